//! Carrying out the options: the intra-option policies' squashed samples
//! become macro-actions (a navigation goal, or an angle of at most a full
//! turn), which the macro layer runs on the environment.

use crate::env::{Env, StepResult};
use crate::frontier::{ChooserConfig, FrontierDriver};
use crate::macros::{MacroAction, MacroConfig, MacroOutcome, MacroStatus};
use crate::oc::act::{goal_cell, look_angle, snap_to_frontier, LOOK};
use crate::oc::method::{Method, Snap};

/// What an option did: the macro-action it asked for and how that went,
/// and the turn it was charged when that moved nothing.
#[derive(Clone, Copy, Debug)]
pub struct OptionOutcome {
    /// The macro-action.
    pub action: MacroAction,
    /// How it went.
    pub outcome: MacroOutcome,
    /// The one-step turn charged for a macro-action that took no step.
    pub charge: Option<(MacroAction, MacroOutcome)>,
}

impl OptionOutcome {
    /// Atomic steps taken, the charge included.
    pub fn steps(&self) -> usize {
        self.outcome.steps + self.charge.map_or(0, |(_, c)| c.steps)
    }

    /// Coverage gained, the charge included.
    pub fn reward(&self) -> f64 {
        self.outcome.reward + self.charge.map_or(0.0, |(_, c)| c.reward)
    }
}

/// Runs the options' macro-actions on one environment; keeps the planner's
/// and the frontier search's buffers between calls.
pub struct OptionRunner {
    method: Method,
    snap: Snap,
    driver: FrontierDriver,
}

impl OptionRunner {
    /// The runner of `method` with the macro-action settings `macros`
    /// (adjusted for the method, [`Method::macro_config`]) and `snap`.
    pub fn new(method: Method, macros: &MacroConfig, snap: Snap) -> OptionRunner {
        OptionRunner {
            method,
            snap,
            driver: FrontierDriver::new(method.macro_config(macros), ChooserConfig::default()),
        }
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
        let charge = (outcome.steps == 0 && !env.done()).then(|| {
            let turn = MacroAction::Rotate {
                angle_rad: env.config().actions.turn_rad,
            };
            (turn, self.driver.runner.run(env, turn, &mut on_step))
        });
        OptionOutcome {
            action,
            outcome,
            charge,
        }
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
                angle_rad: look_angle(a[0]),
            };
            return (m, self.driver.runner.run(env, m, on_step));
        }
        let n = env.map().config().size;
        let target = goal_cell([a[0], a[1]], n, n);
        if self.method == Method::Arbitrary && self.snap == Snap::Cell {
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
        if self.method == Method::Arbitrary {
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
