//! A short run of `cargo xtask fuzz` over every loader, so that a
//! regression (a panic, a hang, an oversized allocation on malformed
//! input) fails CI: 20 000 mutated inputs per loader, fixed seeds. The
//! long run is `cargo xtask fuzz all --iterations 10000000`.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use xtask::fuzz::FuzzRun;

mod common;

#[global_allocator]
static A: testkit::Counting = testkit::Counting;

/// Inputs per loader.
const INPUTS: u64 = 20_000;
/// Bytes one input may ask the allocator for, in all (not at once).
const ALLOC_CAP: u64 = 1 << 30;

fn fuzz(target: &str) {
    let out = testkit::tmp(&format!("fuzz-{target}"));
    fn bytes() -> u64 {
        testkit::thread_allocations().1
    }
    // A hang detector, not a speed test: far above any input's time.
    let done = AtomicU64::new(0);
    let run = FuzzRun {
        iterations: INPUTS,
        seed: 1,
        jobs: 1,
        time_limit: Duration::from_secs(10),
        out: &out,
        allocated: Some((bytes, ALLOC_CAP)),
        stop: &AtomicBool::new(false),
        done: &done,
    };
    let r = xtask::fuzz::fuzz(target, &run).expect("fuzz run");
    assert_eq!(r.inputs, INPUTS);
    assert_eq!(done.into_inner(), INPUTS);
    assert!(
        r.panics.is_empty() && r.over_cap.is_empty() && r.slow.is_empty(),
        "{target}: {} panics ({:?}), {} oversized allocations ({:?}), {} inputs over 10 s",
        r.panics.len(),
        r.panics.first(),
        r.over_cap.len(),
        r.over_cap.first(),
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

/// `cargo xtask fuzz` meters every input with its own allocator: with a
/// 0 MiB cap each input is over it (a finding, the run fails, the input is
/// kept), with the default cap none is; two workers share the inputs. A
/// 0 s time limit makes every input a slow one.
#[test]
fn the_command_holds_inputs_to_the_allocation_cap_over_two_workers() {
    let out = testkit::tmp("fuzz-cli-cap");
    let dir = out.to_str().expect("utf-8");
    let args = |cap: &'static str| {
        [
            "fuzz",
            "toml",
            "--iterations",
            "40",
            "--seed",
            "3",
            "--jobs",
            "2",
            "--alloc-cap-mib",
            cap,
            "--out",
            dir,
        ]
    };
    // The row's cells: loader, inputs, ..., over the cap (8th).
    let cells = |table: &str| -> Vec<String> {
        let row = table.lines().find(|l| l.starts_with("| toml |"));
        row.expect("a row")
            .split('|')
            .map(|c| c.trim().to_string())
            .collect()
    };
    let (ok, table, err) = common::run(&args("1024"));
    assert!(ok, "{err}");
    let row = cells(&table);
    assert_eq!((row[2].as_str(), row[8].as_str()), ("40", "0"), "{table}");
    let (ok, table, err) = common::run(&args("0"));
    assert!(!ok && err.contains("findings"), "{table}\n{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(cells(&table)[8], "40", "every input allocates: {table}");
    let kept = std::fs::read_dir(&out).expect("findings kept").count();
    assert_eq!(kept, 40, "one file a finding");
    // A time limit of 0 s: every input is over it, timed again or not.
    let mut slow: Vec<&str> = args("1024").to_vec();
    slow.extend(["--time-limit", "0"]);
    let (ok, table, err) = common::run(&slow);
    assert!(!ok && err.contains("findings"), "{table}\n{err}");
    assert_eq!(cells(&table)[7], "40", "every input is slow: {table}");
    let _ = std::fs::remove_dir_all(&out);
}

/// A stop (the command's Ctrl-C) ends every worker after the input under
/// way: the report counts what ran, each input once.
#[test]
fn a_stop_ends_the_run_with_the_inputs_that_ran() {
    let out = testkit::tmp("fuzz-stop");
    let (stop, done) = (AtomicBool::new(false), AtomicU64::new(0));
    let run = FuzzRun {
        iterations: 1_000_000,
        seed: 2,
        jobs: 2,
        time_limit: Duration::from_secs(10),
        out: &out,
        allocated: None,
        stop: &stop,
        done: &done,
    };
    let r = std::thread::scope(|s| {
        let h = s.spawn(|| xtask::fuzz::fuzz("toml", &run));
        while done.load(Ordering::Relaxed) < 200 && !h.is_finished() {
            std::thread::sleep(Duration::from_millis(5));
        }
        stop.store(true, Ordering::Relaxed);
        h.join().expect("no panic")
    })
    .expect("fuzz run");
    assert!((200..1_000_000).contains(&r.inputs), "{r:?}");
    assert_eq!(r.inputs, done.load(Ordering::Relaxed));
    assert_eq!(r.accepted + r.refused + r.panics.len() as u64, r.inputs);
    let _ = std::fs::remove_dir_all(&out);
}
