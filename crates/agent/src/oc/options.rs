//! Carrying out the options: the intra-option policies' squashed samples
//! become macro-actions (a navigation goal, or an angle of at most a full
//! turn), which the macro layer runs on the environment.

use crate::env::{Env, StepResult};
use crate::frontier::{ChooserConfig, FrontierDriver};
use crate::macros::{MacroAction, MacroConfig, MacroOutcome, MacroStatus};
use crate::oc::act::{goal_cell, look_angle, snap_to_frontier, LOOK};
use crate::oc::method::{Goals, Method, Snap};

/// What an option did: the macro-action it asked for and how that went,
/// and what the decision ran after it: the one-step turn charged when it
/// moved nothing, or with `MacroConfig::fixed_steps` the navigations (and
/// turns) that fill its steps.
#[derive(Clone, Debug)]
pub struct OptionOutcome {
    /// The macro-action.
    pub action: MacroAction,
    /// How it went.
    pub outcome: MacroOutcome,
    /// What ran after it within the same decision, in order.
    pub then: Vec<(MacroAction, MacroOutcome)>,
}

impl OptionOutcome {
    /// Atomic steps taken by the decision.
    pub fn steps(&self) -> usize {
        self.outcome.steps + self.then.iter().map(|(_, o)| o.steps).sum::<usize>()
    }

    /// Coverage gained by the decision.
    pub fn reward(&self) -> f64 {
        self.outcome.reward + self.then.iter().map(|(_, o)| o.reward).sum::<f64>()
    }
}

/// Runs the options' macro-actions on one environment; keeps the planner's
/// and the frontier search's buffers between calls.
pub struct OptionRunner {
    /// Goals anywhere ([`Goals::Anywhere`]; always for `arbitrary`).
    anywhere: bool,
    snap: Snap,
    look_full_at: f32,
    driver: FrontierDriver,
    /// After this many navigations in a row that gained no coverage, goals
    /// anywhere go to the frontier nearest them (0: never).
    stall_snap: u32,
    /// Navigations in a row that gained no coverage.
    idle: u32,
}

impl OptionRunner {
    /// The runner of `method` with the macro-action settings `macros`
    /// (adjusted for the method, [`Method::macro_config`]), `snap`, and
    /// the squashed value at which a look-around reaches a full turn
    /// ([`crate::oc::NetConfig::look_full_at`]).
    pub fn new(
        method: Method,
        macros: &MacroConfig,
        snap: Snap,
        look_full_at: f32,
    ) -> OptionRunner {
        OptionRunner {
            anywhere: method == Method::Arbitrary,
            snap,
            look_full_at,
            driver: FrontierDriver::new(method.macro_config(macros), ChooserConfig::default()),
            stall_snap: 0,
            idle: 0,
        }
    }

    /// The same runner, with goals anywhere snapped to the frontier
    /// ([`Snap`] over frontier goals) once `after` navigations in a row
    /// gained no coverage, until one gains some (0: never). An evaluation
    /// diagnostic: a policy that keeps choosing two explored ends of a
    /// house is sent to the pocket it left.
    pub fn with_stall_snap(mut self, after: u32) -> OptionRunner {
        self.stall_snap = after;
        self
    }

    /// The same runner with navigation goals where `goals` says
    /// (`arbitrary`'s stay anywhere). Goals anywhere are driven to until
    /// arrival: "the frontier near the goal was seen" would end a
    /// navigation to a point in the open after one step.
    pub fn with_goals(mut self, goals: Goals) -> OptionRunner {
        self.anywhere |= goals == Goals::Anywhere;
        if self.anywhere {
            self.driver.runner.config.stop_when_explored = false;
        }
        self
    }

    /// The macro-action settings it runs with.
    pub fn macro_config(&self) -> &MacroConfig {
        &self.driver.runner.config
    }

    /// Runs option `w` with squashed action `a` on `env`, calling `on_step`
    /// after every atomic step. No decision is free: an option that moved
    /// nothing (a goal the agent stands at or cannot reach, a look-around
    /// of less than half a turn step) is charged one turn step in place, so
    /// every decision costs at least one step of the budget.
    pub fn run<E: Env>(
        &mut self,
        env: &mut E,
        w: usize,
        a: &[f32],
        mut on_step: impl FnMut(&mut E, &StepResult),
    ) -> OptionOutcome {
        let (action, outcome) = self.run_option(env, w, a, &mut on_step);
        if w != LOOK {
            self.idle = if outcome.reward > 0.0 {
                0
            } else {
                self.idle + 1
            };
        }
        let mut done = OptionOutcome {
            action,
            outcome,
            then: Vec::new(),
        };
        let cfg = *self.macro_config();
        let turn = env.config().actions.turn_rad;
        if cfg.fixed_steps {
            while done.steps() < cfg.max_steps && !env.done() {
                let left = cfg.max_steps - done.steps();
                let (m, o) = self.fill(env, w, left, turn, &mut on_step);
                done.then.push((m, o));
            }
        } else if done.outcome.steps == 0 && !env.done() {
            let m = MacroAction::Rotate { angle_rad: turn };
            done.then
                .push((m, self.driver.runner.run(env, m, &mut on_step)));
        }
        done
    }

