//! Scenes, ground truth, body and renderer against closed-form cases; the
//! bundled data; the procedural generator's determinism and connectivity.

use std::f32::consts::{FRAC_PI_2, PI};
use std::path::{Path, PathBuf};

use glam::Vec3;
use mapping::synthetic::BoxRoom;
use mapping::{CameraPose, GridGeometry};
use sim::dataset::{Dataset, SceneAsset, Split};
use sim::floorplan::{extrude, FloorPlanOptions, OccupancyGrid};
use sim::pointnav::load_pointnav;
use sim::procgen::{generate, Family};
use sim::{
    Action, ActionConfig, AgentPose, AgentSpec, Camera, Footprint, Frame, MeshBuilder, Raycaster,
    RenderOptions, Scene, World,
};

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data")
}

fn agent() -> AgentSpec {
    AgentSpec::from_file(&data().join("agents/agent.urdf")).expect("bundled URDF")
}

fn scene_of(room: &BoxRoom) -> Scene {
    let mut m = MeshBuilder::default();
    let (x0, z0) = room.min;
    let (x1, z1) = room.max;
    let c = [200, 100, 50];
    m.horizontal(0.0, (x0, z0), (x1, z1), c);
    m.horizontal(room.height, (x0, z0), (x1, z1), c);
    m.wall((x0, z0), (x1, z0), 0.0, room.height, c);
    m.wall((x1, z0), (x1, z1), 0.0, room.height, c);
    m.wall((x1, z1), (x0, z1), 0.0, room.height, c);
    m.wall((x0, z1), (x0, z0), 0.0, room.height, c);
    for (a, b) in &room.boxes {
        m.cuboid(*a, *b, [50, 50, 200]);
    }
    m.build(Path::new("box-room"))
        .expect("valid")
        .with_floor_y(0.0)
}

#[test]
fn raycaster_matches_the_analytic_box_room() {
    let room = BoxRoom::furnished();
    let scene = scene_of(&room);
    let caster = Raycaster::new(&scene);
    let cam = Camera {
        width: 61,
        height: 47,
        hfov_rad: 1.4,
        max_depth_m: 1000.0,
    };
    let k = cam.intrinsics();
    let mut frame = Frame::default();
    let mut reference = vec![0.0; cam.width * cam.height];
    for (i, pos) in [
        Vec3::new(0.3, 1.25, 0.2),
        Vec3::new(-5.0, 0.5, 4.0),
        Vec3::new(4.0, 2.0, -3.5),
    ]
    .into_iter()
    .enumerate()
    {
        for yaw in [0.0, 0.7, 2.0, -2.9] {
            let pose = CameraPose::from_yaw(pos, yaw);
            caster.render(
                &scene,
                &cam,
                &pose,
                RenderOptions {
                    rgb: true,
                    parallel: i % 2 == 0,
                },
                &mut frame,
            );
            room.render_depth(&k, &pose, 1000.0, &mut reference);
            // Rays grazing a box edge may go either way (the tracer keeps a
            // 1e-6 barycentric slack so that shared edges never leak).
            let bad: Vec<(usize, f32, f32)> = frame
                .depth
                .iter()
                .zip(&reference)
                .enumerate()
                .filter(|(_, (&a, &b))| (a - b).abs() > 1e-4 * b.max(1.0))
                .map(|(p, (&a, &b))| (p, a, b))
                .collect();
            assert!(
                bad.len() <= frame.depth.len() / 500,
                "pose {pos} yaw {yaw}: {} pixels differ: {:?}",
                bad.len(),
                &bad[..bad.len().min(5)]
            );
            assert!(
                frame.rgb.chunks(3).all(|px| px.iter().any(|&c| c > 0)),
                "every pixel is lit"
            );
        }
    }
    // Range clip: nothing within 0.5 m reads 0.
    let short = Camera {
        max_depth_m: 0.5,
        ..cam
    };
    caster.render(
        &scene,
        &short,
        &CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0),
        RenderOptions::default(),
        &mut frame,
    );
    assert!(frame.depth.iter().all(|&d| d == 0.0));
}

#[test]
fn scalar_cast_agrees_with_packets() {
    let scene = scene_of(&BoxRoom::furnished());
    let caster = Raycaster::new(&scene);
    // Above the desk: at y = 1 the ray would graze the desk top's edge,
    // which the triangle test's slack counts as a hit on the desk's side.
    let hit = caster
        .cast(Vec3::new(0.0, 1.25, 0.0), Vec3::new(1.0, 0.0, 0.0), 100.0)
        .expect("wall");
    assert!(
        (hit.t - 6.0).abs() < 1e-5,
        "east wall at x = 6, got {}",
        hit.t
    );
    let hit = caster
        .cast(Vec3::new(2.0, 2.0, 0.0), Vec3::NEG_Y, 100.0)
        .expect("desk top");
    assert!(
        (hit.t - 1.0).abs() < 1e-5,
        "desk top at y = 1, got {}",
        hit.t
    );
    assert!(
        caster
            .cast(Vec3::new(0.0, 1.25, 0.0), Vec3::X, 5.0)
            .is_none(),
        "beyond t_max"
    );
}

