//! The evaluation protocol as a library: the agents an evaluation can run
//! (parsed once), the episodes of a dataset split with their start poses
//! and seeds, one episode's run, [`Results`] (the schema of
//! `results.json`), and the statistics a report draws from them. The
//! command line (`cargo xtask eval`) adds its arguments, files, resuming
//! and progress; any other front end needs only this:
//!
//! ```no_run
//! use agent::protocol::{evaluate, jobs, EvalAgent};
//! use agent::EnvConfig;
//! use sim::dataset::{Dataset, Split};
//! use sim::{AgentSpec, Footprint, LoadOptions};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let data = std::path::Path::new("data");
//! let ds = Dataset::open("procgen-small", data, &LoadOptions::default())?;
//! let spec = AgentSpec::from_file(&data.join("agents/agent.urdf"))?;
//! let env = EnvConfig { max_steps: 500, ..EnvConfig::default() };
//! let fp = Footprint { radius_m: spec.radius_m, height_m: spec.height_m, step_m: env.step_m };
//! let assets = ds.load_assets(Split::Test, &fp, env.map.cell_m)?;
//! let agent = EvalAgent::scripted("frontier")?;
//! let results = evaluate(&agent, &ds.name, Split::Test, &jobs(&assets, 0, 2), env, &spec)?;
//! println!("{} at 500 steps", results.mean_coverage(500));
//! # Ok(())
//! # }
//! ```

use std::collections::BTreeMap;
use std::sync::Arc;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sim::dataset::{SceneAsset, Split};
use sim::pointnav::PointNavSet;
use sim::{AgentPose, AgentSpec};

use crate::env::{Env, EnvConfig, EnvError, Episode, ExploreEnv};
use crate::episode::{
    run_frontier, run_frontier_with, EpisodeInfo, EpisodeRecord, FrontierConfig, Recorder,
};
use crate::macros::MacroConfig;
use crate::oc::{Acting, PolicyAgent, TrainError};

/// The agents that run without a checkpoint: the frontier agent, and the
/// same without its full turns on arrival (a diagnostic: what looking
/// around is worth on a dataset).
pub const SCRIPTED: [&str; 2] = ["frontier", "frontier-nosweep"];

/// An evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    /// No scripted agent of that name.
    #[error("unknown method {name:?} (known: {}; learned methods need a checkpoint)", SCRIPTED.join(", "))]
    UnknownMethod {
        /// The name given.
        name: String,
    },
    /// An epsilon out of range, or given to a policy without options.
    #[error("{0}")]
    Epsilon(String),
    /// Macro-actions out of range, or given to a trained policy.
    #[error("{0}")]
    Macros(String),
    /// The environment could not be made or reset.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The policy failed (a checkpoint that does not fit, an environment
    /// that does not fit the network).
    #[error(transparent)]
    Policy(#[from] TrainError),
    /// A start of an episode file where the agent cannot stand.
    #[error("{file}: episodes[{file_index}] (episode_id {episode_id}): start ({x:.2}, {z:.2}) is not within {max_m} m of navigable floor in scene {scene} (a mesh with the wrong up axis? pass --up)")]
    OffFloor {
        /// The episode file.
        file: String,
        /// The episode's position in the file.
        file_index: usize,
        /// Its id.
        episode_id: String,
        /// Its scene.
        scene: String,
        /// Start x, metres.
        x: f32,
        /// Start z, metres.
        z: f32,
        /// How far a start may be moved onto the floor, metres.
        max_m: f32,
    },
}

/// How far a start from an episode file may be moved to the nearest
/// navigable cell, metres: another simulator's navigable area differs
/// from ours at its edges by about an agent radius.
pub const START_SNAP_M: f32 = 0.5;

/// An agent to evaluate.
#[derive(Clone)]
pub enum EvalAgent {
    /// Yamauchi's frontier agent: the nearest frontier, then a full turn,
    /// with these macro-actions.
    Frontier(MacroConfig),
    /// The frontier agent without its full turns on arrival.
    FrontierNoSweep(MacroConfig),
    /// A trained policy.
    Learned(Box<PolicyAgent>),
}

