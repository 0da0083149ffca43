//! `cargo xtask render` and `cargo xtask scenes` end to end: the frame the
//! binary writes for the Embree reference pose, in the documented world
//! frame and yaw convention, and clean failures on bad input.

use std::path::PathBuf;

mod common;
use common::run;

fn ray(name: &str) -> PathBuf {
    xtask::workspace_root().join("data/peers/ray").join(name)
}

#[test]
fn render_writes_the_embree_frame() {
    let out = std::env::temp_dir().join(format!("xtask-render-{}", std::process::id()));
    // Pose 6 of poses.json: Z-up (19.275, 15.725, 0.88), yaw 2.258253 along
    // (cos, sin, 0). Our frame: (x, z, -y), yaw - pi/2.
    let yaw = format!("{}", 2.258253f64 - std::f64::consts::FRAC_PI_2);
    let scene = ray("house.ply");
    let (ok, stdout, stderr) = run(&[
        "render",
        "--scene",
        scene.to_str().expect("utf8"),
        "--up",
        "z",
        "--pos",
        "19.275,0.88,-15.725",
        "--yaw",
        &yaw,
        "--size",
        "256x256",
        "--hfov",
        "90",
        "--max-depth",
        "1000",
        "--out",
        out.to_str().expect("utf8"),
        "--repeat",
        "2",
    ]);
    assert!(ok, "{stderr}");
    let line: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON line");
    assert!(line["mrays_per_s"].as_f64().expect("rate") > 0.0);
    let ours = xtask::npy::read(&out.join("depth.npy")).expect("depth.npy");
    let theirs = xtask::npy::read(&ray("depth_house_256_pose6.npy")).expect("reference");
    assert_eq!(ours.shape, vec![256, 256]);
    assert_eq!(ours.dtype, xtask::npy::Dtype::F32);
    let close = ours
        .data
        .iter()
        .zip(&theirs.data)
        .filter(|(a, b)| (*a - *b).abs() <= 1e-3)
        .count();
    assert!(
        close as f64 >= 0.995 * 65536.0,
        "{close} of 65536 pixels within 1 mm"
    );
    let png = image::open(out.join("rgb.png")).expect("rgb.png").to_rgb8();
    assert_eq!(png.dimensions(), (256, 256));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn render_and_scenes_fail_cleanly() {
    for (args, needle) in [
        (
            vec![
                "render",
                "--scene",
                "/nonexistent/x.glb",
                "--pos",
                "0,1,0",
                "--yaw",
                "0",
                "--out",
                "/tmp/x",
            ],
            "x.glb",
        ),
        (
            vec![
                "render", "--scene", "a.glb", "--up", "w", "--pos", "0,1,0", "--yaw", "0", "--out",
                "/tmp/x",
            ],
            "unknown up axis",
        ),
        (
            vec![
                "render", "--scene", "a.glb", "--pos", "0,1", "--yaw", "0", "--out", "/tmp/x",
            ],
            "X,Y,Z",
        ),
        (
            vec!["scenes", "--dataset", "no-such-dataset"],
            "no-such-dataset",
        ),
    ] {
        let (ok, _, err) = run(&args);
        assert!(!ok, "{args:?} should fail");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: expected {needle:?} in {err}"
        );
    }
}

#[test]
fn scenes_lists_the_bundled_floor_plans() {
    let (ok, stdout, stderr) = run(&["scenes", "--dataset", "floorplans", "--split", "test"]);
    assert!(ok, "{stderr}");
    let rows = stdout
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| scene"))
        .count();
    assert!(rows >= 5, "{stdout}");
}