fn rect_grid(w_m: f32, d_m: f32) -> OccupancyGrid {
    let cell = 0.05;
    let (cols, rows) = (
        (w_m / cell).round() as usize + 2,
        (d_m / cell).round() as usize + 2,
    );
    let mut solid = vec![false; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            solid[r * cols + c] = r == 0 || c == 0 || r == rows - 1 || c == cols - 1;
        }
    }
    OccupancyGrid {
        rows,
        cols,
        cell_m: cell,
        x0: -cell,
        z0: -cell,
        solid,
        label: None,
    }
}

#[test]
fn explorable_area_of_a_rectangle_is_the_eroded_rectangle() {
    let scene = extrude(
        &rect_grid(4.0, 3.0),
        Path::new("rect"),
        &FloorPlanOptions::default(),
    )
    .expect("extrudes");
    let fp = Footprint::default();
    let asset = SceneAsset::new(scene, &fp, 0.05).expect("navigable");
    // Walls are the inner faces of the border cells: free interior 4 x 3 m.
    // Cell centres at least r + half a cell from a blocked cell centre.
    let expect = (4.0 - 2.0 * 0.2) * (3.0 - 2.0 * 0.2);
    let got = asset.component.area_m2 as f32;
    assert!(
        (got - expect).abs() < 0.1 * expect,
        "explorable {got} m2, expected about {expect}"
    );
    // The mask in a map grid centred on the start covers the same cells.
    let start = asset.start_poses(1, 1)[0];
    let map = GridGeometry::centred_on(512, 512, 0.05, start.x, start.z);
    let (mask, area) = asset.explorable_in(&start, &map);
    assert_eq!(mask.count_ones(), asset.component.cells);
    assert!((area as f32 - got).abs() < 1e-3);
}

#[test]
fn body_stops_at_walls_and_slides_along_them() {
    let scene = extrude(
        &rect_grid(4.0, 3.0),
        Path::new("rect"),
        &FloorPlanOptions::default(),
    )
    .expect("extrudes");
    let spec = agent();
    let mut world = World::new(&scene, &spec, 0.1).expect("world");
    let cfg = ActionConfig::default();
    // Facing -Z (north wall at z = 0) from z = 1: three free steps, then blocked.
    world.reset(AgentPose {
        x: 2.0,
        z: 1.0,
        yaw: 0.0,
    });
    let mut moved = Vec::new();
    for _ in 0..5 {
        let o = world.act(Action::MoveForward, &cfg);
        moved.push((o.moved_m, o.collided));
    }
    assert!(
        moved[..3]
            .iter()
            .all(|&(m, c)| (m - 0.25).abs() < 1e-3 && !c),
        "{moved:?}"
    );
    assert!(
        moved[4].1 && moved[4].0 < 1e-3,
        "blocked at the wall: {moved:?}"
    );
    let z = world.pose().z;
    assert!(
        (z - spec.radius_m).abs() < 0.02,
        "stops one radius from the wall, z = {z}"
    );
    // 45 degrees to the wall: slides along it (moves in x only).
    world.reset(AgentPose {
        x: 2.0,
        z: 0.22,
        yaw: PI / 4.0,
    });
    let before = world.pose();
    let o = world.act(Action::MoveForward, &cfg);
    let after = world.pose();
    assert!(o.collided && o.moved_m > 0.05 && o.moved_m < 0.25, "{o:?}");
    assert!(
        after.x < before.x - 0.05,
        "slid west along the wall: {before:?} -> {after:?}"
    );
    // Turns change only the heading, by 10 degrees.
    world.act(Action::TurnLeft, &cfg);
    assert!((world.pose().yaw - (PI / 4.0 + cfg.turn_rad)).abs() < 1e-5);
    world.act(Action::TurnRight, &cfg);
    world.act(Action::TurnRight, &cfg);
    assert!((world.pose().yaw - (PI / 4.0 - cfg.turn_rad)).abs() < 1e-5);
}

