//! `cargo xtask probe`: does a trained option policy tell states apart?
//! Samples states along frontier-agent episodes on a dataset split (every
//! `--every` steps) and reports, for the checkpoint's network, how much
//! each map and RGB feature varies across them against its typical size,
//! how much the option values vary, and how much they move when the
//! frontier layer is blanked.

use std::path::PathBuf;

use agent::protocol::jobs;
use agent::{run_frontier, Env, EnvConfig, Episode, ExploreEnv, MacroConfig, Recorder};
use anyhow::{bail, Context, Result};
use sim::dataset::{Dataset, Split};
use sim::LoadOptions;

use crate::{bundled_agent, load_assets, workspace_root};

/// Arguments of `cargo xtask probe`.
#[derive(clap::Args, Debug, Clone)]
pub struct ProbeArgs {
    /// A trained option policy: a `cargo xtask train` run folder or its
    /// checkpoint file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Built-in dataset or a manifest .json.
    #[arg(long, default_value = "procgen-small")]
    pub dataset: String,
    /// Split the episodes come from.
    #[arg(long, default_value = "test")]
    pub split: Split,
    /// Start poses per scene.
    #[arg(long, default_value_t = 1)]
    pub episodes_per_scene: usize,
    /// Steps per episode.
    #[arg(long, default_value_t = 1000)]
    pub steps: usize,
    /// A state is sampled every this many steps.
    #[arg(long, default_value_t = 100)]
    pub every: usize,
}

/// Runs the command; prints the figures.
pub fn run(a: &ProbeArgs) -> Result<()> {
    if a.every == 0 || a.steps == 0 || a.episodes_per_scene == 0 {
        bail!("--every, --steps and --episodes-per-scene must be at least 1");
    }
    let file = if a.checkpoint.is_dir() {
        a.checkpoint.join("checkpoint.safetensors")
    } else {
        a.checkpoint.clone()
    };
    let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
    let policy = agent::oc::PolicyAgent::from_checkpoint(&bytes)
        .with_context(|| format!("reading {}", file.display()))?;
    let ds = Dataset::open(
        &a.dataset,
        &workspace_root().join("data"),
        &LoadOptions::default(),
    )?;
    let spec = bundled_agent()?;
    let env_cfg = EnvConfig {
        max_steps: a.steps,
        ..policy.env
    };
    let assets = load_assets(&ds, a.split, &spec, &env_cfg)?;
    let mut states = Vec::new();
    for job in jobs(&assets, 0, a.episodes_per_scene) {
        let mut env = ExploreEnv::new(env_cfg, spec.clone())?;
        env.reset(&Episode {
            scene: job.asset.clone(),
            start: job.start,
        })?;
        let mut failed = None;
        let mut rec = Recorder::default();
        run_frontier(&mut env, &MacroConfig::default(), &mut rec, |env, _, _| {
            if env.steps() % a.every == 0 && failed.is_none() {
                match policy.observe(env) {
                    Ok(s) => states.push(s),
                    Err(e) => failed = Some(e),
                }
            }
        });
        if let Some(e) = failed {
            return Err(e).context(format!("{} episode {}", job.asset.scene.name(), job.index));
        }
    }
    let p = policy.probe(&states)?;
    println!(
        "{} states from {} on {}/{} (every {} steps of the frontier agent)",
        p.states,
        policy.method.name(),
        ds.name,
        a.split.name(),
        a.every
    );
    println!("| quantity | navigate | look around |");
    println!("|---|---|---|");
    println!(
        "| sd of V(s, w) across states | {:.3e} | {:.3e} |",
        p.value_sd[0], p.value_sd[1]
    );
    println!(
        "| mean abs V(s, w) | {:.3e} | {:.3e} |",
        p.value_mean_abs[0], p.value_mean_abs[1]
    );
    println!(
        "| mean abs change of V with the frontier layer blanked | {:.3e} | {:.3e} |",
        p.frontier_blank_change[0], p.frontier_blank_change[1]
    );
    let q = p.map_spread;
    println!(
        "map features: sd across states / mean magnitude, quartiles {:.3e} / {:.3e} / {:.3e}; {} of {} features 0 on every state",
        q.q1, q.median, q.q3, p.map_dead, p.map_features
    );
    if let Some(q) = p.rgb_spread {
        println!(
            "RGB features: sd across states / mean magnitude, quartiles {:.3e} / {:.3e} / {:.3e}",
            q.q1, q.median, q.q3
        );
    }
    Ok(())
}
