//! What can go wrong in training and in running a trained policy.

use nn::NnError;

use crate::oc::config::ConfigError;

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
