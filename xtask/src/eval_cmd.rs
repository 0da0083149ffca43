//! `cargo xtask eval`: runs every episode of a method on a dataset split
//! (in parallel, with a progress bar) and writes `DIR/results.json`.
//!
//! Each finished episode is first written on its own
//! (`DIR/episodes/<scene>-<index>.json`, atomically), so an interrupted run
//! keeps what it finished, and a rerun with the same arguments and
//! `--resume` picks those episodes up instead of running them again.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use agent::{
    run_frontier, run_frontier_with, Env, EnvConfig, Episode, EpisodeRecord, ExploreEnv,
    FrontierConfig, MacroConfig, Recorder,
};
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sim::dataset::{Dataset, SceneAsset, Split};
use sim::{AgentSpec, Footprint, LoadOptions, UpAxis};

use crate::workspace_root;

/// Methods `eval` can run.
/// `frontier-nosweep` is the frontier agent without its full turns on
/// arrival (a diagnostic: what looking around is worth on a dataset).
pub const METHODS: &[&str] = &["frontier", "frontier-nosweep"];

/// Arguments of `cargo xtask eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct EvalArgs {
    /// Method: frontier (no learning), or frontier-nosweep (the same
    /// without its full turn on arrival); the learned methods come with
    /// --checkpoint.
    #[arg(long, default_value = "frontier")]
    pub method: String,
    /// A trained policy: a `cargo xtask train` run folder or its
    /// checkpoint file; the method is the run's (full, disabled,
    /// arbitrary, atomic).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Built-in dataset (procgen-small, procgen-large, floorplans, meshes) or
    /// a manifest .json.
    #[arg(long, conflicts_with = "scenes")]
    pub dataset: Option<String>,
    /// Any folder of supported scene files (meshes, ROS maps, HouseExpo JSON).
    #[arg(long)]
    pub scenes: Option<PathBuf>,
    /// Up axis of mesh files in --scenes.
    #[arg(long)]
    pub up: Option<UpAxis>,
    /// Split: train, val, test or all (a --scenes folder is split too; use
    /// `all` for every file).
    #[arg(long, default_value = "test")]
    pub split: Split,
    /// Start poses per scene.
    #[arg(long, default_value_t = 5)]
    pub episodes_per_scene: usize,
    /// Atomic steps per episode.
    #[arg(long, default_value_t = 1000)]
    pub steps: usize,
    /// Seed of the start poses.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Keep the episodes an interrupted run of the same command already
    /// wrote to DIR/episodes (same method, seed, steps and start pose)
    /// instead of running them again.
    #[arg(long)]
    pub resume: bool,
    /// Epsilon of a learned option policy's choice of options (0 = greedy,
    /// the paper's protocol); a value above 0 labels the method
    /// `NAME-epsE` in the results.
    #[arg(long, default_value_t = 0.0)]
    pub epsilon: f32,
    /// Also write the table and figures (`cargo xtask report DIR`) when done.
    #[arg(long)]
    pub report: bool,
    /// A TOML file whose `[env]` table (as in a training config; see
    /// `cargo xtask train --print-config`) sets the environment: map,
    /// sensors, action sizes. Overrides a checkpoint's own environment;
    /// the file's other tables are ignored, so a training config will do
    /// (one without `[env]` means the defaults).
    #[arg(long)]
    pub env_config: Option<PathBuf>,
    /// Name of the method in the results, table and figure names (default:
    /// the method's, or `NAME-epsE`): to tell apart runs of one method,
    /// e.g. `full-150` and `full-750`, in one report. Letters, digits,
    /// `.`, `_` and `-`.
    #[arg(long)]
    pub label: Option<String>,
}

/// `results.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Results {
    /// Method.
    pub method: String,
    /// Dataset name.
    pub dataset: String,
    /// Split.
    pub split: String,
    /// Steps per episode.
    pub steps: usize,
    /// Start-pose seed.
    pub seed: u64,
    /// The environment (map, sensors, action sizes); results written
    /// before it was recorded ran with the defaults.
    #[serde(default)]
    pub env: EnvConfig,
    /// Episodes, sorted by scene and index.
    pub episodes: Vec<EpisodeRecord>,
}

/// The `[env]` table of a TOML file (other tables ignored; no table: the
/// defaults).
#[derive(Deserialize)]
struct EnvFile {
    #[serde(default)]
    env: EnvConfig,
}

/// Reads the `[env]` table of `path`; errors name the file and the key.
pub fn read_env_config(path: &Path) -> Result<EnvConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let f: EnvFile =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    f.env.validate().map_err(|e| match e.config_key() {
        Some((key, what)) => anyhow::anyhow!("{}: {key}: {what}", path.display()),
        None => anyhow::anyhow!("{}: [env] {e}", path.display()),
    })?;
    Ok(f.env)
}

