//! Running whole episodes of a method and recording what happened: coverage
//! and trajectory length after every step, the macro-actions chosen, the
//! final map.

use serde::{Deserialize, Serialize};
use sim::AgentPose;

use crate::env::{Env, StepResult};
use crate::frontier::{ChooserConfig, FrontierDriver};
use crate::macros::{MacroAction, MacroConfig, MacroOutcome, MacroRunner, MacroStatus};
use mapping::{BitGrid, Layer, MapState};

/// One macro-action of an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MacroRecord {
    /// Atomic step at which it started.
    pub step: usize,
    /// Option index for methods with options (0 = navigate, 1 = look
    /// around); `None` for methods without.
    pub option: Option<u8>,
    /// What was asked.
    pub action: MacroAction,
    /// How it ended.
    pub status: MacroStatus,
    /// Atomic steps it took.
    pub steps: usize,
    /// Coverage gained, fraction of the explorable area.
    pub reward: f64,
    /// For learned policies with both options, the option values `V(s, w)` at the
    /// decision that started it (navigate, look around): what the greedy
    /// choice was made on. Absent for other methods and older records.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub values: Option<[f32; 2]>,
}

/// The final map as a class per cell, run-length encoded row-major.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FinalMap {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Cell size, metres.
    pub cell_m: f32,
    /// World x of column 0's left edge, metres.
    pub origin_x: f32,
    /// World z of row 0's top edge, metres.
    pub origin_z: f32,
    /// `[class, run length]` pairs; classes: 0 unexplored, 1 explored free,
    /// 2 obstacle, 3 frontier, 4 visited by the agent, 5 explorable but
    /// not explored (in records written before it existed, such cells
    /// read 0).
    pub rle: Vec<[u32; 2]>,
}

/// Map classes of [`FinalMap`].
pub mod class {
    /// Not seen.
    pub const UNEXPLORED: u8 = 0;
    /// Seen, free.
    pub const FREE: u8 = 1;
    /// Obstacle (seen occupied or collided).
    pub const OBSTACLE: u8 = 2;
    /// Frontier.
    pub const FRONTIER: u8 = 3;
    /// On the agent's trajectory.
    pub const VISITED: u8 = 4;
    /// Not seen, but explorable (the ground truth coverage counts): what
    /// the agent left out.
    pub const UNSEEN: u8 = 5;
}

impl FinalMap {
    /// Encodes a map, with the cells of `explorable` (the scene's
    /// explorable area, on the map's grid) it did not explore as
    /// [`class::UNSEEN`].
    pub fn of(map: &MapState, explorable: Option<&BitGrid>) -> FinalMap {
        let g = *map.geometry();
        let mut rle: Vec<[u32; 2]> = Vec::new();
        let (explored, frontier, traj) = (
            map.layer(Layer::Explored),
            map.layer(Layer::Frontier),
            map.layer(Layer::Trajectory),
        );
        for r in 0..g.rows {
            for c in 0..g.cols {
                let k = if traj.get(r, c) {
                    class::VISITED
                } else if map.is_blocked(r, c) {
                    class::OBSTACLE
                } else if frontier.get(r, c) {
                    class::FRONTIER
                } else if explored.get(r, c) {
                    class::FREE
                } else if explorable.is_some_and(|x| x.get(r, c)) {
                    class::UNSEEN
                } else {
                    class::UNEXPLORED
                };
                match rle.last_mut() {
                    Some([last, n]) if *last == u32::from(k) => *n += 1,
                    _ => rle.push([u32::from(k), 1]),
                }
            }
        }
        FinalMap {
            rows: g.rows,
            cols: g.cols,
            cell_m: g.cell_m,
            origin_x: g.origin_x,
            origin_z: g.origin_z,
            rle,
        }
    }

    /// Decodes into one class per cell, row-major.
    pub fn decode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.rows * self.cols);
        for &[k, n] in &self.rle {
            out.extend(std::iter::repeat_n(k as u8, n as usize));
        }
        out.resize(self.rows * self.cols, class::UNEXPLORED);
        out
    }
}

