//! `cargo xtask eval`: runs every episode of a method on a dataset split
//! (in parallel, with a progress bar) and writes `DIR/results.json`.
//!
//! Each finished episode is first written on its own
//! (`DIR/episodes/<scene>-<index>.json`, atomically), so an interrupted run
//! keeps what it finished, and a rerun with the same arguments and
//! `--resume` picks those episodes up instead of running them again.

use std::path::{Path, PathBuf};

use agent::protocol::{self, run_episode, EvalAgent, Results};
use agent::{EnvConfig, EpisodeRecord, MacroConfig};
use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::Deserialize;
use sim::dataset::{Dataset, Split};
use sim::pointnav::{pointnav_set, PaperSplit, PointNavSet};
use sim::{LoadOptions, UpAxis};

use crate::{bundled_agent, load_assets, workspace_root};

/// Arguments of `cargo xtask eval`.
#[derive(clap::Args, Debug, Clone)]
#[command(group = clap::ArgGroup::new("source").required(true).args(["dataset", "scenes"]))]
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
    /// Built-in dataset (procgen-small, procgen-large, procgen-furnished, procgen-wide, floorplans, meshes) or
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
    /// Start poses per scene [default: 5; with --episodes, every start
    /// the file has; with --paper-split, the paper's count].
    #[arg(long)]
    pub episodes_per_scene: Option<usize>,
    /// A Habitat PointNav episode file (`.json.gz` or `.json`): the
    /// episodes are its starts, in file order, in the scenes it names,
    /// which are looked for under --scenes (a `scene_id` as it is, then
    /// with leading folders dropped). The up axis of a mesh is --up, else
    /// what Habitat's `*.stage_config.json` / `*.scene_dataset_config.json`
    /// say, else Y.
    #[arg(long, requires = "scenes", conflicts_with = "paper_split")]
    pub episodes: Option<PathBuf>,
    /// The paper's evaluation over Habitat's PointNav v1 episodes:
    /// `gibson-val` (14 scenes x 71 starts) or `mp3d-test` (18 x 51), with
    /// --scenes Habitat's `data` folder (holding `datasets/pointnav/...`
    /// and `scene_datasets/...`).
    #[arg(long, requires = "scenes")]
    pub paper_split: Option<String>,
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
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Start over in a folder that holds an evaluation: its episodes and
    /// results are deleted first. Without it (or --resume) such a folder is
    /// refused, so two runs never mix.
    #[arg(long)]
    pub force: bool,
    /// Epsilon of a learned option policy's choice of options (0 = greedy,
    /// the paper's protocol); a value above 0 labels the method
    /// `NAME-epsE` in the results.
    #[arg(long, default_value_t = 0.0)]
    pub epsilon: f32,
    /// A diagnostic for policies with goals anywhere: after K navigations
    /// in a row that gained no coverage, the next goal goes to the
    /// reachable frontier nearest it, until one gains again (0 = never,
    /// the trained behaviour); labels the method `NAME-snapK`.
    #[arg(long, default_value_t = 0)]
    pub stall_snap: u32,
    /// Also write the table and figures (`cargo xtask report DIR`) when done.
    #[arg(long)]
    pub report: bool,
    /// A TOML file whose `[env]` table (as in a training config; see
    /// `cargo xtask train --print-config`) sets the environment: map,
    /// sensors, action sizes. Overrides a checkpoint's own environment.
    /// For a scripted agent, its `[macros]` table sets the macro-actions
    /// (e.g. `stop_when_explored = false`: a navigation goes on to its goal
    /// when the frontier there has been seen); a trained policy keeps its
    /// own. The file's other tables are ignored, so a training config will
    /// do (one without `[env]` means the defaults).
    #[arg(long)]
    pub env_config: Option<PathBuf>,
    /// Run only slice I of N of the episodes (`I/N`, 0-based): job k of
    /// the episode list is in slice k mod N, with the start pose and seed
    /// it has in the whole run. `cargo xtask merge` joins the slices.
    #[arg(long, value_parser = protocol::Shard::parse)]
    pub shard: Option<(usize, usize)>,
    /// Name of the method in the results, table and figure names (default:
    /// the method's, or `NAME-epsE`): to tell apart runs of one method,
    /// e.g. `full-150` and `full-750`, in one report. Letters, digits,
    /// `.`, `_` and `-`.
    #[arg(long)]
    pub label: Option<String>,
}

