//! PPO training of the option-critic over synchronised environments
//! (paper section 3.2 and Algorithm 1).
//!
//! One update: every environment runs `macro_steps_per_update`
//! macro-actions chosen by the current policy (option by epsilon-greedy
//! argmax V, terminated with Bernoulli(beta) after each macro-action,
//! intra-option actions sampled from the squashed Gaussians); then
//! `epochs` passes over mini-batches of environments minimise the clipped
//! surrogate, the option-value regression and the termination loss, with
//! an entropy bonus, gradient-norm clipping and Adam.
//!
//! Batch norm: the network is always evaluated with its running
//! statistics (the rollout's and the update's log-probabilities must come
//! from the same function for the PPO ratio), so batch norm acts as a
//! learnt per-channel affine map and its statistics are never updated.

use std::sync::atomic::{AtomicBool, Ordering};

use mapping::Pool;
use nn::{
    clip_grad_norm, Adam, AdamConfig, Grads, Graph, NnError, ParamStore, Rng, Tensor, Var,
    Workspace,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::env::{Env, EnvConfig};
use crate::macros::MacroConfig;
use crate::oc::act::{
    choose_option, sample_categorical, sample_squashed, terminates, EpsilonSchedule, LOOK, NAVIGATE,
};
use crate::oc::loss::{
    advantages, normalise_advantages, ppo_clip_loss, squashed_log_prob, squashed_log_prob_of,
    termination_coefs, termination_loss, value_loss, value_targets, Transition,
};
use crate::oc::net::{NetConfig, OptionCriticNet, ATOMIC_ACTIONS};
use crate::oc::options::{OptionRunner, Snap};

/// The atomic actions in the order of the atomic network's logits.
pub const ATOMIC: [sim::Action; ATOMIC_ACTIONS] = [
    sim::Action::MoveForward,
    sim::Action::TurnLeft,
    sim::Action::TurnRight,
];

/// The learned methods of the paper's comparison that use options.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Both options.
    Full,
    /// Look-around disabled: navigation only.
    Disabled,
    /// ANS-style: a goal anywhere on the map (not snapped to a frontier),
    /// same planner, no look-around.
    Arbitrary,
    /// No options: PPO over the atomic actions (forward, left, right),
    /// one decision per step, same encoders.
    Atomic,
}

impl Method {
    /// Parses a command-line name.
    pub fn parse(s: &str) -> Option<Method> {
        match s {
            "full" => Some(Method::Full),
            "disabled" => Some(Method::Disabled),
            "arbitrary" => Some(Method::Arbitrary),
            "atomic" => Some(Method::Atomic),
            _ => None,
        }
    }

    /// Its command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Method::Full => "full",
            Method::Disabled => "disabled",
            Method::Arbitrary => "arbitrary",
            Method::Atomic => "atomic",
        }
    }

    /// Options the policy may choose.
    pub fn allowed(self) -> [bool; 2] {
        match self {
            Method::Full => [true, true],
            Method::Disabled | Method::Arbitrary | Method::Atomic => [true, false],
        }
    }

    /// The macro-action settings it runs with, from `base`: the
    /// arbitrary-goal baseline navigates to its goal until it arrives,
    /// stalls, finds it unreachable or uses the step cap, since its goals
    /// are not frontier cells and "the frontier near the goal was seen"
    /// would end nearly every one of its navigations after one step.
    pub fn macro_config(self, base: &MacroConfig) -> MacroConfig {
        MacroConfig {
            stop_when_explored: base.stop_when_explored && self != Method::Arbitrary,
            ..*base
        }
    }

    /// The goal snapping its runs default to: `reachable` for the
    /// arbitrary-goal baseline, whose goals sampled outside the house
    /// would otherwise end without a step (free to re-sample, and after
    /// about 350 training episodes nearly all of its decisions,
    /// `docs/results.md`); `cell` for the others. [`TrainConfig::default`]
    /// keeps `cell`, what checkpoints written before the key existed were
    /// trained with.
    pub fn default_snap(self) -> Snap {
        match self {
            Method::Arbitrary => Snap::Reachable,
            _ => Snap::Cell,
        }
    }

    /// Whether it acts with atomic actions rather than options.
    pub fn is_atomic(self) -> bool {
        self == Method::Atomic
    }

    /// Every method, in the paper's order.
    pub const ALL: [Method; 4] = [
        Method::Full,
        Method::Disabled,
        Method::Arbitrary,
        Method::Atomic,
    ];

    /// The names of [`Method::ALL`], comma-separated (for messages).
    pub fn known() -> String {
        Method::ALL.map(Method::name).join(", ")
    }
}

/// Every training parameter, with the reference defaults (see the
/// project's SPEC: the public re-implementation's values).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Seed of initialisation, sampling and episode order.
    pub seed: u64,
    /// Training episodes (finished ones), then training stops.
    pub episodes: u64,
    /// Atomic steps per training episode (the budget).
    pub episode_steps: usize,
    /// Synchronised environments.
    pub envs: usize,
    /// Macro-actions per environment between updates.
    pub macro_steps_per_update: usize,
    /// Discount per macro-step.
    pub gamma: f32,
    /// GAE's lambda over macro-steps of one option (0 = the paper's one-step
    /// advantage).
    pub gae_tau: f32,
    /// PPO clip range.
    pub clip: f32,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Mini-batches per pass (environments are split among them).
    pub minibatches: usize,
    /// Adam learning rate.
    pub lr: f32,
    /// Adam epsilon.
    pub adam_eps: f32,
    /// Weight of the entropy bonus.
    pub entropy_coef: f32,
    /// Weight of the option-value regression.
    pub value_coef: f32,
    /// Weight of the termination loss.
    pub termination_coef: f32,
    /// Termination margin xi.
    pub xi: f32,
    /// Gradient-norm clip.
    pub max_grad_norm: f32,
    /// Advantages are normalised over each rollout, divided by their
    /// standard deviation or by this where it is larger (value units:
    /// coverage fraction); 0 (the default) is plain normalisation.
    pub adv_min_sd: f32,
    /// Weight of a penalty on the navigation goal's pre-squash mean,
    /// `mean(mean_goal^2)` over the mini-batch's states (0, the default,
    /// is none): a pull toward the map's centre that the squashed
    /// Gaussian otherwise lacks once `tanh` saturates, where samples
    /// around the mean all give nearly the same goal and the policy
    /// gradient on the mean is noise.
    pub goal_mean_reg: f32,
    /// Epsilon-greedy policy over options.
    pub epsilon: EpsilonSchedule,
    /// Write a checkpoint every this many updates (and at the end).
    pub checkpoint_every: usize,
    /// The network.
    pub net: NetConfig,
    /// How a navigation goal is snapped to the frontier (`cell`, the
    /// default, or `reachable`; the presets use [`Method::default_snap`]).
    pub snap: Snap,
    /// The macro-actions (navigation step cap, arrival, stall and
    /// "frontier seen" stops); evaluation of the trained policy uses the
    /// same. By default navigations do not stop when the frontier near
    /// their goal has been seen (`docs/results.md`: 150-episode runs with
    /// the stop covered less); checkpoints written before this table
    /// existed were trained with the stop and keep it.
    #[serde(default = "MacroConfig::default")]
    pub macros: MacroConfig,
    /// The environment trained in (map, sensors, action sizes; the
    /// episode budget is `episode_steps`); evaluation of the trained
    /// policy uses the same unless told otherwise. Checkpoints written
    /// before this table existed were trained with its defaults.
    #[serde(default = "EnvConfig::default")]
    pub env: EnvConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 0,
            episodes: 750,
            episode_steps: 1000,
            envs: 8,
            macro_steps_per_update: 20,
            gamma: 0.99,
            gae_tau: 0.95,
            clip: 0.2,
            epochs: 4,
            minibatches: 4,
            lr: 2.5e-5,
            adam_eps: 1e-5,
            entropy_coef: 0.001,
            value_coef: 1.0,
            termination_coef: 0.5,
            xi: 0.01,
            max_grad_norm: 0.5,
            adv_min_sd: 0.0,
            goal_mean_reg: 0.0,
            epsilon: EpsilonSchedule::default(),
            checkpoint_every: 5,
            net: NetConfig::default(),
            snap: Snap::Cell,
            macros: MacroConfig {
                stop_when_explored: false,
                ..MacroConfig::default()
            },
            env: EnvConfig::default(),
        }
    }
}

