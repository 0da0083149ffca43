//! The option-critic's learning side: value targets, advantages and the
//! three loss terms of the paper (section 3.2), over a rollout of
//! macro-steps.
//!
//! Indexing convention for a rollout of one environment with `T`
//! macro-steps: the network is evaluated on `T + 1` states `s_0..s_T`
//! (the last one only to bootstrap), giving option values `V(s_t, .)` and
//! terminations `beta(s_t, .)`. Transition `t` took option `w_t` from `s_t`,
//! earned `r_t` (the coverage gained over the macro-action) and ended the
//! episode when `done_t`; then `s_{t+1}` belongs to the next episode and is
//! never used for `t`'s targets.

pub mod act;
pub mod checkpoint;
pub mod collective;
pub mod config;
pub mod error;
pub mod eval;
pub mod loss;
pub mod method;
pub mod net;
pub mod options;
pub mod policy;
pub mod probe;
pub mod train;

pub use act::{
    choose_option, goal_cell, look_angle, sample_categorical, sample_squashed, snap_to_frontier,
    terminates, EpsilonSchedule, LOOK, NAVIGATE,
};
pub use checkpoint::{
    read_checkpoint_meta, verify as verify_checkpoint, CheckpointMeta, Counters, RankState,
    SlotAction, SlotState,
};
pub use collective::{Collective, Single, ThreadRanks};
pub use config::{ConfigError, Discount, NormStats, TrainConfig, PRESETS};
pub use error::TrainError;
pub use eval::{Acted, PolicyAgent, PolicyState};
pub use loss::{
    advantages, gae, lambda_targets, max_allowed, normalise_advantages, ppo_clip_loss,
    squashed_log_prob, squashed_log_prob_of, termination_coefs, termination_loss, value_loss,
    value_targets, Transition,
};
pub use method::{Acting, Goals, Method, Snap, ATOMIC};
pub use net::{AtomicOut, NetConfig, NetOut, OptionCriticNet, ATOMIC_ACTIONS};
pub use options::{OptionOutcome, OptionRunner};
pub use policy::PolicyEnv;
pub use probe::{Observed, Probe, Quartiles};
pub use train::{Trainer, UpdateMetrics};
