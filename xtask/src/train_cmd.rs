//! `cargo xtask train`: PPO training of a learned method on a
//! dataset's train split, with a progress bar, `metrics.jsonl`, atomic
//! checkpoints, `--resume`, and Ctrl-C that saves and stops.
//!
//! Files in `--out`: `config.toml` (the effective configuration),
//! `metrics.jsonl` (one JSON line per update), `checkpoint.safetensors`
//! (see [`agent::oc::Trainer::checkpoint`]), and `done` once the episode
//! budget is reached.
//!
//! With `--distributed` the process is one rank of a data-parallel run
//! under `mpirun` ([`crate::distributed`]): every rank trains on its own
//! episodes, rank 0 writes the files, and the episode budget counts all
//! ranks' episodes. `distributed.json` then gives the number of ranks and
//! each rank's parameter digest at the last checkpoint (they must be
//! equal; a run whose ranks disagree stops with an error).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use agent::oc::{Acting, Method, TrainConfig, TrainError, Trainer, UpdateMetrics};
use agent::{EnvConfig, Episode, ExploreEnv};
use anyhow::{bail, Context, Result};
use serde::Serialize;
use sim::dataset::{Dataset, Split};
use sim::LoadOptions;

use crate::{bundled_agent, load_assets};
use crate::{workspace_root, write_atomic};

/// Arguments of `cargo xtask train`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Method: full (both options), disabled (look-around off), arbitrary
    /// (goal anywhere on the map), atomic (PPO over forward / left / right
    /// every step).
    #[arg(long, default_value = "full")]
    pub method: String,
    /// A TOML file overriding any of the preset's values (unknown keys and
    /// out-of-range values are errors naming the key); see
    /// `--print-config` for every key with its value.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Starting values: `paper` (the paper's protocol: 750 episodes, 8
    /// environments) or `quick` (a few minutes, to try the pipeline).
    #[arg(long, default_value = "paper", value_parser = ["paper", "quick"])]
    pub preset: String,
    /// Dataset whose train split is used.
    #[arg(long, default_value = "procgen-small")]
    pub dataset: String,
    /// Run folder.
    #[arg(long, required_unless_present = "print_config")]
    pub out: Option<PathBuf>,
    /// Continue the run in --out from its checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Threads for the network's kernels (0 = all cores; environments step
    /// in parallel on all cores between network passes either way). 1
    /// makes a run reproducible bit for bit.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Run as one rank of a data-parallel run under `mpirun` (a runner
    /// built with `--features mpi`): gradients are averaged over the ranks
    /// before every Adam step, rank 0 writes the run folder. Resume with
    /// the same number of ranks.
    #[arg(long)]
    pub distributed: bool,
}

/// Restores `t` from the first of `files` that exists and is whole,
/// saying so when it skips a damaged one.
///
/// # Errors
/// None of them restores (each failure named), or one belongs to another
/// method or configuration.
fn restore_latest<E: agent::oc::PolicyEnv>(t: &mut Trainer<E>, files: &[&Path]) -> Result<()> {
    let mut failed = Vec::new();
    for f in files.iter().filter(|f| f.exists()) {
        let attempt = std::fs::read(f).map_err(anyhow::Error::from).and_then(|b| {
            agent::oc::verify_checkpoint(&b)?;
            Ok(b)
        });
        let bytes = match attempt {
            Ok(b) => b,
            Err(e) => {
                eprintln!(
                    "{} is damaged ({e}); trying the checkpoint before it",
                    f.display()
                );
                failed.push(format!("{}: {e}", f.display()));
                continue;
            }
        };
        // Refuses another method or configuration, naming why.
        t.restore(&bytes)
            .with_context(|| format!("reading {}", f.display()))?;
        if !failed.is_empty() {
            eprintln!("resuming from {}", f.display());
        }
        return Ok(());
    }
    bail!("no checkpoint to resume from: {}", failed.join("; "))
}

/// The effective configuration of `method`: the preset, then the file's
/// values.
///
/// # Errors
/// An unreadable file, a TOML error (unknown key, wrong type: the message
/// names the key and line), or a value out of range (naming the key).
pub fn resolve_config(
    preset_name: &str,
    method: Method,
    file: Option<&Path>,
) -> Result<TrainConfig> {
    let base = TrainConfig::preset(preset_name, method);
    let cfg = match file {
        None => base,
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            // Overlay the file on the preset: serialise the preset, merge
            // tables, deserialise (unknown keys are refused there).
            let mut merged: toml::Table = toml::from_str(&toml::to_string(&base)?)?;
            let over: toml::Table =
                toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            merge(&mut merged, over);
            toml::Value::Table(merged)
                .try_into::<TrainConfig>()
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
    };
    cfg.validate().map_err(|e| match file {
        Some(p) => anyhow::anyhow!("{}: {e}", p.display()),
        None => anyhow::anyhow!("preset {preset_name}: {e}"),
    })?;
    Ok(cfg)
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

#[derive(Serialize)]
struct MetricsLine<'a> {
    #[serde(flatten)]
    m: &'a UpdateMetrics,
    mean_finished_coverage: Option<f64>,
    seconds: f64,
}

