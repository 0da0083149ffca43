//! Errors of the nn crate.

/// What can go wrong in the nn crate.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// An op got inputs whose shapes do not fit.
    #[error("{op}: {detail} (shapes {a:?} and {b:?})")]
    Shape {
        /// The op.
        op: &'static str,
        /// What does not fit.
        detail: String,
        /// First shape.
        a: Vec<usize>,
        /// Second shape (empty when there is one input only).
        b: Vec<usize>,
    },
    /// A data buffer does not match its shape.
    #[error("{what}: shape {shape:?} needs {} values, got {len}", shape.iter().product::<usize>())]
    Data {
        /// What was built.
        what: &'static str,
        /// The shape.
        shape: Vec<usize>,
        /// Values given.
        len: usize,
    },
    /// A parameter name is unknown or used twice.
    #[error("parameter {name:?}: {what}")]
    Param {
        /// The dotted name.
        name: String,
        /// What is wrong.
        what: String,
    },
    /// A safetensors file could not be read, or one of its tensors does not
    /// fit the model.
    #[error("safetensors{}: {what}", tensor.as_ref().map(|t| format!(" tensor {t:?}")).unwrap_or_default())]
    SafeTensors {
        /// The tensor concerned, when there is one.
        tensor: Option<String>,
        /// What is wrong.
        what: String,
    },
    /// The graph was asked for something it cannot do.
    #[error("graph: {0}")]
    Graph(String),
}

impl NnError {
    /// A [`NnError::Shape`] for `op`.
    pub fn shape(op: &'static str, detail: impl Into<String>, a: &[usize], b: &[usize]) -> NnError {
        NnError::Shape {
            op,
            detail: detail.into(),
            a: a.to_vec(),
            b: b.to_vec(),
        }
    }
}
