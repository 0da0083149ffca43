//! One environment as the Python side sees it: a scene set to draw
//! episodes from, the Rust environment, and the writers that copy its
//! observation into caller-owned buffers (numpy arrays, single or one row
//! of a batch).

use std::sync::Arc;

use agent::episode::Recorder;
use agent::oc::{Acted, Method, OptionRunner, PolicyAgent, PolicyState, Snap};
use agent::{Env, EnvConfig, Episode, ExploreEnv, FrontierAgent, FrontierDecision, MacroConfig};
use mapping::Pool;
use sim::procgen::SplitMix64;
use sim::{Action, AgentPose, SceneAsset};

/// What an observation holds, and at which sizes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObsSpec {
    /// Depth image height and width, pixels.
    pub depth: (usize, usize),
    /// RGB image height and width, pixels; `None` when RGB is off.
    pub rgb: Option<(usize, usize)>,
    /// Side of the five map layers after max-pooling, cells.
    pub map: usize,
    /// Max-pool factor from the agent's map to the observed one.
    pub map_pool: usize,
    /// Largest depth value, metres.
    pub max_depth_m: f32,
}

impl ObsSpec {
    /// The observation of environments of `cfg`, with RGB or not, the map
    /// pooled by `map_pool`.
    pub fn new(cfg: &EnvConfig, rgb: bool, map_pool: usize) -> Result<ObsSpec, String> {
        let n = cfg.map.size;
        if map_pool == 0 || !n.is_multiple_of(map_pool) {
            return Err(format!(
                "map_pool = {map_pool}: must divide the map size {n} (env.map.size)"
            ));
        }
        let s = &cfg.sensor;
        Ok(ObsSpec {
            depth: (s.depth_height, s.depth_width),
            rgb: rgb.then_some((s.rgb_height, s.rgb_width)),
            map: n / map_pool,
            map_pool,
            max_depth_m: s.max_depth_m,
        })
    }

    /// Values in one depth image.
    pub fn depth_len(&self) -> usize {
        self.depth.0 * self.depth.1
    }

    /// Bytes in one RGB image (0 without RGB).
    pub fn rgb_len(&self) -> usize {
        self.rgb.map_or(0, |(h, w)| 3 * h * w)
    }

    /// Values in the five map layers.
    pub fn map_len(&self) -> usize {
        5 * self.map * self.map
    }
}

/// Where one observation goes: slices of caller-owned buffers.
pub struct ObsOut<'a> {
    /// `[H, W]` depth, metres.
    pub depth: &'a mut [f32],
    /// `[H, W, 3]` RGB (empty without RGB).
    pub rgb: &'a mut [u8],
    /// `[5, S, S]` map layers, 0 or 1.
    pub map: &'a mut [u8],
    /// `x, z, yaw`.
    pub pose: &'a mut [f32],
    /// `cos yaw, sin yaw`.
    pub heading: &'a mut [f32],
}

/// What a step or a reset reports beside the observation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOut {
    /// Coverage gained (the step's reward).
    pub reward: f64,
    /// Every explorable cell is explored.
    pub terminated: bool,
    /// The step budget is used up.
    pub truncated: bool,
    /// Coverage so far, in `[0, 1]`.
    pub coverage: f64,
    /// Atomic steps taken in the episode.
    pub steps: usize,
    /// The step's forward move hit something.
    pub collided: bool,
}

/// A macro-action's report.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MacroOut {
    /// As for an atomic step, summed over the macro-action's steps.
    pub step: StepOut,
    /// Atomic steps the decision took.
    pub atomic_steps: usize,
    /// How its macro-action ended (`done`, `explored`, `stalled`, ...).
    pub status: String,
}

/// One environment over a scene set.
pub struct Slot {
    env: ExploreEnv,
    assets: Arc<Vec<Arc<SceneAsset>>>,
    spec: ObsSpec,
    runner: OptionRunner,
    pool: Vec<f32>,
    /// The scene of the current episode, as an index into `assets`.
    scene: usize,
    /// The start index and seed of the current episode.
    start: (usize, u64),
    /// Seed stream for resets without a seed.
    seeds: SplitMix64,
    started: bool,
}

/// Which start pose an episode takes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Start {
    /// The `k`-th of the scene's start poses for the reset's seed (the
    /// `k`-th episode of that scene in `cargo xtask eval --seed SEED`).
    Index(usize),
    /// A pose given outright.
    Pose(AgentPose),
}