/// The agent description bundled in `data/agents/`.
pub fn bundled_agent() -> Result<AgentSpec> {
    Ok(AgentSpec::from_file(
        &workspace_root().join("data/agents/agent.urdf"),
    )?)
}

/// Loads the scenes of a split with their ground truth (at the map cell
/// and step height of `env`), in parallel.
pub fn load_assets(
    ds: &Dataset,
    split: Split,
    spec: &AgentSpec,
    env: &EnvConfig,
) -> Result<Vec<Arc<SceneAsset>>> {
    let fp = Footprint {
        radius_m: spec.radius_m,
        height_m: spec.height_m,
        step_m: env.step_m,
    };
    let cell_m = env.map.cell_m;
    let entries = ds.split(split);
    if entries.is_empty() {
        bail!("dataset {} has no scenes in split {split:?}", ds.name);
    }
    entries
        .par_iter()
        .map(|e| {
            let scene = ds.load(e)?;
            Ok(Arc::new(SceneAsset::new(scene, &fp, cell_m)?))
        })
        .collect()
}

fn episode_path(out: &Path, scene: &str, index: usize) -> PathBuf {
    out.join("episodes")
        .join(format!("{scene}-{index:03}.json"))
}

/// One episode to run: a scene, the index and seed of its start pose.
#[derive(Clone)]
pub struct EpisodeJob {
    /// The scene.
    pub asset: Arc<SceneAsset>,
    /// Index of the start pose within the scene.
    pub index: usize,
    /// Seed of the start poses.
    pub seed: u64,
    /// The start pose.
    pub start: sim::AgentPose,
}

/// Runs one episode of `method`.
pub fn run_episode(
    method: &str,
    dataset: &str,
    job: &EpisodeJob,
    env_cfg: EnvConfig,
    spec: &AgentSpec,
    policy: Option<&agent::oc::PolicyAgent>,
) -> Result<EpisodeRecord> {
    let mut env = ExploreEnv::new(env_cfg, spec.clone())?;
    let ep = Episode {
        scene: job.asset.clone(),
        start: job.start,
    };
    env.reset(&ep)?;
    let mut rec = Recorder::default();
    match (method, policy) {
        ("frontier", None) => {
            run_frontier(&mut env, &MacroConfig::default(), &mut rec, |_, _, _| {})
        }
        ("frontier-nosweep", None) => {
            let fcfg = FrontierConfig {
                sweeps: false,
                ..FrontierConfig::default()
            };
            run_frontier_with(
                &mut env,
                &MacroConfig::default(),
                &fcfg,
                &mut rec,
                |_, _, _| {},
            )
        }
        (_, Some(policy)) => {
            let mut agent = policy.clone();
            // A seed per episode: the same episode gives the same run.
            let seed = job.seed
                ^ (job.index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ name_hash(job.asset.scene.name());
            agent.run(&mut env, &mut rec, seed)?;
        }
        (other, None) => bail!(
            "unknown method {other:?} (known: {}; learned methods need --checkpoint)",
            METHODS.join(", ")
        ),
    }
    let area =
        env.explorable().count_ones() as f64 * f64::from(env.map().geometry().cell_area_m2());
    Ok(rec.finish(
        method,
        dataset,
        job.asset.scene.name(),
        job.index,
        job.seed,
        job.start,
        area,
        env.map(),
        env_cfg.max_steps,
    ))
}

/// FNV-1a of a scene name (episode seeds).
fn name_hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    })
}

/// Reads a checkpoint given as a run folder or a file.
fn read_checkpoint(p: &Path) -> Result<Vec<u8>> {
    let file = if p.is_dir() {
        p.join("checkpoint.safetensors")
    } else {
        p.to_path_buf()
    };
    std::fs::read(&file).with_context(|| format!("reading {}", file.display()))
}

