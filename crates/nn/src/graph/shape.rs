//! Ops that move or sum values without arithmetic on them: concatenation,
//! reshapes, gathers, row broadcasts and sums, each with its backward.

use super::*;

impl<'p> Graph<'p> {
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
        let flat: Vec<usize> = idx.iter().enumerate().map(|(r, &i)| r * k + i).collect();
        Ok(self.take_flat(x, flat))
    }

    /// Picks the elements `idx` of `x` read flat (row-major), `[idx.len()]`;
    /// an index may repeat (its gradients add).
    ///
    /// # Errors
    /// An index out of range.
    pub fn take(&mut self, x: Var, idx: &[usize]) -> Result<Var, NnError> {
        let n = self.value(x).numel();
        if let Some(&i) = idx.iter().find(|&&i| i >= n) {
            return Err(NnError::shape(
                "take",
                format!("index {i} out of range"),
                self.shape(x),
                &[idx.len()],
            ));
        }
        Ok(self.take_flat(x, idx.to_vec()))
    }

    fn take_flat(&mut self, x: Var, idx: Vec<usize>) -> Var {
        let mut y = self.alloc_dirty(&[idx.len()]);
        let xv = self.value(x).data();
        for (o, &i) in y.data_mut().iter_mut().zip(&idx) {
            *o = xv[i];
        }
        let grad = self.needs(x);
        self.push(y, Op::Gather { x, idx }, grad)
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
}

/// The backward of this file's ops.
pub(super) fn backward(c: &mut Back<'_>, op: &Op, gy: &Tensor) {
    let gyd = gy.data();
    let (nodes, params, pool, g) = (c.nodes, c.params, &mut *c.pool, &mut *c.g);
    let v = |x: Var| val(nodes, params, x);
    let last = |x: Var| v(x).shape().last().copied().unwrap_or(1).max(1);
    match op {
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
        Op::Gather { x, idx } => {
            if let Some(dx) = slot(nodes, params, pool, g, *x) {
                for (&j, &gv) in idx.iter().zip(gyd) {
                    dx[j] += gv;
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
            // A fresh buffer is written once (`0.0 + v`, the bits of the
            // add onto zeros), not zeroed first.
            if let Some((dx, fresh)) = slot_fresh(nodes, params, pool, g, *x) {
                crate::kernels::for_chunks(dx, 1 << 15, |_, d| {
                    if fresh {
                        d.fill(0.0 + v);
                    } else {
                        d.iter_mut().for_each(|d| *d += v);
                    }
                });
            }
        }
        Op::Reshape(x) => {
            if let Some(dx) = slot(nodes, params, pool, g, *x) {
                dx.iter_mut().zip(gyd).for_each(|(d, &gv)| *d += gv);
            }
        }
        _ => {}
    }
}
