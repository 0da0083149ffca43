//! `lexo._lexo`: the Rust side of the Python package. Environments (one,
//! or a batch stepped on Rust threads with the GIL released) that write
//! their observations into numpy arrays the caller owns, and the
//! evaluation protocol. The gymnasium classes in `python/lexo/` wrap
//! these. Errors come back as Python exceptions (`ValueError`,
//! `FileNotFoundError`) with the command line's messages.

mod slot;

/// The module's Rust allocations through mimalloc, as the `xtask` binary's
/// (Python's own memory is untouched).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use agent::oc::{PolicyAgent, PolicyState};
use agent::protocol::{self, EvalAgent};
use agent::EnvConfig;
use agent::{FrontierAgent, FrontierConfig, MacroConfig};
use numpy::{PyReadonlyArray1, PyReadwriteArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;
use sim::{
    AgentPose, AgentSpec, Dataset, Footprint, LoadOptions, SceneAsset, SceneError, Split, UpAxis,
};

use slot::{MacroOut, ObsOut, ObsSpec, Slot, Start, StepOut};

/// The agent the project bundles (`data/agents/agent.urdf`).
const AGENT_URDF: &str = include_str!("../../../data/agents/agent.urdf");

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// A scene error as the exception a Python user expects: a missing file
/// is `FileNotFoundError`, anything else `ValueError`; the message is the
/// command line's.
fn scene_err(e: SceneError) -> PyErr {
    match &e {
        SceneError::Io { cause, .. } if cause.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(e.to_string())
        }
        _ => value_err(e.to_string()),
    }
}

fn agent_spec() -> PyResult<AgentSpec> {
    AgentSpec::from_urdf_str(AGENT_URDF, "agent.urdf").map_err(|e| value_err(e.to_string()))
}

/// The environment settings: the defaults, or a JSON object of `[env]`
/// fields over them; the budget is `max_steps`.
fn env_config(json: Option<&str>, max_steps: usize) -> PyResult<EnvConfig> {
    let base = match json {
        Some(j) => serde_json::from_str::<EnvConfig>(j)
            .map_err(|e| value_err(format!("env_config: {e}")))?,
        None => EnvConfig::default(),
    };
    if max_steps == 0 {
        return Err(value_err("max_steps = 0: must be at least 1"));
    }
    let cfg = EnvConfig { max_steps, ..base };
    cfg.validate().map_err(|e| match e.config_key() {
        Some((k, why)) => value_err(format!("env_config: {k} = {why}")),
        None => value_err(format!("env_config: {e}")),
    })?;
    Ok(cfg)
}

/// A dataset by built-in name, manifest or folder, with `data_dir` the
/// bundled data.
fn open_dataset(name: &str, data_dir: &Path) -> PyResult<Dataset> {
    Dataset::open(name, data_dir, &LoadOptions::default()).map_err(scene_err)
}

fn parse_split(split: &str) -> PyResult<Split> {
    split.parse::<Split>().map_err(value_err)
}

/// Runs `f` on a rayon pool of its own, dropped (its threads ended) when
/// `f` returns. The module never starts rayon's global pool: a process
/// that forks after using lexo (gymnasium's `AsyncVectorEnv`,
/// `multiprocessing`) would otherwise leave its children a global pool
/// whose threads did not survive the fork, and they would hang in it.
fn on_own_pool<T: Send>(f: impl FnOnce() -> T + Send) -> PyResult<T> {
    let pool = rayon::ThreadPoolBuilder::new()
        .build()
        .map_err(|e| value_err(format!("threads: {e}")))?;
    Ok(pool.install(f))
}

fn load_assets(
    ds: &Dataset,
    split: Split,
    spec: &AgentSpec,
    cfg: &EnvConfig,
) -> PyResult<Arc<Vec<Arc<SceneAsset>>>> {
    let fp = Footprint {
        radius_m: spec.radius_m,
        height_m: spec.height_m,
        step_m: cfg.step_m,
    };
    let assets = on_own_pool(|| ds.load_assets(split, &fp, cfg.map.cell_m))?;
    Ok(Arc::new(assets.map_err(scene_err)?))
}

/// The start an episode's options ask for: an index, or `(x, z, yaw)`.
fn parse_start(start: Option<&Bound<'_, PyAny>>) -> PyResult<Option<Start>> {
    let Some(s) = start else { return Ok(None) };
    if s.is_none() {
        return Ok(None);
    }
    if let Ok(k) = s.extract::<i64>() {
        return usize::try_from(k)
            .map(|k| Some(Start::Index(k)))
            .map_err(|_| {
                value_err(format!(
                    "options[\"start\"] = {k}: an index must be at least 0"
                ))
            });
    }
    if let Ok((x, z, yaw)) = s.extract::<(f32, f32, f32)>() {
        return Ok(Some(Start::Pose(AgentPose { x, z, yaw })));
    }
    Err(value_err(
        "options[\"start\"]: expected a start index (int) or a pose (x, z, yaw) in metres and radians",
    ))
}