/// A configuration value out of range: the dotted key and why.
#[derive(Debug, thiserror::Error)]
#[error("{key}: {what}")]
pub struct ConfigError {
    /// Dotted key, as in the TOML file.
    pub key: String,
    /// What is wrong.
    pub what: String,
}

impl TrainConfig {
    /// Checks every value's range.
    ///
    /// # Errors
    /// The first value out of range, naming its key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, what: &str| {
            Err(ConfigError {
                key: key.into(),
                what: what.into(),
            })
        };
        let unit = |v: f32| (0.0..=1.0).contains(&v);
        if self.episodes == 0 {
            return bad("episodes", "must be at least 1");
        }
        if self.episode_steps == 0 {
            return bad("episode_steps", "must be at least 1");
        }
        if self.envs == 0 {
            return bad("envs", "must be at least 1");
        }
        if self.macro_steps_per_update == 0 {
            return bad("macro_steps_per_update", "must be at least 1");
        }
        if !unit(self.gamma) {
            return bad("gamma", "must be in [0, 1]");
        }
        if !unit(self.gae_tau) {
            return bad("gae_tau", "must be in [0, 1]");
        }
        if !(self.clip > 0.0 && self.clip < 1.0) {
            return bad("clip", "must be in (0, 1)");
        }
        if self.epochs == 0 {
            return bad("epochs", "must be at least 1");
        }
        if self.minibatches == 0 || self.minibatches > self.envs {
            return bad("minibatches", "must be between 1 and envs");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", "must be positive");
        }
        if self.adam_eps.is_nan() || self.adam_eps <= 0.0 {
            return bad("adam_eps", "must be positive");
        }
        for (k, v) in [
            ("entropy_coef", self.entropy_coef),
            ("value_coef", self.value_coef),
            ("termination_coef", self.termination_coef),
            ("xi", self.xi),
            ("adv_min_sd", self.adv_min_sd),
            ("goal_mean_reg", self.goal_mean_reg),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(k, "must be finite and at least 0");
            }
        }
        if self.max_grad_norm.is_nan() || self.max_grad_norm <= 0.0 {
            return bad("max_grad_norm", "must be positive");
        }
        let e = &self.epsilon;
        if !unit(e.start) {
            return bad("epsilon.start", "must be in [0, 1]");
        }
        if !unit(e.end) {
            return bad("epsilon.end", "must be in [0, 1]");
        }
        if self.checkpoint_every == 0 {
            return bad("checkpoint_every", "must be at least 1");
        }
        let n = &self.net;
        if n.map_input < 128 {
            return bad(
                "net.map_input",
                "must be at least 128 (seven stride-2 convolutions)",
            );
        }
        if n.map_channels.contains(&0) {
            return bad("net.map_channels", "every entry must be at least 1");
        }
        if n.map_hidden == 0 || n.trunk == 0 {
            return bad("net.map_hidden / net.trunk", "must be at least 1");
        }
        if n.rgb && n.rgb_input < 32 {
            return bad("net.rgb_input", "must be at least 32");
        }
        if n.rgb_trainable {
            return bad("net.rgb_trainable", "training ResNet18 inside PPO is not supported; it is a fixed feature extractor (load weights with rgb_weights)");
        }
        if !n.init_log_std.is_finite() {
            return bad("net.init_log_std", "must be finite");
        }
        let m = &self.macros;
        if m.max_steps == 0 {
            return bad("macros.max_steps", "must be at least 1");
        }
        if !(m.reach_radius_cells > 0.0 && m.reach_radius_cells.is_finite()) {
            return bad("macros.reach_radius_cells", "must be positive");
        }
        if m.stall_steps == 0 {
            return bad("macros.stall_steps", "must be at least 1");
        }
        let env = EnvConfig {
            max_steps: self.episode_steps,
            ..self.env
        };
        if let Err(e) = env.validate() {
            let (key, what) = e
                .config_key()
                .unwrap_or_else(|| ("env".into(), e.to_string()));
            return Err(ConfigError { key, what });
        }
        if !env.map.size.is_multiple_of(n.map_input) {
            return bad(
                "env.map.size",
                "must be a multiple of net.map_input (the map is max-pooled to it)",
            );
        }
        Ok(())
    }
}

/// What the policy reads from an environment besides the map.
pub trait PolicyEnv: Env + Send {
    /// Writes the current RGB view as `[3, side, side]` floats, ImageNet
    /// normalised; `false` when the environment has no camera.
    fn rgb_chw(&mut self, side: usize, out: &mut [f32]) -> bool;
}

impl PolicyEnv for crate::env::ExploreEnv {
    fn rgb_chw(&mut self, side: usize, out: &mut [f32]) -> bool {
        let f = self.rgb();
        resize_rgb(&f.rgb, f.width, f.height, side, out);
        true
    }
}

impl PolicyEnv for crate::fake::FakeEnv {
    fn rgb_chw(&mut self, _side: usize, _out: &mut [f32]) -> bool {
        false
    }
}

