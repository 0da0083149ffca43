//! A short run of `cargo xtask fuzz` over every loader, so that a
//! regression (a panic, a hang, an oversized allocation on malformed
//! input) fails CI: 20 000 mutated inputs per loader, fixed seeds. The
//! long run is `cargo xtask fuzz all --iterations 10000000`.

use std::time::Duration;

#[global_allocator]
static A: testkit::Counting = testkit::Counting;

/// Inputs per loader.
const INPUTS: u64 = 20_000;
/// Bytes one input may ask the allocator for, in all (not at once).
const ALLOC_CAP: u64 = 1 << 30;

fn fuzz(target: &str) {
    let out = testkit::tmp(&format!("fuzz-{target}"));
    let bytes = || testkit::thread_allocations().1;
    // A hang detector, not a speed test: far above any input's time.
    let r = xtask::fuzz::fuzz(
        target,
        INPUTS,
        1,
        Duration::from_secs(10),
        &out,
        Some((&bytes, ALLOC_CAP)),
    )
    .expect("fuzz run");
    assert_eq!(r.inputs, INPUTS);
    assert!(
        r.panics.is_empty() && r.slow.is_empty(),
        "{target}: {} panics or oversized allocations ({:?}), {} inputs over 10 s",
        r.panics.len(),
        r.panics.first(),
        r.slow.len()
    );
    assert!(r.accepted > 0 && r.refused > 0, "{target}: {r:?}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn glb() {
    fuzz("glb");
}

#[test]
fn obj() {
    fuzz("obj");
}

#[test]
fn ply() {
    fuzz("ply");
}

#[test]
fn ros_yaml() {
    fuzz("ros-yaml");
}

#[test]
fn ros_image() {
    fuzz("ros-image");
}

#[test]
fn houseexpo() {
    fuzz("houseexpo");
}

#[test]
fn pointnav() {
    fuzz("pointnav");
}

#[test]
fn checkpoint() {
    fuzz("checkpoint");
}

#[test]
fn toml_config() {
    fuzz("toml");
}