impl Slot {
    /// An environment of `cfg` over `assets` (at least one).
    pub fn new(
        cfg: EnvConfig,
        spec: ObsSpec,
        assets: Arc<Vec<Arc<SceneAsset>>>,
        agent: sim::AgentSpec,
    ) -> Result<Slot, String> {
        if assets.is_empty() {
            return Err("no scenes to draw episodes from".into());
        }
        let mut cfg = cfg;
        cfg.sensor.rgb_every_step = spec.rgb.is_some();
        let env = ExploreEnv::new(cfg, agent).map_err(|e| e.to_string())?;
        // The paper's action space: the options' macro-actions, as the
        // full method runs them (a goal snaps to the nearest frontier).
        let runner = OptionRunner::new(Method::Full, &MacroConfig::default(), Snap::Cell, 1.0);
        Ok(Slot {
            env,
            assets,
            spec,
            runner,
            pool: vec![0.0; spec.map_len()],
            scene: 0,
            start: (0, 0),
            seeds: SplitMix64::new(0),
            started: false,
        })
    }

    /// The observation's layout.
    pub fn spec(&self) -> ObsSpec {
        self.spec
    }

    /// Names of the scenes episodes are drawn from.
    pub fn scene_names(&self) -> Vec<String> {
        self.assets
            .iter()
            .map(|a| a.scene.name().to_string())
            .collect()
    }

    /// The current episode: scene name, start index (`None` for a pose
    /// given outright) and seed.
    pub fn episode(&self) -> (String, usize, u64) {
        let name = self.assets[self.scene].scene.name().to_string();
        (name, self.start.0, self.start.1)
    }

    /// The environment.
    pub fn env(&self) -> &ExploreEnv {
        &self.env
    }

    /// Starts an episode. With `seed` the episode is reproducible: the
    /// scene (unless named) is drawn from it and the start pose is the
    /// scene's `k`-th for it; without, the next seed of the stream the last
    /// seeded reset began.
    pub fn reset(
        &mut self,
        seed: Option<u64>,
        scene: Option<&str>,
        start: Option<Start>,
    ) -> Result<StepOut, String> {
        let seed = seed.unwrap_or_else(|| self.seeds.next_u64());
        self.seeds = SplitMix64::new(seed ^ 0xA076_1D64_78BD_642F);
        let scene = match scene {
            Some(name) => self
                .assets
                .iter()
                .position(|a| a.scene.name() == name)
                .ok_or_else(|| {
                    format!(
                        "options[\"scene\"] = {name:?}: not among this environment's {} scenes ({})",
                        self.assets.len(),
                        preview(&self.scene_names())
                    )
                })?,
            None => (SplitMix64::new(seed).next_u64() % self.assets.len() as u64) as usize,
        };
        let asset = self.assets[scene].clone();
        let (index, pose) = match start.unwrap_or(Start::Index(0)) {
            Start::Index(k) => {
                if k > 100_000 {
                    return Err(format!("options[\"start\"] = {k}: at most 100000"));
                }
                (k, asset.start_poses(seed, k + 1)[k])
            }
            Start::Pose(p) => {
                if !(p.x.is_finite() && p.z.is_finite() && p.yaw.is_finite()) {
                    return Err(format!(
                        "options[\"start\"] = ({}, {}, {}): must be finite",
                        p.x, p.z, p.yaw
                    ));
                }
                (usize::MAX, p)
            }
        };
        self.env
            .reset(&Episode {
                scene: asset,
                start: pose,
            })
            .map_err(|e| e.to_string())?;
        self.scene = scene;
        self.start = (index, seed);
        self.started = true;
        Ok(self.status(0.0, false))
    }

    /// One atomic step: 0 forward, 1 left, 2 right.
    pub fn step(&mut self, action: i64) -> Result<StepOut, String> {
        self.check_started()?;
        let r = self.env.step(atomic_action(action)?);
        Ok(self.status(r.reward, r.info.collided))
    }

