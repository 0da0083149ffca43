//! Compute kernels under the graph: matrix products on faer, im2col and
//! col2im for convolution, pooling.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

fn par() -> Par {
    match crate::threads() {
        1 => Par::Seq,
        n => Par::rayon(n),
    }
}

/// Runs `f` over `chunks` of `data`, in parallel when threads allow.
fn for_chunks(data: &mut [f32], chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if chunk == 0 {
        return;
    }
    if crate::threads() == 1 {
        data.chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    } else {
        data.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    }
}

/// `dst (m x n) (+)= op(a) * op(b)`, all row-major. `a` is `m x k`, or
/// `k x m` when `ta`; `b` is `k x n`, or `n x k` when `tb`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    add: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !add {
            dst.fill(0.0);
        }
        return;
    }
    let a = if ta {
        MatRef::from_row_major_slice(a, k, m).transpose()
    } else {
        MatRef::from_row_major_slice(a, m, k)
    };
    let b = if tb {
        MatRef::from_row_major_slice(b, n, k).transpose()
    } else {
        MatRef::from_row_major_slice(b, k, n)
    };
    let d = MatMut::from_row_major_slice_mut(dst, m, n);
    let acc = if add { Accum::Add } else { Accum::Replace };
    matmul(d, acc, a, b, 1.0f32, par());
}

/// Geometry of a 2-D convolution or pooling window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Window {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Window {
    pub fn new(x: [usize; 4], kh: usize, kw: usize, stride: usize, pad: usize) -> Option<Window> {
        let [n, c, h, w] = x;
        if stride == 0 || h + 2 * pad < kh || w + 2 * pad < kw {
            return None;
        }
        Some(Window {
            n,
            c,
            h,
            w,
            kh,
            kw,
            stride,
            pad,
            oh: (h + 2 * pad - kh) / stride + 1,
            ow: (w + 2 * pad - kw) / stride + 1,
        })
    }

    /// Output positions per image.
    pub fn l(&self) -> usize {
        self.oh * self.ow
    }

    /// Rows of the column matrix.
    pub fn ckk(&self) -> usize {
        self.c * self.kh * self.kw
    }
}

/// Unfolds `x` (NCHW) into `cols`, `(C kh kw) x (N oh ow)` row-major.
pub(crate) fn im2col(x: &[f32], g: &Window, cols: &mut [f32]) {
    let (l, nl) = (g.l(), g.n * g.l());
    for_chunks(cols, nl, |row, out| {
        let c = row / (g.kh * g.kw);
        let ki = (row / g.kw) % g.kh;
        let kj = row % g.kw;
        for n in 0..g.n {
            let plane = &x[(n * g.c + c) * g.h * g.w..][..g.h * g.w];
            let o = &mut out[n * l..][..l];
            for oh in 0..g.oh {
                let ih = (oh * g.stride + ki) as isize - g.pad as isize;
                let orow = &mut o[oh * g.ow..][..g.ow];
                if ih < 0 || ih >= g.h as isize {
                    orow.fill(0.0);
                    continue;
                }
                let src = &plane[ih as usize * g.w..][..g.w];
                if g.stride == 1 {
                    // Contiguous run with zero borders.
                    for (ow, v) in orow.iter_mut().enumerate() {
                        let iw = (ow + kj) as isize - g.pad as isize;
                        *v = if iw >= 0 && (iw as usize) < g.w {
                            src[iw as usize]
                        } else {
                            0.0
                        };
                    }
                } else {
                    for (ow, v) in orow.iter_mut().enumerate() {
                        let iw = (ow * g.stride + kj) as isize - g.pad as isize;
                        *v = if iw >= 0 && (iw as usize) < g.w {
                            src[iw as usize]
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
    });
}

/// Folds `cols` back and adds into `dx` (NCHW): the adjoint of [`im2col`].
pub(crate) fn col2im_add(cols: &[f32], g: &Window, dx: &mut [f32]) {
    let (l, nl, kk) = (g.l(), g.n * g.l(), g.kh * g.kw);
    // Parallel over channels: a channel owns its kernel rows and its planes.
    // dx is NCHW, so a channel's planes are strided; work per (n, c) plane.
    for_chunks(dx, g.h * g.w, |nc, plane| {
        let (n, c) = (nc / g.c, nc % g.c);
        for k in 0..kk {
            let (ki, kj) = (k / g.kw, k % g.kw);
            let src = &cols[(c * kk + k) * nl + n * l..][..l];
            for oh in 0..g.oh {
                let ih = (oh * g.stride + ki) as isize - g.pad as isize;
                if ih < 0 || ih >= g.h as isize {
                    continue;
                }
                let drow = &mut plane[ih as usize * g.w..][..g.w];
                let srow = &src[oh * g.ow..][..g.ow];
                for (ow, &v) in srow.iter().enumerate() {
                    let iw = (ow * g.stride + kj) as isize - g.pad as isize;
                    if iw >= 0 && (iw as usize) < g.w {
                        drow[iw as usize] += v;
                    }
                }
            }
        }
    });
}

/// Max pooling (padding counts as -inf); writes the flat input index of
/// each maximum into `arg` (first maximum on ties, as PyTorch).
pub(crate) fn max_pool(x: &[f32], g: &Window, y: &mut [f32], arg: &mut [u32]) {
    let hw = g.h * g.w;
    for nc in 0..g.n * g.c {
        let plane = &x[nc * hw..][..hw];
        for oh in 0..g.oh {
            for ow in 0..g.ow {
                let mut best = f32::NEG_INFINITY;
                let mut at = u32::MAX;
                for ki in 0..g.kh {
                    let ih = (oh * g.stride + ki) as isize - g.pad as isize;
                    if ih < 0 || ih >= g.h as isize {
                        continue;
                    }
                    for kj in 0..g.kw {
                        let iw = (ow * g.stride + kj) as isize - g.pad as isize;
                        if iw < 0 || iw >= g.w as isize {
                            continue;
                        }
                        let i = ih as usize * g.w + iw as usize;
                        let v = plane[i];
                        if v > best || v.is_nan() || at == u32::MAX {
                            best = v;
                            at = (nc * hw + i) as u32;
                            if v.is_nan() {
                                break;
                            }
                        }
                    }
                }
                let o = nc * g.l() + oh * g.ow + ow;
                y[o] = best;
                arg[o] = at;
            }
        }
    }
}

/// PyTorch's adaptive pooling bins: `[start, end)` of output `i` of `o`
/// over `n` inputs.
pub(crate) fn adaptive_bin(i: usize, o: usize, n: usize) -> (usize, usize) {
    ((i * n) / o, ((i + 1) * n).div_ceil(o))
}
