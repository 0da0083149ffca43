//! Macro-actions: navigate to a goal cell with the fast-marching planner and
//! the local controller, or rotate by an angle in atomic turns. Each runs
//! until it is done, blocked, or has used its step cap (50), and never past
//! the episode budget.

use planning::{steer, Command, Planner, PlannerConfig, Progress, ProgressMonitor};
use serde::{Deserialize, Serialize};
use sim::Action;

use crate::env::{Env, StepResult};

/// A macro-action.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum MacroAction {
    /// Go to a map cell `(row, col)`.
    Navigate {
        /// Goal cell.
        goal: (usize, usize),
    },
    /// Turn in place by an angle, radians (positive = left).
    Rotate {
        /// Angle, radians.
        angle_rad: f32,
    },
}

/// How a macro-action ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MacroStatus {
    /// The goal is reached, or the rotation is complete.
    Done,
    /// The frontier around the goal was seen on the way (no frontier cell
    /// is left near it).
    Explored,
    /// No progress toward the goal for the stall window (goal blacklisted).
    Stalled,
    /// The goal cannot be reached on the current map (goal blacklisted).
    Unreachable,
    /// The macro-action used its step cap.
    StepCap,
    /// The episode budget is used up.
    Budget,
}

/// Parameters of the macro layer.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MacroConfig {
    /// Atomic steps per macro-action at most.
    pub max_steps: usize,
    /// The goal counts as reached within this distance, cells.
    pub reach_radius_cells: f64,
    /// Give a goal up after this many forward moves without getting one
    /// cell closer.
    pub stall_steps: u32,
    /// End navigation once no frontier cell is left near the goal.
    pub stop_when_explored: bool,
    /// "Near the goal" for `stop_when_explored`, cells.
    pub explored_radius_cells: u32,
    /// Radius of the blacklisted disk around an abandoned goal, cells.
    pub blacklist_radius_cells: u32,
    /// The paper's "50 steps for all macro-actions": a learned option's
    /// decision runs for exactly `max_steps` steps (or to the end of the
    /// episode). A navigation that arrives early, gives up or moves nothing
    /// goes on to the nearest reachable frontier (the frontier agent's
    /// choice), and a look-around that ends early turns on, for what is
    /// left. Off: a decision ends with its macro-action, at most
    /// `max_steps` steps.
    pub fixed_steps: bool,
    /// The planner (agent radius, lookahead, window).
    #[serde(skip)]
    pub planner: PlannerConfig,
}

impl Default for MacroConfig {
    fn default() -> Self {
        MacroConfig {
            max_steps: 50,
            reach_radius_cells: 3.0,
            stall_steps: 8,
            stop_when_explored: true,
            explored_radius_cells: 6,
            blacklist_radius_cells: 2,
            fixed_steps: false,
            planner: PlannerConfig {
                window_margin: Some(40),
                ..PlannerConfig::default()
            },
        }
    }
}

impl MacroConfig {
    /// The first setting out of range, as (key, what is wrong).
    ///
    /// # Errors
    /// A zero step cap or stall count, or a reach radius that is not a
    /// positive number.
    pub fn check(&self) -> Result<(), (&'static str, &'static str)> {
        if self.max_steps == 0 {
            return Err(("max_steps", "must be at least 1"));
        }
        if !(self.reach_radius_cells > 0.0 && self.reach_radius_cells.is_finite()) {
            return Err(("reach_radius_cells", "must be positive"));
        }
        if self.stall_steps == 0 {
            return Err(("stall_steps", "must be at least 1"));
        }
        Ok(())
    }
}

/// What a macro-action did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MacroOutcome {
    /// How it ended.
    pub status: MacroStatus,
    /// Atomic steps taken.
    pub steps: usize,
    /// Sum of the step rewards (coverage increase).
    pub reward: f64,
}

/// Runs macro-actions; keeps the planner's buffers between calls.
pub struct MacroRunner {
    /// Parameters.
    pub config: MacroConfig,
    planner: Planner,
}

impl MacroRunner {
    /// A runner with `config`.
    pub fn new(config: MacroConfig) -> MacroRunner {
        MacroRunner {
            config,
            planner: Planner::new(config.planner),
        }
    }

    /// The planner's last path (map cells), for recordings.
    pub fn path(&self) -> &[(usize, usize)] {
        self.planner.path()
    }

