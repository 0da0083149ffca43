//! The training configuration: every parameter with its reference default,
//! its validation (errors name the TOML key), and the named presets.

use serde::{Deserialize, Serialize};

use crate::env::EnvConfig;
use crate::macros::MacroConfig;
use crate::oc::act::EpsilonSchedule;
use crate::oc::method::{Goals, Method, Snap};
use crate::oc::net::NetConfig;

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
    /// Discount per macro-step (see [`TrainConfig::discount`]).
    pub gamma: f32,
    /// What `gamma` discounts: every decision alike (`decision`, the
    /// paper's form, whose macro-actions all take 50 steps) or time, a
    /// macro-step of k atomic steps by `gamma^(k / macros.max_steps)`
    /// (`time`, the semi-Markov discount of options; a full-length
    /// macro-action still discounts by `gamma`).
    pub discount: Discount,
    /// GAE's lambda over macro-steps of one option (0 = the paper's one-step
    /// advantage).
    pub gae_tau: f32,
    /// Lambda of the value targets ([`crate::oc::loss::lambda_targets`];
    /// the atomic method's state values alike): 0 (the default) is the
    /// paper's one-step target `r + gamma U(s')`; larger values weigh the
    /// rewards the rollout received over the bootstrap through `max V(s')`.
    pub value_lambda: f32,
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
    /// Coverage charged per atomic step in the reward the learner sees
    /// (0, the default, is none): time priced in the reward itself, so
    /// that a decision that spends steps and sees nothing new (a turn in
    /// place) loses value in proportion to its length, whatever the
    /// discount. Evaluation reports coverage, never this reward.
    pub step_cost: f32,
    /// Coverage charged per decision in the learner's reward (option
    /// methods; 0, the default, is none): the deliberation cost of Harb et
    /// al. (2018, "When waiting is not an option"). In an episode of fixed
    /// length a cost per step is the same total for every policy, so it
    /// cannot tell a run of short turns in place from one long navigation;
    /// a cost per decision charges the run of turns for every turn.
    pub decision_cost: f32,
    /// Where the map encoder's batch-norm statistics come from: `rollout`
    /// (the default: after every update they are set to those of the
    /// rollout's states, so the next rollout and its update normalise with
    /// the same ones) or `frozen` (the initial mean 0 and variance 1,
    /// which normalise nothing: the encoder's output then hardly depends
    /// on the map).
    pub norm_stats: NormStats,
    /// Epsilon-greedy policy over options.
    pub epsilon: EpsilonSchedule,
    /// Write a checkpoint every this many updates (and at the end).
    pub checkpoint_every: usize,
    /// The network.
    pub net: NetConfig,
    /// How a navigation goal is snapped to the frontier (`cell`, the
    /// default, or `reachable`; the presets use [`Method::default_snap`]).
    pub snap: Snap,
    /// Where a navigation's goal may lie (`frontier`, the default and the
    /// paper's, or `anywhere`); `arbitrary`'s goals are anywhere whatever
    /// this says. Checkpoints written before the key existed have
    /// `frontier`.
    #[serde(default)]
    pub goals: Goals,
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
            discount: Discount::Decision,
            gae_tau: 0.95,
            value_lambda: 0.0,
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
            step_cost: 0.0,
            decision_cost: 0.0,
            norm_stats: NormStats::Rollout,
            epsilon: EpsilonSchedule::default(),
            checkpoint_every: 5,
            net: NetConfig::default(),
            snap: Snap::Cell,
            goals: Goals::Frontier,
            macros: MacroConfig {
                stop_when_explored: false,
                ..MacroConfig::default()
            },
            env: EnvConfig::default(),
        }
    }
}

/// Where batch norm's statistics come from ([`TrainConfig::norm_stats`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormStats {
    /// The statistics of the last rollout's states.
    Rollout,
    /// Never updated.
    Frozen,
}

/// What the discount applies to ([`TrainConfig::discount`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Discount {
    /// Each macro-step by `gamma`, however many atomic steps it took.
    Decision,
    /// Each macro-step by `gamma` to the power of its share of
    /// `macros.max_steps`.
    Time,
}

impl Discount {
    /// The exponent of `gamma` for a macro-step of `steps` atomic steps
    /// with macro-actions of at most `max_steps`: 1 for `Decision`.
    pub fn duration(self, steps: usize, max_steps: usize) -> f32 {
        match self {
            Discount::Decision => 1.0,
            Discount::Time => steps as f32 / max_steps.max(1) as f32,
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
        if !unit(self.value_lambda) {
            return bad("value_lambda", "must be in [0, 1]");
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
            ("step_cost", self.step_cost),
            ("decision_cost", self.decision_cost),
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
        if n.rgb_trainable && !n.rgb {
            return bad("net.rgb_trainable", "needs net.rgb = true");
        }
        if !n.init_log_std.is_finite() {
            return bad("net.init_log_std", "must be finite");
        }
        if !(n.look_full_at > 0.0 && n.look_full_at <= 1.0) {
            return bad("net.look_full_at", "must be in (0, 1]");
        }
        if let Err((key, what)) = self.macros.check() {
            return bad(&format!("macros.{key}"), what);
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

/// The named presets: `paper` (the paper's protocol: [`TrainConfig::default`])
/// and `quick` (8 episodes on 4 environments, to try the pipeline).
pub const PRESETS: [&str; 2] = ["paper", "quick"];

impl TrainConfig {
    /// The preset `name` ([`PRESETS`]; anything else is `paper`) for
    /// `method`, whose goal snapping is the method's
    /// ([`Method::default_snap`]).
    pub fn preset(name: &str, method: Method) -> TrainConfig {
        let mut c = match name {
            "quick" => {
                let mut c = TrainConfig {
                    episodes: 8,
                    envs: 4,
                    macro_steps_per_update: 10,
                    minibatches: 2,
                    epochs: 2,
                    lr: 2.5e-4,
                    checkpoint_every: 2,
                    ..TrainConfig::default()
                };
                c.epsilon.decay_decisions = 200;
                c.net.rgb = false;
                c
            }
            _ => TrainConfig::default(),
        };
        c.snap = method.default_snap();
        c
    }
}