/// Box-averaged (or nearest, when upscaling) resize of packed RGB bytes to
/// `[3, side, side]`, ImageNet normalised.
fn resize_rgb(rgb: &[u8], w: usize, h: usize, side: usize, out: &mut [f32]) {
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    let hw = side * side;
    for r in 0..side {
        let (y0, y1) = (
            r * h / side,
            ((r + 1) * h / side).max(r * h / side + 1).min(h),
        );
        for c in 0..side {
            let (x0, x1) = (
                c * w / side,
                ((c + 1) * w / side).max(c * w / side + 1).min(w),
            );
            let mut acc = [0.0f32; 3];
            for y in y0..y1 {
                for x in x0..x1 {
                    for (k, a) in acc.iter_mut().enumerate() {
                        *a += f32::from(rgb[(y * w + x) * 3 + k]);
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)).max(1) as f32;
            for k in 0..3 {
                out[k * hw + r * side + c] = (acc[k] / n / 255.0 - MEAN[k]) / STD[k];
            }
        }
    }
}

/// Counters of a run (saved in checkpoints).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Finished training episodes.
    pub episodes: u64,
    /// Episodes started (the next episode's index).
    pub started: u64,
    /// Option choices made (0 for the atomic method).
    pub decisions: u64,
    /// Macro-actions run, the decision points that drive epsilon (for the
    /// atomic method: its actions, one per step).
    pub macro_steps: u64,
    /// Atomic steps run.
    pub atomic_steps: u64,
    /// Updates done.
    pub updates: u64,
}

/// One update's figures, for `metrics.jsonl`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateMetrics {
    /// Counters after the update.
    pub counters: Counters,
    /// Final coverage of the episodes that finished during this rollout.
    pub finished_coverage: Vec<f64>,
    /// Mean reward per macro-step.
    pub mean_reward: f32,
    /// Fraction of macro-steps that looked around.
    pub look_fraction: f32,
    /// Mean PPO surrogate loss.
    pub policy_loss: f32,
    /// Mean option-value loss.
    pub value_loss: f32,
    /// Mean termination loss.
    pub termination_loss: f32,
    /// Entropy of the intra-option policies.
    pub entropy: f32,
    /// Gradient norm before clipping (mean).
    pub grad_norm: f32,
    /// Standard deviation of the rollout's advantages before they were
    /// normalised (the `adv_min_sd` floor binds where it is smaller;
    /// absent, read as 0, in metrics written before it was logged).
    #[serde(default)]
    pub adv_sd: f32,
    /// Mean absolute pre-squash goal mean over the rollout's navigation
    /// decisions, per coordinate (`tanh` of 2 is 0.96: beyond about 2
    /// the goal sits at the map's edge whatever the sample; absent, read
    /// as 0, in metrics written before it was logged).
    #[serde(default)]
    pub goal_mean_abs: f32,
    /// Epsilon at the end of the rollout.
    pub epsilon: f32,
}

/// Training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A bad configuration value.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The network or a tensor op failed.
    #[error(transparent)]
    Nn(#[from] NnError),
    /// An environment failed to reset.
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
    /// A checkpoint could not be read or does not belong to this run.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A loss or gradient became NaN or infinite. The update stopped at
    /// that mini-batch (earlier ones of the same update were applied), so
    /// the run continues only from its last checkpoint.
    #[error("non-finite {what} at update {update}")]
    NonFinite {
        /// Which quantity.
        what: &'static str,
        /// The update it happened in.
        update: u64,
    },
    /// The environments do not match the network.
    #[error("{0}")]
    Mismatch(String),
}

struct Slot<E> {
    env: E,
    runner: OptionRunner,
    option: Option<usize>,
}

/// The network's inputs for one state.
#[derive(Clone)]
pub(crate) struct StateIn {
    map: Vec<f32>,
    rgb: Vec<f32>,
    /// `cos`, `sin` of the agent's yaw (read by the atomic network only).
    heading: [f32; 2],
}

/// One stored macro-step (or atomic step).
#[derive(Clone, Copy)]
struct Step {
    tr: Transition,
    /// Pre-squash action, padded to 2 (look-around uses the first); for
    /// the atomic method the action's index in [`ATOMIC`], as `u[0]`.
    u: [f32; 2],
    logp: f32,
}

/// The trainer: network, optimiser, environments and counters.
pub struct Trainer<E: PolicyEnv> {
    /// Settings.
    pub config: TrainConfig,
    /// The method.
    pub method: Method,
    /// The network.
    pub net: OptionCriticNet,
    /// Its parameters.
    pub store: ParamStore,
    /// Adam.
    pub opt: Adam,
    /// Sampling and episode order.
    pub rng: Rng,
    /// Progress.
    pub counters: Counters,
    slots: Vec<Slot<E>>,
    /// Buffers of the heads' passes, the RGB passes and the updates (one
    /// workspace per graph shape, so each reuses its own).
    ws: Workspace,
    ws_rgb: Workspace,
    ws_update: Workspace,
}

impl<E: PolicyEnv> Trainer<E> {
    /// A new run: seeded network and optimiser over `envs`
    /// (`config.envs` of them).
    ///
    /// # Errors
    /// A bad configuration, or environments that do not fit it.
    pub fn new(
        config: TrainConfig,
        method: Method,
        envs: Vec<E>,
    ) -> Result<Trainer<E>, TrainError> {
        config.validate()?;
        if envs.len() != config.envs {
            return Err(TrainError::Mismatch(format!(
                "{} environments given, envs = {}",
                envs.len(),
                config.envs
            )));
        }
        let mut rng = Rng::new(config.seed);
        let mut store = ParamStore::new();
        let net = if method.is_atomic() {
            OptionCriticNet::new_atomic(&mut store, config.net, &mut rng)?
        } else {
            OptionCriticNet::new(&mut store, config.net, &mut rng)?
        };
        let opt = Adam::new(AdamConfig {
            lr: config.lr,
            eps: config.adam_eps,
            ..AdamConfig::default()
        });
        let slots = envs
            .into_iter()
            .map(|env| Slot {
                env,
                runner: OptionRunner::new(method, &config.macros, config.snap),
                option: None,
            })
            .collect();
        Ok(Trainer {
            config,
            method,
            net,
            store,
            opt,
            rng,
            counters: Counters::default(),
            slots,
            ws: Workspace::new(),
            ws_rgb: Workspace::new(),
            ws_update: Workspace::new(),
        })
    }

    /// Starts an episode in every environment (episode indices from the
    /// counters, so a resumed run goes on with new episodes).
    ///
    /// # Errors
    /// A reset failed.
    pub fn start(&mut self, episode: &dyn Fn(u64) -> E::Episode) -> Result<(), TrainError> {
        for s in &mut self.slots {
            s.env.reset(&episode(self.counters.started))?;
            self.counters.started += 1;
            s.option = None;
        }
        Ok(())
    }

    fn observe(&mut self) -> Result<Vec<StateIn>, TrainError> {
        let nc = self.config.net;
        self.slots
            .par_iter_mut()
            .map(|s| observe_env(&mut s.env, &nc))
            .collect()
    }

    fn rgb_features(&mut self, states: &[StateIn]) -> Result<Vec<Vec<f32>>, TrainError> {
        rgb_features_of(&self.net, &self.store, &mut self.ws_rgb, states)
    }

    fn heads(
        &mut self,
        states: &[StateIn],
        feats: &[Vec<f32>],
    ) -> Result<Vec<HeadVals>, TrainError> {
        heads_of(&self.net, &self.store, &mut self.ws, states, feats)
    }