fn status_dict<'py>(py: Python<'py>, s: &StepOut) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("reward", s.reward)?;
    d.set_item("terminated", s.terminated)?;
    d.set_item("truncated", s.truncated)?;
    d.set_item("coverage", s.coverage)?;
    d.set_item("steps", s.steps)?;
    d.set_item("collided", s.collided)?;
    Ok(d)
}

fn spec_dict<'py>(py: Python<'py>, s: &ObsSpec) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("depth", s.depth)?;
    d.set_item("rgb", s.rgb)?;
    d.set_item("map", s.map)?;
    d.set_item("max_depth_m", s.max_depth_m)?;
    Ok(d)
}

/// A contiguous writable view of a numpy array of exactly `len` values.
fn slice_mut<'a, T: numpy::Element>(
    a: &'a mut PyReadwriteArrayDyn<'_, T>,
    len: usize,
    what: &str,
) -> PyResult<&'a mut [T]> {
    let n = a.len();
    let s = a
        .as_slice_mut()
        .map_err(|_| value_err(format!("{what}: the array must be C-contiguous")))?;
    if n != len {
        return Err(value_err(format!("{what}: {n} values, expected {len}")));
    }
    Ok(s)
}

/// A file's bytes; a missing one is `FileNotFoundError`, naming it.
fn read_file(p: &Path) -> PyResult<Vec<u8>> {
    std::fs::read(p).map_err(|e| {
        let msg = format!("{}: {e}", p.display());
        if e.kind() == std::io::ErrorKind::NotFound {
            PyFileNotFoundError::new_err(msg)
        } else {
            value_err(msg)
        }
    })
}

/// Settings every environment constructor takes.
struct Made {
    cfg: EnvConfig,
    spec: ObsSpec,
    assets: Arc<Vec<Arc<SceneAsset>>>,
    agent: AgentSpec,
    dataset: String,
}

#[allow(clippy::too_many_arguments)]
fn make(
    dataset: &str,
    split: &str,
    max_steps: usize,
    env_json: Option<&str>,
    rgb: bool,
    map_pool: usize,
    data_dir: PathBuf,
) -> PyResult<Made> {
    let cfg = env_config(env_json, max_steps)?;
    let spec = ObsSpec::new(&cfg, rgb, map_pool).map_err(value_err)?;
    let agent = agent_spec()?;
    let ds = open_dataset(dataset, &data_dir)?;
    let assets = load_assets(&ds, parse_split(split)?, &agent, &cfg)?;
    Ok(Made {
        cfg,
        spec,
        assets,
        agent,
        dataset: ds.name,
    })
}

