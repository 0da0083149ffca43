//! `cargo xtask experiment`: the paper's comparison in one command. Trains
//! each learned method (`cargo xtask train`), evaluates it and the frontier
//! baseline on the test split with the same protocol (`cargo xtask eval`),
//! and writes the table and figures (`cargo xtask report`).
//!
//! Layout of `--out`: `train/<method>/` (runs), `eval/<method>/`
//! (results.json per method), and the report (`table.md`, figures).
//! Rerunning with `--resume` continues unfinished training runs and keeps
//! finished evaluation episodes.

use std::path::PathBuf;

use anyhow::{bail, Result};

use crate::eval_cmd::EvalArgs;
use crate::report_cmd::ReportArgs;
use crate::train_cmd::TrainArgs;

/// Arguments of `cargo xtask experiment`.
#[derive(clap::Args, Debug, Clone)]
pub struct ExperimentArgs {
    /// Learned methods to train, comma-separated (full, disabled,
    /// arbitrary, atomic); the frontier baseline is always evaluated.
    #[arg(long, default_value = "full", value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Training preset: paper (750 episodes, 8 environments) or quick.
    #[arg(long, default_value = "quick", value_parser = ["paper", "quick"])]
    pub preset: String,
    /// A TOML file overriding the preset (as for `train`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Dataset: trained on its train split, evaluated on its test split.
    #[arg(long, default_value = "procgen-small")]
    pub dataset: String,
    /// Start poses per test scene.
    #[arg(long, default_value_t = 5)]
    pub episodes_per_scene: usize,
    /// Atomic steps per evaluation episode.
    #[arg(long, default_value_t = 1000)]
    pub steps: usize,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue an interrupted experiment in --out.
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Run the evaluations in --out again from scratch (their episodes are
    /// deleted first; finished training runs are kept: delete
    /// train/METHOD to train it again). Without it (or --resume) a folder
    /// that holds evaluations is refused.
    #[arg(long)]
    pub force: bool,
    /// Hide progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs the command.
pub fn run(a: &ExperimentArgs) -> Result<()> {
    for m in &a.methods {
        if agent::oc::Method::parse(m).is_none() {
            bail!(
                "unknown method {m:?} in --methods (known: {})",
                agent::oc::Method::known()
            );
        }
    }
    let mut evals = Vec::new();
    let mut runs = Vec::new();
    for m in &a.methods {
        let run_dir = a.out.join("train").join(m);
        let resume = a.resume || run_dir.join("done").exists();
        crate::train_cmd::run(&TrainArgs {
            method: m.clone(),
            config: a.config.clone(),
            preset: a.preset.clone(),
            dataset: a.dataset.clone(),
            out: Some(run_dir.clone()),
            resume,
            print_config: false,
            quiet: a.quiet,
            threads: 0,
            distributed: false,
        })?;
        if !run_dir.join("done").exists() {
            println!("training of {m} was interrupted; rerun with --resume");
            return Ok(());
        }
        runs.push(run_dir.clone());
        evals.push((m.clone(), Some(run_dir)));
    }
    evals.push(("frontier".to_string(), None));
    let mut dirs = Vec::new();
    for (m, ckpt) in evals {
        let out = a.out.join("eval").join(&m);
        crate::eval_cmd::run(&EvalArgs {
            method: m.clone(),
            checkpoint: ckpt,
            dataset: Some(a.dataset.clone()),
            scenes: None,
            up: None,
            split: sim::dataset::Split::Test,
            episodes_per_scene: Some(a.episodes_per_scene),
            episodes: None,
            paper_split: None,
            steps: a.steps,
            seed: 0,
            out: out.clone(),
            quiet: a.quiet,
            resume: a.resume,
            force: a.force,
            report: false,
            epsilon: 0.0,
            stall_snap: 0,
            label: None,
            shard: None,
            // The frontier agent runs in the environment trained in.
            env_config: a.config.clone(),
        })?;
        dirs.push(out);
    }
    crate::report_cmd::run(&ReportArgs {
        dirs,
        out: Some(a.out.clone()),
        trajectories: 4,
        runs,
        // Every learned method against the frontier agent on the same
        // episodes.
        baseline: vec!["frontier".to_string()],
        html: true,
    })?;
    Ok(())
}
