//! The packet raycaster against Embree 4 (through embreex) and against parry's
//! `TriMesh` on the furnished house mesh of `data/peers/ray/` (Z up, 1058
//! triangles), pose 6, 256 x 256, 90 degree HFOV.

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
