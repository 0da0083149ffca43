//! Running a trained option-critic for evaluation: the same decisions as
//! in training (Algorithm 1) with epsilon 0, Bernoulli terminations and
//! intra-option actions from a seeded RNG (or their means), no learning.
//! The atomic baseline samples an atomic action every step (or takes the
//! most probable one).

use nn::{ParamStore, Rng, Workspace};

use crate::env::{EnvConfig, StepResult};
use crate::episode::Recorder;
use crate::macros::{MacroAction, MacroConfig};
use crate::oc::act::{sample_categorical, LOOK};
use crate::oc::checkpoint::read_checkpoint_meta;
use crate::oc::error::TrainError;
use crate::oc::method::{Acting, Goals, Method, Snap, ATOMIC};
use crate::oc::net::OptionCriticNet;
use crate::oc::options::OptionRunner;
use crate::oc::policy::{
    atomic_heads_of, decide, heads_of, observe_env, rgb_features_of, PolicyEnv,
};
use crate::oc::probe::{probe, Observed, Probe};

/// Where a policy is within an episode ([`PolicyAgent::start`]).
pub struct PolicyState {
    rng: Rng,
    option: Option<usize>,
    runner: OptionRunner,
}

/// What one decision of [`PolicyAgent::act`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Acted {
    /// The option taken (0 navigate, 1 look around), or for the atomic
    /// method the index of its atomic action in [`ATOMIC`].
    pub choice: usize,
    /// The option's macro-action (`None` for the atomic method).
    pub action: Option<MacroAction>,
    /// The option values it was chosen on (zeros for the atomic method).
    pub values: [f32; 2],
    /// Atomic steps it ran.
    pub steps: usize,
    /// Coverage gained.
    pub reward: f64,
    /// A forward move collided on the way.
    pub collided: bool,
}

/// A trained policy.
pub struct PolicyAgent {
    /// The method it was trained as.
    pub method: Method,
    /// The macro-action settings it was trained with.
    pub macros: MacroConfig,
    /// The goal snapping it was trained with.
    pub snap: Snap,
    /// Where its navigation goals lie, as in training.
    pub goals: Goals,
    /// The environment it was trained in (its `max_steps` is the default:
    /// the evaluation sets the budget).
    pub env: EnvConfig,
    net: OptionCriticNet,
    store: ParamStore,
    ws: Workspace,
    /// Take the intra-option policies' means instead of sampling.
    pub deterministic: bool,
    /// Epsilon of the policy over options (0, the default, is the paper's
    /// greedy argmax; a small value is a diagnostic for policies whose
    /// option values are too close to choose by).
    pub epsilon: f32,
    /// Goals anywhere go to the frontier nearest them after this many
    /// navigations in a row without a gain (0, the default: never; an
    /// evaluation diagnostic, [`OptionRunner::with_stall_snap`]).
    pub stall_snap: u32,
}

impl Clone for PolicyAgent {
    /// The same policy with buffers of its own.
    fn clone(&self) -> Self {
        PolicyAgent {
            method: self.method,
            macros: self.macros,
            snap: self.snap,
            goals: self.goals,
            env: self.env,
            net: self.net.clone(),
            store: self.store.clone(),
            ws: Workspace::new(),
            deterministic: self.deterministic,
            epsilon: self.epsilon,
            stall_snap: self.stall_snap,
        }
    }
}

impl PolicyAgent {
    /// The policy of checkpoint bytes ([`crate::oc::Trainer::checkpoint`]).
    ///
    /// # Errors
    /// Unreadable bytes, or tensors that do not fit the recorded network.
    pub fn from_checkpoint(bytes: &[u8]) -> Result<PolicyAgent, TrainError> {
        let meta = read_checkpoint_meta(bytes)?;
        let mut store = ParamStore::new();
        let net = meta
            .method
            .build_net(&mut store, meta.config.net, &mut Rng::new(0))?;
        let loaded = store.load_safetensors(bytes, "", false)?;
        if loaded.len() != store.len() {
            return Err(TrainError::Checkpoint(format!(
                "{} of {} network tensors present",
                loaded.len(),
                store.len()
            )));
        }
        Ok(PolicyAgent {
            method: meta.method,
            macros: meta.config.macros,
            snap: meta.config.snap,
            goals: meta.config.goals,
            env: meta.config.env,
            net,
            store,
            ws: Workspace::new(),
            deterministic: false,
            epsilon: 0.0,
            stall_snap: 0,
        })
    }