/// Everything recorded about one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Method name.
    pub method: String,
    /// Dataset name.
    pub dataset: String,
    /// Scene id.
    pub scene: String,
    /// Episode index within the scene.
    pub index: usize,
    /// Seed of the start poses.
    pub seed: u64,
    /// Start pose.
    pub start: AgentPose,
    /// Explorable area of the episode, m2.
    pub explorable_m2: f64,
    /// Coverage ratio after every atomic step (index 0 = after the first).
    pub coverage: Vec<f32>,
    /// Covered area after every step, m2.
    pub coverage_m2: Vec<f32>,
    /// Forward actions so far, after every step (the paper's trajectory length).
    pub forward_actions: Vec<u32>,
    /// Distance travelled so far after every step, metres.
    pub path_m: Vec<f32>,
    /// Agent position `(x, z)` after every step, metres.
    pub trajectory: Vec<[f32; 2]>,
    /// The macro-actions in order.
    pub macros: Vec<MacroRecord>,
    /// Why the episode ended: `budget`, or `explored` (no reachable
    /// frontier left; the curves are padded with the last value).
    pub ended: String,
    /// Atomic steps actually taken.
    pub steps_taken: usize,
    /// The final map.
    pub final_map: FinalMap,
}

/// Per-step bookkeeping shared by every method.
#[derive(Default)]
pub struct Recorder {
    coverage: Vec<f32>,
    coverage_m2: Vec<f32>,
    forward: Vec<u32>,
    path_m: Vec<f32>,
    trajectory: Vec<[f32; 2]>,
    forward_count: u32,
    path: f32,
    macros: Vec<MacroRecord>,
}

impl Recorder {
    /// Records one atomic step.
    pub fn step(&mut self, r: &StepResult) {
        if r.info.action == sim::Action::MoveForward {
            self.forward_count += 1;
            self.path += r.info.moved_m;
        }
        self.coverage.push(r.obs.coverage.ratio as f32);
        self.coverage_m2.push(r.obs.coverage.covered_m2 as f32);
        self.forward.push(self.forward_count);
        self.path_m.push(self.path);
        self.trajectory.push([r.obs.pose.x, r.obs.pose.z]);
    }

    /// Records a macro-action.
    pub fn macro_action(
        &mut self,
        step: usize,
        option: Option<u8>,
        action: MacroAction,
        o: &MacroOutcome,
    ) {
        self.macros.push(MacroRecord {
            step,
            option,
            action,
            status: o.status,
            steps: o.steps,
            reward: o.reward,
            values: None,
        });
    }

    /// Records a macro-action of a learned option policy with the option
    /// values it was chosen on.
    pub fn macro_action_valued(
        &mut self,
        step: usize,
        option: u8,
        action: MacroAction,
        o: &MacroOutcome,
        values: [f32; 2],
    ) {
        self.macro_action(step, Some(option), action, o);
        if let Some(m) = self.macros.last_mut() {
            m.values = Some(values);
        }
    }

    /// Finishes the record of the episode `info` that ended on `map`,
    /// padding the curves to `budget` steps.
    pub fn finish(
        mut self,
        info: &EpisodeInfo<'_>,
        map: &MapState,
        explorable: Option<&BitGrid>,
        budget: usize,
    ) -> EpisodeRecord {
        let start = info.start;
        let taken = self.coverage.len();
        let ended = if taken >= budget {
            "budget"
        } else {
            "explored"
        };
        let pad = |v: &mut Vec<f32>, first: f32| {
            let last = v.last().copied().unwrap_or(first);
            v.resize(budget, last);
        };
        pad(&mut self.coverage, 0.0);
        pad(&mut self.coverage_m2, 0.0);
        pad(&mut self.path_m, 0.0);
        let lf = self.forward.last().copied().unwrap_or(0);
        self.forward.resize(budget, lf);
        let lt = self
            .trajectory
            .last()
            .copied()
            .unwrap_or([start.x, start.z]);
        self.trajectory.resize(budget, lt);
        EpisodeRecord {
            method: info.method.into(),
            dataset: info.dataset.into(),
            scene: info.scene.into(),
            index: info.index,
            seed: info.seed,
            start,
            explorable_m2: info.explorable_m2,
            coverage: self.coverage,
            coverage_m2: self.coverage_m2,
            forward_actions: self.forward,
            path_m: self.path_m,
            trajectory: self.trajectory,
            macros: self.macros,
            ended: ended.into(),
            steps_taken: taken,
            final_map: FinalMap::of(map, explorable),
        }
    }
}

