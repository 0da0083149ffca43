//! The soak's growth test catches a leak: 4 MiB kept per episode.

use std::sync::atomic::AtomicBool;

// The live heap is what the soak judges: this allocator keeps it.
#[global_allocator]
static A: testkit::Counting = testkit::Counting;

use xtask::soak::{soak, SoakArgs};

#[test]
fn a_leak_of_a_few_mebibytes_an_episode_fails_the_soak() {
    let out = testkit::tmp("soak-leak");
    let a = SoakArgs {
        hours: None,
        // A fixed count of episodes, each giving a sample: the window
        // (the second half) holds about 12 on any machine.
        minutes: None,
        episodes: Some(24),
        sample_s: 1e-3,
        steps: 20,
        record_every: 1000,
        checkpoint: None,
        max_growth: 0.02,
        seed: 0,
        out: out.clone(),
        leak_kb_per_episode: 4096,
    };
    let s = soak(&a, &AtomicBool::new(false), Some(testkit::live_bytes)).expect("soak");
    assert!(!s.flat && s.live_growth.is_some_and(|g| g > 0.1), "{s:?}");
    let _ = std::fs::remove_dir_all(&out);
}
