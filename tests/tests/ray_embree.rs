//! The packet raycaster against Embree 4 (through embreex) and against parry's
//! `TriMesh` on the furnished house mesh of `data/peers/ray/` (Z up, 1058
//! triangles), pose 6, 256 x 256, 90 degree HFOV, and on a cut of a dense,
//! scan-like mesh.

use std::path::PathBuf;

use mapping::CameraPose;
use sim::{mesh, Camera, Frame, ParryCaster, Raycaster, RenderOptions, UpAxis};
use xtask::npy;

fn fixture(name: &str) -> PathBuf {
    xtask::workspace_root().join("data/peers/ray").join(name)
}

/// Pose `i` of `poses.json` in our frame. The file is Z up and looks along
/// `(cos a, sin a, 0)`; after `(x, y, z) -> (x, z, -y)` that direction is
/// `(cos a, 0, -sin a)`, which is our yaw `a - pi/2` (yaw 0 looks along -Z).
fn pose(i: usize) -> CameraPose {
    let text = std::fs::read_to_string(fixture("poses.json")).expect("poses.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("poses.json parses");
    let p = &json["poses"][i];
    let f = |k: &str| p[k].as_f64().expect("pose field") as f32;
    let position = UpAxis::Z.to_world(glam::Vec3::new(f("x"), f("y"), f("z")));
    CameraPose::from_yaw(position, f("yaw") - std::f32::consts::FRAC_PI_2)
}

fn camera() -> Camera {
    Camera {
        width: 256,
        height: 256,
        hfov_rad: std::f32::consts::FRAC_PI_2,
        max_depth_m: 1000.0,
    }
}

#[test]
fn depth_matches_embree_pose6() {
    let scene = mesh::load_ply(&fixture("house.ply"), UpAxis::Z).expect("house.ply loads");
    assert_eq!(scene.triangles().len(), 1058);
    let caster = Raycaster::new(&scene);
    let mut frame = Frame::default();
    caster.render(
        &scene,
        &camera(),
        &pose(6),
        RenderOptions::default(),
        &mut frame,
    );
    let reference = npy::read(&fixture("depth_house_256_pose6.npy")).expect("Embree depth");
    let triid = npy::read(&fixture("triid_house_256_pose6.npy")).expect("Embree triangle ids");
    assert_eq!(reference.shape, vec![256, 256]);
    let (mut close, mut same_tri, mut hits) = (0usize, 0usize, 0usize);
    for i in 0..256 * 256 {
        let theirs = reference.data[i] as f32;
        let ours = frame.depth[i];
        let their_hit = triid.data[i] >= 0.0;
        assert_eq!(
            ours > 0.0,
            their_hit,
            "hit/miss differs at pixel {i}: ours {ours}, Embree {theirs}"
        );
        hits += usize::from(their_hit);
        if (ours - theirs).abs() <= 1e-3 {
            close += 1;
        }
        if their_hit && frame.triangle[i] as f64 == triid.data[i] {
            same_tri += 1;
        }
    }
    let frac = close as f64 / (256.0 * 256.0);
    assert!(
        frac >= 0.995,
        "only {:.3} % of pixels within 1 mm of Embree",
        100.0 * frac
    );
    // Triangle ids may differ on shared edges only.
    assert!(
        same_tri as f64 >= 0.99 * hits as f64,
        "triangle ids agree on {same_tri} of {hits} hits"
    );
    assert!(frame.rgb.iter().any(|&c| c > 0), "RGB is shaded");
}

/// The run-time choice of vector width (AVX-512 or AVX2 where the CPU has
/// them) changes no bit of a frame against the x86-64 baseline.
#[test]
fn vector_width_changes_nothing() {
    let scene = mesh::load_ply(&fixture("house.ply"), UpAxis::Z).expect("house.ply loads");
    let wide = Raycaster::new(&scene);
    let base = wide.clone().with_baseline_vectors();
    let (mut a, mut b) = (Frame::default(), Frame::default());
    for i in (0..100).step_by(9) {
        let p = pose(i);
        wide.render(&scene, &camera(), &p, RenderOptions::default(), &mut a);
        base.render(&scene, &camera(), &p, RenderOptions::default(), &mut b);
        let bits = |f: &Frame| f.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "pose {i}: depth differs");
        assert_eq!(a.triangle, b.triangle, "pose {i}: triangle ids differ");
        assert_eq!(a.rgb, b.rgb, "pose {i}: RGB differs");
    }
}

