//! The tape: a Wengert list of nodes in push order, each with its value and
//! the op that made it; backward is one reverse loop over it, handing each
//! node to the backward of its op family (one file per family, forward and
//! backward side by side).

mod conv;
mod elementwise;
mod linear;
mod loss;
mod norm;
mod pool;
mod pooling;
mod shape;

pub use conv::ConvBn;
pub use norm::BnInputs;
pub use pool::Workspace;

use crate::kernels::{
    acc2, adaptive_bin, col2im_add, for_planes, gemm, gemm_add_abt, im2col, im2col_rows, map1,
    map2, max_pool, plane_sums, sum_and_dot_f64, sum_f64, zip2, Window,
};
use crate::params::{Grads, Kind, ParamId, ParamStore};
use crate::{NnError, Tensor};
use pool::{alloc, alloc_dirty, Pool};

/// PyTorch's batch-norm momentum.
const BN_MOMENTUM: f32 = 0.1;

/// What an op's backward reads and writes: the tape, the store, the buffer
/// pool, and the gradients of the nodes (filled from the last node down).
struct Back<'a> {
    /// The node whose gradient is being passed back.
    node: usize,
    nodes: &'a [Node],
    params: &'a ParamStore,
    pool: &'a mut Pool,
    g: &'a mut [Option<Tensor>],
}

/// A node of a [`Graph`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(usize);

#[derive(Debug)]
enum Val {
    Own(Tensor),
    Param(ParamId),
}

#[derive(Debug)]
struct Node {
    val: Val,
    op: Op,
    /// Whether a gradient flows into this node from a parameter or a leaf
    /// that asked for one.
    grad: bool,
}

#[derive(Debug)]
enum Op {
    Leaf,
    Param(ParamId),
    Conv {
        x: Var,
        w: Var,
        b: Option<Var>,
        win: Window,
    },
    Bn {
        x: Var,
        w: Var,
        b: Var,
        /// The statistics it normalised with (the batch's in training
        /// mode, the running ones in evaluation mode): the backward forms
        /// x-hat again from `x` with them.
        mean: Vec<f32>,
        inv_std: Vec<f32>,
        train: bool,
    },
    Relu(Var),
    Sigmoid(Var),
    Tanh(Var),
    Exp(Var),
    MaxPool {
        x: Var,
        arg: Vec<u32>,
    },
    AvgPool {
        x: Var,
        oh: usize,
        ow: usize,
    },
    Linear {
        x: Var,
        w: Var,
        b: Option<Var>,
    },
    Add(Var, Var),
    Sub(Var, Var),
    Mul(Var, Var),
    Scale(Var, f32),
    Offset(Var),
    Clamp {
        x: Var,
        lo: f32,
        hi: f32,
    },
    Minimum(Var, Var),
    Concat {
        parts: Vec<Var>,
        outer: usize,
    },
    Reshape(Var),
    Softmax(Var),
    LogSoftmax(Var),
    /// Elements of `x` read flat.
    Gather {
        x: Var,
        idx: Vec<usize>,
    },
    SumLast(Var),
    BroadcastRows {
        x: Var,
    },
    Sum(Var),
    Mean(Var),
    Mse(Var, Var),
    Huber {
        a: Var,
        b: Var,
        delta: f32,
    },
    GaussLogProb {
        mean: Var,
        log_std: Var,
        x: Var,
    },
}

/// A forward pass being recorded (or, with [`Graph::no_grad`], only
/// computed). Parameters are read in place from the store.
#[derive(Debug)]
pub struct Graph<'p> {
    params: &'p ParamStore,
    nodes: Vec<Node>,
    pool: Pool,
    record: bool,
    train: bool,
    /// Batch norm's momentum for its running statistics.
    bn_momentum: f32,
    updates: Vec<(ParamId, Tensor)>,
    leaf_grads: Vec<(Var, Tensor)>,
}

/// ReLU of one value, `max(v, 0)`, as [`Graph::relu`] and
/// [`Graph::batch_norm_relu`] compute it.
#[inline(always)]
fn relu_value(v: f32) -> f32 {
    v.max(0.0)
}

fn val<'a>(nodes: &'a [Node], params: &'a ParamStore, v: Var) -> &'a Tensor {
    match &nodes[v.0].val {
        Val::Own(t) => t,
        Val::Param(id) => params.get(*id),
    }
}

