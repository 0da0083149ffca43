//! Batch norm over channels, in training mode (batch statistics, queued
//! running updates) and evaluation mode, and its backward.

use super::conv::ConvBn;
use super::*;

/// Batch-norm numerics.
const BN_EPS: f32 = 1e-5;

/// A batch norm's inputs, as [`Graph::batch_norm`] takes them, for
/// [`Graph::conv2d_batch_norm`] (in a [`ConvBn`]).
#[derive(Clone, Copy, Debug)]
pub struct BnInputs {
    /// Scale, `[C]`.
    pub weight: Var,
    /// Shift, `[C]`.
    pub bias: Var,
    /// Running mean buffer.
    pub running_mean: ParamId,
    /// Running variance buffer.
    pub running_var: ParamId,
    /// `num_batches_tracked`, when kept.
    pub counter: Option<ParamId>,
}

/// `1 / sqrt(var + eps)` of evaluation mode.
fn eval_inv_std(var: f32) -> f32 {
    1.0 / (var + BN_EPS).sqrt()
}

/// Batch norm of one channel folded to `(k1, k0)`, `y = x k1 + k0`, from
/// its mean, `1 / std`, weight and bias.
fn folded(mu: f32, is: f32, wc: f32, bc: f32) -> (f32, f32) {
    (is * wc, bc - mu * is * wc)
}

/// Batch norm's folded affine per channel (then a ReLU, with `relu`), as
/// a convolution applies it to its output ([`Graph::conv2d_batch_norm`]).
#[derive(Debug)]
pub(super) struct Folded {
    k1: Vec<f32>,
    k0: Vec<f32>,
    relu: bool,
}

impl Folded {
    /// Applies channel `c`'s affine (and the ReLU) to `vals` in place,
    /// with batch norm's operations (`max(v k1 + k0, 0)`).
    pub(super) fn apply(&self, c: usize, vals: &mut [f32]) {
        let (k1, k0) = (self.k1[c], self.k0[c]);
        if self.relu {
            vals.iter_mut().for_each(|v| *v = relu_value(*v * k1 + k0));
        } else {
            vals.iter_mut().for_each(|v| *v = *v * k1 + k0);
        }
    }

    /// [`Folded::apply`] to every `l`-value channel plane of `y`
    /// (`[.., C, l]`).
    pub(super) fn planes(&self, y: &mut [f32], l: usize) {
        let c = self.k1.len();
        for_planes(y, l, |i, p| self.apply(i % c, p));
    }
}