impl EvalAgent {
    /// A scripted agent by name ([`SCRIPTED`]).
    ///
    /// # Errors
    /// An unknown name.
    pub fn scripted(name: &str) -> Result<EvalAgent, ProtocolError> {
        let m = MacroConfig::default();
        match name {
            "frontier" => Ok(EvalAgent::Frontier(m)),
            "frontier-nosweep" => Ok(EvalAgent::FrontierNoSweep(m)),
            _ => Err(ProtocolError::UnknownMethod { name: name.into() }),
        }
    }

    /// The scripted agent with the macro-actions `macros` instead of the
    /// defaults; a trained policy keeps the ones it was trained with.
    ///
    /// # Errors
    /// `macros` out of range ([`MacroConfig::check`]), or a trained policy.
    pub fn with_macros(self, macros: MacroConfig) -> Result<EvalAgent, ProtocolError> {
        if let Err((key, what)) = macros.check() {
            return Err(ProtocolError::Macros(format!("macros.{key}: {what}")));
        }
        match self {
            EvalAgent::Frontier(_) => Ok(EvalAgent::Frontier(macros)),
            EvalAgent::FrontierNoSweep(_) => Ok(EvalAgent::FrontierNoSweep(macros)),
            EvalAgent::Learned(_) => Err(ProtocolError::Macros(
                "a trained policy runs the macro-actions it was trained with".into(),
            )),
        }
    }

    /// A scripted agent's macro-actions (`None` for a trained policy).
    pub fn macros(&self) -> Option<MacroConfig> {
        match self {
            EvalAgent::Frontier(m) | EvalAgent::FrontierNoSweep(m) => Some(*m),
            EvalAgent::Learned(_) => None,
        }
    }

    /// What [`Results::macros`] records: a scripted agent's macro-actions
    /// when they are not the defaults.
    pub fn recorded_macros(&self) -> Option<MacroConfig> {
        self.macros().filter(|m| *m != MacroConfig::default())
    }

    /// The trained policy of checkpoint bytes, choosing options
    /// epsilon-greedily with `epsilon` (0 is the paper's greedy protocol).
    ///
    /// # Errors
    /// Unreadable bytes, an epsilon outside [0, 1], or an epsilon above 0
    /// for the atomic policy, which has no options.
    pub fn learned(bytes: &[u8], epsilon: f32) -> Result<EvalAgent, ProtocolError> {
        let mut agent = PolicyAgent::from_checkpoint(bytes)?;
        if !(0.0..=1.0).contains(&epsilon) {
            return Err(ProtocolError::Epsilon(format!(
                "epsilon must be in [0, 1], got {epsilon}"
            )));
        }
        if epsilon > 0.0 && agent.method.acting() == Acting::Atomic {
            return Err(ProtocolError::Epsilon(
                "epsilon applies to option policies; the atomic baseline has no options".into(),
            ));
        }
        agent.epsilon = epsilon;
        Ok(EvalAgent::Learned(Box::new(agent)))
    }

    /// Its name in results: the scripted agent's, or the method's
    /// (`NAME-epsE` with an epsilon above 0, then `-snapK` with a stall
    /// snap after K navigations).
    pub fn name(&self) -> String {
        match self {
            EvalAgent::Frontier(_) => SCRIPTED[0].into(),
            EvalAgent::FrontierNoSweep(_) => SCRIPTED[1].into(),
            EvalAgent::Learned(p) => {
                let mut name = p.method.name().to_string();
                if p.epsilon > 0.0 {
                    name += &format!("-eps{}", p.epsilon);
                }
                if p.stall_snap > 0 {
                    name += &format!("-snap{}", p.stall_snap);
                }
                name
            }
        }
    }

    /// The environment it should run in unless told otherwise: a policy's
    /// training environment, the defaults for a scripted agent.
    pub fn env(&self) -> EnvConfig {
        match self {
            EvalAgent::Learned(p) => p.env,
            _ => EnvConfig::default(),
        }
    }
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
    pub start: AgentPose,
}

