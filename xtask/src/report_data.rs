//! The data behind `cargo xtask report`: evaluation results grouped by
//! method and dataset, the environment they ran in, and training curves.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use agent::protocol::{mean_ci, Results};
use agent::{EnvConfig, EpisodeRecord, MacroConfig};
use anyhow::{bail, Context, Result};

/// Episodes averaged in each point of a training curve.
pub(crate) const TRAIN_WINDOW: usize = 40;

/// A run's learning curve: final coverage of its training episodes in the
/// order they finished, as a trailing mean over [`TRAIN_WINDOW`] episodes
/// with a 95 % band, against the number of finished episodes.
pub(crate) fn training_curve(run: &Path) -> Result<Series> {
    let path = run.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut finished = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))?;
        let cov = v["finished_coverage"].as_array().with_context(|| {
            format!(
                "{} line {}: no finished_coverage array",
                path.display(),
                i + 1
            )
        })?;
        finished.extend(cov.iter().filter_map(serde_json::Value::as_f64));
    }
    if finished.is_empty() {
        bail!("{}: no finished training episode", path.display());
    }
    let step = (finished.len() / 150).max(1);
    let pts = (1..=finished.len())
        .filter(|k| k % step == 0 || *k == finished.len())
        .map(|k| {
            let (m, ci) = mean_ci(&finished[k.saturating_sub(TRAIN_WINDOW)..k]);
            (k as f64, m, ci)
        })
        .collect();
    let name = run
        .file_name()
        .map_or_else(|| run.display().to_string(), |n| n.to_string_lossy().into());
    Ok((name, pts))
}

pub(crate) type Series = (String, Vec<(f64, f64, f64)>);

/// A (method, dataset) group of episodes.
pub(crate) struct Group {
    pub(crate) method: String,
    pub(crate) dataset: String,
    /// The environment its results ran in (`load` refuses a group
    /// whose files differ).
    pub(crate) env: EnvConfig,
    pub(crate) episodes: Vec<EpisodeRecord>,
}

pub(crate) fn load(dirs: &[PathBuf]) -> Result<Vec<Group>> {
    type Held = (EnvConfig, Option<MacroConfig>, Vec<EpisodeRecord>);
    let mut groups: BTreeMap<(String, String), Held> = BTreeMap::new();
    for d in dirs {
        let path = d.join("results.json");
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let r: Results = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}: not an eval results file", path.display()))?;
        if r.episodes.is_empty() {
            bail!("{}: no episodes", path.display());
        }
        let g = groups
            .entry((r.method.clone(), r.dataset.clone()))
            .or_insert_with(|| (r.env, r.macros, Vec::new()));
        if g.0 != r.env {
            bail!(
                "{}: {} on {} ran in another environment than the results of the same name before it ({} against {}); give one run its own --label",
                path.display(),
                r.method,
                r.dataset,
                describe_env(&r.env),
                describe_env(&g.0)
            );
        }
        if g.1 != r.macros {
            bail!(
                "{}: {} on {} ran with other macro-actions than the results of the same name before it ({:?} against {:?}); give one run its own --label",
                path.display(),
                r.method,
                r.dataset,
                r.macros,
                g.1
            );
        }
        g.2.extend(r.episodes);
    }
    Ok(groups
        .into_iter()
        .map(|((method, dataset), (env, _, episodes))| Group {
            method,
            dataset,
            env,
            episodes,
        })
        .collect())
}

/// The settings that set what a step can see, in words.
pub(crate) fn describe_env(e: &EnvConfig) -> String {
    format!(
        "{:.0} degree field of view, depth to {} m mapped to {} m, map {} x {} cells of {} m, steps of {} m and {:.1} degrees",
        e.sensor.hfov_deg,
        e.sensor.max_depth_m,
        e.map.max_range_m,
        e.map.size,
        e.map.size,
        e.map.cell_m,
        e.actions.forward_m,
        e.actions.turn_rad.to_degrees()
    )
}

/// A note listing each group's environment when they are not all the same.
pub(crate) fn env_note(groups: &[Group]) -> String {
    if groups.windows(2).all(|w| w[0].env == w[1].env) {
        return String::new();
    }
    let mut s = String::from("\nThese results ran in different environments:\n\n");
    for g in groups {
        s += &format!(
            "- {} on {}: {}\n",
            g.method,
            g.dataset,
            describe_env(&g.env)
        );
    }
    s
}