/// Keeps the lines of `metrics.jsonl` up to update `updates` (a run killed
/// after writing metrics but before its checkpoint must not repeat them);
/// returns the training seconds of the last line kept (0 without one), from
/// which a resumed run's `seconds` go on.
fn trim_metrics(path: &Path, updates: u64) -> Result<f64> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(0.0);
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v.get("counters")?.get("updates")?.as_u64())
                .is_some_and(|u| u <= updates)
        })
        .collect();
    let seconds = kept
        .last()
        .and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .and_then(|v| v.get("seconds")?.as_f64())
        .unwrap_or(0.0);
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    write_atomic(path, out.as_bytes())?;
    Ok(seconds)
}

/// Runs the command.
pub fn run(a: &TrainArgs) -> Result<()> {
    if !a.distributed || a.print_config {
        return run_rank(a, None);
    }
    let session = crate::distributed::Session::start()?;
    let (rank, size) = session.rank_size();
    match run_rank(a, Some(&session)) {
        Err(e) if size > 1 => {
            // The other ranks wait in an exchange: end them all.
            eprintln!("error: rank {rank} of {size}: {e:#}");
            session.abort(1)
        }
        r => r,
    }
}

/// Trains, alone or as one rank of `session`'s run.
fn run_rank(a: &TrainArgs, session: Option<&crate::distributed::Session>) -> Result<()> {
    let Some(method) = Method::parse(&a.method) else {
        bail!(
            "unknown --method {:?} (known: {})",
            a.method,
            Method::known()
        );
    };
    let cfg = resolve_config(&a.preset, method, a.config.as_deref())?;
    if a.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    let out = a.out.clone().context("--out is required")?;
    nn::set_threads(a.threads);
    let ckpt = out.join("checkpoint.safetensors");
    // The checkpoint before the last, kept so that a damaged last one
    // (a full disk, a cut copy) does not lose the run.
    let prev = out.join("checkpoint.prev.safetensors");
    if (ckpt.exists() || prev.exists()) && !a.resume {
        bail!(
            "{} holds a run already; pass --resume to continue it, or choose another --out",
            out.display()
        );
    }
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    if a.resume && out.join("done").exists() {
        println!("{}: the run is complete", out.display());
        return Ok(());
    }

    let data = workspace_root().join("data");
    let ds = Dataset::open(&a.dataset, &data, &LoadOptions::default())?;
    let spec = bundled_agent()?;
    let env_cfg = EnvConfig {
        max_steps: cfg.episode_steps,
        ..cfg.env
    };
    let assets = load_assets(&ds, Split::Train, &spec, &env_cfg)?;
    let envs = (0..cfg.envs)
        .map(|_| ExploreEnv::new(env_cfg, spec.clone()))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let mut t = Trainer::new(cfg, method, envs)?;
    if let Some(s) = session {
        t.distribute(s.collective());
    }
    let (rank, ranks) = (t.collective().rank(), t.collective().size());
    // Rank 0 keeps the run folder; the others read it only to resume.
    let writer = rank == 0;
    let resuming = a.resume && (ckpt.exists() || prev.exists());
    if resuming {
        restore_latest(&mut t, &[&ckpt, &prev])?;
    }
    let seconds_before = if !writer {
        0.0
    } else if resuming {
        trim_metrics(&out.join("metrics.jsonl"), t.counters.updates)?
    } else {
        trim_metrics(&out.join("metrics.jsonl"), 0)?
    };
    if writer {
        write_atomic(&out.join("config.toml"), toml::to_string(&cfg)?.as_bytes())?;
    }

    // Episode i: scene i mod n, its (i / n)-th seeded start pose.
    let n = assets.len() as u64;
    let seed = cfg.seed;
    let episode = move |i: u64| -> Episode {
        let asset = &assets[(i % n) as usize];
        let k = (i / n) as usize;
        let start = asset.start_poses(seed, k + 1)[k];
        Episode {
            scene: Arc::clone(asset),
            start,
        }
    };
    t.start(&episode)?;

    let stop = crate::stop_on_ctrl_c();
    let bar = crate::progress::Progress::new(
        cfg.episodes,
        if ranks > 1 {
            format!("train {} on {} ({ranks} ranks)", method.name(), ds.name)
        } else {
            format!("train {} on {}", method.name(), ds.name)
        },
        a.quiet || !writer,
    );
    bar.set_position(t.run_counters().episodes.min(cfg.episodes));
    let started = Instant::now();
    let mut metrics = if writer {
        Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(out.join("metrics.jsonl"))
                .with_context(|| format!("opening {}", out.join("metrics.jsonl").display()))?,
        )
    } else {
        None
    };
    // Every rank takes part in a checkpoint; rank 0 writes it, once the
    // ranks' parameters are found equal.
    let save = |t: &Trainer<ExploreEnv>| -> Result<()> {
        let bytes = t.checkpoint()?;
        if ranks > 1 {
            check_ranks_agree(t, &out)?;
        }
        if !writer {
            return Ok(());
        }
        if ckpt.exists() {
            std::fs::rename(&ckpt, &prev)
                .with_context(|| format!("renaming {} to {}", ckpt.display(), prev.display()))?;
        }
        write_atomic(&ckpt, &bytes)
    };
    // Ctrl-C, seen inside an update or between two: save, and say so also
    // where the progress bar is hidden (output not a terminal).
    let interrupted = |t: &Trainer<ExploreEnv>| -> Result<()> {
        save(t)?;
        bar.abandon_with_message("interrupted; checkpoint saved");
        if writer {
            println!(
                "stopped at {} episodes ({} updates); `--resume` continues from {}",
                t.checkpoint_counters().episodes,
                t.checkpoint_counters().updates,
                ckpt.display()
            );
        }
        Ok(())
    };
    while t.run_counters().episodes < cfg.episodes {
        let m = match t.iterate(&episode, &stop) {
            Ok(Some(m)) => m,
            Ok(None) => return interrupted(&t),
            Err(e @ TrainError::NonFinite { .. }) => {
                bar.abandon();
                bail!(
                    "{e}; training stopped, the last good checkpoint in {} is kept",
                    out.display()
                );
            }
            Err(e) => return Err(e.into()),
        };
        let mean = (!m.finished_coverage.is_empty())
            .then(|| m.finished_coverage.iter().sum::<f64>() / m.finished_coverage.len() as f64);
        let line = MetricsLine {
            m: &m,
            mean_finished_coverage: mean,
            seconds: seconds_before + started.elapsed().as_secs_f64(),
        };
        if let Some(f) = metrics.as_mut() {
            writeln!(f, "{}", serde_json::to_string(&line)?)?;
            f.flush()?;
        }
        bar.set_position(t.run_counters().episodes.min(cfg.episodes));
        let coverage = mean.map_or("-".into(), |c| format!("{c:.3}"));
        bar.set_message(if method.acting() == Acting::Atomic {
            format!(
                "coverage {coverage} | pi {:.3} v {:.4} entropy {:.3}",
                m.policy_loss, m.value_loss, m.entropy
            )
        } else {
            format!(
                "coverage {coverage} | pi {:.3} v {:.4} beta {:.4} | look {:.0}% eps {:.2}",
                m.policy_loss,
                m.value_loss,
                m.termination_loss,
                100.0 * m.look_fraction,
                m.epsilon
            )
        });
        if t.stopping(&stop) {
            return interrupted(&t);
        }
        if t.counters.updates % cfg.checkpoint_every as u64 == 0 {
            save(&t)?;
        }
    }
    save(&t)?;
    if !writer {
        return Ok(());
    }
    write_atomic(&out.join("done"), b"")?;
    bar.finish_with_message("done");
    println!(
        "trained {} for {} episodes ({} updates) in {:.0} s; checkpoint {}",
        method.name(),
        t.run_counters().episodes,
        t.counters.updates,
        started.elapsed().as_secs_f64(),
        ckpt.display()
    );
    Ok(())
}

