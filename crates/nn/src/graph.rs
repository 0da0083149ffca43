//! The tape: a Wengert list of nodes in push order, each with its value and
//! the op that made it; backward is one reverse loop over it.

use crate::kernels::{
    acc2, adaptive_bin, col2im_add, for_planes, for_planes2, gemm, im2col, im2col_rows, map1, map2,
    max_pool, plane_sums, sum_f64, Window,
};
use crate::params::{Grads, Kind, ParamId, ParamStore};
use crate::{NnError, Tensor};

/// A node of a [`Graph`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(usize);

/// Buffers handed from one graph to the next so that repeated steps reuse
/// memory instead of allocating it.
#[derive(Debug, Default)]
pub struct Workspace {
    pool: Vec<Vec<f32>>,
    nodes: Vec<Node>,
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
        xhat: Tensor,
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
    updates: Vec<(ParamId, Tensor)>,
    leaf_grads: Vec<(Var, Tensor)>,
}

/// One image of a convolution: `yn` (`[O, L]`) from `xn` (`[C, H, W]`)
/// and the weight `wv`, in tiles of `tile` output rows; `cols` holds
/// `ckk x tile ow` values, `part` `o x tile ow` (unused when one tile
/// covers the image).
#[allow(clippy::too_many_arguments)]
fn conv_image(
    xn: &[f32],
    wv: &[f32],
    one: &Window,
    o: usize,
    tile: usize,
    yn: &mut [f32],
    cols: &mut [f32],
    part: &mut [f32],
) {
    let (ckk, l) = (one.ckk(), one.l());
    if tile >= one.oh {
        im2col(xn, one, &mut cols[..ckk * l]);
        conv_gemm(yn, o, l, ckk, wv, &cols[..ckk * l]);
        return;
    }
    for r0 in (0..one.oh).step_by(tile) {
        let r1 = (r0 + tile).min(one.oh);
        let nc = (r1 - r0) * one.ow;
        let p = &mut part[..o * nc];
        conv_tile(xn, wv, one, o, r0..r1, cols, p);
        for (oc, src) in p.chunks(nc).enumerate() {
            yn[oc * l + r0 * one.ow..][..nc].copy_from_slice(src);
        }
    }
}

/// Output rows `rows` of one image's convolution into `out`
/// (`[o, rows.len() ow]`), through the column buffer `cols`.
fn conv_tile(
    xn: &[f32],
    wv: &[f32],
    one: &Window,
    o: usize,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
    out: &mut [f32],
) {
    let (ckk, nc) = (one.ckk(), rows.len() * one.ow);
    let c = &mut cols[..ckk * nc];
    im2col_rows(xn, one, rows, c);
    conv_gemm(out, o, nc, ckk, wv, c);
}

/// `dst (m x n) = a (m x k) * b (k x n)`, all row-major, for a
/// convolution's products: short reductions on one thread take the
/// unpacked kernel of `small_k`, the rest faer.
fn conv_gemm(dst: &mut [f32], m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) {
    if crate::kernel_threads() == 1 && crate::small_k::gemm(dst, m, n, k, a, b) {
        return;
    }
    gemm(dst, m, n, k, a, false, b, false, false);
}

/// One image (`win.n == 1`) of a convolution on several threads: tiles of
/// `tile` output rows are dealt round-robin to the column buffers in
/// `cols` (one per thread), each tile's im2col and product run
/// sequentially into its block of `tm` (`[o, rows ow]` blocks, tile after
/// tile), then the blocks are copied to `y` (`[O, L]`) in parallel over
/// the output channels.
#[allow(clippy::too_many_arguments)]
fn conv_image_rows_parallel(
    xn: &[f32],
    wv: &[f32],
    win: &Window,
    o: usize,
    tile: usize,
    y: &mut [f32],
    tm: &mut [f32],
    cols: &mut [Tensor],
) {
    use rayon::prelude::*;
    let (l, ow) = (win.l(), win.ow);
    let ranges: Vec<std::ops::Range<usize>> = (0..win.oh)
        .step_by(tile)
        .map(|r0| r0..(r0 + tile).min(win.oh))
        .collect();
    let t = cols.len();
    let mut work: Vec<Vec<(std::ops::Range<usize>, &mut [f32])>> =
        (0..t).map(|_| Vec::new()).collect();
    let mut rest: &mut [f32] = &mut *tm;
    for (k, r) in ranges.iter().enumerate() {
        let (block, tail) = rest.split_at_mut(o * r.len() * ow);
        work[k % t].push((r.clone(), block));
        rest = tail;
    }
    work.par_iter_mut()
        .zip(cols.par_iter_mut())
        .for_each(|(tiles, c)| {
            crate::sequential(|| {
                for (r, block) in tiles.iter_mut() {
                    conv_tile(xn, wv, win, o, r.clone(), c.data_mut(), block);
                }
            });
        });
    drop(work);
    let tm: &[f32] = tm;
    y.par_chunks_mut(l).enumerate().for_each(|(oc, yc)| {
        let mut off = 0;
        for r in &ranges {
            let nc = r.len() * ow;
            yc[r.start * ow..][..nc].copy_from_slice(&tm[off + oc * nc..][..nc]);
            off += o * nc;
        }
    });
}