/// The gradient buffer of `v`, created zeroed with `v`'s shape; `None` when
/// no gradient flows into `v`.
fn slot<'g>(
    nodes: &[Node],
    params: &ParamStore,
    pool: &mut Pool,
    g: &'g mut [Option<Tensor>],
    v: Var,
) -> Option<&'g mut [f32]> {
    grad_buffer(nodes, params, pool, g, v, true).map(|(d, _)| d)
}

/// As [`slot`], for a caller that writes every value: a buffer created here
/// is not zeroed first, and the flag says so. Into a fresh buffer the caller
/// writes `0.0 + v` (the bits `+=` onto zeros gives), into an old one it
/// adds.
fn slot_fresh<'g>(
    nodes: &[Node],
    params: &ParamStore,
    pool: &mut Pool,
    g: &'g mut [Option<Tensor>],
    v: Var,
) -> Option<(&'g mut [f32], bool)> {
    grad_buffer(nodes, params, pool, g, v, false)
}

/// The gradient buffer of `v` (created, zeroed or not, when there is none)
/// and whether it was created here.
fn grad_buffer<'g>(
    nodes: &[Node],
    params: &ParamStore,
    pool: &mut Pool,
    g: &'g mut [Option<Tensor>],
    v: Var,
    zeroed: bool,
) -> Option<(&'g mut [f32], bool)> {
    if !nodes[v.0].grad {
        return None;
    }
    let fresh = g[v.0].is_none();
    if fresh {
        let shape = val(nodes, params, v).shape();
        g[v.0] = Some(if zeroed {
            alloc(pool, shape, 0.0)
        } else {
            alloc_dirty(pool, shape)
        });
    }
    g[v.0].as_mut().map(|t| (t.data_mut(), fresh))
}