/// What names an episode in its record ([`Recorder::finish`]).
#[derive(Clone, Copy, Debug)]
pub struct EpisodeInfo<'a> {
    /// The method (or its label).
    pub method: &'a str,
    /// The dataset.
    pub dataset: &'a str,
    /// The scene.
    pub scene: &'a str,
    /// Index of the start pose within the scene.
    pub index: usize,
    /// Seed of the start poses.
    pub seed: u64,
    /// The start pose.
    pub start: AgentPose,
    /// The scene's explorable area, m2.
    pub explorable_m2: f64,
}

/// Parameters of the frontier agent.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrontierConfig {
    /// Goal choice.
    pub chooser: ChooserConfig,
    /// Rotate a full turn on arrival at all (Yamauchi's agent: yes). Off,
    /// the agent only turns to face a frontier it arrived at without a
    /// step: the same agent without its look-around, to measure what the
    /// sweeps are worth in a dataset.
    pub sweeps: bool,
    /// Rotate a full turn on arrival only when the last turn was made at
    /// least this far away, metres (a second sweep from nearly the same spot
    /// sees nothing new).
    pub min_sweep_spacing_m: f32,
    /// After a full turn, frontier cells this close to the agent that are
    /// still frontiers cannot be cleared from here and are blacklisted,
    /// metres.
    pub clear_radius_m: f32,
}

impl Default for FrontierConfig {
    fn default() -> Self {
        FrontierConfig {
            chooser: ChooserConfig::default(),
            sweeps: true,
            min_sweep_spacing_m: 1.0,
            clear_radius_m: 1.0,
        }
    }
}

/// Runs the frontier agent on `env` (already reset) until the budget is
/// used or no reachable frontier is left. `on_step` sees every step.
pub fn run_frontier<E: Env>(
    env: &mut E,
    cfg: &MacroConfig,
    rec: &mut Recorder,
    on_step: impl FnMut(&mut E, &StepResult, &MacroAction),
) {
    run_frontier_with(env, cfg, &FrontierConfig::default(), rec, on_step)
}

/// [`run_frontier`] with explicit frontier-agent parameters.
pub fn run_frontier_with<E: Env>(
    env: &mut E,
    cfg: &MacroConfig,
    fcfg: &FrontierConfig,
    rec: &mut Recorder,
    mut on_step: impl FnMut(&mut E, &StepResult, &MacroAction),
) {
    let mut agent = FrontierAgent::new(cfg, fcfg);
    // Every decision either takes a step or blacklists frontier cells, so
    // this ends; the cap guards against a bug only.
    for _ in 0..100_000 {
        if env.done() || agent.act(env, rec, &mut on_step).is_none() {
            return;
        }
    }
}

/// The frontier agent one decision at a time: navigate to the nearest
/// reachable frontier, then (with sweeps) turn a full circle on arrival,
/// or face the frontier. Its state is what it remembers between
/// decisions: where it last swept, and a frontier it could not clear.
pub struct FrontierAgent {
    cfg: MacroConfig,
    fcfg: FrontierConfig,
    driver: FrontierDriver,
    rotator: MacroRunner,
    last_sweep: Option<(f32, f32)>,
    stuck_on: Option<(usize, usize)>,
}

/// What one decision of [`FrontierAgent::act`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrontierDecision {
    /// Atomic steps it ran (the navigation and the turn after it).
    pub steps: usize,
    /// Coverage gained.
    pub reward: f64,
    /// How the navigation ended.
    pub status: MacroStatus,
}

impl FrontierAgent {
    /// An agent with the macro-actions `cfg` and the parameters `fcfg`, at
    /// the start of an episode.
    pub fn new(cfg: &MacroConfig, fcfg: &FrontierConfig) -> FrontierAgent {
        FrontierAgent {
            cfg: *cfg,
            fcfg: *fcfg,
            driver: FrontierDriver::new(*cfg, fcfg.chooser),
            rotator: MacroRunner::new(MacroConfig {
                max_steps: cfg.max_steps.max(36),
                ..*cfg
            }),
            last_sweep: None,
            stuck_on: None,
        }
    }