    /// Runs one rollout and one update. Returns the update's figures; stops
    /// early (without updating) when `stop` is raised.
    ///
    /// # Errors
    /// A failed reset, a network error, or a non-finite loss (nothing of
    /// the update is applied then).
    pub fn iterate(
        &mut self,
        episode: &dyn Fn(u64) -> E::Episode,
        stop: &AtomicBool,
    ) -> Result<Option<UpdateMetrics>, TrainError> {
        if self.method.is_atomic() {
            return self.iterate_atomic(episode, stop);
        }
        let t_max = self.config.macro_steps_per_update;
        let e_n = self.slots.len();
        let allowed = self.method.allowed();
        let mut states: Vec<Vec<StateIn>> = vec![Vec::with_capacity(t_max + 1); e_n];
        let mut feats: Vec<Vec<Vec<f32>>> = vec![Vec::with_capacity(t_max + 1); e_n];
        let mut heads: Vec<Vec<HeadVals>> = vec![Vec::with_capacity(t_max + 1); e_n];
        let mut steps: Vec<Vec<Step>> = vec![Vec::with_capacity(t_max); e_n];
        let mut finished = Vec::new();
        for t in 0..=t_max {
            let obs = self.observe()?;
            let f = self.rgb_features(&obs)?;
            let h = self.heads(&obs, &f)?;
            for (i, (o, fi)) in obs.into_iter().zip(f).enumerate() {
                states[i].push(o);
                feats[i].push(fi);
                heads[i].push(h[i].clone());
            }
            if t == t_max {
                break;
            }
            if stop.load(Ordering::SeqCst) {
                return Ok(None);
            }
            // Decisions (Algorithm 1), in environment order for determinism.
            let mut actions = Vec::with_capacity(e_n);
            for (i, hv) in h.iter().enumerate() {
                let eps = self.config.epsilon.at(self.counters.macro_steps);
                let d = decide(hv, self.slots[i].option, allowed, eps, false, &mut self.rng);
                self.counters.decisions += u64::from(d.chose);
                self.slots[i].option = Some(d.option);
                actions.push((d.option, d.u, d.logp, d.a));
            }
            let outcomes: Vec<(f64, usize, bool, f64)> = self
                .slots
                .par_iter_mut()
                .zip(&actions)
                .map(|(s, (w, _, _, a))| {
                    let mut coverage = 0.0;
                    let (_, o) = s
                        .runner
                        .run(&mut s.env, *w, a, |_, r| coverage = r.obs.coverage.ratio);
                    (o.reward, o.steps, s.env.done(), coverage)
                })
                .collect();
            for (i, ((w, u, logp, _), (reward, n_steps, done, coverage))) in
                actions.iter().zip(&outcomes).enumerate()
            {
                steps[i].push(Step {
                    tr: Transition {
                        option: *w,
                        reward: *reward as f32,
                        done: *done,
                    },
                    u: *u,
                    logp: *logp,
                });
                self.counters.macro_steps += 1;
                self.counters.atomic_steps += *n_steps as u64;
                if *done {
                    let env = &mut self.slots[i].env;
                    finished.push(*coverage);
                    self.counters.episodes += 1;
                    env.reset(&episode(self.counters.started))?;
                    self.counters.started += 1;
                    self.slots[i].option = None;
                }
            }
        }
        let values: Vec<Vec<[f32; 2]>> = heads
            .iter()
            .map(|h| h.iter().map(|h| h.values).collect())
            .collect();
        let betas: Vec<Vec<[f32; 2]>> = heads
            .iter()
            .map(|h| h.iter().map(|h| h.betas).collect())
            .collect();
        let m = self.update(&states, &feats, &values, &betas, &steps)?;
        self.counters.updates += 1;
        let (mean_reward, look_fraction) = rollout_figures(&steps);
        Ok(Some(UpdateMetrics {
            counters: self.counters,
            finished_coverage: finished,
            mean_reward,
            look_fraction,
            goal_mean_abs: goal_mean_abs(&heads, &steps),
            epsilon: self.config.epsilon.at(self.counters.macro_steps),
            ..m
        }))
    }

    /// [`Trainer::iterate`] for the atomic method: every environment takes
    /// `macro_steps_per_update` atomic steps sampled from the categorical
    /// policy, each rewarded with its coverage increase; the update is the
    /// same PPO (clipped surrogate, value regression to
    /// `r + gamma V(s')`, GAE, entropy bonus) without options.
    fn iterate_atomic(
        &mut self,
        episode: &dyn Fn(u64) -> E::Episode,
        stop: &AtomicBool,
    ) -> Result<Option<UpdateMetrics>, TrainError> {
        let t_max = self.config.macro_steps_per_update;
        let e_n = self.slots.len();
        let mut states: Vec<Vec<StateIn>> = vec![Vec::with_capacity(t_max + 1); e_n];
        let mut feats: Vec<Vec<Vec<f32>>> = vec![Vec::with_capacity(t_max + 1); e_n];
        let mut values: Vec<Vec<[f32; 2]>> = vec![Vec::with_capacity(t_max + 1); e_n];
        let mut steps: Vec<Vec<Step>> = vec![Vec::with_capacity(t_max); e_n];
        let mut finished = Vec::new();
        for t in 0..=t_max {
            let obs = self.observe()?;
            let f = self.rgb_features(&obs)?;
            let h = atomic_heads_of(&self.net, &self.store, &mut self.ws, &obs, &f)?;
            for (i, (o, fi)) in obs.into_iter().zip(f).enumerate() {
                states[i].push(o);
                feats[i].push(fi);
                values[i].push([h[i].0; 2]);
            }
            if t == t_max {
                break;
            }
            if stop.load(Ordering::SeqCst) {
                return Ok(None);
            }
            // Sampled in environment order for determinism.
            let actions: Vec<(usize, f32)> = h
                .iter()
                .map(|(_, logits)| sample_categorical(logits, false, &mut self.rng))
                .collect();
            let outcomes: Vec<(f64, bool, f64)> = self
                .slots
                .par_iter_mut()
                .zip(&actions)
                .map(|(s, &(a, _))| {
                    let r = s.env.step(ATOMIC[a]);
                    (r.reward, s.env.done(), r.obs.coverage.ratio)
                })
                .collect();
            for (i, (&(a, logp), &(reward, done, coverage))) in
                actions.iter().zip(&outcomes).enumerate()
            {
                steps[i].push(Step {
                    tr: Transition {
                        option: NAVIGATE,
                        reward: reward as f32,
                        done,
                    },
                    u: [a as f32, 0.0],
                    logp,
                });
                self.counters.macro_steps += 1;
                self.counters.atomic_steps += 1;
                if done {
                    finished.push(coverage);
                    self.counters.episodes += 1;
                    self.slots[i].env.reset(&episode(self.counters.started))?;
                    self.counters.started += 1;
                }
            }
        }
        // One option whose termination is never taken: the targets and
        // advantages reduce to the usual one-option ones.
        let betas: Vec<Vec<[f32; 2]>> = values.iter().map(|v| vec![[0.0; 2]; v.len()]).collect();
        let m = self.update(&states, &feats, &values, &betas, &steps)?;
        self.counters.updates += 1;
        let (mean_reward, look_fraction) = rollout_figures(&steps);
        Ok(Some(UpdateMetrics {
            counters: self.counters,
            finished_coverage: finished,
            mean_reward,
            look_fraction,
            epsilon: 0.0,
            ..m
        }))
    }