/// Runs the command; returns the results it wrote.
pub fn run(a: &EvalArgs) -> Result<Results> {
    let mut a = a.clone();
    let policy = match &a.checkpoint {
        Some(p) => {
            let mut agent = agent::oc::PolicyAgent::from_checkpoint(&read_checkpoint(p)?)
                .with_context(|| format!("reading {}", p.display()))?;
            if !(0.0..=1.0).contains(&a.epsilon) {
                bail!("--epsilon must be in [0, 1], got {}", a.epsilon);
            }
            if a.epsilon > 0.0 && agent.method.is_atomic() {
                bail!("--epsilon applies to option policies; the atomic baseline has no options");
            }
            agent.epsilon = a.epsilon;
            a.method = if a.epsilon > 0.0 {
                format!("{}-eps{}", agent.method.name(), a.epsilon)
            } else {
                agent.method.name().to_string()
            };
            Some(agent)
        }
        None => {
            if a.epsilon != 0.0 {
                bail!("--epsilon applies to learned option policies (--checkpoint)");
            }
            None
        }
    };
    if let Some(l) = &a.label {
        if l.is_empty()
            || !l
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
        {
            bail!("--label must be letters, digits, '.', '_' or '-', got {l:?}");
        }
    }
    // The name the results carry; `a.method` still says what runs.
    let name = a.label.clone().unwrap_or_else(|| a.method.clone());
    let a = &a;
    if policy.is_none() && !METHODS.contains(&a.method.as_str()) {
        bail!(
            "unknown --method {:?} (known: {})",
            a.method,
            METHODS.join(", ")
        );
    }
    if a.steps == 0 || a.episodes_per_scene == 0 {
        bail!("--steps and --episodes-per-scene must be at least 1");
    }
    let opts = LoadOptions {
        up: a.up,
        ..Default::default()
    };
    let data = workspace_root().join("data");
    let ds = match (&a.dataset, &a.scenes) {
        (Some(name), None) => Dataset::open(name, &data, &opts)?,
        (None, Some(dir)) => Dataset::from_dir(dir, &opts)?,
        _ => bail!("give --dataset NAME or --scenes DIR"),
    };
    let spec = bundled_agent()?;
    let env_base = match (&a.env_config, &policy) {
        (Some(p), _) => read_env_config(p)?,
        (None, Some(policy)) => policy.env,
        (None, None) => EnvConfig::default(),
    };
    let env_cfg = EnvConfig {
        max_steps: a.steps,
        ..env_base
    };
    let assets = load_assets(&ds, a.split, &spec, &env_cfg)?;
    let mut jobs = Vec::new();
    for asset in &assets {
        for (index, start) in asset
            .start_poses(a.seed, a.episodes_per_scene)
            .into_iter()
            .enumerate()
        {
            jobs.push(EpisodeJob {
                asset: asset.clone(),
                index,
                seed: a.seed,
                start,
            });
        }
    }
    std::fs::create_dir_all(a.out.join("episodes"))
        .with_context(|| format!("creating {}", a.out.display()))?;
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(jobs.len() as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {elapsed} elapsed, ETA {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_prefix(format!("{name} on {}/{:?}", ds.name, a.split));
    let records: Vec<Result<EpisodeRecord>> = jobs
        .par_iter()
        .map(|job| {
            let (asset, i, start) = (&job.asset, &job.index, &job.start);
            let path = episode_path(&a.out, asset.scene.name(), *i);
            // With --resume, reuse a finished episode of the same run.
            if let Some(r) = std::fs::read(&path)
                .ok()
                .filter(|_| a.resume)
                .and_then(|b| serde_json::from_slice::<EpisodeRecord>(&b).ok())
            {
                if r.method == name
                    && r.seed == a.seed
                    && r.coverage.len() == a.steps
                    && r.start == *start
                {
                    bar.inc(1);
                    return Ok(r);
                }
            }
            let mut r = run_episode(&a.method, &ds.name, job, env_cfg, &spec, policy.as_ref())
                .with_context(|| format!("{} episode {i}", asset.scene.name()))?;
            r.method.clone_from(&name);
            crate::write_atomic(&path, &serde_json::to_vec(&r)?)?;
            bar.inc(1);
            bar.set_message(format!(
                "last: {} {:.2}",
                r.scene,
                r.coverage.last().copied().unwrap_or(0.0)
            ));
            Ok(r)
        })
        .collect();
    bar.finish_and_clear();
    let mut episodes = records.into_iter().collect::<Result<Vec<_>>>()?;
    episodes.sort_by(|x, y| (&x.scene, x.index).cmp(&(&y.scene, y.index)));
    let results = Results {
        method: name.clone(),
        dataset: ds.name.clone(),
        split: format!("{:?}", a.split).to_lowercase(),
        steps: a.steps,
        seed: a.seed,
        env: env_cfg,
        episodes,
    };
    let path = a.out.join("results.json");
    crate::write_atomic(&path, &serde_json::to_vec(&results)?)?;
    let mean = |k: usize| {
        results
            .episodes
            .iter()
            .map(|e| f64::from(e.coverage[k.min(e.coverage.len() - 1)]))
            .sum::<f64>()
            / results.episodes.len() as f64
    };
    eprintln!(
        "{} episodes of {} on {}/{}: mean coverage {:.3} at {} steps, {:.3} at {} steps; wrote {}",
        results.episodes.len(),
        results.method,
        results.dataset,
        results.split,
        mean(a.steps.min(500) - 1),
        a.steps.min(500),
        mean(a.steps - 1),
        a.steps,
        path.display()
    );
    if a.report {
        crate::report_cmd::run(&crate::report_cmd::ReportArgs {
            dirs: vec![a.out.clone()],
            out: None,
            trajectories: 4,
            runs: Vec::new(),
            baseline: Vec::new(),
        })?;
    }
    Ok(results)
}