impl EpisodeJob {
    /// The seed of a learned policy's terminations and sampled actions in
    /// this episode: the same episode gives the same run.
    pub fn policy_seed(&self) -> u64 {
        policy_seed(self.seed, self.index, self.asset.scene.name())
    }
}

/// The seed of a learned policy in the episode of start pose `index` of
/// scene `scene`, its start poses drawn with `seed` (what
/// [`EpisodeJob::policy_seed`] gives that episode).
pub fn policy_seed(seed: u64, index: usize, scene: &str) -> u64 {
    seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ name_hash(scene)
}

/// The episodes of an evaluation: `per_scene` start poses (drawn with
/// `seed`) in every scene, scene by scene.
pub fn jobs(assets: &[Arc<SceneAsset>], seed: u64, per_scene: usize) -> Vec<EpisodeJob> {
    let mut out = Vec::new();
    for asset in assets {
        for (index, start) in asset.start_poses(seed, per_scene).into_iter().enumerate() {
            out.push(EpisodeJob {
                asset: asset.clone(),
                index,
                seed,
                start,
            });
        }
    }
    out
}

/// The episodes of an episode file ([`sim::pointnav::pointnav_set`]),
/// in file order, over `assets` (the set's scenes, loaded in its order):
/// each start placed on the floor ([`SceneAsset::place_start`] within
/// [`START_SNAP_M`]), its index the one it has among its scene's starts.
///
/// # Errors
/// A start with no navigable floor near it, naming `file` and the episode.
pub fn pointnav_jobs(
    set: &PointNavSet,
    assets: &[Arc<SceneAsset>],
    seed: u64,
    file: &str,
) -> Result<Vec<EpisodeJob>, ProtocolError> {
    set.starts
        .iter()
        .map(|e| {
            let asset = &assets[e.scene];
            let p = e.start.pose;
            let start =
                asset
                    .place_start(p, START_SNAP_M)
                    .ok_or_else(|| ProtocolError::OffFloor {
                        file: file.into(),
                        file_index: e.file_index,
                        episode_id: e.start.episode_id.clone(),
                        scene: asset.scene.name().into(),
                        x: p.x,
                        z: p.z,
                        max_m: START_SNAP_M,
                    })?;
            Ok(EpisodeJob {
                asset: asset.clone(),
                index: e.index,
                seed,
                start,
            })
        })
        .collect()
}

/// Which of `count` disjoint slices of an evaluation's episodes a run
/// holds: job `k` (in [`jobs`] order) belongs to slice `k % count`, so the
/// slices cover every episode once, and each episode keeps the start pose
/// and seed it has in the whole run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// This slice, `0..count`.
    pub index: usize,
    /// Slices in all.
    pub count: usize,
    /// Episodes of the whole evaluation.
    pub total: usize,
}

impl Shard {
    /// Parses `I/N` (`0 <= I < N`).
    ///
    /// # Errors
    /// Not of that form.
    pub fn parse(s: &str) -> Result<(usize, usize), String> {
        let bad = || format!("shard {s:?}: expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (i, n): (usize, usize) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if n == 0 || i >= n {
            return Err(bad());
        }
        Ok((i, n))
    }

    /// The jobs of slice `index` of `count`, with the slice's description.
    pub fn select(jobs: Vec<EpisodeJob>, index: usize, count: usize) -> (Shard, Vec<EpisodeJob>) {
        let total = jobs.len();
        let mine = jobs
            .into_iter()
            .enumerate()
            .filter(|(k, _)| k % count.max(1) == index)
            .map(|(_, j)| j)
            .collect();
        (
            Shard {
                index,
                count,
                total,
            },
            mine,
        )
    }
}