    fn update(
        &mut self,
        states: &[Vec<StateIn>],
        feats: &[Vec<Vec<f32>>],
        values: &[Vec<[f32; 2]>],
        betas: &[Vec<[f32; 2]>],
        steps: &[Vec<Step>],
    ) -> Result<UpdateMetrics, TrainError> {
        let cfg = self.config;
        let e_n = states.len();
        // Targets and advantages from the rollout's (fixed) values.
        let mut targets = Vec::new();
        let mut advs = Vec::new();
        let mut coefs = Vec::new();
        for i in 0..e_n {
            let trs: Vec<Transition> = steps[i].iter().map(|s| s.tr).collect();
            targets.push(value_targets(&values[i], &betas[i], &trs, cfg.gamma));
            advs.push(advantages(
                &values[i],
                &betas[i],
                &trs,
                cfg.gamma,
                cfg.gae_tau,
            ));
            coefs.push(termination_coefs(&values[i], &trs, cfg.xi));
        }
        let adv_sd = normalise_advantages(&mut advs, cfg.adv_min_sd);
        let mut order: Vec<usize> = (0..e_n).collect();
        let mut sums = [0.0f32; 5];
        let mut count = 0usize;
        let mut grads = Grads::new();
        for _ in 0..cfg.epochs {
            // A seeded shuffle of the environments into mini-batches.
            for k in (1..order.len()).rev() {
                order.swap(k, self.rng.below(k + 1));
            }
            let per = e_n.div_ceil(cfg.minibatches);
            for group in order.chunks(per) {
                grads.zero();
                let parts = if self.method.is_atomic() {
                    self.minibatch_loss_atomic(
                        group, states, feats, steps, &targets, &advs, &mut grads,
                    )?
                } else {
                    self.minibatch_loss(
                        group, states, feats, steps, &targets, &advs, &coefs, &mut grads,
                    )?
                };
                let norm = clip_grad_norm(&mut grads, cfg.max_grad_norm);
                if !norm.is_finite() {
                    return Err(TrainError::NonFinite {
                        what: "gradient norm",
                        update: self.counters.updates,
                    });
                }
                self.opt.step(&mut self.store, &grads);
                for (s, v) in sums.iter_mut().zip(parts.iter().chain([norm].iter())) {
                    *s += v;
                }
                count += 1;
            }
        }
        let n = count.max(1) as f32;
        Ok(UpdateMetrics {
            policy_loss: sums[0] / n,
            value_loss: sums[1] / n,
            termination_loss: sums[2] / n,
            entropy: sums[3] / n,
            grad_norm: sums[4] / n,
            adv_sd,
            ..Default::default()
        })
    }

    /// Forward and backward of one mini-batch of environments; returns the
    /// loss parts (policy, value, termination, entropy).
    #[allow(clippy::too_many_arguments)]
    fn minibatch_loss(
        &mut self,
        group: &[usize],
        states: &[Vec<StateIn>],
        feats: &[Vec<Vec<f32>>],
        steps: &[Vec<Step>],
        targets: &[Vec<f32>],
        advs: &[Vec<f32>],
        coefs: &[Vec<f32>],
        grads: &mut Grads,
    ) -> Result<[f32; 4], TrainError> {
        let cfg = self.config;
        let t1 = cfg.macro_steps_per_update + 1;
        let mut st = Vec::new();
        let mut ft = Vec::new();
        let (mut u_nav, mut u_look) = (Vec::new(), Vec::new());
        let (mut pick_now, mut pick_next) = (Vec::new(), Vec::new());
        let (mut logp_old, mut adv, mut tgt, mut coef) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut looks = 0usize;
        for (gi, &e) in group.iter().enumerate() {
            st.extend(states[e].iter());
            ft.extend(feats[e].iter());
            for t in 0..t1 {
                let s = steps[e].get(t);
                let u = s.map_or([0.0; 2], |s| s.u);
                let is_look = s.is_some_and(|s| s.tr.option == LOOK);
                u_nav.extend_from_slice(if is_look { &[0.0, 0.0] } else { &u });
                u_look.push(if is_look { u[0] } else { 0.0 });
            }
            for (t, s) in steps[e].iter().enumerate() {
                let row = gi * t1 + t;
                pick_now.push(row * 2 + s.tr.option);
                pick_next.push((row + 1) * 2 + s.tr.option);
                logp_old.push(s.logp);
                looks += usize::from(s.tr.option == LOOK);
            }
            adv.extend_from_slice(&advs[e]);
            tgt.extend_from_slice(&targets[e]);
            coef.extend_from_slice(&coefs[e]);
        }
        let m = st.len();
        let b = logp_old.len();
        let (maps, rgb) = batch_inputs(&cfg.net, &st, &ft)?;
        let mut g = Graph::new(&self.store, std::mem::take(&mut self.ws_update));
        let mv = g.input(maps);
        let rv = rgb.map(|r| g.input(r));
        let o = self.net.forward(&mut g, mv, rv)?;
        let un = Tensor::new(&[m, 2], u_nav)?;
        let ul = Tensor::new(&[m, 1], u_look)?;
        let lp_nav = squashed_log_prob(&mut g, o.nav_mean, o.nav_log_std, &un)?;
        let lp_look = squashed_log_prob(&mut g, o.look_mean, o.look_log_std, &ul)?;
        let a = g.reshape(lp_nav, &[m, 1])?;
        let c = g.reshape(lp_look, &[m, 1])?;
        let lp = g.concat(&[a, c])?;
        let logp = select(&mut g, lp, &pick_now)?;
        let v_now = select(&mut g, o.values, &pick_now)?;
        let beta_next = select(&mut g, o.betas, &pick_next)?;
        let l_pi = ppo_clip_loss(&mut g, logp, &logp_old, &adv, cfg.clip)?;
        let l_v = value_loss(&mut g, v_now, &tgt)?;
        let l_t = termination_loss(&mut g, beta_next, &coef)?;
        // State-independent standard deviations: the entropy of the
        // option taken, averaged over the transitions.
        let f_look = looks as f32 / b.max(1) as f32;
        let ent_nav = mean_row_entropy(&mut g, o.nav_log_std, m);
        let ent_look = mean_row_entropy(&mut g, o.look_log_std, m);
        let en = g.scale(ent_nav, 1.0 - f_look);
        let el = g.scale(ent_look, f_look);
        let ent = g.add(en, el)?;
        let wv = g.scale(l_v, cfg.value_coef);
        let wt = g.scale(l_t, cfg.termination_coef);
        let we = g.scale(ent, -cfg.entropy_coef);
        let s1 = g.add(l_pi, wv)?;
        let s2 = g.add(s1, wt)?;
        let mut total = g.add(s2, we)?;
        if cfg.goal_mean_reg > 0.0 {
            let sq = g.mul(o.nav_mean, o.nav_mean)?;
            let l_m = g.mean(sq);
            let wm = g.scale(l_m, cfg.goal_mean_reg);
            total = g.add(total, wm)?;
        }
        let parts = [
            g.value(l_pi).data()[0],
            g.value(l_v).data()[0],
            g.value(l_t).data()[0],
            g.value(ent).data()[0],
        ];
        self.ws_update = backward_finite(g, total, grads, self.counters.updates)?;
        Ok(parts)
    }