/// Compares the ranks' parameter digests; rank 0 records them in
/// `distributed.json`.
///
/// # Errors
/// The ranks' networks differ (naming the first that does), or the file
/// could not be written.
fn check_ranks_agree(t: &Trainer<ExploreEnv>, out: &Path) -> Result<()> {
    let c = t.collective();
    let mine = agent::oc::collective::store_digest(&t.store);
    let digests: Vec<String> = c
        .all_gather(&mine.to_le_bytes())
        .iter()
        .map(|b| {
            let mut w = [0u8; 8];
            w.copy_from_slice(&b[..8.min(b.len())]);
            format!("{:016x}", u64::from_le_bytes(w))
        })
        .collect();
    if let Some(r) = digests.iter().position(|d| *d != digests[0]) {
        bail!(
            "the parameters of rank {r} differ from rank 0's after update {} \
             (digests {} and {}): the ranks no longer train one network",
            t.counters.updates,
            digests[r],
            digests[0]
        );
    }
    if c.rank() == 0 {
        let doc = serde_json::json!({
            "ranks": c.size(),
            "updates": t.counters.updates,
            "parameter_digests": digests,
        });
        write_atomic(
            &out.join("distributed.json"),
            serde_json::to_string_pretty(&doc)?.as_bytes(),
        )?;
    }
    Ok(())
}
