//! `cargo xtask merge DIR... --out DIR`: joins the shards of one evaluation
//! (`cargo xtask eval --shard I/N`, e.g. the tasks of a Slurm job array)
//! into the `results.json` the unsharded run gives. Refuses shards of
//! different methods, datasets, budgets, seeds or environments, and a
//! slice given twice or missing, naming the shard.

use std::path::PathBuf;

use agent::protocol::{merge, Results};
use anyhow::{Context, Result};

/// Arguments of `cargo xtask merge`.
#[derive(clap::Args, Debug, Clone)]
pub struct MergeArgs {
    /// Shard folders (each with a `results.json` of `eval --shard`).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Output folder for the merged `results.json`.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the command; returns the merged results.
pub fn run(a: &MergeArgs) -> Result<Results> {
    let mut shards = Vec::new();
    for d in &a.dirs {
        let path = d.join("results.json");
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let r: Results = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}: not a results file", path.display()))?;
        shards.push((d.display().to_string(), r));
    }
    let merged = merge(shards)?;
    let path = a.out.join("results.json");
    crate::write_atomic(&path, &serde_json::to_vec(&merged)?)?;
    eprintln!(
        "merged {} shards: {} episodes of {} on {}/{}; wrote {}",
        a.dirs.len(),
        merged.episodes.len(),
        merged.method,
        merged.dataset,
        merged.split,
        path.display()
    );
    Ok(merged)
}