#[test]
fn procgen_is_deterministic_sized_and_connected() {
    for (family, lo, hi) in [
        (Family::Small, 30.0, 150.0),
        (Family::Large, 150.0, 600.0),
        (Family::Furnished, 35.0, 155.0),
    ] {
        for seed in 0..6 {
            let a = generate(family, seed).expect("generates");
            let b = generate(family, seed).expect("generates");
            assert_eq!(
                a.scene.vertices(),
                b.scene.vertices(),
                "{family:?} {seed}: same seed, same mesh"
            );
            assert_eq!(a.scene.colors(), b.scene.colors());
            assert!(
                (lo..=hi).contains(&a.footprint_m2),
                "{family:?} {seed}: footprint {} m2",
                a.footprint_m2
            );
            assert!(
                a.rooms.len() >= 2,
                "{family:?} {seed}: {} rooms",
                a.rooms.len()
            );
            // Connectivity checked independently of the generator: the
            // navigable component of the rendered geometry touches every room.
            let asset =
                SceneAsset::new(a.scene.clone(), &Footprint::default(), 0.05).expect("navigable");
            let g = asset.topdown.geometry;
            for (k, room) in a.rooms.iter().enumerate() {
                let reached = (room.z0..room.z1).any(|z| {
                    (room.x0..room.x1).any(|x| {
                        let (wx, wz) = ((x as f32 + 0.5) * 0.05, (z as f32 + 0.5) * 0.05);
                        let (r, c) = g.cell_of(wx, wz);
                        g.contains(r, c) && asset.component.mask[r as usize * g.cols + c as usize]
                    })
                });
                assert!(reached, "{family:?} {seed}: room {k} {room:?} unreachable");
            }
            let area = asset.component.area_m2 as f32;
            assert!(
                area > 0.3 * a.footprint_m2 && area < a.footprint_m2,
                "{family:?} {seed}: explorable {area} of {}",
                a.footprint_m2
            );
        }
        assert_ne!(
            generate(family, 1).expect("gen").scene.vertices(),
            generate(family, 2).expect("gen").scene.vertices()
        );
    }
}