    /// Runs `env` (already reset) to the end of its budget, recording every
    /// step and macro-action (with the option taken: 0 navigate, 1 look
    /// around), with the macro-action settings of its training
    /// ([`PolicyAgent::macros`]). `seed` drives terminations and sampled
    /// actions.
    ///
    /// # Errors
    /// The environment does not fit the network (map size, camera).
    pub fn run<E: PolicyEnv>(
        &mut self,
        env: &mut E,
        rec: &mut Recorder,
        seed: u64,
    ) -> Result<(), TrainError> {
        let mut st = self.start(seed);
        // Every macro-action takes at least one step or ends the episode,
        // but a policy may choose one that does neither (a goal it stands
        // on); the cap bounds such a run (the atomic policy steps every
        // time).
        let cap = match self.method.acting() {
            Acting::Atomic => usize::MAX,
            Acting::Options => 4 * env.config().max_steps.max(1),
        };
        for _ in 0..cap {
            if env.done() {
                break;
            }
            self.act(env, &mut st, rec, &mut |_, _| {})?;
        }
        Ok(())
    }

    /// Whether its navigation goals may lie anywhere (`goals =
    /// "anywhere"`, or `arbitrary`, whose always do).
    pub fn goals_anywhere(&self) -> bool {
        self.goals == Goals::Anywhere || self.method == Method::Arbitrary
    }

    /// A new episode's state of this policy: its sampling stream from
    /// `seed`, no option under way, and its training's macro-actions.
    pub fn start(&self, seed: u64) -> PolicyState {
        let nc = self.net.config;
        PolicyState {
            rng: Rng::new(seed),
            option: None,
            runner: OptionRunner::new(self.method, &self.macros, self.snap, nc.look_full_at)
                .with_goals(self.goals)
                .with_stall_snap(self.stall_snap),
        }
    }

    /// One decision on `env` (not done): the option (kept or chosen anew,
    /// as in training) and its macro-action, with what ran after it; for
    /// the atomic method, one atomic step. Every step and macro-action goes
    /// to `rec`, and every step to `on_step` as well.
    ///
    /// # Errors
    /// The environment does not fit the network (map size, camera).
    pub fn act<E: PolicyEnv>(
        &mut self,
        env: &mut E,
        st: &mut PolicyState,
        rec: &mut Recorder,
        on_step: &mut impl FnMut(&mut E, &StepResult),
    ) -> Result<Acted, TrainError> {
        let nc = self.net.config;
        let states = [observe_env(env, &nc)?];
        let f = rgb_features_of(&self.net, &self.store, &mut self.ws, &states)?;
        if self.method.acting() == Acting::Atomic {
            let h = atomic_heads_of(&self.net, &self.store, &mut self.ws, &states, &f)?;
            let (a, _) = sample_categorical(&h[0].1, self.deterministic, &mut st.rng);
            let r = env.step(ATOMIC[a]);
            rec.step(&r);
            on_step(env, &r);
            return Ok(Acted {
                choice: a,
                action: None,
                values: [0.0; 2],
                steps: 1,
                reward: r.reward,
                collided: r.info.collided,
            });
        }
        let h = heads_of(&self.net, &self.store, &mut self.ws, &states, &f)?;
        let d = decide(
            &h[0],
            st.option,
            self.method.allowed(),
            self.epsilon,
            self.deterministic,
            &mut st.rng,
        );
        st.option = Some(d.option);
        let start = env.steps();
        let mut collided = false;
        let done = st.runner.run(env, d.option, &d.a, |e, r| {
            collided |= r.info.collided;
            rec.step(r);
            on_step(e, r);
        });
        // What ran after the option's macro-action (a charged turn, or the
        // rest of a fixed-length decision) is recorded after it.
        let mut at = 0;
        let parts = std::iter::once((done.action, done.outcome)).chain(done.then.iter().copied());
        for (m, o) in parts {
            if self.method.allowed()[LOOK] {
                rec.macro_action_valued(start + at, d.option as u8, m, &o, h[0].values);
            } else {
                // One option only: its values decide nothing.
                rec.macro_action(start + at, Some(d.option as u8), m, &o);
            }
            at += o.steps;
        }
        Ok(Acted {
            choice: d.option,
            action: Some(done.action),
            values: h[0].values,
            steps: done.steps(),
            reward: done.reward(),
            collided,
        })
    }

    /// The network's view of `env`'s current state, for [`PolicyAgent::probe`].
    ///
    /// # Errors
    /// The environment does not fit the network (map size, camera).
    pub fn observe<E: PolicyEnv>(&self, env: &mut E) -> Result<Observed, TrainError> {
        Ok(Observed(observe_env(env, &self.net.config)?))
    }

    /// How much the network's features and values vary across `states`,
    /// and how its values move when the frontier layer is blanked
    /// ([`crate::oc::probe`]).
    ///
    /// # Errors
    /// Fewer than two states, or states of another network.
    pub fn probe(&self, states: &[Observed]) -> Result<Probe, TrainError> {
        let s: Vec<_> = states.iter().map(|o| o.0.clone()).collect();
        probe(&self.net, &self.store, &s)
    }
}
