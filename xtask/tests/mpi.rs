//! Data-parallel training under `mpirun -np 2` on one machine (the runner's
//! `mpi` feature; `cargo test -p xtask --features mpi --test mpi`): the
//! ranks keep one network bit for bit, an update's averaged gradient is
//! the gradient over the union of the ranks' mini-batches, and a killed
//! rank fails the run, leaving the last checkpoint whole to resume from.

#![cfg(feature = "mpi")]

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{s, tmp, xtask, TINY};

/// [`TINY`] with `episodes` episodes and two mini-batches an epoch.
fn tiny(episodes: u32) -> String {
    TINY.replace("episodes = 6", &format!("episodes = {episodes}"))
        .replace("minibatches = 1", "minibatches = 2")
}

/// `mpirun -np 2` with what a root shell in a container needs, and
/// oversubscription allowed (CI machines may count fewer slots).
fn mpirun() -> Command {
    let mut c = Command::new("mpirun");
    c.args(["-np", "2", "--oversubscribe"])
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        // No network interfaces to probe between two local processes.
        .env("OMPI_MCA_btl", "self,vader")
        .env("OMPI_MCA_rmaps_base_oversubscribe", "1");
    c
}

fn train_args<'a>(cfg: &'a Path, out: &'a Path) -> Vec<&'a str> {
    vec![
        env!("CARGO_BIN_EXE_xtask"),
        "train",
        "--distributed",
        "--preset",
        "quick",
        "--config",
        s(cfg),
        "--out",
        s(out),
        "--quiet",
        "--threads",
        "1",
    ]
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn json(p: &Path) -> serde_json::Value {
    let t = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&t).expect("JSON")
}

fn metrics(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str(l).expect("metrics line"))
        .collect()
}

#[test]
fn two_ranks_train_one_network_on_both_ranks_episodes() {
    let d = tmp("mpi-train");
    let cfg = d.join("tiny.toml");
    std::fs::write(&cfg, tiny(8)).expect("config");
    let out = d.join("run");
    let o = mpirun()
        .args(train_args(&cfg, &out))
        .output()
        .expect("mpirun");
    assert!(o.status.success(), "{}", text(&o));
    assert!(out.join("done").exists());
    // Every rank's digest of its parameters, compared after the last
    // update: one network.
    let dist = json(&out.join("distributed.json"));
    assert_eq!(dist["ranks"], 2);
    let digests = dist["parameter_digests"].as_array().expect("digests");
    assert_eq!(digests.len(), 2);
    assert_eq!(digests[0], digests[1], "{dist}");
    // The metrics count both ranks: 2 ranks x 2 environments x 3
    // macro-steps a update, and the budget over both ranks' episodes.
    let m = metrics(&out);
    assert!(m.len() >= 2, "{} updates", m.len());
    for (k, line) in m.iter().enumerate() {
        let c = &line["counters"];
        assert_eq!(c["updates"].as_u64(), Some(k as u64 + 1));
        assert_eq!(c["macro_steps"].as_u64(), Some(12 * (k as u64 + 1)));
        // Every update exchanged its gradients (and timed it).
        assert!(
            line["grad_sync_floats"].as_u64().expect("floats") > 1000,
            "{line}"
        );
        assert!(line["grad_sync_seconds"].as_f64().expect("seconds") >= 0.0);
    }
    let last = &m[m.len() - 1]["counters"];
    assert!(last["episodes"].as_u64().expect("episodes") >= 8);
    let finished: usize = m
        .iter()
        .map(|l| l["finished_coverage"].as_array().map_or(0, Vec::len))
        .sum();
    assert_eq!(Some(finished as u64), last["episodes"].as_u64());
    // The checkpoint carries both ranks' places, and one process refuses
    // to resume it.
    let bytes = std::fs::read(out.join("checkpoint.safetensors")).expect("checkpoint");
    let meta = agent::oc::read_checkpoint_meta(&bytes).expect("meta");
    assert_eq!(meta.ranks.len(), 2);
    std::fs::remove_file(out.join("done")).expect("rm done");
    let o = xtask()
        .args(["train", "--preset", "quick", "--config", s(&cfg)])
        .args(["--out", s(&out), "--resume", "--quiet"])
        .output()
        .expect("run");
    assert!(!o.status.success());
    assert!(text(&o).contains("2 ranks"), "{}", text(&o));
}

