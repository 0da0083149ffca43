//! The workspace pool: buffers handed from one graph to the next, and
//! the best-fit reuse of them within a graph.

use super::*;

/// Buffers handed from one graph to the next so that repeated steps reuse
/// memory instead of allocating it.
#[derive(Debug, Default)]
pub struct Workspace {
    pub(super) pool: Vec<Vec<f32>>,
    pub(super) nodes: Vec<Node>,
}

impl Workspace {
    /// An empty workspace.
    pub fn new() -> Workspace {
        Workspace::default()
    }

    /// Bytes held for reuse.
    pub fn pooled_bytes(&self) -> usize {
        self.pool.iter().map(|v| v.capacity() * 4).sum()
    }
}

/// A tensor in a pooled buffer: one of exactly the size when there is one,
/// else the smallest that is large enough but not more than twice the
/// size (a small request must not take a large buffer that a later large
/// request of the same step needs), else a new one.
pub(super) fn alloc(pool: &mut Pool, shape: &[usize], fill: f32) -> Tensor {
    let buf = take(pool, shape.iter().product());
    Tensor::from_buffer(shape, buf, fill)
}

/// [`alloc`] without the fill: for outputs that are written entirely.
pub(super) fn alloc_dirty(pool: &mut Pool, shape: &[usize]) -> Tensor {
    let buf = take(pool, shape.iter().product());
    Tensor::from_buffer_dirty(shape, buf)
}

fn take(pool: &mut Pool, n: usize) -> Vec<f32> {
    best_fit(&mut pool.fresh, n)
        .or_else(|| best_fit(&mut pool.old, n))
        .unwrap_or_else(|| Vec::with_capacity(n))
}

fn best_fit(list: &mut Vec<Vec<f32>>, n: usize) -> Option<Vec<f32>> {
    let mut best: Option<(usize, usize)> = None;
    for (i, v) in list.iter().enumerate() {
        let c = v.capacity();
        if c == n {
            best = Some((i, c));
            break;
        }
        if c > n && c <= 2 * n.max(8) && best.is_none_or(|(_, b)| c < b) {
            best = Some((i, c));
        }
    }
    best.map(|(i, _)| list.swap_remove(i))
}

/// The buffers of a graph: those handed over by the previous graph
/// (`old`) and those returned during this one (`fresh`). What the previous
/// graph left and this one never took is dropped at the end, so the pool
/// holds at most one graph's worth (inputs made outside the pool, or a
/// graph of another shape, cannot make it grow without bound).
#[derive(Debug, Default)]
pub(super) struct Pool {
    pub(super) fresh: Vec<Vec<f32>>,
    pub(super) old: Vec<Vec<f32>>,
}

impl Pool {
    pub(super) fn push(&mut self, v: Vec<f32>) {
        self.fresh.push(v);
    }
}

impl Extend<Vec<f32>> for Pool {
    fn extend<I: IntoIterator<Item = Vec<f32>>>(&mut self, iter: I) {
        self.fresh.extend(iter);
    }
}