/// The per-image convolution backward, with groups of images on parallel
/// threads when allowed (one group otherwise, whose products may then use
/// the threads themselves): each group has its own column buffer and
/// partial weight gradient (summed afterwards, in group order); input
/// gradients of different images are disjoint.
#[allow(clippy::too_many_arguments)]
fn conv_backward_per_image(
    nodes: &[Node],
    params: &ParamStore,
    pool: &mut Pool,
    g: &mut [Option<Tensor>],
    gyd: &[f32],
    x: Var,
    w: Var,
    win: &Window,
    o: usize,
) {
    use rayon::prelude::*;
    let one = Window { n: 1, ..*win };
    let (ckk, l) = (win.ckk(), win.l());
    let xv = val(nodes, params, x);
    let wv = val(nodes, params, w).data();
    let chw: usize = xv.shape()[1..].iter().product();
    let xd = xv.data();
    let groups = crate::image_groups(win.n);
    let per = win.n.div_ceil(groups);
    let (nw, nx) = (nodes[w.0].grad, nodes[x.0].grad);
    let mut cols: Vec<Tensor> = (0..groups).map(|_| alloc_dirty(pool, &[ckk, l])).collect();
    // The weight transposed (`ckk x o`) for the short-reduction kernel of
    // the input gradient's product, when it applies (sequential products:
    // one thread, or groups of images each on its own).
    let sequential_products = groups > 1 || crate::kernel_threads() == 1;
    let wt = (nx && o <= crate::small_k::MAX_K && sequential_products).then(|| {
        let mut t = alloc_dirty(pool, &[ckk, o]);
        let td = t.data_mut();
        for (oc, row) in wv.chunks(ckk).enumerate() {
            for (q, &v) in row.iter().enumerate() {
                td[q * o + oc] = v;
            }
        }
        t
    });
    let mut dws: Vec<Tensor> = if nw {
        (0..groups).map(|_| alloc(pool, &[o, ckk], 0.0)).collect()
    } else {
        Vec::new()
    };
    let dx = if nx {
        slot(nodes, params, pool, g, x)
    } else {
        None
    };
    let mut dx_parts: Vec<Option<&mut [f32]>> = match dx {
        Some(d) => d.chunks_mut(per * chw).map(Some).collect(),
        None => (0..groups).map(|_| None).collect(),
    };
    let mut dw_parts: Vec<Option<&mut Tensor>> = if nw {
        dws.iter_mut().map(Some).collect()
    } else {
        (0..groups).map(|_| None).collect()
    };
    let run =
        |gi: usize, c: &mut Tensor, dxp: &mut Option<&mut [f32]>, dwp: &mut Option<&mut Tensor>| {
            let first = gi * per;
            for n in first..(first + per).min(win.n) {
                let dy = &gyd[n * o * l..][..o * l];
                if let Some(dw) = dwp.as_deref_mut() {
                    im2col(&xd[n * chw..][..chw], &one, c.data_mut());
                    gemm(dw.data_mut(), o, ckk, l, dy, false, c.data(), true, true);
                }
                if let Some(dxg) = dxp.as_deref_mut() {
                    match &wt {
                        Some(t) => conv_gemm(c.data_mut(), ckk, l, o, t.data(), dy),
                        None => gemm(c.data_mut(), ckk, l, o, wv, true, dy, false, false),
                    }
                    col2im_add(c.data(), &one, &mut dxg[(n - first) * chw..][..chw]);
                }
            }
        };
    if groups > 1 {
        cols.par_iter_mut()
            .zip(dx_parts.par_iter_mut())
            .zip(dw_parts.par_iter_mut())
            .enumerate()
            .for_each(|(gi, ((c, dxp), dwp))| crate::sequential(|| run(gi, c, dxp, dwp)));
    } else {
        run(0, &mut cols[0], &mut dx_parts[0], &mut dw_parts[0]);
    }
    drop(dx_parts);
    drop(dw_parts);
    if let Some(dw) = slot(nodes, params, pool, g, w) {
        for part in &dws {
            dw.iter_mut().zip(part.data()).for_each(|(a, b)| *a += b);
        }
    }
    pool.extend(dws.into_iter().map(Tensor::into_data));
    pool.extend(cols.into_iter().map(Tensor::into_data));
    pool.extend(wt.map(Tensor::into_data));
}

/// Values of the column matrix per forward tile (1 MiB of f32, half of
/// one core's 2 MiB L2 on this machine kind): the unfolded input of a tile is multiplied
/// while it is still in cache, and the tile's product is large enough for
/// the matrix kernel (a 256 KiB tile, one output row at ResNet18's widths,
/// was measured slower).
const COL_TILE: usize = 1 << 18;

/// Whether a convolution runs image by image (large outputs, where one
/// product per image is efficient and needs no reordering) or as one
/// product over the batch (small outputs).
fn per_image(win: &Window) -> bool {
    win.n == 1 || win.l() >= 256
}

/// A tensor in a pooled buffer: one of exactly the size when there is one,
/// else the smallest that is large enough but not more than twice the
/// size (a small request must not take a large buffer that a later large
/// request of the same step needs), else a new one.
fn alloc(pool: &mut Pool, shape: &[usize], fill: f32) -> Tensor {
    let buf = take(pool, shape.iter().product());
    Tensor::from_buffer(shape, buf, fill)
}