impl<'p> Graph<'p> {
    /// Batch norm over the channels of `x` `[N, C, H, W]` with weight and
    /// bias `[C]` and running statistics `running_mean`, `running_var`
    /// (store buffers) and `counter` (`num_batches_tracked`, optional). In
    /// training mode it normalises with the batch statistics (biased
    /// variance) and queues the running update (momentum 0.1 unless
    /// [`Graph::set_bn_momentum`] says otherwise, unbiased variance); in evaluation mode it uses the running statistics.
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
        self.batch_norm_then(x, w, b, [running_mean, running_var], counter, false)
    }

    /// [`Graph::batch_norm`] followed by [`Graph::relu`], with the same
    /// values. Where no gradient flows back through it (a graph that does
    /// not record, or inputs that need none), both are one pass over the
    /// planes, `max(x k1 + k0, 0)`, and one output; otherwise they are the
    /// two ops.
    ///
    /// # Errors
    /// As [`Graph::batch_norm`].
    pub fn batch_norm_relu(
        &mut self,
        x: Var,
        w: Var,
        b: Var,
        running_mean: ParamId,
        running_var: ParamId,
        counter: Option<ParamId>,
    ) -> Result<Var, NnError> {
        self.batch_norm_then(x, w, b, [running_mean, running_var], counter, true)
    }

    /// [`Graph::conv2d`] followed by [`Graph::batch_norm`] (and with
    /// `relu`, by [`Graph::relu`]), with the same values. In evaluation
    /// mode, where no gradient flows back through them, the convolution
    /// applies batch norm's affine and the ReLU to its output as it stores
    /// each block of it, while the block is in cache: one output, and no
    /// pass of its own. Otherwise these are the two (or three) ops.
    ///
    /// # Errors
    /// As [`Graph::conv2d`] and [`Graph::batch_norm`].
    pub fn conv2d_batch_norm(&mut self, x: Var, layer: ConvBn) -> Result<Var, NnError> {
        let ConvBn {
            weight: w,
            bias: b,
            stride,
            pad,
            bn,
            relu,
        } = layer;
        let stats = [bn.running_mean, bn.running_var];
        if !self.folds_bn([x, w, bn.weight, bn.bias].into_iter().chain(b)) {
            let y = self.conv2d(x, w, b, stride, pad)?;
            let (bw, bb) = (bn.weight, bn.bias);
            return self.batch_norm_then(y, bw, bb, stats, bn.counter, relu);
        }
        let c = self.dims4("conv2d", w)?[0];
        let after = self.folded_bn(&bn, c, relu)?;
        let (y, _) = self.conv_values(x, w, b, stride, pad, Some(&after))?;
        Ok(self.push(y, Op::Leaf, false))
    }

    /// Whether a convolution and batch norm over `vars` (their inputs and
    /// parameters) run as one op: in evaluation mode, with no gradient to
    /// flow back.
    pub(super) fn folds_bn(&self, vars: impl IntoIterator<Item = Var>) -> bool {
        let grad = self.record && vars.into_iter().any(|v| self.needs(v));
        !(self.train || grad)
    }

    /// `bn` over `c` channels in evaluation mode, folded to its affine
    /// (then the ReLU, with `relu`), after checking its shapes.
    pub(super) fn folded_bn(&self, bn: &BnInputs, c: usize, relu: bool) -> Result<Folded, NnError> {
        let stats = [bn.running_mean, bn.running_var];
        self.check_bn(&[c], c, [bn.weight, bn.bias], stats)?;
        let (rm, rv) = (
            self.params.get(bn.running_mean).data(),
            self.params.get(bn.running_var).data(),
        );
        let (wv, bv) = (self.value(bn.weight).data(), self.value(bn.bias).data());
        let (k1, k0) = (0..c)
            .map(|ch| folded(rm[ch], eval_inv_std(rv[ch]), wv[ch], bv[ch]))
            .unzip();
        Ok(Folded { k1, k0, relu })
    }

    /// That the weight and bias (`wb`) and the running statistics
    /// (`stats`) of a batch norm over `c` channels are `[c]`; `xs` is the
    /// input's shape (or the channel count), for the message.
    fn check_bn(
        &self,
        xs: &[usize],
        c: usize,
        wb: [Var; 2],
        stats: [ParamId; 2],
    ) -> Result<(), NnError> {
        for v in wb {
            if self.shape(v) != [c] {
                return Err(NnError::shape(
                    "batch_norm",
                    "weight and bias must be [channels]",
                    self.shape(v),
                    xs,
                ));
            }
        }
        for id in stats {
            if self.params.get(id).shape() != [c] {
                return Err(NnError::shape(
                    "batch_norm",
                    "running statistics must be [channels]",
                    self.params.get(id).shape(),
                    xs,
                ));
            }
        }
        Ok(())
    }

    fn batch_norm_then(
        &mut self,
        x: Var,
        w: Var,
        b: Var,
        [running_mean, running_var]: [ParamId; 2],
        counter: Option<ParamId>,
        relu: bool,
    ) -> Result<Var, NnError> {
        let xs = self.dims4("batch_norm", x)?;
        let c = xs[1];
        self.check_bn(&xs, c, [w, b], [running_mean, running_var])?;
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
            let mom = self.bn_momentum;
            let rm = self.params.get(running_mean).data();
            let rv = self.params.get(running_var).data();
            let unbias = m as f32 / (m as f32 - 1.0);
            let new_m: Vec<f32> = (0..c)
                .map(|i| (1.0 - mom) * rm[i] + mom * mean[i])
                .collect();
            let new_v: Vec<f32> = (0..c)
                .map(|i| (1.0 - mom) * rv[i] + mom * var[i] * unbias)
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
                inv_std[ch] = eval_inv_std(rv[ch]);
            }
        }
        let mut y = self.alloc_dirty(&xs);
        let grad = self.needs(x) || self.needs(w) || self.needs(b);
        // With a backward to come, the output is formed through x-hat, as
        // the backward forms x-hat again; without, with the folded affine.
        let keep = self.record && grad;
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
                for_planes(y.data_mut(), hw, |nc, dst| {
                    let (mu, is, wc, bc) = coef(nc);
                    for (d, &v) in dst.iter_mut().zip(&xv[nc * hw..][..hw]) {
                        *d = (v - mu) * is * wc + bc;
                    }
                });
            } else {
                // The ReLU fused in where it is asked for (see below).
                let act = |v: f32| if relu { relu_value(v) } else { v };
                for_planes(y.data_mut(), hw, |nc, dst| {
                    let (mu, is, wc, bc) = coef(nc);
                    let (k1, k0) = folded(mu, is, wc, bc);
                    for (d, &v) in dst.iter_mut().zip(&xv[nc * hw..][..hw]) {
                        *d = act(v * k1 + k0);
                    }
                });
            }
        }
        if relu && !keep {
            // Fused above; nothing flows back.
            self.pool.push(inv_std);
            return Ok(self.push(y, Op::Leaf, false));
        }
        let train = self.train;
        let y = self.push(
            y,
            Op::Bn {
                x,
                w,
                b,
                mean,
                inv_std,
                train,
            },
            grad,
        );
        Ok(if relu { self.relu(y) } else { y })
    }
}