    /// [`Trainer::minibatch_loss`] for the atomic method: the clipped
    /// surrogate on the categorical policy, the value regression and the
    /// entropy bonus; parts (policy, value, 0, entropy).
    #[allow(clippy::too_many_arguments)]
    fn minibatch_loss_atomic(
        &mut self,
        group: &[usize],
        states: &[Vec<StateIn>],
        feats: &[Vec<Vec<f32>>],
        steps: &[Vec<Step>],
        targets: &[Vec<f32>],
        advs: &[Vec<f32>],
        grads: &mut Grads,
    ) -> Result<[f32; 4], TrainError> {
        let cfg = self.config;
        let (mut st, mut ft) = (Vec::new(), Vec::new());
        let (mut actions, mut logp_old, mut adv, mut tgt) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &e in group {
            // The bootstrap state s_T only served the targets.
            for (t, s) in steps[e].iter().enumerate() {
                st.push(&states[e][t]);
                ft.push(&feats[e][t]);
                actions.push(s.u[0] as usize);
                logp_old.push(s.logp);
            }
            adv.extend_from_slice(&advs[e]);
            tgt.extend_from_slice(&targets[e]);
        }
        let b = st.len();
        let (maps, rgb) = batch_inputs(&cfg.net, &st, &ft)?;
        let heading = heading_input(&st)?;
        let mut g = Graph::new(&self.store, std::mem::take(&mut self.ws_update));
        let mv = g.input(maps);
        let rv = rgb.map(|r| g.input(r));
        let hv = g.input(heading);
        let o = self.net.forward_atomic(&mut g, mv, rv, hv)?;
        let logp = g.categorical_log_prob(o.logits, &actions)?;
        let l_pi = ppo_clip_loss(&mut g, logp, &logp_old, &adv, cfg.clip)?;
        let v = g.reshape(o.value, &[b])?;
        let l_v = value_loss(&mut g, v, &tgt)?;
        let h = g.categorical_entropy(o.logits)?;
        let hs = g.sum(h);
        let ent = g.scale(hs, 1.0 / b.max(1) as f32);
        let wv = g.scale(l_v, cfg.value_coef);
        let we = g.scale(ent, -cfg.entropy_coef);
        let s1 = g.add(l_pi, wv)?;
        let total = g.add(s1, we)?;
        let parts = [
            g.value(l_pi).data()[0],
            g.value(l_v).data()[0],
            0.0,
            g.value(ent).data()[0],
        ];
        self.ws_update = backward_finite(g, total, grads, self.counters.updates)?;
        Ok(parts)
    }

    /// The run's state as safetensors bytes: parameters and batch-norm
    /// buffers under their names, Adam's moments as `adam.m.NAME` and
    /// `adam.v.NAME`, and in the header (`lexo.run`, JSON) the method, the
    /// configuration, the counters, Adam's step and the RNG state.
    ///
    /// # Errors
    /// Serialisation failed.
    pub fn checkpoint(&self) -> Result<Vec<u8>, TrainError> {
        let mut all = self.store.clone();
        let names: Vec<String> = self
            .store
            .ids()
            .map(|id| self.store.name(id).to_string())
            .collect();
        for (i, m, v) in self.opt.moments() {
            all.add(&format!("adam.m.{}", names[i]), nn::Kind::Buffer, m.clone())?;
            all.add(&format!("adam.v.{}", names[i]), nn::Kind::Buffer, v.clone())?;
        }
        let (seed, pos) = self.rng.state();
        let meta = CheckpointMeta {
            format: 1,
            method: self.method,
            config: self.config,
            counters: self.counters,
            adam_t: self.opt.t,
            rng_seed: seed.iter().map(|b| format!("{b:02x}")).collect(),
            rng_pos: pos.to_string(),
        };
        let json =
            serde_json::to_string(&meta).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        let header = std::collections::HashMap::from([("lexo.run".to_string(), json)]);
        Ok(all.to_safetensors(Some(header))?)
    }

    /// Restores a [`Trainer::checkpoint`] of the same method and
    /// configuration; episodes that were under way when it was written
    /// start afresh (they were not counted).
    ///
    /// # Errors
    /// Unreadable bytes (naming the tensor), another method or
    /// configuration, or missing tensors.
    pub fn restore(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        let meta = read_checkpoint_meta(bytes)?;
        if meta.method != self.method {
            return Err(TrainError::Checkpoint(format!(
                "it belongs to method {:?}, not {:?}",
                meta.method.name(),
                self.method.name()
            )));
        }
        if meta.config != self.config {
            return Err(TrainError::Checkpoint(
                "it was written with another configuration; resume with the run's own config"
                    .into(),
            ));
        }
        let loaded = self.store.load_safetensors(bytes, "", false)?;
        if loaded.len() != self.store.len() {
            let missing: Vec<&str> = self
                .store
                .ids()
                .map(|id| self.store.name(id))
                .filter(|n| !loaded.iter().any(|l| l == n))
                .take(3)
                .collect();
            return Err(TrainError::Checkpoint(format!(
                "tensors missing: {}",
                missing.join(", ")
            )));
        }
        let all = nn::read_all(bytes)?;
        let mut opt = Adam::new(self.opt.config);
        for id in self.store.ids() {
            let name = self.store.name(id);
            if let (Some(m), Some(v)) = (
                all.get(&format!("adam.m.{name}")),
                all.get(&format!("adam.v.{name}")),
            ) {
                opt.set_moments(id.index(), m.clone(), v.clone());
            }
        }
        opt.t = meta.adam_t;
        self.opt = opt;
        let seed_bytes: Vec<u8> = (0..meta.rng_seed.len() / 2)
            .filter_map(|i| u8::from_str_radix(meta.rng_seed.get(2 * i..2 * i + 2)?, 16).ok())
            .collect();
        let seed: [u8; 32] = seed_bytes
            .try_into()
            .map_err(|_| TrainError::Checkpoint("rng_seed is not 32 hex bytes".into()))?;
        let pos: u128 = meta
            .rng_pos
            .parse()
            .map_err(|_| TrainError::Checkpoint("rng_pos is not a number".into()))?;
        self.rng = Rng::from_state(seed, pos);
        self.counters = meta.counters;
        Ok(())
    }

    /// The environments (for evaluation and tests).
    pub fn envs(&self) -> impl Iterator<Item = &E> {
        self.slots.iter().map(|s| &s.env)
    }

    /// The macro-action settings.
    pub fn macro_config(&self) -> &MacroConfig {
        // `validate` and `new` guarantee at least one environment.
        self.slots[0].runner.macro_config()
    }
}