    /// One decision of the paper's action space: option 0 navigates to
    /// `goal` (map rows and columns scaled to `[-1, 1]`, snapped to the
    /// nearest frontier), option 1 turns by `angle` radians (at most a
    /// full turn either way; positive turns left).
    pub fn macro_step(
        &mut self,
        option: i64,
        goal: [f32; 2],
        angle: f32,
    ) -> Result<MacroOut, String> {
        self.check_started()?;
        let tau = std::f32::consts::TAU;
        let a = match option {
            0 => {
                if !goal
                    .iter()
                    .all(|g| g.is_finite() && (-1.0..=1.0).contains(g))
                {
                    return Err(format!("goal {goal:?}: both values must be in [-1, 1]"));
                }
                vec![goal[0], goal[1]]
            }
            1 => {
                if !(angle.is_finite() && angle.abs() <= tau) {
                    return Err(format!("angle {angle}: radians, must be in [-2 pi, 2 pi]"));
                }
                vec![angle / tau]
            }
            other => {
                return Err(format!(
                    "option {other}: expected 0 (navigate) or 1 (look around)"
                ))
            }
        };
        let mut collided = false;
        let o = self.runner.run(&mut self.env, option as usize, &a, |_, r| {
            collided |= r.info.collided
        });
        Ok(MacroOut {
            step: self.status(o.reward(), collided),
            atomic_steps: o.steps(),
            status: format!("{:?}", o.outcome.status).to_lowercase(),
        })
    }

    /// One decision of a trained policy, with its own macro-actions (one
    /// atomic step for the atomic method).
    pub fn policy_step(
        &mut self,
        agent: &mut PolicyAgent,
        state: &mut PolicyState,
    ) -> Result<(StepOut, Acted), String> {
        self.check_started()?;
        if self.env.done() {
            return Err("the episode's step budget is spent: call reset() first".into());
        }
        let mut rec = Recorder::default();
        let a = agent
            .act(&mut self.env, state, &mut rec, &mut |_, _| {})
            .map_err(|e| e.to_string())?;
        Ok((self.status(a.reward, a.collided), a))
    }

    /// One decision of the frontier agent: a navigation and the turn after
    /// it; `None` when it has no reachable frontier left.
    pub fn frontier_step(
        &mut self,
        agent: &mut FrontierAgent,
    ) -> Result<(StepOut, Option<FrontierDecision>), String> {
        self.check_started()?;
        if self.env.done() {
            return Err("the episode's step budget is spent: call reset() first".into());
        }
        let mut rec = Recorder::default();
        let mut collided = false;
        let d = agent.act(&mut self.env, &mut rec, &mut |_, r, _| {
            collided |= r.info.collided
        });
        let reward = d.map_or(0.0, |d| d.reward);
        Ok((self.status(reward, collided), d))
    }

    fn check_started(&self) -> Result<(), String> {
        if self.started {
            Ok(())
        } else {
            Err("step before reset: call reset() first".into())
        }
    }

    fn status(&self, reward: f64, collided: bool) -> StepOut {
        let c = self.env.coverage();
        StepOut {
            reward,
            terminated: c.explorable_cells > 0 && c.covered_cells >= c.explorable_cells,
            truncated: self.env.done(),
            coverage: c.ratio,
            steps: self.env.steps(),
            collided,
        }
    }

    /// Writes the current observation into `out`.
    pub fn write_obs(&mut self, out: ObsOut<'_>) -> Result<(), String> {
        let spec = self.spec;
        out.depth.copy_from_slice(&self.env.depth().depth);
        if spec.rgb.is_some() {
            let f = self.env.rgb();
            out.rgb.copy_from_slice(&f.rgb);
        }
        // A scene wider than the configured map has a larger one: pooled
        // more, to the observation's one size.
        let pool = self.env.map().config().size / spec.map.max(1);
        self.env
            .map()
            .export_channels(pool.max(1), Pool::Max, &mut self.pool)
            .map_err(|e| e.to_string())?;
        for (o, &v) in out.map.iter_mut().zip(&self.pool) {
            *o = u8::from(v > 0.5);
        }
        let p = self.env.pose();
        out.pose.copy_from_slice(&[p.x, p.z, p.yaw]);
        out.heading.copy_from_slice(&[p.yaw.cos(), p.yaw.sin()]);
        Ok(())
    }
}

/// The atomic action of its number: 0 forward, 1 left, 2 right.
pub fn atomic_action(action: i64) -> Result<Action, String> {
    match action {
        0 => Ok(Action::MoveForward),
        1 => Ok(Action::TurnLeft),
        2 => Ok(Action::TurnRight),
        other => Err(format!(
            "action {other}: expected 0 (forward), 1 (left) or 2 (right)"
        )),
    }
}

/// The first few of `names`, for messages.
fn preview(names: &[String]) -> String {
    let mut s = names.iter().take(5).cloned().collect::<Vec<_>>().join(", ");
    if names.len() > 5 {
        s.push_str(", ...");
    }
    s
}
