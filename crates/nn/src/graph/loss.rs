//! Softmax, losses and distributions: (log-)softmax, MSE and Huber, Gaussian
//! and categorical log-probabilities and entropies, with their backward.

use super::*;

impl<'p> Graph<'p> {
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
}

/// The backward of this file's ops.
pub(super) fn backward(c: &mut Back<'_>, op: &Op, gy: &Tensor) {
    let gyd = gy.data();
    let i = c.node;
    let (nodes, params, pool, g) = (c.nodes, c.params, &mut *c.pool, &mut *c.g);
    let v = |x: Var| val(nodes, params, x);
    let last = |x: Var| v(x).shape().last().copied().unwrap_or(1).max(1);
    match op {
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
        _ => {}
    }
}