/// Merging shards failed: what is wrong, naming the shard.
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// No results given.
    #[error("no shards to merge")]
    Empty,
    /// A results file is not a shard.
    #[error("{0}: not a shard (run eval with --shard I/N)")]
    NotAShard(String),
    /// Two shards of different runs.
    #[error("{name}: its {what} differs from {first}'s")]
    Differs {
        /// The shard that differs.
        name: String,
        /// The first shard.
        first: String,
        /// What differs (method, dataset, split, steps, seed, environment, shard count).
        what: &'static str,
    },
    /// A slice given twice, or an episode in two shards.
    #[error("{name}: {what}")]
    Overlap {
        /// The shard.
        name: String,
        /// What overlaps.
        what: String,
    },
    /// Slices or episodes missing.
    #[error("{0}")]
    Missing(String),
}

/// Merges the results of the `count` shards of one evaluation, each named
/// (for errors) by `name`, into the results an unsharded run gives.
///
/// # Errors
/// Shards of different runs, a slice given twice or missing, or an episode
/// in two shards; the error names the shard.
pub fn merge(shards: Vec<(String, Results)>) -> Result<Results, MergeError> {
    let mut it = shards.into_iter();
    let (first_name, first) = it.next().ok_or(MergeError::Empty)?;
    let fs = first
        .shard
        .ok_or_else(|| MergeError::NotAShard(first_name.clone()))?;
    let mut seen = vec![false; fs.count];
    seen[fs.index] = true;
    let mut keys: BTreeMap<(String, usize), String> = BTreeMap::new();
    let mut episodes = Vec::new();
    let mut add = |name: &str, eps: Vec<EpisodeRecord>| -> Result<(), MergeError> {
        for e in eps {
            if let Some(other) = keys.insert((e.scene.clone(), e.index), name.to_string()) {
                return Err(MergeError::Overlap {
                    name: name.into(),
                    what: format!("episode {} {} is in {other} too", e.scene, e.index),
                });
            }
            episodes.push(e);
        }
        Ok(())
    };
    let mut base = first.clone();
    add(&first_name, first.episodes)?;
    for (name, r) in it {
        let sh = r.shard.ok_or_else(|| MergeError::NotAShard(name.clone()))?;
        let differs = |what| MergeError::Differs {
            name: name.clone(),
            first: first_name.clone(),
            what,
        };
        let checks = [
            (r.method != base.method, "method"),
            (r.dataset != base.dataset, "dataset"),
            (r.split != base.split, "split"),
            (r.steps != base.steps, "steps"),
            (r.seed != base.seed, "seed"),
            (r.env != base.env, "environment"),
            (sh.count != fs.count || sh.total != fs.total, "shard count"),
        ];
        if let Some(&(_, what)) = checks.iter().find(|(bad, _)| *bad) {
            return Err(differs(what));
        }
        if std::mem::replace(&mut seen[sh.index], true) {
            return Err(MergeError::Overlap {
                name,
                what: format!("slice {}/{} given twice", sh.index, sh.count),
            });
        }
        add(&name, r.episodes)?;
    }
    let missing: Vec<String> = seen
        .iter()
        .enumerate()
        .filter(|(_, &s)| !s)
        .map(|(i, _)| format!("{i}/{}", fs.count))
        .collect();
    if !missing.is_empty() {
        return Err(MergeError::Missing(format!(
            "shards missing: {}",
            missing.join(", ")
        )));
    }
    if episodes.len() != fs.total {
        return Err(MergeError::Missing(format!(
            "{} episodes in the shards, {} in the evaluation",
            episodes.len(),
            fs.total
        )));
    }
    base.shard = None;
    episodes.sort_by(|x, y| (&x.scene, x.index).cmp(&(&y.scene, y.index)));
    base.episodes = episodes;
    Ok(base)
}

/// FNV-1a of a scene name (episode seeds).
fn name_hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    })
}