/// The `[env]` and `[macros]` tables of a TOML file (other tables
/// ignored; no `[env]`: the defaults).
#[derive(Deserialize)]
pub struct EnvFile {
    /// The environment.
    #[serde(default)]
    pub env: EnvConfig,
    /// Macro-actions of a scripted agent, when the file has the table.
    #[serde(default)]
    pub macros: Option<MacroConfig>,
}

/// Reads the `[env]` and `[macros]` tables of `path`; errors name the file
/// and the key.
pub fn read_env_config(path: &Path) -> Result<EnvFile> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let f: EnvFile =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    f.env.validate().map_err(|e| match e.config_key() {
        Some((key, what)) => anyhow::anyhow!("{}: {key}: {what}", path.display()),
        None => anyhow::anyhow!("{}: [env] {e}", path.display()),
    })?;
    if let Some(Err((key, what))) = f.macros.map(|m| m.check()) {
        bail!("{}: macros.{key}: {what}", path.display());
    }
    Ok(f)
}

fn episode_path(out: &Path, scene: &str, index: usize) -> PathBuf {
    out.join("episodes")
        .join(protocol::episode_file(scene, index))
}

/// Makes `out` ready for an evaluation: a folder that holds one already
/// (a `results.json`, or episodes) is continued with `resume`, cleared with
/// `force`, and refused otherwise.
fn prepare_out(out: &Path, resume: bool, force: bool) -> Result<()> {
    let episodes = out.join("episodes");
    let results = out.join("results.json");
    let held: Vec<PathBuf> = std::fs::read_dir(&episodes)
        .map(|d| {
            d.flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "json"))
                .collect()
        })
        .unwrap_or_default();
    if !resume && (results.exists() || !held.is_empty()) {
        if !force {
            bail!(
                "{} holds an evaluation already ({} episodes{}); pass --resume to continue it or --force to start over",
                out.display(),
                held.len(),
                if results.exists() { ", results.json" } else { "" }
            );
        }
        for p in held.iter().chain(results.exists().then_some(&results)) {
            std::fs::remove_file(p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    std::fs::create_dir_all(&episodes).with_context(|| format!("creating {}", episodes.display()))
}

/// Reads a checkpoint given as a run folder or a file: the file and its
/// bytes.
fn read_checkpoint(p: &Path) -> Result<(PathBuf, Vec<u8>)> {
    let file = if p.is_dir() {
        p.join("checkpoint.safetensors")
    } else {
        p.to_path_buf()
    };
    let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
    Ok((file, bytes))
}

/// An episode file's evaluation: the file, the scene folder, the starts
/// per scene at most, and the paper split it is.
type EpisodeFile = (PathBuf, PathBuf, Option<usize>, Option<PaperSplit>);

/// The episode file `--episodes` or `--paper-split` gives, if any.
fn episode_file(a: &EvalArgs) -> Result<Option<EpisodeFile>> {
    Ok(match (&a.episodes, &a.paper_split, &a.scenes) {
        (Some(f), None, Some(dir)) => Some((f.clone(), dir.clone(), a.episodes_per_scene, None)),
        (None, Some(name), Some(root)) => {
            let p = PaperSplit::named(name).map_err(anyhow::Error::msg)?;
            let cap = a.episodes_per_scene.unwrap_or(p.per_scene);
            Some((
                root.join(p.episodes),
                root.join(p.scenes),
                Some(cap),
                Some(p),
            ))
        }
        _ => None,
    })
}

/// The paper's split has its scenes, each with at least `want` starts
/// (the paper's count unless `--episodes-per-scene` says fewer).
fn check_paper_split(p: &PaperSplit, want: usize, set: &PointNavSet, file: &Path) -> Result<()> {
    let n = set.dataset.scenes.len();
    if n != p.scene_count {
        bail!(
            "{}: names {n} scenes; the paper's {} has {}",
            file.display(),
            p.name,
            p.scene_count
        );
    }
    let short: Vec<String> = set
        .dataset
        .scenes
        .iter()
        .enumerate()
        .filter_map(|(k, e)| {
            let have = set.starts.iter().filter(|s| s.scene == k).count();
            (have < want).then(|| format!("{} ({have})", e.id))
        })
        .collect();
    if !short.is_empty() {
        bail!(
            "{}: {} starts per scene wanted ({} in the paper's {}); these scenes have fewer: {}",
            file.display(),
            want,
            p.per_scene,
            p.name,
            short.join(", ")
        );
    }
    Ok(())
}

/// Runs the command; returns the results it wrote.
pub fn run(a: &EvalArgs) -> Result<Results> {
    let agent = match &a.checkpoint {
        Some(p) => {
            let (file, bytes) = read_checkpoint(p)?;
            let mut agent = EvalAgent::learned(&bytes, a.epsilon)
                .with_context(|| format!("reading {}", file.display()))?;
            if let EvalAgent::Learned(p) = &mut agent {
                if a.stall_snap > 0 && !p.goals_anywhere() {
                    bail!(
                        "--stall-snap applies to policies with goals anywhere; {} has frontier goals",
                        file.display()
                    );
                }
                p.stall_snap = a.stall_snap;
            }
            agent
        }
        None => {
            if a.epsilon != 0.0 {
                bail!("--epsilon applies to learned option policies (--checkpoint)");
            }
            if a.stall_snap != 0 {
                bail!("--stall-snap applies to learned option policies (--checkpoint)");
            }
            EvalAgent::scripted(&a.method)?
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
    // The name the results carry.
    let name = a.label.clone().unwrap_or_else(|| agent.name());
    if a.steps == 0 || a.episodes_per_scene == Some(0) {
        bail!("--steps and --episodes-per-scene must be at least 1");
    }
    let opts = LoadOptions {
        up: a.up,
        ..Default::default()
    };
    let data = workspace_root().join("data");
    let (ds, split, set) = match (episode_file(a)?, &a.dataset, &a.scenes) {
        (Some((file, dir, cap, paper)), None, Some(_)) => {
            let set = pointnav_set(&file, &dir, &opts, cap)?;
            if let Some(p) = paper {
                check_paper_split(&p, cap.unwrap_or(p.per_scene), &set, &file)?;
            }
            let file = file.display().to_string();
            (set.dataset.clone(), Split::All, Some((set, file)))
        }
        (None, Some(name), None) => (Dataset::open(name, &data, &opts)?, a.split, None),
        (None, None, Some(dir)) => (Dataset::from_dir(dir, &opts)?, a.split, None),
        _ => bail!("give --dataset NAME or --scenes DIR"),
    };
    let spec = bundled_agent()?;
    let file = a.env_config.as_deref().map(read_env_config).transpose()?;
    let env_base = file.as_ref().map_or_else(|| agent.env(), |f| f.env);
    let agent = match file.and_then(|f| f.macros) {
        Some(m) if agent.macros().is_some() => agent.with_macros(m)?,
        _ => agent,
    };
    let env_cfg = EnvConfig {
        max_steps: a.steps,
        ..env_base
    };
    let assets = load_assets(&ds, split, &spec, &env_cfg)?;
    let jobs = match &set {
        Some((set, file)) => protocol::pointnav_jobs(set, &assets, a.seed, file)?,
        None => protocol::jobs(&assets, a.seed, a.episodes_per_scene.unwrap_or(5)),
    };
    let (shard, jobs) = match a.shard {
        Some((i, n)) => {
            let (sh, mine) = protocol::Shard::select(jobs, i, n);
            (Some(sh), mine)
        }
        None => (None, jobs),
    };
    prepare_out(&a.out, a.resume, a.force)?;
    let bar = crate::progress::Progress::new(
        jobs.len() as u64,
        format!("{name} on {}/{}", ds.name, split.name()),
        a.quiet,
    );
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
            let mut r = run_episode(&agent, &ds.name, job, env_cfg, &spec)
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
    let episodes = records.into_iter().collect::<Result<Vec<_>>>()?;
    let mut results = Results::new(name.clone(), &ds.name, split, env_cfg, a.seed, episodes);
    results.shard = shard;
    results.macros = agent.recorded_macros();
    let path = a.out.join("results.json");
    crate::write_atomic(&path, &serde_json::to_vec(&results)?)?;

    eprintln!(
        "{} episodes of {} on {}/{}: mean coverage {:.3} at {} steps, {:.3} at {} steps; wrote {}",
        results.episodes.len(),
        results.method,
        results.dataset,
        results.split,
        results.mean_coverage(a.steps.min(500)),
        a.steps.min(500),
        results.mean_coverage(a.steps),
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
            html: false,
        })?;
    }
    Ok(results)
}
