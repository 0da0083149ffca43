//! `cargo xtask fmm` end to end: the binary's output against scikit-fmm, and
//! bad input giving a clear message and a non-zero exit, never a panic.

use std::path::{Path, PathBuf};

mod common;
use common::{run, tmp};

fn fixture(name: &str) -> PathBuf {
    xtask::workspace_root().join("data/peers/fmm").join(name)
}

fn assert_clean_failure(args: &[&str], needle: &str) {
    let (ok, _, err) = run(args);
    assert!(!ok, "{args:?} should fail");
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    assert!(
        err.contains(needle),
        "{args:?}: expected {needle:?} in: {err}"
    );
}

#[test]
fn writes_the_scikit_fmm_field_and_times_it() {
    let dir = tmp("fmm-ok");
    let out = dir.join("d.npy");
    let grid = fixture("grid_house_512.pgm");
    let (ok, stdout, err) = run(&[
        "fmm",
        "--grid",
        grid.to_str().expect("utf8"),
        "--goal",
        "447,437",
        "--order",
        "2",
        "--out",
        out.to_str().expect("utf8"),
        "--repeat",
        "2",
    ]);
    assert!(ok, "{err}");
    let line: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON line");
    assert!(line["median_ms"].as_f64().expect("median_ms") > 0.0);
    let ours = xtask::npy::read(&out).expect("our field");
    let theirs = xtask::npy::read(&fixture("fmm_grid_house_512_order2.npy")).expect("reference");
    assert_eq!(ours.shape, theirs.shape);
    assert_eq!(ours.dtype, xtask::npy::Dtype::F64);
    for (a, b) in ours.data.iter().zip(&theirs.data) {
        assert_eq!(a.is_nan(), b.is_nan());
        if !a.is_nan() {
            assert!((a - b).abs() < 1e-3);
        }
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_input_fails_cleanly() {
    let dir = tmp("fmm-bad");
    let grid = fixture("grid_house_512.pgm");
    let g = grid.to_str().expect("utf8");
    let missing = dir.join("missing.pgm");
    assert_clean_failure(
        &[
            "fmm",
            "--grid",
            missing.to_str().expect("utf8"),
            "--goal",
            "1,1",
        ],
        "missing.pgm",
    );
    let malformed = dir.join("broken.pgm");
    std::fs::write(&malformed, b"P5\n512 512\n255\n\x00\x01").expect("write");
    assert_clean_failure(
        &[
            "fmm",
            "--grid",
            malformed.to_str().expect("utf8"),
            "--goal",
            "1,1",
        ],
        "broken.pgm",
    );
    let garbage = dir.join("garbage.pgm");
    std::fs::write(&garbage, b"not an image at all").expect("write");
    assert_clean_failure(
        &[
            "fmm",
            "--grid",
            garbage.to_str().expect("utf8"),
            "--goal",
            "1,1",
        ],
        "garbage.pgm",
    );
    let truncated_npy = dir.join("short.npy");
    let mut bytes = xtask::npy::encode(&[4, 4], xtask::npy::Dtype::U8, &[0.0; 16]);
    bytes.truncate(bytes.len() - 3);
    std::fs::write(&truncated_npy, bytes).expect("write");
    assert_clean_failure(
        &[
            "fmm",
            "--grid",
            truncated_npy.to_str().expect("utf8"),
            "--goal",
            "1,1",
        ],
        "short.npy",
    );
    let unknown = dir.join("grid.txt");
    std::fs::write(&unknown, b"0 1").expect("write");
    assert_clean_failure(
        &[
            "fmm",
            "--grid",
            unknown.to_str().expect("utf8"),
            "--goal",
            "1,1",
        ],
        "unknown grid format",
    );
    assert_clean_failure(
        &["fmm", "--grid", g, "--goal", "512,3"],
        "outside the 512x512 grid",
    );
    assert_clean_failure(&["fmm", "--grid", g, "--goal", "3,-4"], "ROW,COL");
    assert_clean_failure(&["fmm", "--grid", g, "--goal", "3"], "ROW,COL");
    assert_clean_failure(
        &["fmm", "--grid", g, "--goal", "1,1", "--order", "3"],
        "--order must be 1 or 2",
    );
    // Find an obstacle cell of the house grid for the goal-on-obstacle case.
    let house = xtask::grid::load(Path::new(g)).expect("grid");
    let i = house.free.iter().position(|f| !f).expect("an obstacle");
    let goal = format!("{},{}", i / house.cols, i % house.cols);
    assert_clean_failure(&["fmm", "--grid", g, "--goal", &goal], "on an obstacle");
    std::fs::remove_dir_all(dir).ok();
}