/// The MPI side of `an_update_averages_to_the_gradient_over_both_ranks_batches`
/// (run by it under mpirun; ignored on its own).
#[test]
#[ignore = "a rank of the gradient test: run by it under mpirun"]
fn rank_of_the_gradient_test() {
    use nn::{Grads, Graph, Kind, ParamStore, Tensor, Workspace};
    let session = xtask::distributed::Session::start().expect("MPI");
    let c = session.collective();
    let (n, d) = (6usize, 5usize);
    let mut store = ParamStore::new();
    let mut rng = nn::Rng::new(7);
    let w: Vec<f32> = (0..2 * d).map(|_| rng.normal()).collect();
    let wid = store
        .add("w", Kind::Param, Tensor::new(&[2, d], w).expect("w"))
        .expect("add");
    let bid = store
        .add(
            "b",
            Kind::Param,
            Tensor::new(&[2], vec![0.3, -0.2]).expect("b"),
        )
        .expect("add");
    // The whole batch, the same on both ranks; rank r takes rows
    // r*n..(r+1)*n of it.
    let xs: Vec<f32> = (0..2 * n * d).map(|_| rng.normal()).collect();
    let ys: Vec<f32> = (0..2 * n * 2).map(|_| rng.normal()).collect();
    let grad_of = |rows: std::ops::Range<usize>| -> Grads {
        let m = rows.len();
        let mut g = Graph::new(&store, Workspace::new());
        let x =
            g.input(Tensor::new(&[m, d], xs[rows.start * d..rows.end * d].to_vec()).expect("x"));
        let y =
            g.input(Tensor::new(&[m, 2], ys[rows.start * 2..rows.end * 2].to_vec()).expect("y"));
        let (wv, bv) = (g.param(wid), g.param(bid));
        let h = g.linear(x, wv, Some(bv)).expect("linear");
        let t = g.tanh(h);
        let l = g.mse(t, y).expect("mse");
        let mut grads = Grads::new();
        g.backward(l, &mut grads).expect("backward");
        grads
    };
    let r = c.rank();
    let mut mine = grad_of(r * n..(r + 1) * n);
    let mut extra = [r as f32];
    let floats = agent::oc::collective::mean_gradients(&*c, &mut mine, &mut extra).expect("mean");
    assert_eq!(floats, 2 * d + 2 + 1, "w, b and the one extra figure");
    assert_eq!(extra[0], 0.5);
    let union = grad_of(0..2 * n);
    let mut worst = 0.0f32;
    for id in [wid, bid] {
        let (a, b) = (mine.get(id).expect("grad"), union.get(id).expect("grad"));
        for (x, y) in a.data().iter().zip(b.data()) {
            worst = worst.max((x - y).abs() / y.abs().max(1e-3));
        }
    }
    println!("rank {r}: worst relative difference {worst:e}");
    assert!(worst < 1e-5, "rank {r}: {worst}");
}

#[test]
fn an_update_averages_to_the_gradient_over_both_ranks_batches() {
    let me = std::env::current_exe().expect("test binary");
    let o = mpirun()
        .arg(me)
        .args([
            "--exact",
            "rank_of_the_gradient_test",
            "--ignored",
            "--nocapture",
        ])
        .output()
        .expect("mpirun");
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    for r in 0..2 {
        assert!(t.contains(&format!("rank {r}: worst relative")), "{t}");
    }
}

/// The processes of `out`'s run with Open MPI rank `rank`.
fn rank_pids(out: &Path, rank: usize) -> Vec<u32> {
    let want = format!("OMPI_COMM_WORLD_RANK={rank}");
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let env = std::fs::read(e.path().join("environ")).unwrap_or_default();
        let has = |hay: &[u8], n: &str| hay.split(|&b| b == 0).any(|w| w == n.as_bytes());
        if has(&cmd, s(out)) && has(&env, &want) {
            pids.push(pid);
        }
    }
    pids
}

#[test]
fn a_killed_rank_fails_the_run_and_the_last_checkpoint_resumes() {
    let d = tmp("mpi-kill");
    let cfg = d.join("tiny.toml");
    std::fs::write(&cfg, tiny(40)).expect("config");
    let out = d.join("run");
    let mut child = mpirun()
        .args(train_args(&cfg, &out))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("mpirun");
    let ckpt = out.join("checkpoint.safetensors");
    let t0 = Instant::now();
    while !ckpt.exists() && t0.elapsed() < Duration::from_secs(600) {
        assert!(child.try_wait().expect("wait").is_none(), "ended early");
        std::thread::sleep(Duration::from_millis(20));
    }
    let pids = rank_pids(&out, 1);
    assert_eq!(pids.len(), 1, "rank 1's process: {pids:?}");
    let killed = Command::new("kill")
        .args(["-KILL", &pids[0].to_string()])
        .status()
        .expect("kill");
    assert!(killed.success());
    let o = child.wait_with_output().expect("mpirun");
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    assert!(!out.join("done").exists());
    // Open MPI names the rank and how it ended.
    assert!(t.contains("rank 1") && t.contains("signal 9"), "{t}");
    // The checkpoint on disk is whole, and two ranks finish the run from it.
    let bytes = std::fs::read(&ckpt).expect("checkpoint");
    agent::oc::verify_checkpoint(&bytes).expect("a whole checkpoint");
    let at = agent::oc::read_checkpoint_meta(&bytes)
        .expect("meta")
        .counters
        .updates;
    let mut args = train_args(&cfg, &out);
    args.push("--resume");
    let o = mpirun().args(args).output().expect("mpirun");
    assert!(o.status.success(), "{}", text(&o));
    assert!(out.join("done").exists());
    let updates: Vec<u64> = metrics(&out)
        .iter()
        .map(|l| l["counters"]["updates"].as_u64().expect("updates"))
        .collect();
    let want: Vec<u64> = (1..=updates.len() as u64).collect();
    assert_eq!(updates, want, "resumed after update {at}");
    assert!(updates.len() as u64 > at);
}