/// One exploration environment.
#[pyclass(module = "lexo._lexo")]
struct Env {
    slot: Slot,
    dataset: String,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (dataset, split, max_steps, env_json, rgb, map_pool, data_dir))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        dataset: &str,
        split: &str,
        max_steps: usize,
        env_json: Option<&str>,
        rgb: bool,
        map_pool: usize,
        data_dir: PathBuf,
    ) -> PyResult<Env> {
        let m = make(dataset, split, max_steps, env_json, rgb, map_pool, data_dir)?;
        Ok(Env {
            slot: Slot::new(m.cfg, m.spec, m.assets, m.agent).map_err(value_err)?,
            dataset: m.dataset,
        })
    }

    /// Sizes of the observation: depth `(H, W)`, rgb `(H, W)` or None,
    /// map side, largest depth.
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, &self.slot.spec())
    }

    /// The dataset's name.
    #[getter]
    fn dataset(&self) -> &str {
        &self.dataset
    }

    /// Names of the scenes episodes are drawn from.
    fn scene_names(&self) -> Vec<String> {
        self.slot.scene_names()
    }

    /// The current episode: `(scene, start index, seed)`.
    fn episode(&self) -> (String, usize, u64) {
        self.slot.episode()
    }

    /// The environment settings, as JSON.
    fn env_json(&self) -> PyResult<String> {
        serde_json::to_string(agent::Env::config(self.slot.env()))
            .map_err(|e| value_err(e.to_string()))
    }

    /// Starts an episode; returns its status.
    #[pyo3(signature = (seed=None, scene=None, start=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        scene: Option<&str>,
        start: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let start = parse_start(start)?;
        let s = py
            .detach(|| self.slot.reset(seed, scene, start))
            .map_err(value_err)?;
        status_dict(py, &s)
    }

    /// One atomic step (0 forward, 1 left, 2 right); returns its status.
    fn step<'py>(&mut self, py: Python<'py>, action: i64) -> PyResult<Bound<'py, PyDict>> {
        let s = py.detach(|| self.slot.step(action)).map_err(value_err)?;
        status_dict(py, &s)
    }

    /// One decision of the options: navigate to `goal` (option 0) or turn
    /// by `angle` radians (option 1). Its status also has `atomic_steps`
    /// and the macro-action's end (`status`).
    fn macro_step<'py>(
        &mut self,
        py: Python<'py>,
        option: i64,
        goal: [f32; 2],
        angle: f32,
    ) -> PyResult<Bound<'py, PyDict>> {
        let m: MacroOut = py
            .detach(|| self.slot.macro_step(option, goal, angle))
            .map_err(value_err)?;
        let d = status_dict(py, &m.step)?;
        d.set_item("atomic_steps", m.atomic_steps)?;
        d.set_item("status", m.status)?;
        Ok(d)
    }

    /// One decision of `policy` (its option and macro-actions, or one
    /// atomic step for the atomic method; for the frontier agent a
    /// navigation and the turn after it). Its status also has
    /// `atomic_steps`, `choice` (the option, or the atomic action),
    /// `values` (the option values it chose on; learned policies) and
    /// `stopped` (the frontier agent found no reachable frontier left).
    fn policy_step<'py>(
        &mut self,
        py: Python<'py>,
        policy: &mut Policy,
    ) -> PyResult<Bound<'py, PyDict>> {
        let slot = &mut self.slot;
        match &mut policy.acting {
            Acting::Learned { agent, state } => {
                let (s, a) = py
                    .detach(|| slot.policy_step(agent, state))
                    .map_err(value_err)?;
                let d = status_dict(py, &s)?;
                d.set_item("atomic_steps", a.steps)?;
                d.set_item("choice", a.choice)?;
                d.set_item("values", a.values.to_vec())?;
                d.set_item("stopped", false)?;
                Ok(d)
            }
            Acting::Frontier { agent, .. } => {
                let (s, a) = py.detach(|| slot.frontier_step(agent)).map_err(value_err)?;
                let d = status_dict(py, &s)?;
                d.set_item("atomic_steps", a.map_or(0, |a| a.steps))?;
                d.set_item("choice", 0)?;
                d.set_item("stopped", a.is_none())?;
                Ok(d)
            }
        }
    }

    /// Writes the observation into the arrays: depth `float32 [H, W]`, rgb
    /// `uint8 [H, W, 3]` (or None without RGB), map `uint8 [5, S, S]`,
    /// pose `float32 [3]` and heading `float32 [2]`.
    fn observe(
        &mut self,
        mut depth: PyReadwriteArrayDyn<'_, f32>,
        rgb: Option<PyReadwriteArrayDyn<'_, u8>>,
        mut map: PyReadwriteArrayDyn<'_, u8>,
        mut pose: PyReadwriteArrayDyn<'_, f32>,
        mut heading: PyReadwriteArrayDyn<'_, f32>,
    ) -> PyResult<()> {
        let sp = self.slot.spec();
        let mut rgb = rgb;
        let rgb_s: &mut [u8] = match (&mut rgb, sp.rgb) {
            (Some(r), Some(_)) => slice_mut(r, sp.rgb_len(), "rgb")?,
            (None, None) => &mut [],
            _ => {
                return Err(value_err(
                    "rgb: give an array exactly when the env renders RGB",
                ))
            }
        };
        let out = ObsOut {
            depth: slice_mut(&mut depth, sp.depth_len(), "depth")?,
            rgb: rgb_s,
            map: slice_mut(&mut map, sp.map_len(), "map")?,
            pose: slice_mut(&mut pose, 3, "pose")?,
            heading: slice_mut(&mut heading, 2, "heading")?,
        };
        self.slot.write_obs(out).map_err(value_err)
    }
}

/// What a [`Policy`] runs.
enum Acting {
    /// A trained checkpoint and its place in the episode.
    Learned {
        agent: Box<PolicyAgent>,
        state: PolicyState,
    },
    /// The scripted frontier agent (with or without its sweeps).
    Frontier {
        fcfg: FrontierConfig,
        agent: Box<FrontierAgent>,
    },
}

/// A policy acting on single environments: a checkpoint's network, with
/// the macro-actions and sampling of its evaluation, or the scripted
/// frontier agent.
#[pyclass(module = "lexo._lexo")]
struct Policy {
    acting: Acting,
    name: String,
}

