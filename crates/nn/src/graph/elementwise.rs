//! Elementwise ops: activations, scaling, clamping and the binary arithmetic,
//! each with its backward.

use super::*;

impl<'p> Graph<'p> {
    fn unary(&mut self, x: Var, f: impl Fn(f32) -> f32 + Sync + Send, op: Op) -> Var {
        let shape = self.shape(x).to_vec();
        let mut y = self.alloc_dirty(&shape);
        map1(y.data_mut(), self.value(x).data(), f);
        let grad = self.needs(x);
        self.push(y, op, grad)
    }

    /// `max(x, 0)` ([`relu_value`]).
    pub fn relu(&mut self, x: Var) -> Var {
        self.unary(x, relu_value, Op::Relu(x))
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
}

/// The backward of this file's ops.
pub(super) fn backward(c: &mut Back<'_>, op: &Op, gy: &Tensor) {
    let gyd = gy.data();
    let i = c.node;
    let (nodes, params, pool, g) = (c.nodes, c.params, &mut *c.pool, &mut *c.g);
    let v = |x: Var| val(nodes, params, x);
    match op {
        Op::Relu(x) => {
            let y = v(Var(i)).data();
            let f = |gv: f32, yv: f32| if yv > 0.0 { gv } else { 0.0 };
            match slot_fresh(nodes, params, pool, g, *x) {
                Some((dx, true)) => map2(dx, gyd, y, move |gv, yv| 0.0 + f(gv, yv)),
                Some((dx, false)) => acc2(dx, gyd, y, f),
                None => {}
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
        Op::Offset(x) => {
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
        Op::Add(a, b) | Op::Sub(a, b) => {
            let sign = if matches!(op, Op::Sub(..)) { -1.0 } else { 1.0 };
            for (x, k) in [(*a, 1.0), (*b, sign)] {
                match slot_fresh(nodes, params, pool, g, x) {
                    Some((dx, true)) => map1(dx, gyd, move |gv| 0.0 + k * gv),
                    Some((dx, false)) => zip2(dx, gyd, move |d, gv| *d += k * gv),
                    None => {}
                }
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
        _ => {}
    }
}