/// Runs one episode of `agent` in an environment of `env_cfg` (its
/// `max_steps` is the budget); the record carries the agent's name.
///
/// # Errors
/// The environment cannot be made or reset, or the policy does not fit it.
pub fn run_episode(
    agent: &EvalAgent,
    dataset: &str,
    job: &EpisodeJob,
    env_cfg: EnvConfig,
    spec: &AgentSpec,
) -> Result<EpisodeRecord, ProtocolError> {
    let mut env = ExploreEnv::new(env_cfg, spec.clone())?;
    env.reset(&Episode {
        scene: job.asset.clone(),
        start: job.start,
    })?;
    let mut rec = Recorder::default();
    match agent {
        EvalAgent::Frontier(macros) => run_frontier(&mut env, macros, &mut rec, |_, _, _| {}),
        EvalAgent::FrontierNoSweep(macros) => {
            let fcfg = FrontierConfig {
                sweeps: false,
                ..FrontierConfig::default()
            };
            run_frontier_with(&mut env, macros, &fcfg, &mut rec, |_, _, _| {});
        }
        EvalAgent::Learned(policy) => {
            let mut p = (**policy).clone();
            p.run(&mut env, &mut rec, job.policy_seed())?;
        }
    }
    let area =
        env.explorable().count_ones() as f64 * f64::from(env.map().geometry().cell_area_m2());
    let name = agent.name();
    let info = EpisodeInfo {
        method: &name,
        dataset,
        scene: job.asset.scene.name(),
        index: job.index,
        seed: job.seed,
        start: job.start,
        explorable_m2: area,
    };
    Ok(rec.finish(&info, env.map(), Some(env.explorable()), env_cfg.max_steps))
}

/// The file an evaluation writes an episode's record to, under its
/// `episodes/` folder: `SCENE-III.json`.
pub fn episode_file(scene: &str, index: usize) -> String {
    format!("{scene}-{index:03}.json")
}

/// Runs every job in parallel and gathers the results.
///
/// # Errors
/// The first episode that failed.
pub fn evaluate(
    agent: &EvalAgent,
    dataset: &str,
    split: Split,
    jobs: &[EpisodeJob],
    env_cfg: EnvConfig,
    spec: &AgentSpec,
) -> Result<Results, ProtocolError> {
    let episodes = jobs
        .par_iter()
        .map(|j| run_episode(agent, dataset, j, env_cfg, spec))
        .collect::<Result<Vec<_>, _>>()?;
    let mut results = Results::new(
        agent.name(),
        dataset,
        split,
        env_cfg,
        jobs.first().map_or(0, |j| j.seed),
        episodes,
    );
    results.macros = agent.recorded_macros();
    Ok(results)
}

/// `results.json`: one method's episodes on one dataset split.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Results {
    /// Method (or its label).
    pub method: String,
    /// Dataset name.
    pub dataset: String,
    /// Split ([`Split::name`]).
    pub split: String,
    /// Steps per episode.
    pub steps: usize,
    /// Start-pose seed.
    pub seed: u64,
    /// The environment (map, sensors, action sizes); results written
    /// before it was recorded ran with the defaults.
    #[serde(default)]
    pub env: EnvConfig,
    /// A scripted agent's macro-actions when they are not the defaults
    /// ([`EvalAgent::with_macros`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub macros: Option<MacroConfig>,
    /// Episodes, sorted by scene and index.
    pub episodes: Vec<EpisodeRecord>,
    /// The slice of the evaluation these results hold (`None`: all of it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
}

impl Results {
    /// The results of `episodes` (sorted here by scene and index), run in
    /// `env` (whose `max_steps` is the budget).
    pub fn new(
        method: String,
        dataset: &str,
        split: Split,
        env: EnvConfig,
        seed: u64,
        mut episodes: Vec<EpisodeRecord>,
    ) -> Results {
        episodes.sort_by(|x, y| (&x.scene, x.index).cmp(&(&y.scene, y.index)));
        Results {
            method,
            dataset: dataset.into(),
            split: split.name().into(),
            steps: env.max_steps,
            seed,
            env,
            macros: None,
            episodes,
            shard: None,
        }
    }