impl Policy {
    fn frontier_config(method: &str) -> PyResult<FrontierConfig> {
        match method {
            "frontier" => Ok(FrontierConfig::default()),
            "frontier-nosweep" => Ok(FrontierConfig {
                sweeps: false,
                ..FrontierConfig::default()
            }),
            other => Err(value_err(format!(
                "method {other:?}: a scripted policy is frontier or frontier-nosweep \
                 (a learned one comes from its checkpoint)"
            ))),
        }
    }
}

#[pymethods]
impl Policy {
    #[new]
    #[pyo3(signature = (checkpoint=None, method=None, seed=0, deterministic=false))]
    fn new(
        checkpoint: Option<PathBuf>,
        method: Option<&str>,
        seed: u64,
        deterministic: bool,
    ) -> PyResult<Policy> {
        match (checkpoint, method) {
            (Some(p), None) => {
                let bytes = read_file(&p)?;
                let mut agent = PolicyAgent::from_checkpoint(&bytes)
                    .map_err(|e| value_err(format!("{}: {e}", p.display())))?;
                agent.deterministic = deterministic;
                let state = agent.start(seed);
                Ok(Policy {
                    name: agent.method.name().to_string(),
                    acting: Acting::Learned {
                        agent: Box::new(agent),
                        state,
                    },
                })
            }
            (None, Some(m)) => {
                let fcfg = Policy::frontier_config(m)?;
                Ok(Policy {
                    name: m.to_string(),
                    acting: Acting::Frontier {
                        fcfg,
                        agent: Box::new(FrontierAgent::new(&MacroConfig::default(), &fcfg)),
                    },
                })
            }
            _ => Err(value_err(
                "give a checkpoint or a scripted method, not both",
            )),
        }
    }

    /// The method: `full`, `disabled`, `arbitrary` or `atomic` for a
    /// checkpoint, `frontier` or `frontier-nosweep` for the scripted agent.
    #[getter]
    fn method(&self) -> &str {
        &self.name
    }

    /// The environment it was trained in, as JSON (`[env]` of
    /// `configs/train.toml`; the defaults for the scripted agent).
    fn env_json(&self) -> PyResult<String> {
        let env = match &self.acting {
            Acting::Learned { agent, .. } => agent.env,
            Acting::Frontier { .. } => EnvConfig::default(),
        };
        serde_json::to_string(&env).map_err(|e| value_err(e.to_string()))
    }

    /// Starts a new episode of the policy: no option under way, and its
    /// sampling stream from `seed` (the scripted agent forgets its sweeps).
    fn reset(&mut self, seed: u64) {
        match &mut self.acting {
            Acting::Learned { agent, state } => *state = agent.start(seed),
            Acting::Frontier { fcfg, agent } => {
                **agent = FrontierAgent::new(&MacroConfig::default(), fcfg);
            }
        }
    }

    /// Starts a new episode of the policy with the sampling stream
    /// `cargo xtask eval --seed SEED` gives the policy in the episode of
    /// start pose `start` of `scene`.
    fn reset_for(&mut self, seed: u64, start: usize, scene: &str) {
        self.reset(protocol::policy_seed(seed, start, scene));
    }
}

/// `N` environments stepped in parallel on Rust threads, with gymnasium's
/// next-step autoreset: the step after an episode ends resets that
/// environment (its action is ignored, its reward is 0).
#[pyclass(module = "lexo._lexo")]
struct VecEnv {
    slots: Vec<Slot>,
    needs_reset: Vec<bool>,
    dataset: String,
    pool: rayon::ThreadPool,
}

