//! The fully connected layer `x w^T + b` and its backward.

use super::*;

impl<'p> Graph<'p> {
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
}

/// The backward of this file's ops.
pub(super) fn backward(c: &mut Back<'_>, op: &Op, gy: &Tensor) {
    let gyd = gy.data();
    let (nodes, params, pool, g) = (c.nodes, c.params, &mut *c.pool, &mut *c.g);
    let v = |x: Var| val(nodes, params, x);
    let needs = |x: Var| nodes[x.0].grad;
    if let Op::Linear { x, w, b } = op {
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
}
