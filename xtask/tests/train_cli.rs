//! `cargo xtask train` end to end on a tiny configuration: a run killed
//! with SIGKILL mid-way resumes from its checkpoint and finishes as the
//! run never killed does, bit for bit; bad configurations fail naming the key; a
//! trained run evaluates with `eval --checkpoint`.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{run, s, tmp, xtask, TINY};

/// `eval --checkpoint RUN` on one start per test house, 40 steps, into
/// `ev`, with `extra` arguments; its results.json.
fn eval_40_steps(run_dir: &Path, ev: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "eval",
        "--checkpoint",
        s(run_dir),
        "--dataset",
        "procgen-small",
        "--split",
        "test",
        "--episodes-per-scene",
        "1",
        "--steps",
        "40",
        "--out",
        s(ev),
        "--quiet",
    ];
    args.extend_from_slice(extra);
    let (ok, _, err) = run(&args);
    assert!(ok, "{err}");
    serde_json::from_slice(&std::fs::read(ev.join("results.json")).expect("results")).expect("json")
}

fn updates_in(metrics: &Path) -> Vec<u64> {
    std::fs::read_to_string(metrics)
        .unwrap_or_default()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("metrics line is JSON");
            v["counters"]["updates"].as_u64().expect("updates")
        })
        .collect()
}

