//! N environments stepped in parallel on rayon's pool. Each environment is
//! independent, so results do not depend on the thread count or schedule.

use rayon::prelude::*;
use sim::Action;

use crate::env::{Env, StepResult};

/// A batch of environments.
pub struct VecEnv<E> {
    /// The environments, in a fixed order.
    pub envs: Vec<E>,
}

impl<E: Env + Send> VecEnv<E> {
    /// Wraps environments.
    pub fn new(envs: Vec<E>) -> Self {
        VecEnv { envs }
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Steps every environment with its action, in parallel.
    ///
    /// # Panics
    /// If `actions` does not have one action per environment.
    pub fn step(&mut self, actions: &[Action], out: &mut Vec<StepResult>) {
        assert_eq!(
            actions.len(),
            self.envs.len(),
            "VecEnv::step: one action per environment"
        );
        self.envs
            .par_iter_mut()
            .zip(actions)
            .map(|(e, &a)| e.step(a))
            .collect_into_vec(out);
    }

    /// Runs `f` on every environment in parallel (e.g. a whole macro-action
    /// each), collecting the results in environment order.
    pub fn map<T: Send>(&mut self, f: impl Fn(usize, &mut E) -> T + Sync) -> Vec<T> {
        self.envs
            .par_iter_mut()
            .enumerate()
            .map(|(i, e)| f(i, e))
            .collect()
    }
}