    /// One decision on `env` (not done): a navigation to the nearest
    /// reachable frontier and the turn after it. `None` when no reachable
    /// frontier is left (or the agent is off the map): the agent has
    /// nothing more to do in this episode.
    pub fn act<E: Env>(
        &mut self,
        env: &mut E,
        rec: &mut Recorder,
        on_step: &mut impl FnMut(&mut E, &StepResult, &MacroAction),
    ) -> Option<FrontierDecision> {
        let (cfg, fcfg) = (self.cfg, self.fcfg);
        let g = *env.map().geometry();
        let pose = env.pose();
        let (r, c) = g.cell_of(pose.x, pose.z);
        if !g.contains(r, c) {
            return None;
        }
        let agent = (r as usize, c as usize);
        let (goal, runner) = self
            .driver
            .choose(env.map(), |ch, map, c| ch.nearest(map, agent, c))?;
        let nav = MacroAction::Navigate {
            goal: goal.approach,
        };
        let start = env.steps();
        let o = runner.run(env, nav, |e, s| {
            rec.step(s);
            on_step(e, s, &nav);
        });
        rec.macro_action(start, None, nav, &o);
        let mut done = FrontierDecision {
            steps: o.steps,
            reward: o.reward,
            status: o.status,
        };
        if !matches!(o.status, MacroStatus::Done | MacroStatus::Explored) {
            if matches!(o.status, MacroStatus::Unreachable | MacroStatus::Stalled) {
                // The macro layer blacklisted the approach cell; the frontier
                // itself goes too, or it would be chosen again.
                env.map_mut().blacklist_disk(
                    goal.frontier.0,
                    goal.frontier.1,
                    cfg.blacklist_radius_cells,
                );
            }
            return Some(done);
        }
        let p = env.pose();
        let far = fcfg.sweeps
            && self
                .last_sweep
                .is_none_or(|(x, z)| (x - p.x).hypot(z - p.z) >= fcfg.min_sweep_spacing_m);
        let turn = if far {
            self.last_sweep = Some((p.x, p.z));
            std::f32::consts::TAU
        } else if o.steps > 0 {
            // Arrived by moving, which faced the goal on the way.
            0.0
        } else {
            // Swept nearby already and standing at the goal: face the
            // frontier cell.
            let (fx, fz) = g.cell_centre(goal.frontier.0, goal.frontier.1);
            let want = (-(fx - p.x)).atan2(-(fz - p.z));
            planning::wrap_angle(want - p.yaw)
        };
        let rot = MacroAction::Rotate { angle_rad: turn };
        let start = env.steps();
        let r = self.rotator.run(env, rot, |e, s| {
            rec.step(s);
            on_step(e, s, &rot);
        });
        if r.steps > 0 {
            rec.macro_action(start, None, rot, &r);
        }
        done.steps += r.steps;
        done.reward += r.reward;
        // Arrived without a step and still a frontier after looking at it:
        // it cannot be cleared from here (seen too obliquely, or a sliver
        // behind an edge). Only this frontier goes, not its neighbourhood.
        let still = env
            .map()
            .layer(Layer::Frontier)
            .get(goal.frontier.0, goal.frontier.1);
        if o.steps == 0 && still && self.stuck_on == Some(goal.frontier) {
            env.map_mut().blacklist_disk(
                goal.frontier.0,
                goal.frontier.1,
                cfg.blacklist_radius_cells,
            );
        }
        self.stuck_on = (o.steps == 0 && still).then_some(goal.frontier);
        if far {
            // After a full sweep, frontier cells this close that are still
            // frontiers (slivers behind furniture, corners seen edge-on)
            // cannot be cleared from here.
            clear_near(env.map_mut(), (p.x, p.z), fcfg.clear_radius_m);
        }
        Some(done)
    }
}

/// Blacklists the frontier cells within `radius_m` of `(x, z)`.
fn clear_near(map: &mut MapState, (x, z): (f32, f32), radius_m: f32) {
    let g = *map.geometry();
    let (r0, c0) = g.cell_of(x, z);
    let k = (radius_m / g.cell_m).ceil() as i64;
    let cells: Vec<(usize, usize)> = map
        .layer(Layer::Frontier)
        .iter_ones()
        .filter(|&(r, c)| (r as i64 - r0).pow(2) + (c as i64 - c0).pow(2) <= k * k)
        .collect();
    for (r, c) in cells {
        map.blacklist_cell(r, c);
    }
}