    /// Up to `left` more steps of a fixed-length decision of option `w`:
    /// a look-around turns on; a navigation goes to the nearest reachable
    /// frontier, or turns one step when there is none or it moved nothing.
    fn fill<E: Env>(
        &mut self,
        env: &mut E,
        w: usize,
        left: usize,
        turn: f32,
        on_step: &mut impl FnMut(&mut E, &StepResult),
    ) -> (MacroAction, MacroOutcome) {
        let g = *env.map().geometry();
        let pose = env.pose();
        let (r, c) = g.cell_of(pose.x, pose.z);
        let agent = g.contains(r, c).then_some((r as usize, c as usize));
        let step = MacroAction::Rotate { angle_rad: turn };
        let found = (w != LOOK).then_some(agent).flatten().and_then(|agent| {
            self.driver
                .choose(env.map(), |ch, map, c| ch.nearest(map, agent, c))
        });
        let (m, o) = match found {
            Some((goal, runner)) => {
                let m = MacroAction::Navigate {
                    goal: goal.approach,
                };
                let cap = std::mem::replace(&mut runner.config.max_steps, left);
                let o = runner.run(env, m, &mut *on_step);
                runner.config.max_steps = cap;
                if o.steps == 0 {
                    // Standing at it: it would be chosen again.
                    let radius = runner.config.blacklist_radius_cells;
                    env.map_mut()
                        .blacklist_disk(goal.frontier.0, goal.frontier.1, radius);
                }
                (m, o)
            }
            None => {
                let m = MacroAction::Rotate {
                    angle_rad: turn * left as f32,
                };
                (m, self.driver.runner.run(env, m, &mut *on_step))
            }
        };
        if o.steps > 0 || env.done() {
            return (m, o);
        }
        (step, self.driver.runner.run(env, step, &mut *on_step))
    }

    fn run_option<E: Env>(
        &mut self,
        env: &mut E,
        w: usize,
        a: &[f32],
        on_step: impl FnMut(&mut E, &StepResult),
    ) -> (MacroAction, MacroOutcome) {
        let full_turn = MacroAction::Rotate {
            angle_rad: std::f32::consts::TAU,
        };
        if w == LOOK {
            let m = MacroAction::Rotate {
                angle_rad: look_angle(a[0], self.look_full_at),
            };
            return (m, self.driver.runner.run(env, m, on_step));
        }
        let n = env.map().config().size;
        let target = goal_cell([a[0], a[1]], n, n);
        let anywhere = self.anywhere && (self.stall_snap == 0 || self.idle < self.stall_snap);
        if anywhere && self.snap == Snap::Cell {
            let m = MacroAction::Navigate { goal: target };
            return (m, self.driver.runner.run(env, m, on_step));
        }
        if self.snap == Snap::Cell {
            // No frontier left: look around instead of idling.
            let m = snap_to_frontier(env.map(), target)
                .map_or(full_turn, |goal| MacroAction::Navigate { goal });
            return (m, self.driver.runner.run(env, m, on_step));
        }
        let g = *env.map().geometry();
        let pose = env.pose();
        let (r, c) = g.cell_of(pose.x, pose.z);
        let agent = g.contains(r, c).then_some((r as usize, c as usize));
        if anywhere {
            let found = agent.and_then(|agent| {
                self.driver.choose(env.map(), |ch, map, c| {
                    ch.reachable_nearest_to(map, agent, target, c)
                })
            });
            let Some((goal, runner)) = found else {
                // Standing on no traversable cell: turn, and look again.
                return (full_turn, self.driver.runner.run(env, full_turn, on_step));
            };
            let m = MacroAction::Navigate { goal };
            return (m, runner.run(env, m, on_step));
        }
        let found = agent.and_then(|agent| {
            self.driver
                .choose(env.map(), |ch, map, c| ch.nearest_to(map, agent, target, c))
        });
        let Some((goal, runner)) = found else {
            // No reachable frontier left: look around instead of idling.
            return (full_turn, self.driver.runner.run(env, full_turn, on_step));
        };
        let m = MacroAction::Navigate {
            goal: goal.approach,
        };
        let o = runner.run(env, m, on_step);
        let failed = matches!(o.status, MacroStatus::Unreachable | MacroStatus::Stalled);
        // Standing at it already: navigating there clears nothing.
        let idle = o.status == MacroStatus::Done && o.steps == 0;
        if failed || idle {
            // (On failure the macro layer blacklisted the approach cell.)
            // The frontier goes, or the same point would choose it again.
            let radius = self.driver.runner.config.blacklist_radius_cells;
            env.map_mut()
                .blacklist_disk(goal.frontier.0, goal.frontier.1, radius);
        }
        (m, o)
    }
}