/// Per-environment slices of the batch buffers.
fn split_rows<'a, T>(s: &'a mut [T], n: usize) -> Vec<&'a mut [T]> {
    let per = s.len() / n.max(1);
    if per == 0 {
        return (0..n).map(|_| <&mut [T]>::default()).collect();
    }
    s.chunks_mut(per).collect()
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (num_envs, dataset, split, max_steps, env_json, rgb, map_pool, data_dir, threads=0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        num_envs: usize,
        dataset: &str,
        split: &str,
        max_steps: usize,
        env_json: Option<&str>,
        rgb: bool,
        map_pool: usize,
        data_dir: PathBuf,
        threads: usize,
    ) -> PyResult<VecEnv> {
        if num_envs == 0 {
            return Err(value_err("num_envs = 0: must be at least 1"));
        }
        let m = make(dataset, split, max_steps, env_json, rgb, map_pool, data_dir)?;
        let slots = (0..num_envs)
            .map(|_| Slot::new(m.cfg, m.spec, m.assets.clone(), m.agent.clone()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(value_err)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| value_err(format!("threads = {threads}: {e}")))?;
        Ok(VecEnv {
            needs_reset: vec![false; num_envs],
            slots,
            dataset: m.dataset,
            pool,
        })
    }

    /// Sizes of one environment's observation (as `Env.spec`).
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, &self.slots[0].spec())
    }

    /// The dataset's name.
    #[getter]
    fn dataset(&self) -> &str {
        &self.dataset
    }

    /// Names of the scenes episodes are drawn from.
    fn scene_names(&self) -> Vec<String> {
        self.slots[0].scene_names()
    }

    /// The current episode of every environment: `(scene, start, seed)`.
    fn episodes(&self) -> Vec<(String, usize, u64)> {
        self.slots.iter().map(Slot::episode).collect()
    }

    /// Resets every environment (`seeds[i]` or the stream's next), writes
    /// the observations into the batch arrays (as `Env.observe`, with a
    /// leading `N`) and the coverage into `coverage`.
    #[pyo3(signature = (seeds, depth, rgb, map, pose, heading, coverage, scene=None, start=None))]
    #[allow(clippy::too_many_arguments)]
    fn reset(
        &mut self,
        py: Python<'_>,
        seeds: Vec<Option<u64>>,
        depth: PyReadwriteArrayDyn<'_, f32>,
        rgb: Option<PyReadwriteArrayDyn<'_, u8>>,
        map: PyReadwriteArrayDyn<'_, u8>,
        pose: PyReadwriteArrayDyn<'_, f32>,
        heading: PyReadwriteArrayDyn<'_, f32>,
        mut coverage: PyReadwriteArrayDyn<'_, f64>,
        scene: Option<&str>,
        start: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let n = self.slots.len();
        if seeds.len() != n {
            return Err(value_err(format!(
                "{} seeds for {n} environments",
                seeds.len()
            )));
        }
        let start = parse_start(start)?;
        let mut b = Batch::new(&self.slots[0].spec(), depth, rgb, map, pose, heading)?;
        let cov = slice_mut(&mut coverage, n, "coverage")?;
        let rows = b.rows(n)?;
        let slots = &mut self.slots;
        let needs = &mut self.needs_reset;
        py.detach(|| {
            self.pool.install(|| {
                slots
                    .par_iter_mut()
                    .zip(rows)
                    .zip(seeds)
                    .zip(cov.par_iter_mut())
                    .zip(needs.par_iter_mut())
                    .try_for_each(|((((slot, out), seed), c), need)| {
                        let s = slot.reset(seed, scene, start)?;
                        *c = s.coverage;
                        *need = false;
                        slot.write_obs(out)
                    })
            })
        })
        .map_err(value_err)
    }

    /// Steps every environment with `actions[i]` (atomic, 0/1/2), or
    /// resets it when its last step ended its episode; writes the
    /// observations and per-environment reward, terminated, truncated,
    /// coverage, steps and whether it was reset this step.
    #[pyo3(signature = (actions, depth, rgb, map, pose, heading, reward, terminated, truncated, coverage, steps, was_reset))]
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArray1<'_, i64>,
        depth: PyReadwriteArrayDyn<'_, f32>,
        rgb: Option<PyReadwriteArrayDyn<'_, u8>>,
        map: PyReadwriteArrayDyn<'_, u8>,
        pose: PyReadwriteArrayDyn<'_, f32>,
        heading: PyReadwriteArrayDyn<'_, f32>,
        mut reward: PyReadwriteArrayDyn<'_, f64>,
        mut terminated: PyReadwriteArrayDyn<'_, bool>,
        mut truncated: PyReadwriteArrayDyn<'_, bool>,
        mut coverage: PyReadwriteArrayDyn<'_, f64>,
        mut steps: PyReadwriteArrayDyn<'_, i64>,
        mut was_reset: PyReadwriteArrayDyn<'_, bool>,
    ) -> PyResult<()> {
        let n = self.slots.len();
        let acts = actions
            .as_slice()
            .map_err(|_| value_err("actions: the array must be C-contiguous"))?;
        if acts.len() != n {
            return Err(value_err(format!(
                "{} actions for {n} environments",
                acts.len()
            )));
        }
        let mut b = Batch::new(&self.slots[0].spec(), depth, rgb, map, pose, heading)?;
        let rows = b.rows(n)?;
        let rw = slice_mut(&mut reward, n, "reward")?;
        let te = slice_mut(&mut terminated, n, "terminated")?;
        let tr = slice_mut(&mut truncated, n, "truncated")?;
        let cv = slice_mut(&mut coverage, n, "coverage")?;
        let st = slice_mut(&mut steps, n, "steps")?;
        let wr = slice_mut(&mut was_reset, n, "was_reset")?;
        let slots = &mut self.slots;
        let needs = &mut self.needs_reset;
        py.detach(|| {
            self.pool.install(|| {
                slots
                    .par_iter_mut()
                    .zip(needs.par_iter_mut())
                    .zip(rows)
                    .zip(acts.par_iter())
                    .zip(rw.par_iter_mut().zip(te.par_iter_mut()))
                    .zip(tr.par_iter_mut().zip(cv.par_iter_mut()))
                    .zip(st.par_iter_mut().zip(wr.par_iter_mut()))
                    .try_for_each(|((((((slot, need), out), &a), (r, t)), (u, c)), (s, w))| {
                        let (o, reset) = step_or_reset(slot, need, a, out)?;
                        *w = reset;
                        *r = o.reward;
                        *t = o.terminated;
                        *u = o.truncated;
                        *c = o.coverage;
                        *s = o.steps as i64;
                        Ok::<(), String>(())
                    })
            })
        })
        .map_err(value_err)
    }

    /// The same work as `steps` calls of `step` with uniformly random
    /// actions (drawn with `seed`), as a loop in Rust with buffers of its
    /// own: the reference the Python-side loop is timed against. Returns
    /// the seconds it took and the environment steps it made.
    fn rust_loop(&mut self, py: Python<'_>, steps: usize, seed: u64) -> PyResult<(f64, usize)> {
        let n = self.slots.len();
        let sp = self.slots[0].spec();
        let mut depth = vec![0.0f32; n * sp.depth_len()];
        let mut rgb = vec![0u8; n * sp.rgb_len()];
        let mut map = vec![0u8; n * sp.map_len()];
        let mut pose = vec![0.0f32; n * 3];
        let mut heading = vec![0.0f32; n * 2];
        let slots = &mut self.slots;
        let needs = &mut self.needs_reset;
        let pool = &self.pool;
        py.detach(|| {
            let t = std::time::Instant::now();
            let mut rng = sim::procgen::SplitMix64::new(seed);
            for _ in 0..steps {
                let acts: Vec<i64> = (0..n).map(|_| (rng.next_u64() % 3) as i64).collect();
                let rows = obs_rows(
                    n,
                    &sp,
                    &mut depth,
                    &mut rgb,
                    &mut map,
                    &mut pose,
                    &mut heading,
                );
                pool.install(|| {
                    slots
                        .par_iter_mut()
                        .zip(needs.par_iter_mut())
                        .zip(rows)
                        .zip(acts.par_iter())
                        .try_for_each(|(((slot, need), out), &a)| {
                            step_or_reset(slot, need, a, out).map(|_| ())
                        })
                })?;
            }
            Ok::<_, String>((t.elapsed().as_secs_f64(), steps * n))
        })
        .map_err(value_err)
    }
}