/// The run description in a checkpoint's header.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Layout version.
    pub format: u32,
    /// The method.
    pub method: Method,
    /// The configuration.
    pub config: TrainConfig,
    /// The counters when it was written.
    pub counters: Counters,
    /// Adam's step count.
    pub adam_t: u64,
    /// ChaCha seed, hex.
    pub rng_seed: String,
    /// ChaCha word position.
    pub rng_pos: String,
}

/// Reads the run description of checkpoint bytes.
///
/// # Errors
/// Unreadable bytes, or no (or a malformed) `lexo.run` entry.
pub fn read_checkpoint_meta(bytes: &[u8]) -> Result<CheckpointMeta, TrainError> {
    let meta = nn::read_metadata(bytes)?;
    let json = meta.get("lexo.run").ok_or_else(|| {
        TrainError::Checkpoint("no lexo.run entry in the header (not a training checkpoint)".into())
    })?;
    serde_json::from_str(json).map_err(|e| TrainError::Checkpoint(format!("lexo.run: {e}")))
}

/// Observes one environment: its map pooled to the network's input and,
/// when the network reads RGB, the camera image.
pub(crate) fn observe_env<E: PolicyEnv>(
    env: &mut E,
    nc: &NetConfig,
) -> Result<StateIn, TrainError> {
    let side = nc.map_input;
    let map = env.map();
    let n = map.config().size;
    if !n.is_multiple_of(side) {
        return Err(TrainError::Mismatch(format!(
            "map size {n} is not a multiple of net.map_input {side}"
        )));
    }
    let mut m = vec![0.0f32; 5 * side * side];
    map.export_channels(n / side, Pool::Max, &mut m)
        .map_err(|e| TrainError::Mismatch(e.to_string()))?;
    let mut rgb = Vec::new();
    if nc.rgb {
        rgb = vec![0.0f32; 3 * nc.rgb_input * nc.rgb_input];
        if !env.rgb_chw(nc.rgb_input, &mut rgb) {
            return Err(TrainError::Mismatch(
                "net.rgb is on but the environment has no camera".into(),
            ));
        }
    }
    let yaw = env.pose().yaw;
    Ok(StateIn {
        map: m,
        rgb,
        heading: [yaw.cos(), yaw.sin()],
    })
}

/// RGB features of states, computed once per state (no tape).
pub(crate) fn rgb_features_of(
    net: &OptionCriticNet,
    store: &ParamStore,
    ws: &mut Workspace,
    states: &[StateIn],
) -> Result<Vec<Vec<f32>>, TrainError> {
    let nc = net.config;
    if !nc.rgb {
        return Ok(vec![Vec::new(); states.len()]);
    }
    let s = nc.rgb_input;
    let b = states.len();
    let mut x = Vec::with_capacity(b * 3 * s * s);
    for st in states {
        x.extend_from_slice(&st.rgb);
    }
    let mut g = Graph::no_grad(store, std::mem::take(ws));
    let xv = g.input(Tensor::new(&[b, 3, s, s], x)?);
    let f = net.rgb_features(&mut g, xv)?;
    let out = g.value(f).data().chunks(512).map(<[f32]>::to_vec).collect();
    *ws = g.into_workspace();
    Ok(out)
}

/// The heads on a batch of states without a tape.
pub(crate) fn heads_of(
    net: &OptionCriticNet,
    store: &ParamStore,
    ws: &mut Workspace,
    states: &[StateIn],
    feats: &[Vec<f32>],
) -> Result<Vec<HeadVals>, TrainError> {
    let mut g = Graph::no_grad(store, std::mem::take(ws));
    let sr: Vec<&StateIn> = states.iter().collect();
    let fr: Vec<&Vec<f32>> = feats.iter().collect();
    let (maps, rgb) = batch_inputs(&net.config, &sr, &fr)?;
    let mv = g.input(maps);
    let rv = rgb.map(|r| g.input(r));
    let o = net.forward(&mut g, mv, rv)?;
    let get = |v: Var, k: usize| {
        g.value(v)
            .data()
            .chunks(k)
            .map(<[f32]>::to_vec)
            .collect::<Vec<_>>()
    };
    let (values, betas, nm, ns, lm, ls) = (
        get(o.values, 2),
        get(o.betas, 2),
        get(o.nav_mean, 2),
        get(o.nav_log_std, 2),
        get(o.look_mean, 1),
        get(o.look_log_std, 1),
    );
    let out = (0..states.len())
        .map(|i| HeadVals {
            values: [values[i][0], values[i][1]],
            betas: [betas[i][0], betas[i][1]],
            nav: (nm[i].clone(), ns[i].clone()),
            look: (lm[i].clone(), ls[i].clone()),
        })
        .collect();
    *ws = g.into_workspace();
    Ok(out)
}

/// The atomic network's value and logits on a batch of states, without a
/// tape.
pub(crate) fn atomic_heads_of(
    net: &OptionCriticNet,
    store: &ParamStore,
    ws: &mut Workspace,
    states: &[StateIn],
    feats: &[Vec<f32>],
) -> Result<Vec<(f32, [f32; ATOMIC_ACTIONS])>, TrainError> {
    let mut g = Graph::no_grad(store, std::mem::take(ws));
    let sr: Vec<&StateIn> = states.iter().collect();
    let fr: Vec<&Vec<f32>> = feats.iter().collect();
    let (maps, rgb) = batch_inputs(&net.config, &sr, &fr)?;
    let mv = g.input(maps);
    let rv = rgb.map(|r| g.input(r));
    let hv = g.input(heading_input(&sr)?);
    let o = net.forward_atomic(&mut g, mv, rv, hv)?;
    let v = g.value(o.value).data().to_vec();
    let l = g.value(o.logits).data();
    let out = (0..states.len())
        .map(|i| {
            let mut logits = [0.0f32; ATOMIC_ACTIONS];
            logits.copy_from_slice(&l[i * ATOMIC_ACTIONS..(i + 1) * ATOMIC_ACTIONS]);
            (v[i], logits)
        })
        .collect();
    *ws = g.into_workspace();
    Ok(out)
}

/// The headings of states, `[B, 2]`.
fn heading_input(states: &[&StateIn]) -> Result<Tensor, NnError> {
    Tensor::new(
        &[states.len(), 2],
        states.iter().flat_map(|s| s.heading).collect(),
    )
}

/// One decision of Algorithm 1.
pub(crate) struct Decision {
    /// The option to run.
    pub option: usize,
    /// Whether a new option was chosen (rather than the current kept).
    pub chose: bool,
    /// Pre-squash action, padded to 2.
    pub u: [f32; 2],
    /// Its log-probability.
    pub logp: f32,
    /// The squashed action.
    pub a: Vec<f32>,
}