/// The backward of this file's ops.
pub(super) fn backward(c: &mut Back<'_>, op: &Op, gy: &Tensor) {
    let gyd = gy.data();
    let (nodes, params, pool, g) = (c.nodes, c.params, &mut *c.pool, &mut *c.g);
    let v = |x: Var| val(nodes, params, x);
    let needs = |x: Var| nodes[x.0].grad;
    if let Op::Bn {
        x,
        w,
        b,
        mean,
        inv_std,
        train,
    } = op
    {
        let xs = v(*x).shape().to_vec();
        let (n, c, hw) = (xs[0], xs[1], xs[2] * xs[3]);
        let m = (n * hw) as f32;
        let xv = v(*x).data();
        let xhat = |nc: usize| (&xv[nc * hw..][..hw], mean[nc % c], inv_std[nc % c]);
        // Per plane, the sums of dy and of dy * xhat, in one pass.
        let (pg, pgx): (Vec<f64>, Vec<f64>) = plane_sums(gyd, hw, |nc, p| {
            let (xp, mu, is) = xhat(nc);
            sum_and_dot_f64(p, xp, mu, is)
        })
        .into_iter()
        .unzip();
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
            if let Some((dx, fresh)) = slot_fresh(nodes, params, pool, g, *x) {
                for_planes(dx, hw, |nc, ds| {
                    let ch = nc % c;
                    let k = wv[ch] * inv_std[ch];
                    let gs = &gyd[nc * hw..][..hw];
                    if train {
                        let (xp, mu, is) = xhat(nc);
                        let (a, bb) = (sg[ch] / m, sgx[ch] / m);
                        write_or_add(ds, fresh, |j| k * (gs[j] - a - (xp[j] - mu) * is * bb));
                    } else {
                        write_or_add(ds, fresh, |j| k * gs[j]);
                    }
                });
            }
        }
    }
}

/// `ds[j] (+)= t(j)`: into a fresh buffer (which holds no values yet)
/// `0.0 + t(j)`, the bits of adding onto zeros; otherwise added.
#[inline(always)]
fn write_or_add(ds: &mut [f32], fresh: bool, t: impl Fn(usize) -> f32) {
    if fresh {
        (0..ds.len()).for_each(|j| ds[j] = 0.0 + t(j));
    } else {
        (0..ds.len()).for_each(|j| ds[j] += t(j));
    }
}