/// One environment's part of a vector step: a step with `action`, or the
/// next-step autoreset when its last step ended its episode (then the
/// action is ignored and the reward is 0); the observation goes to `out`.
/// Returns the status and whether it was a reset.
fn step_or_reset(
    slot: &mut Slot,
    need: &mut bool,
    action: i64,
    out: ObsOut<'_>,
) -> Result<(StepOut, bool), String> {
    let reset = *need;
    let o = if reset {
        slot.reset(None, None, None)?
    } else {
        slot.step(action)?
    };
    *need = o.terminated || o.truncated;
    slot.write_obs(out)?;
    Ok((o, reset))
}

/// One [`ObsOut`] per environment over batch slices.
fn obs_rows<'a>(
    n: usize,
    sp: &ObsSpec,
    depth: &'a mut [f32],
    rgb: &'a mut [u8],
    map: &'a mut [u8],
    pose: &'a mut [f32],
    heading: &'a mut [f32],
) -> Vec<ObsOut<'a>> {
    let rgb = if sp.rgb.is_some() {
        split_rows(rgb, n)
    } else {
        (0..n).map(|_| <&mut [u8]>::default()).collect()
    };
    split_rows(depth, n)
        .into_iter()
        .zip(rgb)
        .zip(split_rows(map, n))
        .zip(split_rows(pose, n))
        .zip(split_rows(heading, n))
        .map(|((((depth, rgb), map), pose), heading)| ObsOut {
            depth,
            rgb,
            map,
            pose,
            heading,
        })
        .collect()
}