/// Keeps the current option unless it terminates (Bernoulli(beta) at this
/// state), else chooses one epsilon-greedily; then samples the option's
/// action (its mean when `deterministic`).
pub(crate) fn decide(
    hv: &HeadVals,
    current: Option<usize>,
    allowed: [bool; 2],
    epsilon: f32,
    deterministic: bool,
    rng: &mut Rng,
) -> Decision {
    let keep = current.filter(|&w| !terminates(hv.betas[w], rng));
    let (option, chose) = match keep {
        Some(w) => (w, false),
        None => (choose_option(hv.values, allowed, epsilon, rng), true),
    };
    let (mean, log_std) = if option == NAVIGATE {
        &hv.nav
    } else {
        &hv.look
    };
    let (u, a) = sample_squashed(mean, log_std, deterministic, rng);
    let logp = squashed_log_prob_of(mean, log_std, &u);
    let mut up = [0.0f32; 2];
    up[..u.len()].copy_from_slice(&u);
    Decision {
        option,
        chose,
        u: up,
        logp,
        a,
    }
}

/// Head outputs for one state.
#[derive(Clone, Debug)]
pub(crate) struct HeadVals {
    values: [f32; 2],
    betas: [f32; 2],
    nav: (Vec<f32>, Vec<f32>),
    look: (Vec<f32>, Vec<f32>),
}

impl HeadVals {
    /// The option values `V(s, w)` (navigate, look around).
    pub(crate) fn values(&self) -> [f32; 2] {
        self.values
    }
}

/// Mean reward per step of a rollout and the fraction of its steps that
/// looked around (0 for the atomic method, whose steps are all recorded
/// under option 0).
fn rollout_figures(steps: &[Vec<Step>]) -> (f32, f32) {
    let n = steps.iter().map(Vec::len).sum::<usize>().max(1) as f32;
    let all = || steps.iter().flatten();
    let reward: f32 = all().map(|s| s.tr.reward).sum();
    let looks = all().filter(|s| s.tr.option == LOOK).count();
    (reward / n, looks as f32 / n)
}

/// Mean absolute pre-squash goal mean (per coordinate) over the
/// navigation decisions of a rollout; `heads[e][t]` is the state that
/// `steps[e][t]` was decided at. 0 without navigation decisions.
fn goal_mean_abs(heads: &[Vec<HeadVals>], steps: &[Vec<Step>]) -> f32 {
    let (mut sum, mut n) = (0.0f32, 0usize);
    for (h, s) in heads.iter().zip(steps) {
        for (hv, st) in h.iter().zip(s) {
            if st.tr.option == NAVIGATE {
                sum += hv.nav.0.iter().map(|v| v.abs()).sum::<f32>();
                n += hv.nav.0.len();
            }
        }
    }
    if n == 0 {
        0.0
    } else {
        sum / n as f32
    }
}

/// Backward from the scalar loss `total` into `grads`, unless the loss is
/// not finite; returns the graph's workspace.
fn backward_finite(
    mut g: Graph<'_>,
    total: Var,
    grads: &mut Grads,
    update: u64,
) -> Result<Workspace, TrainError> {
    if !g.value(total).data()[0].is_finite() {
        return Err(TrainError::NonFinite {
            what: "loss",
            update,
        });
    }
    g.backward(total, grads)?;
    Ok(g.into_workspace())
}

/// Entropy of the Gaussian of each row of `log_std` (`[M, D]`), summed
/// over the dimensions and averaged over the rows.
fn mean_row_entropy(g: &mut Graph<'_>, log_std: Var, m: usize) -> Var {
    let h = g.gaussian_entropy(log_std);
    let s = g.sum(h);
    g.scale(s, 1.0 / m.max(1) as f32)
}

/// Stacks per-state inputs into the network's batch tensors.
fn batch_inputs(
    nc: &NetConfig,
    states: &[&StateIn],
    feats: &[&Vec<f32>],
) -> Result<(Tensor, Option<Tensor>), NnError> {
    let b = states.len();
    let s = nc.map_input;
    let mut maps = Vec::with_capacity(b * 5 * s * s);
    for st in states {
        maps.extend_from_slice(&st.map);
    }
    let maps = Tensor::new(&[b, 5, s, s], maps)?;
    let rgb = if nc.rgb {
        let mut f = Vec::with_capacity(b * 512);
        for x in feats {
            f.extend_from_slice(x);
        }
        Some(Tensor::new(&[b, 512], f)?)
    } else {
        None
    };
    Ok((maps, rgb))
}

/// Elements `picks[i]` of `x` (`[M, K]` flattened row-major), `[B]`: a
/// product with a constant selection matrix, so gradients flow back.
fn select(g: &mut Graph<'_>, x: Var, picks: &[usize]) -> Result<Var, NnError> {
    let n: usize = g.shape(x).iter().product();
    let b = picks.len();
    let mut s = vec![0.0f32; b * n];
    for (i, &p) in picks.iter().enumerate() {
        s[i * n + p] = 1.0;
    }
    let sel = g.input(Tensor::new(&[b, n], s)?);
    let flat = g.reshape(x, &[1, n])?;
    let y = g.linear(flat, sel, None)?;
    g.reshape(y, &[b])
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The evaluation path (one state at a time, RGB and heads sharing one
    /// workspace) gives the heads the trainer's batched path gives.
    #[test]
    fn heads_of_one_state_equal_the_batched_heads() {
        let nc = NetConfig {
            map_channels: [8, 8, 16, 16, 16, 16, 16],
            map_hidden: 32,
            rgb_input: 32,
            trunk: 32,
            ..NetConfig::default()
        };
        let mut store = ParamStore::new();
        let mut rng = Rng::new(4);
        let net = OptionCriticNet::new(&mut store, nc, &mut rng).unwrap();
        // Larger heads than the 0.01-scaled initial ones, so differences show.
        for name in ["head.value.weight", "head.beta.weight"] {
            let id = store.id(name).unwrap();
            store
                .get_mut(id)
                .data_mut()
                .iter_mut()
                .for_each(|v| *v *= 100.0);
        }
        let states: Vec<StateIn> = (0..8)
            .map(|_| StateIn {
                map: (0..5 * 128 * 128)
                    .map(|_| f32::from(u8::from(rng.uniform() < 0.3)))
                    .collect(),
                rgb: (0..3 * 32 * 32).map(|_| rng.normal()).collect(),
                heading: [1.0, 0.0],
            })
            .collect();
        let (mut ws_rgb, mut ws) = (Workspace::new(), Workspace::new());
        let f = rgb_features_of(&net, &store, &mut ws_rgb, &states).unwrap();
        let batched = heads_of(&net, &store, &mut ws, &states, &f).unwrap();
        let mut shared = Workspace::new();
        for _ in 0..2 {
            for (i, s) in states.iter().enumerate() {
                let one = [s.clone()];
                let f1 = rgb_features_of(&net, &store, &mut shared, &one).unwrap();
                let h1 = heads_of(&net, &store, &mut shared, &one, &f1).unwrap();
                for (a, b) in f1[0].iter().zip(&f[i]) {
                    assert!(
                        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "rgb {i}: {a} vs {b}"
                    );
                }
                for k in 0..2 {
                    let (a, b) = (h1[0].values[k], batched[i].values[k]);
                    assert!(
                        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "value {i} {k}: {a} vs {b}"
                    );
                    let (a, b) = (h1[0].betas[k], batched[i].betas[k]);
                    assert!((a - b).abs() <= 1e-4, "beta {i} {k}: {a} vs {b}");
                }
            }
        }
    }
}
