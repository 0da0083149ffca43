//! Max pooling and adaptive average pooling, and their backward.

use super::*;

impl<'p> Graph<'p> {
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
        let grad = self.needs(x);
        // The maxima's indices route the gradient; without one, none.
        let mut arg = vec![0u32; if grad { y.numel() } else { 0 }];
        let routes = grad.then_some(&mut arg[..]);
        max_pool(self.value(x).data(), &win, y.data_mut(), routes);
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
}

/// The backward of this file's ops.
pub(super) fn backward(c: &mut Back<'_>, op: &Op, gy: &Tensor) {
    let gyd = gy.data();
    let (nodes, params, pool, g) = (c.nodes, c.params, &mut *c.pool, &mut *c.g);
    let v = |x: Var| val(nodes, params, x);
    match op {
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
                            let v = gyd[p * oh * ow + i * ow + j] / ((r1 - r0) * (c1 - c0)) as f32;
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
        _ => {}
    }
}