impl<'p> Graph<'p> {
    /// A recording graph in evaluation mode (batch norm uses its running
    /// statistics). Switch with [`Graph::set_train`].
    pub fn new(params: &'p ParamStore, ws: Workspace) -> Graph<'p> {
        let Workspace { pool, mut nodes } = ws;
        nodes.clear();
        Graph {
            params,
            nodes,
            pool: Pool {
                fresh: Vec::new(),
                old: pool,
            },
            record: true,
            train: false,
            bn_momentum: BN_MOMENTUM,
            updates: Vec::new(),
            leaf_grads: Vec::new(),
        }
    }

    /// A graph that records nothing (no backward): evaluation mode, values
    /// only, intermediate buffers returned to the pool as soon as possible
    /// is up to the caller ([`Graph::into_workspace`]).
    pub fn no_grad(params: &'p ParamStore, ws: Workspace) -> Graph<'p> {
        let mut g = Graph::new(params, ws);
        g.record = false;
        g
    }

    /// Training mode: batch norm normalises with batch statistics and
    /// queues running-statistic updates ([`Graph::take_buffer_updates`]).
    pub fn set_train(&mut self, train: bool) -> &mut Self {
        self.train = train;
        self
    }

    /// The momentum of batch norm's running-statistic updates in training
    /// mode: `running = (1 - m) running + m batch` (PyTorch's 0.1 by
    /// default; 1 replaces the statistics with the batch's).
    pub fn set_bn_momentum(&mut self, m: f32) -> &mut Self {
        self.bn_momentum = m;
        self
    }

    /// Whether batch norm runs in training mode.
    pub fn is_train(&self) -> bool {
        self.train
    }

    /// Whether the graph records for backward.
    pub fn is_recording(&self) -> bool {
        self.record
    }

    /// The store the graph reads.
    pub fn params(&self) -> &'p ParamStore {
        self.params
    }

    /// Ends the graph; its buffers go back to a workspace for the next one.
    pub fn into_workspace(self) -> Workspace {
        self.into_workspace_keeping(None).1
    }

    /// [`Graph::into_workspace`], handing back the value of `keep`: say an
    /// input passed in with [`Graph::input`], which a caller who runs the
    /// next graph on the same input then moves in again instead of copying
    /// it in ([`Graph::input_from`]). `None` for a parameter.
    pub fn into_workspace_keeping(self, keep: Option<Var>) -> (Option<Tensor>, Workspace) {
        let Graph {
            mut nodes,
            mut pool,
            leaf_grads,
            ..
        } = self;
        pool.extend(leaf_grads.into_iter().map(|(_, t)| t.into_data()));
        let mut kept_input = None;
        for (i, n) in nodes.drain(..).enumerate() {
            if let Val::Own(t) = n.val {
                if keep == Some(Var(i)) {
                    kept_input = Some(t);
                    continue;
                }
                pool.push(t.into_data());
            }
            match n.op {
                Op::Bn { inv_std, .. } => pool.push(inv_std),
                Op::MaxPool { .. } | Op::Gather { .. } => {}
                _ => {}
            }
        }
        // What the previous graph left and this one never took goes.
        let mut kept = pool.fresh;
        kept.retain(|v| v.capacity() > 0);
        (kept_input, Workspace { pool: kept, nodes })
    }

    /// Running-statistic updates queued by batch norm in training mode,
    /// to apply with [`ParamStore::apply_updates`] once the graph is done.
    pub fn take_buffer_updates(&mut self) -> Vec<(ParamId, Tensor)> {
        std::mem::take(&mut self.updates)
    }

    fn alloc(&mut self, shape: &[usize], fill: f32) -> Tensor {
        alloc(&mut self.pool, shape, fill)
    }

    /// A pooled tensor whose contents the caller overwrites entirely.
    fn alloc_dirty(&mut self, shape: &[usize]) -> Tensor {
        alloc_dirty(&mut self.pool, shape)
    }

    fn free(&mut self, t: Tensor) {
        self.pool.push(t.into_data());
    }

    /// The value of `v`.
    pub fn value(&self, v: Var) -> &Tensor {
        match &self.nodes[v.0].val {
            Val::Own(t) => t,
            Val::Param(id) => self.params.get(*id),
        }
    }

    /// The shape of `v`.
    pub fn shape(&self, v: Var) -> &[usize] {
        self.value(v).shape()
    }

    fn needs(&self, v: Var) -> bool {
        self.nodes[v.0].grad
    }

    fn push(&mut self, t: Tensor, op: Op, grad: bool) -> Var {
        let op = if self.record { op } else { Op::Leaf };
        self.nodes.push(Node {
            val: Val::Own(t),
            op,
            grad: grad && self.record,
        });
        Var(self.nodes.len() - 1)
    }

    /// A constant input (no gradient).
    pub fn input(&mut self, t: Tensor) -> Var {
        self.push(t, Op::Leaf, false)
    }

    /// An input whose gradient [`Graph::backward`] keeps
    /// ([`Graph::leaf_grad`]).
    pub fn leaf(&mut self, t: Tensor) -> Var {
        let grad = self.record;
        self.push(t, Op::Leaf, grad)
    }

    /// The gradient of a [`Graph::leaf`] after backward.
    pub fn leaf_grad(&self, v: Var) -> Option<&Tensor> {
        self.leaf_grads
            .iter()
            .find(|(w, _)| *w == v)
            .map(|(_, t)| t)
    }

    /// A copy of `t` as a constant input, in a pooled buffer.
    pub fn input_from(&mut self, t: &Tensor) -> Var {
        let mut o = self.alloc_dirty(t.shape());
        o.data_mut().copy_from_slice(t.data());
        self.input(o)
    }

    /// A store entry as a node, read in place. Trainable entries get
    /// gradients in [`Graph::backward`].
    pub fn param(&mut self, id: ParamId) -> Var {
        let grad = self.params.kind(id) == Kind::Param && self.record;
        self.nodes.push(Node {
            val: Val::Param(id),
            op: if self.record { Op::Param(id) } else { Op::Leaf },
            grad,
        });
        Var(self.nodes.len() - 1)
    }

    fn dims4(&self, op: &'static str, v: Var) -> Result<[usize; 4], NnError> {
        match *self.shape(v) {
            [n, c, h, w] => Ok([n, c, h, w]),
            ref s => Err(NnError::shape(op, "expected a 4-d NCHW tensor", s, &[])),
        }
    }

    fn same_shape(&self, op: &'static str, a: Var, b: Var) -> Result<(), NnError> {
        if self.shape(a) != self.shape(b) {
            return Err(NnError::shape(
                op,
                "shapes must be equal",
                self.shape(a),
                self.shape(b),
            ));
        }
        Ok(())
    }

    fn last_dim(&self, op: &'static str, x: Var) -> Result<usize, NnError> {
        match self.shape(x).last() {
            Some(&k) if k > 0 => Ok(k),
            _ => Err(NnError::shape(
                op,
                "needs a non-empty last dimension",
                self.shape(x),
                &[],
            )),
        }
    }

    /// Reverse pass from the scalar `root` (seed 1), adding the gradients of
    /// trainable parameters into `grads`.
    ///
    /// # Errors
    /// The graph records nothing, or `root` is not a scalar.
    pub fn backward(&mut self, root: Var, grads: &mut Grads) -> Result<(), NnError> {
        if self.value(root).numel() != 1 {
            return Err(NnError::shape(
                "backward",
                "the root must be a scalar (use backward_with)",
                self.shape(root),
                &[],
            ));
        }
        let seed = Tensor::full(self.shape(root), 1.0);
        self.backward_with(root, &seed, grads)
    }

    /// Reverse pass from `root` with the upstream gradient `seed` (the
    /// gradient of `sum(root * seed)`).
    ///
    /// # Errors
    /// The graph records nothing, or `seed` has another shape than `root`.
    pub fn backward_with(
        &mut self,
        root: Var,
        seed: &Tensor,
        grads: &mut Grads,
    ) -> Result<(), NnError> {
        if !self.record {
            return Err(NnError::Graph(
                "backward on a graph made with no_grad".into(),
            ));
        }
        if seed.shape() != self.shape(root) {
            return Err(NnError::shape(
                "backward",
                "seed and root shapes differ",
                seed.shape(),
                self.shape(root),
            ));
        }
        let mut g: Vec<Option<Tensor>> = Vec::new();
        g.resize_with(root.0 + 1, || None);
        let mut s = self.alloc_dirty(seed.shape());
        s.data_mut().copy_from_slice(seed.data());
        g[root.0] = Some(s);
        for i in (0..=root.0).rev() {
            let Some(gy) = g[i].take() else { continue };
            if !self.nodes[i].grad {
                self.free(gy);
                continue;
            }
            if matches!(self.nodes[i].op, Op::Leaf) {
                self.leaf_grads.retain(|(w, _)| w.0 != i);
                self.leaf_grads.push((Var(i), gy));
                continue;
            }
            if let Op::Param(id) = self.nodes[i].op {
                // The whole gradient of a parameter: it becomes the stored
                // one (or is added to it), without a copy.
                if let Some(left) = grads.accumulate(id, gy) {
                    self.free(left);
                }
                continue;
            }
            self.backprop(i, &gy, &mut g)?;
            self.free(gy);
        }
        for t in g.into_iter().flatten() {
            self.free(t);
        }
        grads.settle();
        Ok(())
    }

    fn backprop(&mut self, i: usize, gy: &Tensor, g: &mut [Option<Tensor>]) -> Result<(), NnError> {
        // Take the op out while its inputs' gradients are written; put back after.
        let op = std::mem::replace(&mut self.nodes[i].op, Op::Leaf);
        let mut c = Back {
            node: i,
            nodes: &self.nodes,
            params: self.params,
            pool: &mut self.pool,
            g,
        };
        match &op {
            // Both are handled by the backward loop.
            Op::Leaf | Op::Param(_) => {}
            Op::Conv { .. } => conv::backward(&mut c, &op, gy),
            Op::Bn { .. } => norm::backward(&mut c, &op, gy),
            Op::Relu(_)
            | Op::Sigmoid(_)
            | Op::Tanh(_)
            | Op::Exp(_)
            | Op::Scale(..)
            | Op::Offset(_)
            | Op::Clamp { .. }
            | Op::Add(..)
            | Op::Sub(..)
            | Op::Mul(..)
            | Op::Minimum(..) => elementwise::backward(&mut c, &op, gy),
            Op::MaxPool { .. } | Op::AvgPool { .. } => pooling::backward(&mut c, &op, gy),
            Op::Linear { .. } => linear::backward(&mut c, &op, gy),
            Op::Reshape(_)
            | Op::Concat { .. }
            | Op::Gather { .. }
            | Op::SumLast(_)
            | Op::BroadcastRows { .. }
            | Op::Sum(_)
            | Op::Mean(_) => shape::backward(&mut c, &op, gy),
            Op::Softmax(_)
            | Op::LogSoftmax(_)
            | Op::Mse(..)
            | Op::Huber { .. }
            | Op::GaussLogProb { .. } => loss::backward(&mut c, &op, gy),
        }
        self.nodes[i].op = op;
        Ok(())
    }
}

impl ParamStore {
    /// Applies the buffer updates of a training-mode graph.
    pub fn apply_updates(&mut self, updates: Vec<(ParamId, Tensor)>) {
        for (id, t) in updates {
            let dst = self.get_mut(id);
            if dst.shape() == t.shape() {
                dst.data_mut().copy_from_slice(t.data());
            }
        }
    }
}
