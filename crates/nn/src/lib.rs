//! The learning engine: `f32` NCHW tensors, a tape-based reverse-mode autograd
//! with a no-record mode, convolution, batch norm and the other layers,
//! ResNet18 in torchvision's layout, SGD and Adam, and safetensors checkpoints,
//! built on faer's matrix kernels.
//!
//! A forward pass runs on a [`Graph`] (a Wengert list: nodes in push order,
//! so backward is one reverse loop). Parameters live in a [`ParamStore`] under
//! PyTorch's dotted names; the graph reads them in place and
//! [`Graph::backward`] writes their gradients into a [`Grads`]. A graph made
//! with [`Graph::no_grad`] keeps values only: rollouts and evaluation pay no
//! backward bookkeeping. Buffers come from a [`Workspace`] that a training
//! loop hands from one step to the next, so repeated steps reuse memory.
//!
//! The crate does no I/O: checkpoints are bytes in, bytes out
//! ([`ParamStore::to_safetensors`], [`ParamStore::load_safetensors`]).

mod error;
mod graph;
mod kernels;
pub mod models;
mod optim;
mod params;
mod rng;
mod small_k;
mod tensor;

pub use error::NnError;
pub use graph::{BnInputs, ConvBn, Graph, Var, Workspace};
pub use optim::{clip_grad_norm, Adam, AdamConfig, Sgd, SgdConfig};
pub use params::{
    read_all, read_dtypes, read_metadata, read_view, Grads, Kind, ParamId, ParamStore,
};
pub use rng::Rng;
pub use tensor::Tensor;

use std::sync::atomic::{AtomicUsize, Ordering};

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Threads the matrix kernels and the im2col loops may use (1 = sequential;
/// 0 = all of rayon's pool). The default is 1: parallel environments
/// usually own the cores.
pub fn set_threads(n: usize) {
    THREADS.store(n, Ordering::Relaxed);
}

thread_local! {
    /// A thread setting for work started on this thread (0: none, so
    /// [`set_threads`]'s holds).
    static HERE: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// The thread setting of [`set_threads`] (1 inside work that is already
/// spread over the threads).
pub fn threads() -> usize {
    match HERE.with(std::cell::Cell::get) {
        0 => THREADS.load(Ordering::Relaxed),
        t => t,
    }
}

/// Runs `f` with the kernels sequential on this thread (it is one of
/// several parallel parts).
pub(crate) fn sequential<R>(f: impl FnOnce() -> R) -> R {
    with_threads(1, f)
}

/// Runs `f` with the thread setting `n` (>= 1) for the kernels it starts
/// on this thread.
pub(crate) fn with_threads<R>(n: usize, f: impl FnOnce() -> R) -> R {
    let prev = HERE.with(|s| s.replace(n));
    let r = f();
    HERE.with(|s| s.set(prev));
    r
}

/// How many threads the kernels may use here: [`threads`] with 0 resolved
/// to the size of rayon's pool.
pub(crate) fn kernel_threads() -> usize {
    match threads() {
        0 => rayon::current_num_threads(),
        t => t,
    }
}

/// How many groups of images to spread `n` over: one per thread when
/// threads are allowed and there are at least two images.
pub(crate) fn image_groups(n: usize) -> usize {
    let t = kernel_threads();
    if t <= 1 || n < 2 {
        1
    } else {
        t.min(n)
    }
}