    /// Runs `m` on `env`, calling `on_step` after every atomic step.
    pub fn run<E: Env>(
        &mut self,
        env: &mut E,
        m: MacroAction,
        mut on_step: impl FnMut(&mut E, &StepResult),
    ) -> MacroOutcome {
        let mut out = MacroOutcome {
            status: MacroStatus::Done,
            steps: 0,
            reward: 0.0,
        };
        let cap = self.config.max_steps;
        match m {
            MacroAction::Rotate { angle_rad } => {
                let turn = env.config().actions.turn_rad;
                let n = (angle_rad.abs() / turn).round() as usize;
                let action = if angle_rad >= 0.0 {
                    Action::TurnLeft
                } else {
                    Action::TurnRight
                };
                for i in 0..n {
                    if env.done() {
                        out.status = MacroStatus::Budget;
                        return out;
                    }
                    if i >= cap {
                        out.status = MacroStatus::StepCap;
                        return out;
                    }
                    let r = env.step(action);
                    out.steps += 1;
                    out.reward += r.reward;
                    on_step(env, &r);
                }
                out
            }
            MacroAction::Navigate { goal } => {
                let mut monitor = ProgressMonitor::new(self.config.stall_steps, 1.0);
                // Progress is judged on forward moves only: turning toward
                // the waypoint does not shorten the distance.
                let mut moved_last = true;
                let mut waypoint: Option<(usize, usize)> = None;
                loop {
                    if env.done() {
                        out.status = MacroStatus::Budget;
                        return out;
                    }
                    let map = env.map();
                    let g = *map.geometry();
                    let pose = env.pose();
                    let (ar, ac) = g.cell_of(pose.x, pose.z);
                    if !g.contains(ar, ac) {
                        out.status = MacroStatus::Unreachable;
                        return out;
                    }
                    let agent = (ar as usize, ac as usize);
                    let d2 = (agent.0 as f64 - goal.0 as f64).powi(2)
                        + (agent.1 as f64 - goal.1 as f64).powi(2);
                    if d2 <= self.config.reach_radius_cells.powi(2) {
                        return out;
                    }
                    if self.config.stop_when_explored
                        && out.steps > 0
                        && !frontier_near(map, goal, self.config.explored_radius_cells)
                    {
                        out.status = MacroStatus::Explored;
                        return out;
                    }
                    if out.steps >= cap {
                        out.status = MacroStatus::StepCap;
                        return out;
                    }
                    let turn = env.config().actions.turn_rad;
                    // While turning in place toward a waypoint, keep it: the
                    // agent's cell has not changed. Any forward move is
                    // decided on a fresh plan.
                    let cached = waypoint
                        .filter(|_| !moved_last)
                        .and_then(|wp: (usize, usize)| {
                            let (wx, wz) = g.cell_centre(wp.0, wp.1);
                            let cmd = steer(pose.x, pose.z, pose.yaw, (wx, wz), turn);
                            (cmd != Command::Forward).then_some(cmd)
                        });
                    let cmd = match cached {
                        Some(cmd) => cmd,
                        None => {
                            let plan = match self.planner.plan_rows(
                                |r, c0, out: &mut [bool]| map.blocked_row(r, c0, out),
                                g.rows,
                                g.cols,
                                agent,
                                goal,
                            ) {
                                Ok(p) => p,
                                Err(_) => {
                                    out.status = MacroStatus::Unreachable;
                                    env.map_mut().blacklist_disk(
                                        goal.0,
                                        goal.1,
                                        self.config.blacklist_radius_cells,
                                    );
                                    return out;
                                }
                            };
                            let verdict = if plan.distance.is_none() || moved_last {
                                monitor.observe(plan.distance)
                            } else {
                                Progress::Moving
                            };
                            let give_up = match verdict {
                                Progress::Unreachable => Some(MacroStatus::Unreachable),
                                Progress::Stalled => Some(MacroStatus::Stalled),
                                Progress::Moving => None,
                            };
                            let Some(wp) = plan.waypoint.filter(|_| give_up.is_none()) else {
                                out.status = give_up.unwrap_or(MacroStatus::Unreachable);
                                env.map_mut().blacklist_disk(
                                    goal.0,
                                    goal.1,
                                    self.config.blacklist_radius_cells,
                                );
                                return out;
                            };
                            waypoint = Some(wp);
                            let (wx, wz) = g.cell_centre(wp.0, wp.1);
                            steer(pose.x, pose.z, pose.yaw, (wx, wz), turn)
                        }
                    };
                    let action = match cmd {
                        Command::Forward => Action::MoveForward,
                        Command::TurnLeft => Action::TurnLeft,
                        Command::TurnRight => Action::TurnRight,
                    };
                    let r = env.step(action);
                    moved_last = action == Action::MoveForward;
                    out.steps += 1;
                    out.reward += r.reward;
                    on_step(env, &r);
                }
            }
        }
    }
}

/// Whether a frontier cell lies within `radius` cells of `cell`.
pub fn frontier_near(map: &mapping::MapState, cell: (usize, usize), radius: u32) -> bool {
    let f = map.layer(mapping::Layer::Frontier);
    let r = i64::from(radius);
    let (r0, c0) = (cell.0 as i64, cell.1 as i64);
    (-r..=r).any(|dr| {
        (-r..=r).any(|dc| {
            dr * dr + dc * dc <= r * r && f.get_checked(r0 + dr, c0 + dc).unwrap_or(false)
        })
    })
}