#[test]
fn procgen_bytes_are_pinned() {
    // Same seed, same bytes on every machine: a digest of house 7's mesh.
    // If this changes, the generator changed and datasets differ: bump it
    // deliberately and say so in the changelog.
    let h = generate(Family::Small, 7).expect("generates");
    let mut digest: u64 = 0xcbf2_9ce4_8422_2325;
    for v in h.scene.vertices() {
        for x in v.to_array() {
            for b in x.to_le_bytes() {
                digest = (digest ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
            }
        }
    }
    assert_eq!(
        digest,
        16585076555454546205,
        "digest of procgen-small-7 (vertices {})",
        h.scene.vertices().len()
    );
}

fn check_dataset(name: &str, limit: usize) {
    let ds = Dataset::builtin(name, &data()).expect("dataset");
    let spec = agent();
    let fp = Footprint {
        radius_m: spec.radius_m,
        height_m: spec.height_m,
        step_m: 0.1,
    };
    let cfg = ActionConfig::default();
    assert!(!ds.split(Split::All).is_empty());
    for entry in ds.split(Split::All).into_iter().take(limit) {
        let scene = ds
            .load(entry)
            .unwrap_or_else(|e| panic!("{name}/{}: {e}", entry.id));
        let asset = SceneAsset::new(scene, &fp, 0.05)
            .unwrap_or_else(|e| panic!("{name}/{}: {e}", entry.id));
        assert!(
            asset.component.area_m2 > 1.0,
            "{}: explorable {} m2",
            entry.id,
            asset.component.area_m2
        );
        let mut world = World::new(&asset.scene, &spec, fp.step_m).expect("world");
        for start in asset.start_poses(0, 2) {
            assert!(
                !world.collides_at(start),
                "{}: start {start:?} inside geometry",
                entry.id
            );
            world.reset(start);
            let mut moved = 0.0;
            for _ in 0..36 {
                moved += world.act(Action::MoveForward, &cfg).moved_m;
                world.act(Action::TurnLeft, &cfg);
            }
            assert!(
                moved > 0.25,
                "{}: agent at {start:?} cannot move (moved {moved} m)",
                entry.id
            );
            assert!(
                (world.pose().yaw - start.yaw.rem_euclid(2.0 * PI)).abs() < 1e-3
                    || (world.pose().yaw - start.yaw).abs() > 6.0
            );
        }
    }
}

#[test]
fn bundled_floor_plans_load_and_are_walkable() {
    check_dataset("floorplans", usize::MAX);
}

#[test]
fn bundled_meshes_load_and_are_walkable() {
    check_dataset("meshes", usize::MAX);
}

#[test]
fn procedural_houses_are_walkable_from_their_starts() {
    check_dataset("procgen-small", 12);
    check_dataset("procgen-large", 4);
    check_dataset("procgen-furnished", 12);
    check_dataset("procgen-wide", 4);
}

/// The wide family is what it is for: every building is longer than the
/// default 25.6 m map, and their explorable floors are large.
#[test]
fn wide_buildings_exceed_the_default_map() {
    let ds = Dataset::builtin("procgen-wide", &data()).expect("dataset");
    let spec = agent();
    let fp = Footprint {
        radius_m: spec.radius_m,
        height_m: spec.height_m,
        step_m: 0.1,
    };
    for entry in ds.split(Split::All) {
        let scene = ds.load(entry).expect("scene");
        let b = scene.bounds();
        let side = (b.max.x - b.min.x).max(b.max.z - b.min.z);
        assert!(side > 25.6 + 10.0, "{}: {side} m", entry.id);
        let asset = SceneAsset::new(scene, &fp, 0.05).expect("asset");
        assert!(
            asset.component.area_m2 > 300.0,
            "{}: {} m2",
            entry.id,
            asset.component.area_m2
        );
    }
}

/// Rooms with an obstacle 1.2 m or more inside their walls: none in the
/// small houses (their furniture stands against the walls), most in the
/// furnished ones (islands, tables, partitions).
#[test]
fn furnished_houses_have_obstacles_inside_their_rooms() {
    let inner_blocked = |family: Family, seed: u64| -> (usize, usize) {
        let h = generate(family, seed).expect("generates");
        let asset =
            SceneAsset::new(h.scene.clone(), &Footprint::default(), 0.05).expect("navigable");
        let g = asset.topdown.geometry;
        let margin = 24; // cells of 5 cm
        let mut with = 0;
        let mut rooms = 0;
        for room in &h.rooms {
            if room.x1 - room.x0 <= 2 * margin + 4 || room.z1 - room.z0 <= 2 * margin + 4 {
                continue;
            }
            rooms += 1;
            let blocked = (room.z0 + margin..room.z1 - margin).any(|z| {
                (room.x0 + margin..room.x1 - margin).any(|x| {
                    let (wx, wz) = ((x as f32 + 0.5) * 0.05, (z as f32 + 0.5) * 0.05);
                    let (r, c) = g.cell_of(wx, wz);
                    g.contains(r, c) && !asset.component.mask[r as usize * g.cols + c as usize]
                })
            });
            with += usize::from(blocked);
        }
        (with, rooms)
    };
    let (mut small, mut furnished, mut rooms) = (0, 0, 0);
    for seed in 0..6 {
        small += inner_blocked(Family::Small, seed).0;
        let (w, n) = inner_blocked(Family::Furnished, seed);
        furnished += w;
        rooms += n;
    }
    assert_eq!(small, 0, "small houses keep their room centres clear");
    assert!(
        2 * furnished >= rooms,
        "{furnished} of {rooms} furnished rooms have an obstacle inside"
    );
}

#[test]
fn start_poses_are_deterministic() {
    let h = generate(Family::Small, 3).expect("generates");
    let asset = SceneAsset::new(h.scene, &Footprint::default(), 0.05).expect("navigable");
    let a = asset.start_poses(42, 5);
    assert_eq!(a, asset.start_poses(42, 5));
    assert_ne!(a, asset.start_poses(43, 5));
}

#[test]
fn pointnav_starts_read_position_and_heading() {
    use std::io::Write;
    let dir = std::env::temp_dir().join(format!("lexo-pointnav-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let path = dir.join("val.json.gz");
    // Rotation of +90 degrees about +Y: looks along -X, our yaw pi/2.
    let (s, c) = (FRAC_PI_2 / 2.0).sin_cos();
    let json = format!(
        r#"{{"episodes": [{{"episode_id": "0", "scene_id": "gibson/Adrian.glb", "start_position": [1.5, 0.1, -2.0], "start_rotation": [0, {s}, 0, {c}]}}]}}"#
    );
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(json.as_bytes()).expect("gzip");
    std::fs::write(&path, gz.finish().expect("gzip")).expect("write");
    let eps = load_pointnav(&path).expect("loads");
    assert_eq!(eps.len(), 1);
    assert_eq!(eps[0].scene_id, "gibson/Adrian.glb");
    assert!((eps[0].pose.x - 1.5).abs() < 1e-6 && (eps[0].pose.z + 2.0).abs() < 1e-6);
    assert!(
        (eps[0].pose.yaw - FRAC_PI_2).abs() < 1e-5,
        "yaw {}",
        eps[0].pose.yaw
    );
    let _ = std::fs::remove_dir_all(&dir);
}