/// The batch arrays of a vector step, checked once.
struct Batch<'py> {
    depth: PyReadwriteArrayDyn<'py, f32>,
    rgb: Option<PyReadwriteArrayDyn<'py, u8>>,
    map: PyReadwriteArrayDyn<'py, u8>,
    pose: PyReadwriteArrayDyn<'py, f32>,
    heading: PyReadwriteArrayDyn<'py, f32>,
    spec: ObsSpec,
}

impl<'py> Batch<'py> {
    fn new(
        spec: &ObsSpec,
        depth: PyReadwriteArrayDyn<'py, f32>,
        rgb: Option<PyReadwriteArrayDyn<'py, u8>>,
        map: PyReadwriteArrayDyn<'py, u8>,
        pose: PyReadwriteArrayDyn<'py, f32>,
        heading: PyReadwriteArrayDyn<'py, f32>,
    ) -> PyResult<Batch<'py>> {
        if rgb.is_some() != spec.rgb.is_some() {
            return Err(value_err(
                "rgb: give an array exactly when the env renders RGB",
            ));
        }
        Ok(Batch {
            depth,
            rgb,
            map,
            pose,
            heading,
            spec: *spec,
        })
    }

    /// One [`ObsOut`] per environment.
    fn rows(&mut self, n: usize) -> PyResult<Vec<ObsOut<'_>>> {
        let sp = self.spec;
        let depth = slice_mut(&mut self.depth, n * sp.depth_len(), "depth")?;
        let rgb: &mut [u8] = match &mut self.rgb {
            Some(r) => slice_mut(r, n * sp.rgb_len(), "rgb")?,
            None => &mut [],
        };
        let map = slice_mut(&mut self.map, n * sp.map_len(), "map")?;
        let pose = slice_mut(&mut self.pose, n * 3, "pose")?;
        let heading = slice_mut(&mut self.heading, n * 2, "heading")?;
        Ok(obs_rows(n, &sp, depth, rgb, map, pose, heading))
    }
}

/// Runs the evaluation protocol of `cargo xtask eval`: `method` (a
/// scripted agent) or `checkpoint` (a trained policy), on a dataset split,
/// `episodes_per_scene` starts per scene (default 5) drawn with `seed`,
/// `steps` each. With `episodes` (a Habitat PointNav episode file), the
/// starts are the file's in the scenes it names under the folder
/// `dataset` (`eval --scenes DIR --episodes FILE`), `episodes_per_scene`
/// capping them. Returns `results.json`'s text; with `out` it also writes
/// `results.json` and `episodes/SCENE-III.json` there, as the command line
/// does.
#[pyfunction]
#[pyo3(signature = (dataset, split, data_dir, method=None, checkpoint=None, episodes_per_scene=None, steps=1000, seed=0, label=None, out=None, episodes=None, up=None))]
#[allow(clippy::too_many_arguments)]
fn evaluate(
    py: Python<'_>,
    dataset: &str,
    split: &str,
    data_dir: PathBuf,
    method: Option<&str>,
    checkpoint: Option<PathBuf>,
    episodes_per_scene: Option<usize>,
    steps: usize,
    seed: u64,
    label: Option<String>,
    out: Option<PathBuf>,
    episodes: Option<PathBuf>,
    up: Option<&str>,
) -> PyResult<String> {
    let agent = match (method, &checkpoint) {
        (Some(m), None) => EvalAgent::scripted(m).map_err(|e| value_err(e.to_string()))?,
        (None, Some(p)) => {
            let bytes = read_file(p)?;
            EvalAgent::learned(&bytes, 0.0)
                .map_err(|e| value_err(format!("{}: {e}", p.display())))?
        }
        (None, None) => EvalAgent::scripted("frontier").map_err(|e| value_err(e.to_string()))?,
        (Some(_), Some(_)) => return Err(value_err("give method or checkpoint, not both")),
    };
    if steps == 0 || episodes_per_scene == Some(0) {
        return Err(value_err("steps and episodes_per_scene must be at least 1"));
    }
    let spec = agent_spec()?;
    let env_cfg = EnvConfig {
        max_steps: steps,
        ..agent.env()
    };
    let (ds, split, jobs) = match &episodes {
        Some(file) => {
            let opts = LoadOptions {
                up: up
                    .map(|u| u.parse::<UpAxis>().map_err(value_err))
                    .transpose()?,
                ..LoadOptions::default()
            };
            let set =
                sim::pointnav::pointnav_set(file, Path::new(dataset), &opts, episodes_per_scene)
                    .map_err(scene_err)?;
            let assets = load_assets(&set.dataset, Split::All, &spec, &env_cfg)?;
            let jobs = protocol::pointnav_jobs(&set, &assets, seed, &file.display().to_string())
                .map_err(|e| value_err(e.to_string()))?;
            (set.dataset, Split::All, jobs)
        }
        None => {
            if up.is_some() {
                return Err(value_err(
                    "up applies to an episode file's scenes (episodes=...)",
                ));
            }
            let split = parse_split(split)?;
            let ds = open_dataset(dataset, &data_dir)?;
            let assets = load_assets(&ds, split, &spec, &env_cfg)?;
            let jobs = protocol::jobs(&assets, seed, episodes_per_scene.unwrap_or(5));
            (ds, split, jobs)
        }
    };
    let mut results = py
        .detach(|| {
            on_own_pool(|| protocol::evaluate(&agent, &ds.name, split, &jobs, env_cfg, &spec))
        })?
        .map_err(|e| value_err(e.to_string()))?;
    if let Some(l) = label {
        results.method.clone_from(&l);
        for e in &mut results.episodes {
            e.method.clone_from(&l);
        }
    }
    let json = serde_json::to_string(&results).map_err(|e| value_err(e.to_string()))?;
    if let Some(dir) = out {
        let io = |e: std::io::Error, p: &Path| value_err(format!("{}: {e}", p.display()));
        let eps = dir.join("episodes");
        std::fs::create_dir_all(&eps).map_err(|e| io(e, &eps))?;
        for e in &results.episodes {
            let p = eps.join(protocol::episode_file(&e.scene, e.index));
            let bytes = serde_json::to_vec(e).map_err(|e| value_err(e.to_string()))?;
            std::fs::write(&p, bytes).map_err(|e| io(e, &p))?;
        }
        let p = dir.join("results.json");
        std::fs::write(&p, &json).map_err(|e| io(e, &p))?;
    }
    Ok(json)
}