/// [`alloc`] without the fill: for outputs that are written entirely.
fn alloc_dirty(pool: &mut Pool, shape: &[usize]) -> Tensor {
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
struct Pool {
    fresh: Vec<Vec<f32>>,
    old: Vec<Vec<f32>>,
}

impl Pool {
    fn push(&mut self, v: Vec<f32>) {
        self.fresh.push(v);
    }
}

impl Extend<Vec<f32>> for Pool {
    fn extend<I: IntoIterator<Item = Vec<f32>>>(&mut self, iter: I) {
        self.fresh.extend(iter);
    }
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
    if !nodes[v.0].grad {
        return None;
    }
    if g[v.0].is_none() {
        g[v.0] = Some(alloc(pool, val(nodes, params, v).shape(), 0.0));
    }
    g[v.0].as_mut().map(Tensor::data_mut)
}

/// Batch-norm numerics.
const BN_EPS: f32 = 1e-5;
const BN_MOMENTUM: f32 = 0.1;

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
        let Graph {
            mut nodes,
            mut pool,
            leaf_grads,
            ..
        } = self;
        pool.extend(leaf_grads.into_iter().map(|(_, t)| t.into_data()));
        for n in nodes.drain(..) {
            if let Val::Own(t) = n.val {
                pool.push(t.into_data());
            }
            match n.op {
                Op::Bn { xhat, inv_std, .. } => {
                    pool.push(xhat.into_data());
                    pool.push(inv_std);
                }
                Op::MaxPool { .. } | Op::Gather { .. } => {}
                _ => {}
            }
        }
        // What the previous graph left and this one never took goes.
        let mut kept = pool.fresh;
        kept.retain(|v| v.capacity() > 0);
        Workspace { pool: kept, nodes }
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

    /// 2-d convolution: `x` `[N, C, H, W]`, `w` `[O, C, kh, kw]`, optional
    /// bias `[O]`; zero padding `pad` on every side.
    ///
    /// # Errors
    /// Shapes that do not fit; the message names both.
    pub fn conv2d(
        &mut self,
        x: Var,
        w: Var,
        b: Option<Var>,
        stride: usize,
        pad: usize,
    ) -> Result<Var, NnError> {
        let xs = self.dims4("conv2d", x)?;
        let ws = self.dims4("conv2d", w)?;
        if ws[1] != xs[1] {
            return Err(NnError::shape(
                "conv2d",
                "input channels differ from the weight's",
                &xs,
                &ws,
            ));
        }
        if let Some(b) = b {
            if self.shape(b) != [ws[0]] {
                return Err(NnError::shape(
                    "conv2d",
                    "bias must be [out channels]",
                    self.shape(b),
                    &ws,
                ));
            }
        }
        let win = Window::new(xs, ws[2], ws[3], stride, pad).ok_or_else(|| {
            NnError::shape(
                "conv2d",
                "kernel larger than the padded input, or stride 0",
                &xs,
                &ws,
            )
        })?;
        let (o, ckk, l, nl) = (ws[0], win.ckk(), win.l(), win.n * win.l());
        let mut y = self.alloc_dirty(&[win.n, o, win.oh, win.ow]);
        let threads = crate::kernel_threads();
        let cols = if win.n == 1 && threads > 1 && win.oh >= 2 {
            // One image on several threads: its output rows in tiles
            // spread over the threads, each tile's product sequential.
            let tile = (COL_TILE / (ckk * win.ow).max(1))
                .clamp(1, win.oh)
                .min(win.oh.div_ceil(threads));
            let mut colbufs: Vec<Tensor> = (0..threads)
                .map(|_| self.alloc_dirty(&[ckk, tile * win.ow]))
                .collect();
            let mut tm = self.alloc_dirty(&[o, l]);
            conv_image_rows_parallel(
                self.value(x).data(),
                self.value(w).data(),
                &win,
                o,
                tile,
                y.data_mut(),
                tm.data_mut(),
                &mut colbufs,
            );
            self.free(tm);
            let mut it = colbufs.into_iter();
            let first = it.next().unwrap_or_default();
            for c in it {
                self.free(c);
            }
            first
        } else if per_image(&win) {
            // One image at a time: the product lands in place.
            let one = Window { n: 1, ..win };
            let chw = xs[1] * xs[2] * xs[3];
            // Output rows in tiles whose columns stay in cache; with
            // threads, groups of images in parallel, each sequential.
            let tile = (COL_TILE / (ckk * win.ow).max(1)).clamp(1, win.oh);
            let tiled = tile < win.oh;
            let groups = crate::image_groups(win.n);
            let per = win.n.div_ceil(groups);
            let mut bufs: Vec<(Tensor, Tensor)> = (0..groups)
                .map(|_| {
                    let c = self.alloc_dirty(&[ckk, tile * win.ow]);
                    let p = if tiled {
                        self.alloc_dirty(&[o, tile * win.ow])
                    } else {
                        Tensor::default()
                    };
                    (c, p)
                })
                .collect();
            {
                let (xd, wv) = (self.value(x).data(), self.value(w).data());
                let run = |gi: usize, yc: &mut [f32], cols: &mut Tensor, part: &mut Tensor| {
                    for (j, yn) in yc.chunks_mut(o * l).enumerate() {
                        let n = gi * per + j;
                        conv_image(
                            &xd[n * chw..][..chw],
                            wv,
                            &one,
                            o,
                            tile,
                            yn,
                            cols.data_mut(),
                            part.data_mut(),
                        );
                    }
                };
                if groups > 1 {
                    use rayon::prelude::*;
                    y.data_mut()
                        .par_chunks_mut(per * o * l)
                        .zip(bufs.par_iter_mut())
                        .enumerate()
                        .for_each(|(gi, (yc, (c, p)))| crate::sequential(|| run(gi, yc, c, p)));
                } else {
                    let (c, p) = &mut bufs[0];
                    run(0, y.data_mut(), c, p);
                }
            }
            let mut bufs = bufs.into_iter();
            let (cols, first_part) = bufs.next().unwrap_or_default();
            if tiled {
                self.free(first_part);
            }
            for (c, p) in bufs {
                self.free(c);
                if tiled {
                    self.free(p);
                }
            }
            cols
        } else {
            // Small images: one product over the batch, then reorder.
            let mut cols = self.alloc_dirty(&[ckk, nl]);
            im2col(self.value(x).data(), &win, cols.data_mut());
            let mut tmp = self.alloc_dirty(&[o, nl]);
            gemm(
                tmp.data_mut(),
                o,
                nl,
                ckk,
                self.value(w).data(),
                false,
                cols.data(),
                false,
                false,
            );
            let (t, yd) = (tmp.data(), y.data_mut());
            for n in 0..win.n {
                for oc in 0..o {
                    yd[(n * o + oc) * l..][..l].copy_from_slice(&t[oc * nl + n * l..][..l]);
                }
            }
            self.free(tmp);
            cols
        };
        self.free(cols);
        if let Some(b) = b {
            let bv = self.value(b).data();
            for (i, plane) in y.data_mut().chunks_mut(l).enumerate() {
                let bo = bv[i % o];
                plane.iter_mut().for_each(|v| *v += bo);
            }
        }
        let grad = self.needs(x) || self.needs(w) || b.is_some_and(|b| self.needs(b));
        Ok(self.push(y, Op::Conv { x, w, b, win }, grad))
    }

    /// Batch norm over the channels of `x` `[N, C, H, W]` with weight and
    /// bias `[C]` and running statistics `running_mean`, `running_var`
    /// (store buffers) and `counter` (`num_batches_tracked`, optional). In
    /// training mode it normalises with the batch statistics (biased
    /// variance) and queues the running update (momentum 0.1, unbiased
    /// variance); in evaluation mode it uses the running statistics.
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn batch_norm(
        &mut self,
        x: Var,
        w: Var,
        b: Var,
        running_mean: ParamId,
        running_var: ParamId,
        counter: Option<ParamId>,
    ) -> Result<Var, NnError> {
        let xs = self.dims4("batch_norm", x)?;
        let c = xs[1];
        for v in [w, b] {
            if self.shape(v) != [c] {
                return Err(NnError::shape(
                    "batch_norm",
                    "weight and bias must be [channels]",
                    self.shape(v),
                    &xs,
                ));
            }
        }
        for id in [running_mean, running_var] {
            if self.params.get(id).shape() != [c] {
                return Err(NnError::shape(
                    "batch_norm",
                    "running statistics must be [channels]",
                    self.params.get(id).shape(),
                    &xs,
                ));
            }
        }
        let (n, hw) = (xs[0], xs[2] * xs[3]);
        let m = n * hw;
        let mut mean = vec![0.0f32; c];
        let mut inv_std = self.alloc(&[c], 0.0).into_data();
        if self.train {
            if m < 2 {
                return Err(NnError::shape(
                    "batch_norm",
                    "training needs more than one value per channel",
                    &xs,
                    &[],
                ));
            }
            let xv = self.value(x).data();
            let mut var = vec![0.0f32; c];
            // Per-plane sums in parallel, reduced per channel in f64; the
            // variance as the mean squared deviation (two passes).
            let sums = plane_sums(xv, hw, |_, p| sum_f64(p, |v| v));
            for ch in 0..c {
                mean[ch] = ((0..n).map(|i| sums[i * c + ch]).sum::<f64>() / m as f64) as f32;
            }
            let mu = &mean;
            let sq = plane_sums(xv, hw, |nc, p| {
                let m = mu[nc % c];
                sum_f64(p, |v| (v - m) * (v - m))
            });
            for ch in 0..c {
                var[ch] = ((0..n).map(|i| sq[i * c + ch]).sum::<f64>() / m as f64) as f32;
                inv_std[ch] = 1.0 / (var[ch] + BN_EPS).sqrt();
            }
            let rm = self.params.get(running_mean).data();
            let rv = self.params.get(running_var).data();
            let unbias = m as f32 / (m as f32 - 1.0);
            let new_m: Vec<f32> = (0..c)
                .map(|i| (1.0 - BN_MOMENTUM) * rm[i] + BN_MOMENTUM * mean[i])
                .collect();
            let new_v: Vec<f32> = (0..c)
                .map(|i| (1.0 - BN_MOMENTUM) * rv[i] + BN_MOMENTUM * var[i] * unbias)
                .collect();
            self.updates.push((running_mean, Tensor::new(&[c], new_m)?));
            self.updates.push((running_var, Tensor::new(&[c], new_v)?));
            if let Some(k) = counter {
                let t = self.params.get(k);
                let next: Vec<f32> = t.data().iter().map(|v| v + 1.0).collect();
                self.updates.push((k, Tensor::new(t.shape(), next)?));
            }
        } else {
            let rm = self.params.get(running_mean).data();
            let rv = self.params.get(running_var).data();
            for ch in 0..c {
                mean[ch] = rm[ch];
                inv_std[ch] = 1.0 / (rv[ch] + BN_EPS).sqrt();
            }
        }
        let mut y = self.alloc_dirty(&xs);
        let grad = self.needs(x) || self.needs(w) || self.needs(b);
        let keep = self.record && grad;
        let mut xhat = if keep {
            self.alloc_dirty(&xs)
        } else {
            Tensor::default()
        };
        {
            let (xv, wv, bv) = (
                self.value(x).data(),
                self.value(w).data(),
                self.value(b).data(),
            );
            let (mean, inv_std) = (&mean, &inv_std);
            let coef = |nc: usize| {
                let ch = nc % c;
                (mean[ch], inv_std[ch], wv[ch], bv[ch])
            };
            if keep {
                for_planes2(y.data_mut(), xhat.data_mut(), hw, |nc, dst, xh| {
                    let (mu, is, wc, bc) = coef(nc);
                    let src = &xv[nc * hw..][..hw];
                    for k in 0..hw {
                        let h = (src[k] - mu) * is;
                        xh[k] = h;
                        dst[k] = h * wc + bc;
                    }
                });
            } else {
                for_planes(y.data_mut(), hw, |nc, dst| {
                    let (mu, is, wc, bc) = coef(nc);
                    let (k1, k0) = (is * wc, bc - mu * is * wc);
                    for (d, &v) in dst.iter_mut().zip(&xv[nc * hw..][..hw]) {
                        *d = v * k1 + k0;
                    }
                });
            }
        }
        let train = self.train;
        Ok(self.push(
            y,
            Op::Bn {
                x,
                w,
                b,
                xhat,
                inv_std,
                train,
            },
            grad,
        ))
    }

    fn unary(&mut self, x: Var, f: impl Fn(f32) -> f32 + Sync + Send, op: Op) -> Var {
        let shape = self.shape(x).to_vec();
        let mut y = self.alloc_dirty(&shape);
        map1(y.data_mut(), self.value(x).data(), f);
        let grad = self.needs(x);
        self.push(y, op, grad)
    }

    /// `max(x, 0)`.
    pub fn relu(&mut self, x: Var) -> Var {
        self.unary(x, |v| v.max(0.0), Op::Relu(x))
    }

    /// Logistic sigmoid.
    pub fn sigmoid(&mut self, x: Var) -> Var {
        self.unary(x, |v| 1.0 / (1.0 + (-v).exp()), Op::Sigmoid(x))
    }

    /// Hyperbolic tangent.
    pub fn tanh(&mut self, x: Var) -> Var {
        self.unary(x, f32::tanh, Op::Tanh(x))
    }

    /// `exp(x)`.
    pub fn exp(&mut self, x: Var) -> Var {
        self.unary(x, f32::exp, Op::Exp(x))
    }

    /// `k * x`.
    pub fn scale(&mut self, x: Var, k: f32) -> Var {
        self.unary(x, |v| k * v, Op::Scale(x, k))
    }

    /// `x + c`.
    pub fn offset(&mut self, x: Var, c: f32) -> Var {
        self.unary(x, |v| v + c, Op::Offset(x))
    }

    /// `x` clamped to `[lo, hi]` (gradient passes where `lo <= x <= hi`).
    pub fn clamp(&mut self, x: Var, lo: f32, hi: f32) -> Var {
        self.unary(x, |v| v.clamp(lo, hi), Op::Clamp { x, lo, hi })
    }

    /// Max pooling, kernel `k`, stride `s`, padding `p` (padding never wins).
    ///
    /// # Errors
    /// Not NCHW, or the kernel does not fit.
    pub fn max_pool2d(&mut self, x: Var, k: usize, s: usize, p: usize) -> Result<Var, NnError> {
        let xs = self.dims4("max_pool2d", x)?;
        let win = Window::new(xs, k, k, s, p)
            .filter(|_| 2 * p <= k)
            .ok_or_else(|| {
                NnError::shape(
                    "max_pool2d",
                    format!("kernel {k}, stride {s}, padding {p} do not fit"),
                    &xs,
                    &[],
                )
            })?;
        let mut y = self.alloc_dirty(&[xs[0], xs[1], win.oh, win.ow]);
        let mut arg = vec![0u32; y.numel()];
        max_pool(self.value(x).data(), &win, y.data_mut(), &mut arg);
        let grad = self.needs(x);
        Ok(self.push(y, Op::MaxPool { x, arg }, grad))
    }

    /// Adaptive average pooling to `oh x ow` (PyTorch's bins).
    ///
    /// # Errors
    /// Not NCHW, or an output size of 0.
    pub fn adaptive_avg_pool2d(&mut self, x: Var, oh: usize, ow: usize) -> Result<Var, NnError> {
        let [n, c, h, w] = self.dims4("adaptive_avg_pool2d", x)?;
        if oh == 0 || ow == 0 || h == 0 || w == 0 {
            return Err(NnError::shape(
                "adaptive_avg_pool2d",
                "empty input or output",
                &[n, c, h, w],
                &[oh, ow],
            ));
        }
        let mut y = self.alloc_dirty(&[n, c, oh, ow]);
        {
            let xv = self.value(x).data();
            let yd = y.data_mut();
            for nc in 0..n * c {
                let plane = &xv[nc * h * w..][..h * w];
                for i in 0..oh {
                    let (r0, r1) = adaptive_bin(i, oh, h);
                    for j in 0..ow {
                        let (c0, c1) = adaptive_bin(j, ow, w);
                        let mut s = 0.0f32;
                        for r in r0..r1 {
                            s += plane[r * w + c0..r * w + c1].iter().sum::<f32>();
                        }
                        yd[nc * oh * ow + i * ow + j] = s / ((r1 - r0) * (c1 - c0)) as f32;
                    }
                }
            }
        }
        let grad = self.needs(x);
        Ok(self.push(y, Op::AvgPool { x, oh, ow }, grad))
    }

    /// `x w^T + b`: `x` `[N, in]`, `w` `[out, in]`, `b` `[out]`.
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Result<Var, NnError> {
        let (xs, ws) = (self.shape(x).to_vec(), self.shape(w).to_vec());
        let (&[n, i], &[o, wi]) = (xs.as_slice(), ws.as_slice()) else {
            return Err(NnError::shape(
                "linear",
                "input [N, in] and weight [out, in] expected",
                &xs,
                &ws,
            ));
        };
        if i != wi {
            return Err(NnError::shape(
                "linear",
                "input features differ from the weight's",
                &xs,
                &ws,
            ));
        }
        if let Some(b) = b {
            if self.shape(b) != [o] {
                return Err(NnError::shape(
                    "linear",
                    "bias must be [out]",
                    self.shape(b),
                    &ws,
                ));
            }
        }
        let mut y = self.alloc_dirty(&[n, o]);
        gemm(
            y.data_mut(),
            n,
            o,
            i,
            self.value(x).data(),
            false,
            self.value(w).data(),
            true,
            false,
        );
        if let Some(b) = b {
            let bv = self.value(b).data();
            for row in y.data_mut().chunks_mut(o) {
                row.iter_mut().zip(bv).for_each(|(v, b)| *v += b);
            }
        }
        let grad = self.needs(x) || self.needs(w) || b.is_some_and(|b| self.needs(b));
        Ok(self.push(y, Op::Linear { x, w, b }, grad))
    }

    fn binary(
        &mut self,
        op_name: &'static str,
        a: Var,
        b: Var,
        f: impl Fn(f32, f32) -> f32 + Sync + Send,
        op: Op,
    ) -> Result<Var, NnError> {
        self.same_shape(op_name, a, b)?;
        let shape = self.shape(a).to_vec();
        let mut y = self.alloc_dirty(&shape);
        map2(y.data_mut(), self.value(a).data(), self.value(b).data(), f);
        let grad = self.needs(a) || self.needs(b);
        Ok(self.push(y, op, grad))
    }

    /// `a + b` (same shapes).
    ///
    /// # Errors
    /// Different shapes.
    pub fn add(&mut self, a: Var, b: Var) -> Result<Var, NnError> {
        self.binary("add", a, b, |p, q| p + q, Op::Add(a, b))
    }

    /// `a - b` (same shapes).
    ///
    /// # Errors
    /// Different shapes.
    pub fn sub(&mut self, a: Var, b: Var) -> Result<Var, NnError> {
        self.binary("sub", a, b, |p, q| p - q, Op::Sub(a, b))
    }

    /// `a * b` elementwise (same shapes).
    ///
    /// # Errors
    /// Different shapes.
    pub fn mul(&mut self, a: Var, b: Var) -> Result<Var, NnError> {
        self.binary("mul", a, b, |p, q| p * q, Op::Mul(a, b))
    }

    /// Elementwise minimum (same shapes; the gradient goes to the smaller,
    /// to `a` on ties).
    ///
    /// # Errors
    /// Different shapes.
    pub fn minimum(&mut self, a: Var, b: Var) -> Result<Var, NnError> {
        self.binary("minimum", a, b, f32::min, Op::Minimum(a, b))
    }

    /// Concatenation along dimension 1 (`[N, d_i, ...]`, the other
    /// dimensions equal).
    ///
    /// # Errors
    /// No parts, or shapes that differ outside dimension 1.
    pub fn concat(&mut self, parts: &[Var]) -> Result<Var, NnError> {
        let Some(&first) = parts.first() else {
            return Err(NnError::Graph("concat of nothing".into()));
        };
        let s0 = self.shape(first).to_vec();
        if s0.len() < 2 {
            return Err(NnError::shape(
                "concat",
                "parts need at least 2 dimensions",
                &s0,
                &[],
            ));
        }
        let mut d = 0;
        for &p in parts {
            let s = self.shape(p);
            if s.len() != s0.len() || s[0] != s0[0] || s[2..] != s0[2..] {
                return Err(NnError::shape(
                    "concat",
                    "parts differ outside dimension 1",
                    &s0,
                    s,
                ));
            }
            d += s[1];
        }
        let mut shape = s0.clone();
        shape[1] = d;
        let outer = s0[0];
        let mut y = self.alloc_dirty(&shape);
        let row: usize = y.numel() / outer.max(1);
        let mut at = 0;
        for &p in parts {
            let inner = self.value(p).numel() / outer.max(1);
            let (pv, yd) = (self.value(p).data(), y.data_mut());
            for n in 0..outer {
                yd[n * row + at..][..inner].copy_from_slice(&pv[n * inner..][..inner]);
            }
            at += inner;
        }
        let grad = parts.iter().any(|&p| self.needs(p));
        Ok(self.push(
            y,
            Op::Concat {
                parts: parts.to_vec(),
                outer,
            },
            grad,
        ))
    }

    /// The same values under `shape`.
    ///
    /// # Errors
    /// Element counts differ.
    pub fn reshape(&mut self, x: Var, shape: &[usize]) -> Result<Var, NnError> {
        if shape.iter().product::<usize>() != self.value(x).numel() {
            return Err(NnError::shape(
                "reshape",
                "element counts differ",
                self.shape(x),
                shape,
            ));
        }
        let mut y = self.alloc_dirty(shape);
        y.data_mut().copy_from_slice(self.value(x).data());
        let grad = self.needs(x);
        Ok(self.push(y, Op::Reshape(x), grad))
    }

    /// `[N, ...]` to `[N, rest]`.
    ///
    /// # Errors
    /// A scalar input.
    pub fn flatten(&mut self, x: Var) -> Result<Var, NnError> {
        let s = self.shape(x).to_vec();
        let Some(&n) = s.first() else {
            return Err(NnError::shape(
                "flatten",
                "cannot flatten a scalar",
                &s,
                &[],
            ));
        };
        self.reshape(x, &[n, s[1..].iter().product()])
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

    /// Softmax over the last dimension.
    ///
    /// # Errors
    /// A scalar or empty input.
    pub fn softmax(&mut self, x: Var) -> Result<Var, NnError> {
        self.softmax_impl(x, false)
    }

    /// Log-softmax over the last dimension.
    ///
    /// # Errors
    /// A scalar or empty input.
    pub fn log_softmax(&mut self, x: Var) -> Result<Var, NnError> {
        self.softmax_impl(x, true)
    }

    fn softmax_impl(&mut self, x: Var, log: bool) -> Result<Var, NnError> {
        let k = self.last_dim(if log { "log_softmax" } else { "softmax" }, x)?;
        let shape = self.shape(x).to_vec();
        let mut y = self.alloc_dirty(&shape);
        for (src, dst) in self
            .value(x)
            .data()
            .chunks(k)
            .zip(y.data_mut().chunks_mut(k))
        {
            let m = src.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            let s: f32 = src.iter().map(|&v| (v - m).exp()).sum();
            if log {
                let ls = s.ln();
                dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v - m - ls);
            } else {
                dst.iter_mut()
                    .zip(src)
                    .for_each(|(d, &v)| *d = (v - m).exp() / s);
            }
        }
        let grad = self.needs(x);
        let op = if log {
            Op::LogSoftmax(x)
        } else {
            Op::Softmax(x)
        };
        Ok(self.push(y, op, grad))
    }

    /// Picks `x[n, idx[n]]` from `x` `[N, K]`.
    ///
    /// # Errors
    /// Not 2-d, wrong index count or an index out of range.
    pub fn gather(&mut self, x: Var, idx: &[usize]) -> Result<Var, NnError> {
        let s = self.shape(x).to_vec();
        let &[n, k] = s.as_slice() else {
            return Err(NnError::shape(
                "gather",
                "expected [N, K]",
                &s,
                &[idx.len()],
            ));
        };
        if idx.len() != n || idx.iter().any(|&i| i >= k) {
            return Err(NnError::shape(
                "gather",
                "one index below K per row expected",
                &s,
                &[idx.len()],
            ));
        }
        let mut y = self.alloc_dirty(&[n]);
        let xv = self.value(x).data();
        for (r, (o, &i)) in y.data_mut().iter_mut().zip(idx).enumerate() {
            *o = xv[r * k + i];
        }
        let grad = self.needs(x);
        Ok(self.push(
            y,
            Op::Gather {
                x,
                idx: idx.to_vec(),
            },
            grad,
        ))
    }

    /// Sum over the last dimension.
    ///
    /// # Errors
    /// A scalar or empty input.
    pub fn sum_last(&mut self, x: Var) -> Result<Var, NnError> {
        let k = self.last_dim("sum_last", x)?;
        let s = self.shape(x).to_vec();
        let mut y = self.alloc_dirty(&s[..s.len() - 1]);
        for (o, src) in y.data_mut().iter_mut().zip(self.value(x).data().chunks(k)) {
            *o = src.iter().sum();
        }
        let grad = self.needs(x);
        Ok(self.push(y, Op::SumLast(x), grad))
    }

    /// Repeats `x` `[D]` as the `n` rows of `[n, D]`.
    ///
    /// # Errors
    /// `x` is not 1-d.
    pub fn broadcast_rows(&mut self, x: Var, n: usize) -> Result<Var, NnError> {
        let &[d] = self.shape(x) else {
            return Err(NnError::shape(
                "broadcast_rows",
                "expected a 1-d input",
                self.shape(x),
                &[n],
            ));
        };
        let mut y = self.alloc_dirty(&[n, d]);
        let xv = self.value(x).data();
        for row in y.data_mut().chunks_mut(d.max(1)) {
            row.copy_from_slice(xv);
        }
        let grad = self.needs(x);
        Ok(self.push(y, Op::BroadcastRows { x }, grad))
    }

    /// Sum of all elements (a scalar).
    pub fn sum(&mut self, x: Var) -> Var {
        let s: f32 = self.value(x).data().iter().sum();
        let mut y = self.alloc_dirty(&[]);
        y.data_mut()[0] = s;
        let grad = self.needs(x);
        self.push(y, Op::Sum(x), grad)
    }

    /// Mean of all elements (a scalar).
    pub fn mean(&mut self, x: Var) -> Var {
        let n = self.value(x).numel().max(1) as f32;
        let s: f32 = self.value(x).data().iter().sum();
        let mut y = self.alloc_dirty(&[]);
        y.data_mut()[0] = s / n;
        let grad = self.needs(x);
        self.push(y, Op::Mean(x), grad)
    }

    /// Mean squared error `mean((a - b)^2)`.
    ///
    /// # Errors
    /// Different shapes.
    pub fn mse(&mut self, a: Var, b: Var) -> Result<Var, NnError> {
        self.same_shape("mse", a, b)?;
        let n = self.value(a).numel().max(1) as f32;
        let s: f32 = self
            .value(a)
            .data()
            .iter()
            .zip(self.value(b).data())
            .map(|(p, q)| (p - q) * (p - q))
            .sum();
        let mut y = self.alloc_dirty(&[]);
        y.data_mut()[0] = s / n;
        let grad = self.needs(a) || self.needs(b);
        Ok(self.push(y, Op::Mse(a, b), grad))
    }

    /// Huber loss with threshold `delta`, mean over elements (PyTorch's
    /// `HuberLoss`).
    ///
    /// # Errors
    /// Different shapes.
    pub fn huber(&mut self, a: Var, b: Var, delta: f32) -> Result<Var, NnError> {
        self.same_shape("huber", a, b)?;
        let n = self.value(a).numel().max(1) as f32;
        let s: f32 = self
            .value(a)
            .data()
            .iter()
            .zip(self.value(b).data())
            .map(|(p, q)| {
                let d = (p - q).abs();
                if d < delta {
                    0.5 * d * d
                } else {
                    delta * (d - 0.5 * delta)
                }
            })
            .sum();
        let mut y = self.alloc_dirty(&[]);
        y.data_mut()[0] = s / n;
        let grad = self.needs(a) || self.needs(b);
        Ok(self.push(y, Op::Huber { a, b, delta }, grad))
    }

    /// Elementwise log-density of `x` under `N(mean, exp(log_std)^2)` (same
    /// shapes).
    ///
    /// # Errors
    /// Different shapes.
    pub fn gaussian_log_prob(&mut self, mean: Var, log_std: Var, x: Var) -> Result<Var, NnError> {
        self.same_shape("gaussian_log_prob", mean, log_std)?;
        self.same_shape("gaussian_log_prob", mean, x)?;
        let half_ln_tau = 0.5 * std::f32::consts::TAU.ln();
        let shape = self.shape(mean).to_vec();
        let mut y = self.alloc_dirty(&shape);
        {
            let (m, ls, xv) = (
                self.value(mean).data(),
                self.value(log_std).data(),
                self.value(x).data(),
            );
            for (i, o) in y.data_mut().iter_mut().enumerate() {
                let z = (xv[i] - m[i]) * (-ls[i]).exp();
                *o = -0.5 * z * z - ls[i] - half_ln_tau;
            }
        }
        let grad = self.needs(mean) || self.needs(log_std) || self.needs(x);
        Ok(self.push(y, Op::GaussLogProb { mean, log_std, x }, grad))
    }

    /// Elementwise entropy of `N(., exp(log_std)^2)`: `0.5 + 0.5 ln(2 pi) +
    /// log_std`.
    pub fn gaussian_entropy(&mut self, log_std: Var) -> Var {
        self.offset(log_std, 0.5 + 0.5 * std::f32::consts::TAU.ln())
    }

    /// Log-probability of category `idx[n]` under the logits `[N, K]`.
    ///
    /// # Errors
    /// As [`Graph::gather`].
    pub fn categorical_log_prob(&mut self, logits: Var, idx: &[usize]) -> Result<Var, NnError> {
        let lp = self.log_softmax(logits)?;
        self.gather(lp, idx)
    }

    /// Entropy of the categorical distributions with logits `[N, K]`, `[N]`.
    ///
    /// # Errors
    /// A scalar or empty input.
    pub fn categorical_entropy(&mut self, logits: Var) -> Result<Var, NnError> {
        let lp = self.log_softmax(logits)?;
        let p = self.softmax(logits)?;
        let plp = self.mul(p, lp)?;
        let s = self.sum_last(plp)?;
        Ok(self.scale(s, -1.0))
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
            self.backprop(i, &gy, &mut g, grads)?;
            self.free(gy);
        }
        for t in g.into_iter().flatten() {
            self.free(t);
        }
        Ok(())
    }

    #[allow(clippy::too_many_lines)]
    fn backprop(
        &mut self,
        i: usize,
        gy: &Tensor,
        g: &mut [Option<Tensor>],
        grads: &mut Grads,
    ) -> Result<(), NnError> {
        // Take the op out while its inputs' gradients are written; put back after.
        let op = std::mem::replace(&mut self.nodes[i].op, Op::Leaf);
        let gyd = gy.data();
        let (nodes, params, pool) = (&self.nodes, self.params, &mut self.pool);
        let v = |x: Var| val(nodes, params, x);
        let needs = |x: Var| nodes[x.0].grad;
        let last = |x: Var| v(x).shape().last().copied().unwrap_or(1).max(1);
        match &op {
            Op::Leaf => {}
            Op::Param(id) => {
                let slot = grads.slot(*id, gy.shape());
                slot.data_mut()
                    .iter_mut()
                    .zip(gyd)
                    .for_each(|(a, b)| *a += b);
            }
            Op::Conv { x, w, b, win } => {
                let (o, ckk, l, nl) = (v(*w).shape()[0], win.ckk(), win.l(), win.n * win.l());
                if let Some(b) = b {
                    if let Some(db) = slot(nodes, params, pool, g, *b) {
                        for (p, plane) in gyd.chunks(l).enumerate() {
                            db[p % o] += plane.iter().sum::<f32>();
                        }
                    }
                }
                if per_image(win) {
                    conv_backward_per_image(nodes, params, pool, g, gyd, *x, *w, win, o);
                } else {
                    // dY as [O, N L].
                    let mut t = alloc_dirty(pool, &[o, nl]);
                    let td = t.data_mut();
                    for n in 0..win.n {
                        for oc in 0..o {
                            td[oc * nl + n * l..][..l]
                                .copy_from_slice(&gyd[(n * o + oc) * l..][..l]);
                        }
                    }
                    let dy = t.data();
                    let mut cols = alloc_dirty(pool, &[ckk, nl]);
                    if needs(*w) {
                        im2col(v(*x).data(), win, cols.data_mut());
                        if let Some(dw) = slot(nodes, params, pool, g, *w) {
                            gemm(dw, o, ckk, nl, dy, false, cols.data(), true, true);
                        }
                    }
                    if needs(*x) {
                        gemm(
                            cols.data_mut(),
                            ckk,
                            nl,
                            o,
                            v(*w).data(),
                            true,
                            dy,
                            false,
                            false,
                        );
                        if let Some(dx) = slot(nodes, params, pool, g, *x) {
                            col2im_add(cols.data(), win, dx);
                        }
                    }
                    pool.push(cols.into_data());
                    pool.push(t.into_data());
                }
            }
            Op::Bn {
                x,
                w,
                b,
                xhat,
                inv_std,
                train,
            } => {
                let xs = v(*x).shape().to_vec();
                let (n, c, hw) = (xs[0], xs[1], xs[2] * xs[3]);
                let m = (n * hw) as f32;
                let xh = xhat.data();
                let pg = plane_sums(gyd, hw, |_, p| sum_f64(p, |v| v));
                let pgx = plane_sums(gyd, hw, |nc, p| {
                    let h = &xh[nc * hw..][..hw];
                    let mut t = 0.0f64;
                    for (pb, hb) in p.chunks(256).zip(h.chunks(256)) {
                        t += f64::from(pb.iter().zip(hb).map(|(a, b)| a * b).sum::<f32>());
                    }
                    t
                });
                let per_channel = |s: &[f64]| -> Vec<f32> {
                    (0..c)
                        .map(|ch| (0..n).map(|i| s[i * c + ch]).sum::<f64>() as f32)
                        .collect()
                };
                let (sg, sgx) = (per_channel(&pg), per_channel(&pgx));
                if let Some(db) = slot(nodes, params, pool, g, *b) {
                    db.iter_mut().zip(&sg).for_each(|(d, s)| *d += s);
                }
                if let Some(dw) = slot(nodes, params, pool, g, *w) {
                    dw.iter_mut().zip(&sgx).for_each(|(d, s)| *d += s);
                }
                if needs(*x) {
                    let wv = v(*w).data();
                    let train = *train;
                    if let Some(dx) = slot(nodes, params, pool, g, *x) {
                        for_planes(dx, hw, |nc, ds| {
                            let ch = nc % c;
                            let k = wv[ch] * inv_std[ch];
                            let (gs, hs) = (&gyd[nc * hw..][..hw], &xh[nc * hw..][..hw]);
                            if train {
                                let (a, bb) = (sg[ch] / m, sgx[ch] / m);
                                for j in 0..hw {
                                    ds[j] += k * (gs[j] - a - hs[j] * bb);
                                }
                            } else {
                                for j in 0..hw {
                                    ds[j] += k * gs[j];
                                }
                            }
                        });
                    }
                }
            }
            Op::Relu(x) => {
                let y = v(Var(i)).data();
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    acc2(dx, gyd, y, |gv, yv| if yv > 0.0 { gv } else { 0.0 });
                }
            }
            Op::Sigmoid(x) | Op::Tanh(x) | Op::Exp(x) => {
                let y = v(Var(i)).data();
                let kind = match &op {
                    Op::Sigmoid(_) => 0,
                    Op::Tanh(_) => 1,
                    _ => 2,
                };
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for ((d, &gv), &yv) in dx.iter_mut().zip(gyd).zip(y) {
                        *d += gv
                            * match kind {
                                0 => yv * (1.0 - yv),
                                1 => 1.0 - yv * yv,
                                _ => yv,
                            };
                    }
                }
            }
            Op::Scale(x, k) => {
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    dx.iter_mut().zip(gyd).for_each(|(d, &gv)| *d += k * gv);
                }
            }
            Op::Offset(x) | Op::Reshape(x) => {
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    dx.iter_mut().zip(gyd).for_each(|(d, &gv)| *d += gv);
                }
            }
            Op::Clamp { x, lo, hi } => {
                let xv = v(*x).data();
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for ((d, &gv), &v) in dx.iter_mut().zip(gyd).zip(xv) {
                        if v >= *lo && v <= *hi {
                            *d += gv;
                        }
                    }
                }
            }
            Op::MaxPool { x, arg } => {
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for (&a, &gv) in arg.iter().zip(gyd) {
                        if a != u32::MAX {
                            dx[a as usize] += gv;
                        }
                    }
                }
            }
            Op::AvgPool { x, oh, ow } => {
                let s = v(*x).shape().to_vec();
                let (nc, h, w) = (s[0] * s[1], s[2], s[3]);
                let (oh, ow) = (*oh, *ow);
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for p in 0..nc {
                        for i in 0..oh {
                            let (r0, r1) = adaptive_bin(i, oh, h);
                            for j in 0..ow {
                                let (c0, c1) = adaptive_bin(j, ow, w);
                                let v =
                                    gyd[p * oh * ow + i * ow + j] / ((r1 - r0) * (c1 - c0)) as f32;
                                for r in r0..r1 {
                                    dx[p * h * w + r * w + c0..p * h * w + r * w + c1]
                                        .iter_mut()
                                        .for_each(|d| *d += v);
                                }
                            }
                        }
                    }
                }
            }
            Op::Linear { x, w, b } => {
                let (n, i_) = (v(*x).shape()[0], v(*x).shape()[1]);
                let o = v(*w).shape()[0];
                if let Some(b) = b {
                    if let Some(db) = slot(nodes, params, pool, g, *b) {
                        for row in gyd.chunks(o) {
                            db.iter_mut().zip(row).for_each(|(d, v)| *d += v);
                        }
                    }
                }
                if needs(*x) {
                    // dx += gy w
                    let mut tmp = alloc_dirty(pool, &[n, i_]);
                    gemm(
                        tmp.data_mut(),
                        n,
                        i_,
                        o,
                        gyd,
                        false,
                        v(*w).data(),
                        false,
                        false,
                    );
                    if let Some(dx) = slot(nodes, params, pool, g, *x) {
                        dx.iter_mut().zip(tmp.data()).for_each(|(d, v)| *d += v);
                    }
                    pool.push(tmp.into_data());
                }
                if needs(*w) {
                    let mut tmp = alloc_dirty(pool, &[o, i_]);
                    gemm(
                        tmp.data_mut(),
                        o,
                        i_,
                        n,
                        gyd,
                        true,
                        v(*x).data(),
                        false,
                        false,
                    );
                    if let Some(dw) = slot(nodes, params, pool, g, *w) {
                        dw.iter_mut().zip(tmp.data()).for_each(|(d, v)| *d += v);
                    }
                    pool.push(tmp.into_data());
                }
            }
            Op::Add(a, b) | Op::Sub(a, b) => {
                let sign = if matches!(op, Op::Sub(..)) { -1.0 } else { 1.0 };
                if let Some(da) = slot(nodes, params, pool, g, *a) {
                    acc2(da, gyd, gyd, |gv, _| gv);
                }
                if let Some(db) = slot(nodes, params, pool, g, *b) {
                    acc2(db, gyd, gyd, move |gv, _| sign * gv);
                }
            }
            Op::Mul(a, b) => {
                let (av, bv) = (v(*a).data(), v(*b).data());
                if let Some(da) = slot(nodes, params, pool, g, *a) {
                    for ((d, &gv), &q) in da.iter_mut().zip(gyd).zip(bv) {
                        *d += gv * q;
                    }
                }
                if let Some(db) = slot(nodes, params, pool, g, *b) {
                    for ((d, &gv), &p) in db.iter_mut().zip(gyd).zip(av) {
                        *d += gv * p;
                    }
                }
            }
            Op::Minimum(a, b) => {
                let (av, bv) = (v(*a).data(), v(*b).data());
                if let Some(da) = slot(nodes, params, pool, g, *a) {
                    for (k, d) in da.iter_mut().enumerate() {
                        if av[k] <= bv[k] {
                            *d += gyd[k];
                        }
                    }
                }
                if let Some(db) = slot(nodes, params, pool, g, *b) {
                    for (k, d) in db.iter_mut().enumerate() {
                        if av[k] > bv[k] {
                            *d += gyd[k];
                        }
                    }
                }
            }
            Op::Concat { parts, outer } => {
                let row = gy.numel() / (*outer).max(1);
                let mut at = 0;
                for &p in parts {
                    let inner = v(p).numel() / (*outer).max(1);
                    if let Some(dp) = slot(nodes, params, pool, g, p) {
                        for n in 0..*outer {
                            dp[n * inner..][..inner]
                                .iter_mut()
                                .zip(&gyd[n * row + at..][..inner])
                                .for_each(|(d, v)| *d += v);
                        }
                    }
                    at += inner;
                }
            }
            Op::Softmax(x) | Op::LogSoftmax(x) => {
                let log = matches!(op, Op::LogSoftmax(_));
                let k = last(*x);
                let y = v(Var(i)).data();
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for ((ds, gs), ys) in dx.chunks_mut(k).zip(gyd.chunks(k)).zip(y.chunks(k)) {
                        if log {
                            let sg: f32 = gs.iter().sum();
                            for j in 0..k {
                                ds[j] += gs[j] - ys[j].exp() * sg;
                            }
                        } else {
                            let dot: f32 = gs.iter().zip(ys).map(|(a, b)| a * b).sum();
                            for j in 0..k {
                                ds[j] += ys[j] * (gs[j] - dot);
                            }
                        }
                    }
                }
            }
            Op::Gather { x, idx } => {
                let k = v(*x).shape()[1];
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for (r, (&j, &gv)) in idx.iter().zip(gyd).enumerate() {
                        dx[r * k + j] += gv;
                    }
                }
            }
            Op::SumLast(x) => {
                let k = last(*x);
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for (ds, &gv) in dx.chunks_mut(k).zip(gyd) {
                        ds.iter_mut().for_each(|d| *d += gv);
                    }
                }
            }
            Op::BroadcastRows { x } => {
                let d = v(*x).shape()[0];
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for row in gyd.chunks(d.max(1)) {
                        dx.iter_mut().zip(row).for_each(|(a, b)| *a += b);
                    }
                }
            }
            Op::Sum(x) | Op::Mean(x) => {
                let n = v(*x).numel().max(1) as f32;
                let v = if matches!(op, Op::Mean(_)) {
                    gyd[0] / n
                } else {
                    gyd[0]
                };
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    dx.iter_mut().for_each(|d| *d += v);
                }
            }
            Op::Mse(a, b) | Op::Huber { a, b, .. } => {
                let delta = match &op {
                    Op::Huber { delta, .. } => Some(*delta),
                    _ => None,
                };
                let (av, bv) = (v(*a).data(), v(*b).data());
                let n = av.len().max(1) as f32;
                let dd: Vec<f32> = av
                    .iter()
                    .zip(bv)
                    .map(|(p, q)| {
                        let d = p - q;
                        gyd[0] / n
                            * match delta {
                                None => 2.0 * d,
                                Some(t) if d.abs() < t => d,
                                Some(t) => t * d.signum(),
                            }
                    })
                    .collect();
                if let Some(da) = slot(nodes, params, pool, g, *a) {
                    da.iter_mut().zip(&dd).for_each(|(x, v)| *x += v);
                }
                if let Some(db) = slot(nodes, params, pool, g, *b) {
                    db.iter_mut().zip(&dd).for_each(|(x, v)| *x -= v);
                }
            }
            Op::GaussLogProb { mean, log_std, x } => {
                let (m, ls, xv) = (v(*mean).data(), v(*log_std).data(), v(*x).data());
                let z: Vec<(f32, f32)> = (0..m.len())
                    .map(|k| {
                        let inv = (-ls[k]).exp();
                        ((xv[k] - m[k]) * inv, inv)
                    })
                    .collect();
                if let Some(dm) = slot(nodes, params, pool, g, *mean) {
                    for (k, d) in dm.iter_mut().enumerate() {
                        *d += gyd[k] * z[k].0 * z[k].1;
                    }
                }
                if let Some(dl) = slot(nodes, params, pool, g, *log_std) {
                    for (k, d) in dl.iter_mut().enumerate() {
                        *d += gyd[k] * (z[k].0 * z[k].0 - 1.0);
                    }
                }
                if let Some(dx) = slot(nodes, params, pool, g, *x) {
                    for (k, d) in dx.iter_mut().enumerate() {
                        *d -= gyd[k] * z[k].0 * z[k].1;
                    }
                }
            }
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