    /// Mean coverage after `step` steps (the last step where an episode is
    /// shorter); NaN without episodes.
    pub fn mean_coverage(&self, step: usize) -> f64 {
        let k = step.max(1) - 1;
        self.episodes
            .iter()
            .map(|e| f64::from(e.coverage[k.min(e.coverage.len().max(1) - 1)]))
            .sum::<f64>()
            / self.episodes.len() as f64
    }
}

/// Mean and 95 % confidence half-width (normal approximation); NaN for no
/// values, a half-width of 0 for one.
pub fn mean_ci(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (m, 0.0);
    }
    let var = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, 1.96 * (var / n).sqrt())
}

/// An episode's coverage after `step` steps (1-based), if it ran that long.
pub fn coverage_at(e: &EpisodeRecord, step: usize) -> Option<f64> {
    (step >= 1 && step <= e.coverage.len()).then(|| f64::from(e.coverage[step - 1]))
}

/// A paired comparison at one step: the mean coverage difference over the
/// episodes both ran, its 95 % half-width, and on how many episodes the
/// method was better, equal or worse.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paired {
    /// Mean difference, method - baseline.
    pub mean: f64,
    /// 95 % half-width.
    pub ci: f64,
    /// Episodes where the method covered more.
    pub better: usize,
    /// Episodes with equal coverage.
    pub equal: usize,
    /// Episodes where it covered less.
    pub worse: usize,
}

/// The episodes of `method` that `baseline` ran too (same scene, start
/// index, seed and start pose), each with its baseline twin.
pub fn pairs<'a>(
    method: &'a [EpisodeRecord],
    baseline: &'a [EpisodeRecord],
) -> Vec<(&'a EpisodeRecord, &'a EpisodeRecord)> {
    type Key = (String, usize, u64, u32, u32, u32);
    let key = |e: &EpisodeRecord| -> Key {
        (
            e.scene.clone(),
            e.index,
            e.seed,
            e.start.x.to_bits(),
            e.start.z.to_bits(),
            e.start.yaw.to_bits(),
        )
    };
    let base: BTreeMap<Key, &EpisodeRecord> = baseline.iter().map(|e| (key(e), e)).collect();
    method
        .iter()
        .filter_map(|e| base.get(&key(e)).map(|&b| (e, b)))
        .collect()
}

/// The paired comparison of [`pairs`] at `step`; `None` when no pair ran
/// that long.
pub fn paired(pairs: &[(&EpisodeRecord, &EpisodeRecord)], step: usize) -> Option<Paired> {
    let d: Vec<f64> = pairs
        .iter()
        .filter_map(|(e, b)| Some(coverage_at(e, step)? - coverage_at(b, step)?))
        .collect();
    if d.is_empty() {
        return None;
    }
    let (mean, ci) = mean_ci(&d);
    let better = d.iter().filter(|&&x| x > 0.0).count();
    let worse = d.iter().filter(|&&x| x < 0.0).count();
    Some(Paired {
        mean,
        ci,
        better,
        equal: d.len() - better - worse,
        worse,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scripted_agent_takes_macro_actions_in_range_and_keeps_its_name() {
        let agent = EvalAgent::scripted("frontier-nosweep").expect("known");
        assert_eq!(agent.macros(), Some(MacroConfig::default()));
        let commit = MacroConfig {
            stop_when_explored: false,
            ..MacroConfig::default()
        };
        let agent = agent.with_macros(commit).expect("in range");
        assert_eq!(agent.macros(), Some(commit));
        assert_eq!(agent.name(), "frontier-nosweep");
        for (bad, key) in [
            (
                MacroConfig {
                    max_steps: 0,
                    ..commit
                },
                "macros.max_steps",
            ),
            (
                MacroConfig {
                    reach_radius_cells: f64::NAN,
                    ..commit
                },
                "macros.reach_radius_cells",
            ),
            (
                MacroConfig {
                    stall_steps: 0,
                    ..commit
                },
                "macros.stall_steps",
            ),
        ] {
            let e = EvalAgent::scripted("frontier")
                .expect("known")
                .with_macros(bad)
                .err()
                .expect("out of range");
            assert!(e.to_string().starts_with(key), "{e}");
        }
    }
}