/// A reference run for tests: the episode `index` of scene `scene` in
/// `cargo xtask eval --seed SEED` (start pose from the protocol's episode
/// list), stepped with `actions` on the Rust environment directly. Returns
/// per step the coverage and `(x, z, yaw)`.
#[pyfunction]
#[pyo3(signature = (dataset, split, data_dir, seed, scene, index, actions, max_steps=1000, env_json=None))]
#[allow(clippy::too_many_arguments)]
fn rust_rollout(
    py: Python<'_>,
    dataset: &str,
    split: &str,
    data_dir: PathBuf,
    seed: u64,
    scene: &str,
    index: usize,
    actions: Vec<i64>,
    max_steps: usize,
    env_json: Option<&str>,
) -> PyResult<Vec<(f64, f32, f32, f32)>> {
    use agent::Env as _;
    let cfg = env_config(env_json, max_steps)?;
    let spec = agent_spec()?;
    let ds = open_dataset(dataset, &data_dir)?;
    let assets = load_assets(&ds, parse_split(split)?, &spec, &cfg)?;
    let job = protocol::jobs(&assets, seed, index + 1)
        .into_iter()
        .find(|j| j.asset.scene.name() == scene && j.index == index)
        .ok_or_else(|| value_err(format!("no scene {scene:?} in the split")))?;
    py.detach(|| {
        let mut env = agent::ExploreEnv::new(cfg, spec).map_err(|e| value_err(e.to_string()))?;
        env.reset(&agent::Episode {
            scene: job.asset.clone(),
            start: job.start,
        })
        .map_err(|e| value_err(e.to_string()))?;
        let mut out = Vec::with_capacity(actions.len());
        for a in actions {
            let r = env.step(slot::atomic_action(a).map_err(value_err)?);
            let p = r.obs.pose;
            out.push((r.obs.coverage.ratio, p.x, p.z, p.yaw));
        }
        Ok(out)
    })
}

/// The scene ids of a dataset split.
#[pyfunction]
fn scene_ids(dataset: &str, split: &str, data_dir: PathBuf) -> PyResult<Vec<String>> {
    let ds = open_dataset(dataset, &data_dir)?;
    Ok(ds
        .split(parse_split(split)?)
        .into_iter()
        .map(|e| e.id.clone())
        .collect())
}

/// The default environment settings, as JSON.
#[pyfunction]
fn default_env_json() -> PyResult<String> {
    serde_json::to_string(&EnvConfig::default()).map_err(|e| value_err(e.to_string()))
}

#[pymodule]
fn _lexo(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(scene_ids, m)?)?;
    m.add_function(wrap_pyfunction!(rust_rollout, m)?)?;
    m.add_function(wrap_pyfunction!(default_env_json, m)?)?;
    m.add("BUILTIN_DATASETS", sim::dataset::BUILTIN.to_vec())?;
    Ok(())
}