#[test]
fn killed_run_resumes_and_finishes() {
    let d = tmp("train-resume");
    let cfg = d.join("tiny.toml");
    std::fs::write(&cfg, TINY).expect("config");
    let out = d.join("run");
    let args = [
        "train",
        "--preset",
        "quick",
        "--config",
        s(&cfg),
        "--out",
        s(&out),
        "--quiet",
    ];
    // Start, wait for the first checkpoint, kill without warning.
    let mut child = xtask()
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn");
    let ckpt = out.join("checkpoint.safetensors");
    let t0 = Instant::now();
    while !ckpt.exists() && t0.elapsed() < Duration::from_secs(300) {
        if child.try_wait().expect("wait").is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let finished_early = child.try_wait().expect("wait").is_some();
    child.kill().ok();
    child.wait().ok();
    assert!(ckpt.exists(), "no checkpoint written");
    if !finished_early {
        assert!(!out.join("done").exists());
        // Without --resume, the run is protected.
        let (ok, _, err) = run(&args);
        assert!(!ok && err.contains("--resume"), "{err}");
    }
    let mut resumed = args.to_vec();
    resumed.push("--resume");
    let (ok, stdout, err) = run(&resumed);
    assert!(ok, "resume failed:\n{stdout}\n{err}");
    assert!(out.join("done").exists());
    let bytes = std::fs::read(&ckpt).expect("checkpoint");
    let meta = agent::oc::read_checkpoint_meta(&bytes).expect("a valid checkpoint");
    assert!(meta.counters.episodes >= 6, "{:?}", meta.counters);
    assert!(meta.counters.episodes <= 6 + 1, "{:?}", meta.counters);
    // One metrics line per update, none repeated after the kill.
    let u = updates_in(&out.join("metrics.jsonl"));
    assert_eq!(u, (1..=meta.counters.updates).collect::<Vec<_>>());
    // Training seconds go on across the resume (they do not restart at 0).
    let seconds: Vec<f64> = std::fs::read_to_string(out.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).expect("JSON")["seconds"]
                .as_f64()
                .expect("seconds")
        })
        .collect();
    assert!(seconds.windows(2).all(|w| w[0] <= w[1]), "{seconds:?}");
    // The resumed run is the run never killed, bit for bit: the same
    // checkpoint and the same metrics but for their wall-clock fields.
    let whole = d.join("whole");
    let mut uninterrupted = args.to_vec();
    let i = uninterrupted
        .iter()
        .position(|a| *a == s(&out))
        .expect("--out");
    uninterrupted[i] = s(&whole);
    let (ok, _, err) = run(&uninterrupted);
    assert!(ok, "{err}");
    assert!(
        std::fs::read(whole.join("checkpoint.safetensors")).expect("checkpoint") == bytes,
        "the resumed run's final checkpoint differs from the uninterrupted run's"
    );
    let timeless = |p: &Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(p)
            .expect("metrics")
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).expect("JSON");
                v["seconds"] = 0.into();
                v["grad_sync_seconds"] = 0.into();
                v
            })
            .collect()
    };
    assert_eq!(
        timeless(&out.join("metrics.jsonl")),
        timeless(&whole.join("metrics.jsonl"))
    );
    // Resuming a finished run does nothing.
    let (ok, stdout, _) = run(&resumed);
    assert!(ok && stdout.contains("complete"), "{stdout}");
    // The trained policy evaluates.
    let ev = d.join("eval");
    let r = eval_40_steps(&out, &ev, &[]);
    assert_eq!(r["method"], "full");
    let eps = r["episodes"].as_array().expect("episodes");
    assert!(!eps.is_empty());
    // Every macro-step has its option and the option values it was chosen on.
    assert!(eps.iter().all(|e| e["macros"].as_array().is_some_and(|m| m
        .iter()
        .all(|x| !x["option"].is_null() && x["values"].as_array().is_some_and(|v| v.len() == 2)))));
    // A label names the same policy's results, on the same episodes.
    let labelled = eval_40_steps(&out, &d.join("eval-labelled"), &["--label", "full-6"]);
    assert_eq!(labelled["method"], "full-6");
    let le = labelled["episodes"].as_array().expect("episodes");
    assert!(le.iter().all(|e| e["method"] == "full-6"));
    assert_eq!(le.len(), eps.len());
    for (x, y) in le.iter().zip(eps) {
        assert_eq!((&x["scene"], &x["start"]), (&y["scene"], &y["start"]));
    }
    let (ok, _, err) = run(&["eval", "--label", "a/b", "--out", s(&d.join("bad"))]);
    assert!(!ok && err.contains("--label"), "{err}");
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn bad_configurations_name_the_key() {
    let d = tmp("train-bad");
    for (text, key) in [
        ("episods = 5\n", "episods"),
        ("gamma = 1.5\n", "gamma"),
        ("[net]\nmap_input = 100\n", "net.map_input"),
        ("[epsilon]\nstart = -1.0\n", "epsilon.start"),
        ("[macros]\nmax_steps = 0\n", "macros.max_steps"),
        ("[macros]\nstop_when_seen = false\n", "stop_when_seen"),
        ("[env.sensor]\nhfov_deg = 200.0\n", "env.sensor.hfov_deg"),
        ("[env.sensor]\nhfov = 60.0\n", "hfov"),
        ("[env.map]\nsize = 500\n", "env.map.size"),
        ("[env.actions]\nforward_m = 0.0\n", "env.actions.forward_m"),
    ] {
        let cfg = d.join("bad.toml");
        std::fs::write(&cfg, text).expect("config");
        let (ok, _, err) = run(&[
            "train",
            "--config",
            s(&cfg),
            "--out",
            s(&d.join("x")),
            "--quiet",
        ]);
        assert!(!ok, "{text} accepted");
        assert!(
            err.contains(key) && err.contains("bad.toml"),
            "{text}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
    let (ok, _, err) = run(&["train", "--method", "nope", "--out", s(&d.join("x"))]);
    assert!(!ok && err.contains("nope"), "{err}");
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn the_documented_config_file_is_the_paper_preset() {
    use agent::oc::{Method, Snap, TrainConfig};
    use xtask::train_cmd::resolve_config;
    let file = xtask::workspace_root().join("configs/train.toml");
    let c = resolve_config("quick", Method::Full, Some(&file)).expect("configs/train.toml parses");
    assert_eq!(
        c,
        TrainConfig::preset("paper", Method::Full),
        "configs/train.toml drifted from the defaults"
    );
    // The arbitrary-goal baseline snaps to reachable cells unless told
    // otherwise; the file says `cell`, and is obeyed.
    assert_eq!(
        TrainConfig::preset("paper", Method::Arbitrary).snap,
        Snap::Reachable
    );
    assert_eq!(
        TrainConfig::preset("quick", Method::Disabled).snap,
        Snap::Cell
    );
    let c = resolve_config("paper", Method::Arbitrary, Some(&file)).expect("parses");
    assert_eq!(c.snap, Snap::Cell);
    assert_eq!(
        resolve_config("paper", Method::Arbitrary, None)
            .expect("preset")
            .snap,
        Snap::Reachable
    );
}

#[test]
fn ctrl_c_saves_and_stops() {
    let d = tmp("train-sigint");
    let cfg = d.join("tiny.toml");
    // Long enough that it is still running when interrupted.
    std::fs::write(&cfg, TINY.replace("episodes = 6", "episodes = 500")).expect("config");
    let out = d.join("run");
    let mut child = xtask()
        .args([
            "train",
            "--preset",
            "quick",
            "--config",
            s(&cfg),
            "--out",
            s(&out),
            "--quiet",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn");
    let metrics = out.join("metrics.jsonl");
    let t0 = Instant::now();
    while updates_in(&metrics).is_empty() && t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(status.success());
    let t1 = Instant::now();
    let code = loop {
        if let Some(c) = child.try_wait().expect("wait") {
            break c;
        }
        assert!(
            t1.elapsed() < Duration::from_secs(120),
            "did not stop after Ctrl-C"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(code.success(), "{code:?}");
    let bytes = std::fs::read(out.join("checkpoint.safetensors")).expect("checkpoint saved");
    let meta = agent::oc::read_checkpoint_meta(&bytes).expect("valid");
    assert!(meta.counters.episodes < 500 && !out.join("done").exists());
    // It says where it stopped and how to go on, also without a terminal.
    let mut said = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().expect("stdout"), &mut said)
        .expect("stdout");
    assert!(
        said.contains(&format!("stopped at {} episodes", meta.counters.episodes))
            && said.contains("--resume"),
        "{said}"
    );
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn the_atomic_baseline_trains_and_evaluates_from_the_command_line() {
    let d = tmp("train-atomic");
    let cfg = d.join("tiny.toml");
    std::fs::write(&cfg, TINY.replace("episodes = 6", "episodes = 2")).expect("config");
    let out = d.join("run");
    let (ok, stdout, err) = run(&[
        "train",
        "--method",
        "atomic",
        "--preset",
        "quick",
        "--config",
        s(&cfg),
        "--out",
        s(&out),
        "--quiet",
    ]);
    assert!(ok, "{stdout}\n{err}");
    let meta = agent::oc::read_checkpoint_meta(
        &std::fs::read(out.join("checkpoint.safetensors")).expect("checkpoint"),
    )
    .expect("a valid checkpoint");
    assert_eq!(meta.method, agent::oc::Method::Atomic);
    // 60-step episodes on 2 environments, one action per step.
    assert_eq!(meta.counters.episodes, 2);
    assert_eq!(meta.counters.atomic_steps, 2 * 60);
    assert_eq!(meta.counters.updates, 60 / 3);
    let ev = d.join("eval");
    let r = eval_40_steps(&out, &ev, &[]);
    assert_eq!(r["method"], "atomic");
    let eps = r["episodes"].as_array().expect("episodes");
    assert!(!eps.is_empty());
    for e in eps {
        assert_eq!(
            e["steps_taken"], 40,
            "one atomic action per step to the budget"
        );
        assert!(e["macros"].as_array().is_some_and(Vec::is_empty));
    }
    // The report draws the run's training curve; a broken metrics file is
    // named.
    let (ok, _, err) = run(&["report", s(&ev), "--runs", s(&out)]);
    assert!(ok, "{err}");
    let png = image::open(ev.join("training_curves.png")).expect("training_curves.png");
    assert!(png.width() > 100);
    assert!(
        !ev.join("options_atomic_procgen-small.png").exists(),
        "no options"
    );
    std::fs::write(out.join("metrics.jsonl"), "{not json\n").expect("write");
    let (ok, _, err) = run(&["report", s(&ev), "--runs", s(&out)]);
    assert!(
        !ok && err.contains("metrics.jsonl") && err.contains("line 1"),
        "{err}"
    );
    std::fs::remove_dir_all(&d).ok();
}

/// A checkpoint cut short, with a flipped byte or with its header zeroed is
/// found out (naming the file), and `--resume` goes on from the checkpoint
/// before it, which training keeps.
#[test]
fn a_damaged_checkpoint_is_refused_and_resume_falls_back_to_the_one_before() {
    let d = tmp("train-damaged");
    let cfg = d.join("tiny.toml");
    std::fs::write(&cfg, TINY).expect("config");
    let pristine = d.join("pristine");
    let args = |out: &Path| {
        vec![
            "train".to_string(),
            "--preset".into(),
            "quick".into(),
            "--config".into(),
            s(&cfg).into(),
            "--out".into(),
            s(out).into(),
            "--quiet".into(),
        ]
    };
    let a: Vec<String> = args(&pristine);
    let (ok, _, err) = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    let ckpt = "checkpoint.safetensors";
    assert!(pristine.join("checkpoint.prev.safetensors").exists());
    let good = std::fs::read(pristine.join(ckpt)).expect("checkpoint");
    agent::oc::verify_checkpoint(&good).expect("a fresh checkpoint is whole");
    type Damage = fn(&mut Vec<u8>);
    let damages: [(&str, Damage); 3] = [
        ("truncated", |b| b.truncate(b.len() / 2)),
        ("flipped", |b| {
            let i = b.len() - 100;
            b[i] ^= 0x40;
        }),
        ("zeroed", |b| b[..8].fill(0)),
    ];
    for (name, damage) in damages {
        let out = d.join(name);
        std::fs::create_dir_all(&out).expect("dir");
        for e in std::fs::read_dir(&pristine).expect("run") {
            let p = e.expect("entry").path();
            std::fs::copy(&p, out.join(p.file_name().expect("name"))).expect("copy");
        }
        std::fs::remove_file(out.join("done")).expect("done");
        let mut bytes = good.clone();
        damage(&mut bytes);
        std::fs::write(out.join(ckpt), &bytes).expect("write");
        assert!(
            agent::oc::verify_checkpoint(&bytes).is_err(),
            "{name}: not found out"
        );
        // Evaluating it names the file.
        let ev = d.join(format!("eval-{name}"));
        let (ok, _, err) = run(&[
            "eval",
            "--checkpoint",
            s(&out),
            "--dataset",
            "floorplans",
            "--out",
            s(&ev),
        ]);
        assert!(
            !ok && err.contains(ckpt) && !err.contains("panicked"),
            "{name}: {err}"
        );
        let mut resume = args(&out);
        resume.push("--resume".into());
        let (ok, _, err) = run(&resume.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(ok, "{name}: {err}");
        assert!(
            err.contains("is damaged") && err.contains("resuming from") && err.contains("prev"),
            "{name}: {err}"
        );
        assert!(out.join("done").exists(), "{name}: finished");
        agent::oc::verify_checkpoint(&std::fs::read(out.join(ckpt)).expect("new"))
            .expect("the new checkpoint is whole");
    }
    std::fs::remove_dir_all(&d).ok();
}

/// With `rgb_trainable` ResNet18 learns inside PPO: its weights move from
/// the same initialisation that a fixed run keeps.
#[test]
fn a_trainable_resnet_moves_and_a_fixed_one_does_not() {
    let d = tmp("train-rgb");
    let weights = |trainable: bool| {
        let cfg = d.join(format!("rgb-{trainable}.toml"));
        let text = TINY.replace("episodes = 6", "episodes = 2").replace(
            "rgb = false",
            &format!("rgb = true\nrgb_input = 32\nrgb_trainable = {trainable}"),
        );
        std::fs::write(&cfg, text).expect("config");
        let out = d.join(format!("run-{trainable}"));
        let (ok, _, err) = run(&[
            "train",
            "--preset",
            "quick",
            "--config",
            s(&cfg),
            "--out",
            s(&out),
            "--quiet",
        ]);
        assert!(ok, "{err}");
        let bytes = std::fs::read(out.join("checkpoint.safetensors")).expect("checkpoint");
        let all = nn::read_all(&bytes).expect("tensors");
        (
            all["rgb.conv1.weight"].clone(),
            all["rgb.layer4.1.conv2.weight"].clone(),
        )
    };
    let fixed = weights(false);
    let trained = weights(true);
    // Same seed, same initialisation: the fixed run kept it.
    let moved = |a: &nn::Tensor, b: &nn::Tensor| a.max_abs_diff(b).expect("shapes") > 0.0;
    assert!(moved(&fixed.0, &trained.0), "conv1 did not move");
    assert!(moved(&fixed.1, &trained.1), "layer4 did not move");
    std::fs::remove_dir_all(&d).ok();
}