#[test]
fn packet_tracer_matches_parry_on_all_poses() {
    let scene = mesh::load_ply(&fixture("house.ply"), UpAxis::Z).expect("house.ply loads");
    let caster = Raycaster::new(&scene);
    let parry = ParryCaster::new(&scene).expect("parry mesh");
    let cam = Camera {
        width: 64,
        height: 48,
        max_depth_m: 6.0,
        ..camera()
    };
    let (mut frame, mut theirs) = (Frame::default(), Vec::new());
    for i in (0..100).step_by(7) {
        let p = pose(i);
        caster.render(
            &scene,
            &cam,
            &p,
            RenderOptions {
                rgb: false,
                parallel: false,
            },
            &mut frame,
        );
        parry.render_depth(&cam, &p, &mut theirs);
        let bad = frame
            .depth
            .iter()
            .zip(&theirs)
            .filter(|(a, b)| (**a - **b).abs() > 1e-3)
            .count();
        assert!(
            bad <= frame.depth.len() / 200,
            "pose {i}: {bad} pixels differ from parry by more than 1 mm"
        );
    }
}

/// A scan-like mesh: `data/peers/ray/dense_cut/`, the triangles of the dense
/// ICL-NUIM office (437 824 triangles, every vertex jittered by 3 mm) that a
/// 64 x 64 patch of one 256 x 256 view sees, with Embree's depth for that
/// patch traced on the whole mesh (`make_cut.py` there).
#[test]
fn depth_matches_embree_on_a_dense_scan() {
    let dir = fixture("dense_cut");
    let scene = mesh::load_ply(&dir.join("office_cut.ply"), UpAxis::Y).expect("office_cut.ply");
    let text = std::fs::read_to_string(dir.join("patch.json")).expect("patch.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("patch.json parses");
    assert_eq!(
        scene.triangles().len() as u64,
        json["triangles"].as_u64().expect("triangles")
    );
    let p = &json["pose"];
    let f = |k: &str| p[k].as_f64().expect("pose field") as f32;
    let pose = CameraPose::from_yaw(glam::Vec3::new(f("x"), f("y"), f("z")), f("yaw"));
    let window = |k: &str| {
        let r = &json["patch"][k];
        let at = |i: usize| r[i].as_u64().expect("patch bound") as usize;
        at(0)..at(1)
    };
    let (rows, cols) = (window("rows"), window("cols"));
    let reference = npy::read(&dir.join("depth_patch.npy")).expect("Embree depth");
    assert_eq!(reference.shape, vec![rows.len(), cols.len()]);
    let caster = Raycaster::new(&scene);
    let mut frame = Frame::default();
    for parallel in [false, true] {
        let opts = RenderOptions {
            rgb: false,
            parallel,
        };
        caster.render(&scene, &camera(), &pose, opts, &mut frame);
        let (mut close, mut hits) = (0usize, 0usize);
        for (k, (v, u)) in rows
            .clone()
            .flat_map(|v| cols.clone().map(move |u| (v, u)))
            .enumerate()
        {
            let theirs = reference.data[k] as f32;
            let ours = frame.depth[v * 256 + u];
            assert_eq!(
                ours > 0.0,
                theirs > 0.0,
                "hit/miss differs at pixel ({u}, {v}): ours {ours}, Embree {theirs}"
            );
            hits += usize::from(theirs > 0.0);
            close += usize::from((ours - theirs).abs() <= 1e-3);
        }
        let n = rows.len() * cols.len();
        assert!(hits > n / 2, "the patch sees the mesh ({hits} of {n} hit)");
        assert!(
            close as f64 >= 0.995 * n as f64,
            "only {close} of {n} patch pixels within 1 mm of Embree"
        );
    }
}
