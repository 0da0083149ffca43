//! A short soak (two cycles): every dataset, the frontier agents and a learned
//! policy, recordings written and deleted; it fails if the memory floor or
//! the open descriptors grow after warm-up. (Its own process: the leak
//! self-check is in `soak_leak.rs`.)

use std::sync::atomic::AtomicBool;

// The live heap is what the soak judges: this allocator keeps it.
#[global_allocator]
static A: testkit::Counting = testkit::Counting;

use xtask::soak::{soak, Sample, SoakArgs};

#[test]
fn two_cycles_over_every_dataset_hold_memory_and_descriptors_flat() {
    let out = testkit::tmp("soak");
    let a = SoakArgs {
        hours: None,
        // Two whole cycles (six datasets x three agents), each episode
        // giving a sample: what is judged does not depend on the
        // machine's speed.
        minutes: None,
        episodes: Some(36),
        sample_s: 1e-3,
        steps: 60,
        record_every: 10,
        checkpoint: None,
        max_growth: 0.02,
        seed: 0,
        out: out.clone(),
        leak_kb_per_episode: 0,
    };
    let s = soak(&a, &AtomicBool::new(false), Some(testkit::live_bytes)).expect("soak");
    eprintln!("{s:?}");
    assert_eq!(s.episodes, 36, "{s:?}");
    assert!(s.recordings >= 3, "{s:?}");
    assert!(
        s.flat,
        "memory floor {:+.2} % or descriptors {} -> {} grew: {s:?}",
        100.0 * s.growth,
        s.fds_start,
        s.fds_end
    );
    assert!(
        !out.join("recording.mcap").exists(),
        "recordings are deleted"
    );
    let samples: Vec<Sample> = std::fs::read_to_string(out.join("soak.jsonl"))
        .expect("samples")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a sample"))
        .collect();
    // One sample before each episode and one at the end.
    assert_eq!(samples.len(), 37, "{} samples", samples.len());
    assert!(samples.windows(2).all(|w| w[0].t_s < w[1].t_s));
    assert!(out.join("soak.png").exists() && out.join("summary.json").exists());
    let _ = std::fs::remove_dir_all(&out);
}
