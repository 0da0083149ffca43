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
pub(crate) fn for_chunks(
    data: &mut [f32],
    chunk: usize,
    f: impl Fn(usize, &mut [f32]) + Sync + Send,
) {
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

/// `f(plane index, plane)` over the `hw`-sized planes of `data`.
pub(crate) fn for_planes(data: &mut [f32], hw: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    for_chunks(data, hw, f);
}

/// `f(plane index, plane)` for every `hw`-sized plane of `data`, in
/// parallel when allowed.
pub(crate) fn plane_sums<T: Send>(
    data: &[f32],
    hw: usize,
    f: impl Fn(usize, &[f32]) -> T + Sync + Send,
) -> Vec<T> {
    if hw == 0 {
        return Vec::new();
    }
    if crate::threads() == 1 {
        data.chunks(hw).enumerate().map(|(i, p)| f(i, p)).collect()
    } else {
        data.par_chunks(hw)
            .enumerate()
            .map(|(i, p)| f(i, p))
            .collect()
    }
}

/// `sum(g(v))` over `p`: 16 f32 lanes per block of 256 values, blocks
/// added in f64 (vectorises, and stays accurate on large planes).
pub(crate) fn sum_f64(p: &[f32], g: impl Fn(f32) -> f32) -> f64 {
    let mut total = 0.0f64;
    for block in p.chunks(256) {
        let mut lanes = [0.0f32; 16];
        let mut it = block.chunks_exact(16);
        for c in &mut it {
            for (l, &v) in lanes.iter_mut().zip(c) {
                *l += g(v);
            }
        }
        let s: f32 = it.remainder().iter().map(|&v| g(v)).sum::<f32>() + lanes.iter().sum::<f32>();
        total += f64::from(s);
    }
    total
}

/// `(sum(p), sum(p * h))` in one pass, `h = (x - mu) * is` formed on the
/// way (batch norm's x-hat, with the forward's operations), each sum as
/// [`sum_f64`] forms its sum (16 f32 lanes per block of 256 values,
/// blocks added in f64).
pub(crate) fn sum_and_dot_f64(p: &[f32], x: &[f32], mu: f32, is: f32) -> (f64, f64) {
    let (mut total, mut dot) = (0.0f64, 0.0f64);
    for (pb, xb) in p.chunks(256).zip(x.chunks(256)) {
        let (mut s, mut d) = ([0.0f32; 16], [0.0f32; 16]);
        let (mut pi, mut xi) = (pb.chunks_exact(16), xb.chunks_exact(16));
        for (pc, xc) in (&mut pi).zip(&mut xi) {
            for l in 0..16 {
                s[l] += pc[l];
                d[l] += pc[l] * ((xc[l] - mu) * is);
            }
        }
        let (pr, xr) = (pi.remainder(), xi.remainder());
        let s_rest: f32 = pr.iter().sum();
        let d_rest: f32 = pr.iter().zip(xr).map(|(a, v)| a * ((v - mu) * is)).sum();
        total += f64::from(s_rest + s.iter().sum::<f32>());
        dot += f64::from(d_rest + d.iter().sum::<f32>());
    }
    (total, dot)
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

/// `dst (m x n) += a (m x k) * bᵀ`, `a`'s rows `lda` apart (a block of
/// columns of a wider matrix), `b` (`n x k`) row-major: a weight
/// gradient's product over one tile of output positions.
///
/// # Panics
/// Slices shorter than the shapes say.
pub(crate) fn gemm_add_abt(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    let a = MatRef::from_row_major_slice_with_stride(&a[..(m - 1) * lda + k], m, k, lda);
    let b = MatRef::from_row_major_slice(&b[..n * k], n, k).transpose();
    let d = MatMut::from_row_major_slice_mut(&mut dst[..m * n], m, n);
    matmul(d, Accum::Add, a, b, 1.0f32, par());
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
    im2col_rows(x, g, 0..g.oh, cols);
}

/// [`im2col`] of the output rows `rows` only: `cols` is
/// `(C kh kw) x (N rows.len() ow)`.
pub(crate) fn im2col_rows(
    x: &[f32],
    full: &Window,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    let g = &Window {
        oh: rows.len(),
        ..*full
    };
    if g.l() <= TABLE_L {
        im2col_table(x, g, rows.start, cols);
        return;
    }
    if shifted_planes(g) {
        im2col_shifted(x, g, full.oh, rows.start, cols);
        return;
    }
    im2col_by_rows(x, g, rows.start, cols);
}

/// Output planes (of a tile's rows) of at most this many positions, 8 x
/// 8 and smaller, are unfolded through a table ([`im2col_table`]): there
/// the shifted copies and the phase planes are a few values each, and
/// their calls and bounds cost more than the values.
const TABLE_L: usize = 64;

/// [`im2col_rows`] through a table: per kernel offset and output
/// position, the offset of the input value in its channel plane, or the
/// plane's size where the window reads padding (a zero). Each (channel,
/// image, kernel offset) is then one gather of `l` values, run under one
/// vector dispatch per channel (channels in parallel when threads
/// allow). The values are those of
/// [`im2col_by_rows`].
fn im2col_table(x: &[f32], g: &Window, row0: usize, cols: &mut [f32]) {
    let (kk, l, nl, hw) = (g.kh * g.kw, g.l(), g.n * g.l(), g.h * g.w);
    if kk * nl == 0 || hw == 0 {
        return;
    }
    let mut table = vec![hw; kk * l];
    for (k, t) in table.chunks_exact_mut(l).enumerate() {
        let (ki, kj) = (k / g.kw, k % g.kw);
        let (lo, hi) = valid_range(g.ow, g.stride, kj, g.pad, g.w);
        for (oi, row) in t.chunks_exact_mut(g.ow).enumerate() {
            let ih = ((row0 + oi) * g.stride + ki) as isize - g.pad as isize;
            if ih < 0 || ih >= g.h as isize {
                continue;
            }
            for (oj, v) in row.iter_mut().enumerate().take(hi).skip(lo) {
                *v = ih as usize * g.w + oj * g.stride + kj - g.pad;
            }
        }
    }
    struct Gather<'a> {
        x: &'a [f32],
        table: &'a [usize],
        g: &'a Window,
        c: usize,
        out: &'a mut [f32],
    }
    impl pulp::WithSimd for Gather<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) {
            let (g, hw) = (self.g, self.g.h * self.g.w);
            let (l, nl) = (g.l(), g.n * g.l());
            for n in 0..g.n {
                let plane = &self.x[(n * g.c + self.c) * hw..][..hw];
                for (k, t) in self.table.chunks_exact(l).enumerate() {
                    let o = &mut self.out[k * nl + n * l..][..l];
                    for (o, &i) in o.iter_mut().zip(t) {
                        // `hw` reads padding: the clamped load keeps the
                        // loop free of branches.
                        let v = plane[i.min(hw - 1)];
                        *o = if i < hw { v } else { 0.0 };
                    }
                }
            }
        }
    }
    for_chunks(cols, kk * nl, |c, out| {
        pulp::Arch::new().dispatch(Gather {
            x,
            table: &table,
            g,
            c,
            out,
        });
    });
}

/// Whether [`im2col_shifted`] applies: each input plane, or each of its
/// `stride`² phase planes, is at most the output's width, so a kernel
/// row's unfolded plane is one shifted copy with its edge columns zeroed.
/// Strided 1 x 1 windows are left to the direct gather, which the phase
/// split would only precede.
fn shifted_planes(g: &Window) -> bool {
    match g.stride {
        1 => g.ow == g.w,
        s => s <= 4 && g.kh * g.kw > 1 && g.w.div_ceil(s) <= g.ow,
    }
}

/// [`im2col_rows`] by phase planes: with stride `s`, the input rows and
/// columns congruent to `(ri, rj)` mod `s` form a phase plane (stored
/// `ow` wide; the plane itself for stride 1), and kernel offset `(ki,
/// kj)` reads the phase plane of `(ki - pad, kj - pad)` mod `s`, shifted
/// by their floor quotients. Each (kernel offset, image) is then one copy
/// over the tile's valid rows, the columns outside the input zeroed after
/// (the copy brings in a neighbouring row's values there), and the
/// invalid rows zeroed. The values are those of [`im2col_by_rows`].
fn im2col_shifted(x: &[f32], g: &Window, full_oh: usize, row0: usize, cols: &mut [f32]) {
    let (s, ow, kk, hw) = (g.stride, g.ow, g.kh * g.kw, g.h * g.w);
    let (l, nl) = (g.l(), g.n * g.l());
    if kk * nl == 0 {
        return;
    }
    let ph = g.h.div_ceil(s);
    let shift = |k: usize| {
        let d = k as isize - g.pad as isize;
        (d.div_euclid(s as isize), d.rem_euclid(s as isize) as usize)
    };
    // The phase rows the tile reads (with stride 1, the plane itself is
    // read, all of it).
    let (q0, q1) = if s == 1 {
        (0, g.h)
    } else {
        (
            (row0 as isize + shift(0).0).clamp(0, ph as isize) as usize,
            ((row0 + g.oh) as isize + shift(g.kh - 1).0).clamp(0, ph as isize) as usize,
        )
    };
    let plen = (q1 - q0) * ow;
    // Per kernel offset: its phase plane, the tile's valid rows, the copy's
    // source offset in the phase plane, and the valid columns.
    let taps: Vec<Tap> = (0..kk)
        .map(|k| {
            let (ki, kj) = (k / g.kw, k % g.kw);
            let ((ai, ri), (aj, rj)) = (shift(ki), shift(kj));
            let (lo, hi) = valid_range(full_oh, s, ki, g.pad, g.h);
            let rlo = lo.clamp(row0, row0 + g.oh) - row0;
            let rhi = (hi.clamp(row0, row0 + g.oh) - row0).max(rlo);
            Tap {
                phase: ri * s + rj,
                rows: rlo..rhi,
                start: ((rlo + row0) as isize + ai - q0 as isize) * ow as isize + aj,
                cols: valid_range(ow, s, kj, g.pad, g.w),
            }
        })
        .collect();
    let mut used = vec![false; s * s];
    taps.iter().for_each(|t| used[t.phase] = true);
    let run = |scratch: &mut Vec<f32>, (c, out): (usize, &mut [f32])| {
        for n in 0..g.n {
            let plane = &x[(n * g.c + c) * hw..][..hw];
            let phases: &[f32] = if s == 1 {
                plane
            } else {
                if scratch.len() < s * s * plen {
                    scratch.resize(s * s * plen, 0.0);
                }
                for q in q0..q1 {
                    for ri in 0..s {
                        let ih = q * s + ri;
                        if ih >= g.h {
                            break;
                        }
                        let src = &plane[ih * g.w..][..g.w];
                        for rj in (0..s.min(g.w)).filter(|&rj| used[ri * s + rj]) {
                            let at = (ri * s + rj) * plen + (q - q0) * ow;
                            let dst = &mut scratch[at..][..ow];
                            let cnt = (g.w - rj).div_ceil(s);
                            gather_every(&mut dst[..cnt], &src[rj..], s);
                        }
                    }
                }
                scratch
            };
            for (k, t) in taps.iter().enumerate() {
                let p = &phases[t.phase * plen..][..plen];
                let o = &mut out[k * nl + n * l..][..l];
                o[..t.rows.start * ow].fill(0.0);
                o[t.rows.end * ow..].fill(0.0);
                if t.rows.is_empty() {
                    continue;
                }
                let dst = &mut o[t.rows.start * ow..t.rows.end * ow];
                // The copy's source, clipped to the phase plane: what falls
                // outside it is in the columns zeroed below.
                let (skip, from, m) = clip_shifted(t.start, dst.len(), plen);
                dst[skip..skip + m].copy_from_slice(&p[from..][..m]);
                let (lo, hi) = t.cols;
                if lo > 0 || hi < ow {
                    for row in dst.chunks_exact_mut(ow) {
                        zero_short(&mut row[..lo]);
                        zero_short(&mut row[hi..]);
                    }
                }
            }
        }
    };
    // The phase planes' scratch, kept per thread from call to call (a
    // tile's band of rows; allocating and zeroing it per call cost more
    // than the unfolding on large planes).
    thread_local! {
        static PHASES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    let run = |c| PHASES.with_borrow_mut(|scratch| run(scratch, c));
    let channels = cols.chunks_mut(kk * nl).enumerate();
    if crate::threads() == 1 {
        channels.for_each(run);
    } else {
        channels.collect::<Vec<_>>().into_par_iter().for_each(run);
    }
}

/// The height and width of each of [`padded_phases`]'s planes: enough
/// for every output position and kernel offset.
pub(crate) fn phase_dims(g: &Window) -> (usize, usize) {
    (g.oh + (g.kh - 1) / g.stride, g.ow + (g.kw - 1) / g.stride)
}

/// One image's channels (`x`, `[C, H, W]`), zero-padded by `g.pad` and
/// split by phase, rows `band` of each phase plane: with stride `s`, plane
/// `(c s + a) s + b` of `out` holds the padded input's rows `s i + a` (`i`
/// in `band`) and columns `s j + b`, `band.len() x pw` each (`pw` of
/// [`phase_dims`]). Kernel offset `(ki, kj)` at output `(oi, oj)` then
/// reads plane `(c s + ki % s) s + kj % s` at `(oi + ki / s, oj + kj /
/// s)`: each kernel offset's inputs for an output row are one contiguous
/// run. Channels in parallel when threads allow.
pub(crate) fn padded_phases(x: &[f32], g: &Window, band: std::ops::Range<usize>, out: &mut [f32]) {
    let (s, (ph, pw)) = (g.stride, phase_dims(g));
    let (hw, bh) = (g.h * g.w, band.len());
    let run = |(c, planes): (usize, &mut [f32])| {
        let src = &x[c * hw..][..hw];
        if s == 2 {
            // Both column phases of an input row in one pass, the input
            // rows in order (a stream the prefetcher follows).
            let (top, bottom) = planes.split_at_mut(2 * bh * pw);
            let mut halves = [top.split_at_mut(bh * pw), bottom.split_at_mut(bh * pw)];
            let valid = [0, 1].map(|a| valid_range(ph, 2, a, g.pad, g.h));
            for (k, i) in band.clone().enumerate() {
                for (a, (p0, p1)) in halves.iter_mut().enumerate() {
                    let (r0, r1) = (&mut p0[k * pw..][..pw], &mut p1[k * pw..][..pw]);
                    let (ilo, ihi) = valid[a];
                    if i < ilo || i >= ihi {
                        r0.fill(0.0);
                        r1.fill(0.0);
                    } else {
                        let from = (2 * i + a - g.pad) * g.w;
                        split_columns(&src[from..][..g.w], g.pad, r0, r1);
                    }
                }
            }
            return;
        }
        for (ab, plane) in planes.chunks_exact_mut(bh * pw).enumerate() {
            let (a, b) = (ab / s, ab % s);
            let (ilo, ihi) = valid_range(ph, s, a, g.pad, g.h);
            let (jlo, jhi) = valid_range(pw, s, b, g.pad, g.w);
            for (i, row) in band.clone().zip(plane.chunks_exact_mut(pw)) {
                if i < ilo || i >= ihi {
                    row.fill(0.0);
                    continue;
                }
                zero_short(&mut row[..jlo]);
                zero_short(&mut row[jhi..]);
                if jlo < jhi {
                    let from = (s * i + a - g.pad) * g.w + s * jlo + b - g.pad;
                    gather_every(&mut row[jlo..jhi], &src[from..], s);
                }
            }
        }
    };
    let per = s * s * bh * pw;
    let channels = out[..g.c * per].chunks_mut(per).enumerate();
    if crate::threads() == 1 {
        channels.for_each(run);
    } else {
        channels.collect::<Vec<_>>().into_par_iter().for_each(run);
    }
}

/// An input row `src`, padded by `pad` on the left, split by column
/// phase for stride 2: `p[b][j]` is the padded row's column `2 j + b`
/// (input column `2 j + b - pad`), zero where that lies outside the row.
/// The input's pairs of columns go to the two phases in one vector pass.
fn split_columns(src: &[f32], pad: usize, p0: &mut [f32], p1: &mut [f32]) {
    let (w, pw) = (src.len(), p0.len());
    // Even input columns `2 k` land in phase `pad % 2` at `k + pad / 2`,
    // odd ones `2 k + 1` in the other phase at `k + (pad + 1) / 2`.
    let (ce, co) = ((pad / 2).min(pw), pad.div_ceil(2).min(pw));
    let (e, o) = if pad.is_multiple_of(2) {
        (p0, p1)
    } else {
        (p1, p0)
    };
    let ne = w.div_ceil(2).min(pw - ce);
    let no = (w / 2).min(pw - co);
    zero_short(&mut e[..ce]);
    zero_short(&mut o[..co]);
    let pairs = ne.min(no);
    struct Pairs<'a> {
        src: &'a [f32],
        e: &'a mut [f32],
        o: &'a mut [f32],
    }
    impl pulp::WithSimd for Pairs<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) {
            let n = self.e.len();
            let (e, o, src) = (self.e, &mut self.o[..n], &self.src[..2 * n]);
            for k in 0..n {
                e[k] = src[2 * k];
                o[k] = src[2 * k + 1];
            }
        }
    }
    pulp::Arch::new().dispatch(Pairs {
        src,
        e: &mut e[ce..ce + pairs],
        o: &mut o[co..co + pairs],
    });
    for k in pairs..ne {
        e[ce + k] = src[2 * k];
    }
    for k in pairs..no {
        o[co + k] = src[2 * k + 1];
    }
    zero_short(&mut e[ce + ne..]);
    zero_short(&mut o[co + no..]);
}

/// The part of `len` values placed at `start` (possibly negative) that
/// falls inside `0..bound`: `(skip, from, m)`, the values `skip..skip + m`
/// at `from..from + m`.
fn clip_shifted(start: isize, len: usize, bound: usize) -> (usize, usize, usize) {
    let skip = ((-start).max(0) as usize).min(len);
    let from = start + skip as isize;
    let end = (start + len as isize).min(bound as isize);
    let m = (end - from).max(0) as usize;
    (skip, (from as usize).min(bound), m)
}

/// Zeroes `s`, whose length is usually a padding's (0-3), with plain
/// stores: a fill becomes a call to `memset`, which costs more than the
/// stores at these lengths.
#[inline(always)]
fn zero_short(s: &mut [f32]) {
    match s {
        [] => {}
        [a] => *a = 0.0,
        [a, b] => (*a, *b) = (0.0, 0.0),
        [a, b, c] => (*a, *b, *c) = (0.0, 0.0, 0.0),
        _ => s.fill(0.0),
    }
}

/// One kernel offset of [`im2col_shifted`].
struct Tap {
    phase: usize,
    rows: std::ops::Range<usize>,
    start: isize,
    cols: (usize, usize),
}

/// [`im2col_rows`] one output row at a time: the general form, for
/// windows [`im2col_shifted`] does not cover; `g.oh` is the tile's rows,
/// from `row0`.
fn im2col_by_rows(x: &[f32], g: &Window, row0: usize, cols: &mut [f32]) {
    let (l, nl) = (g.l(), g.n * g.l());
    for_chunks(cols, nl, |row, out| {
        let c = row / (g.kh * g.kw);
        let ki = (row / g.kw) % g.kh;
        let kj = row % g.kw;
        for n in 0..g.n {
            let plane = &x[(n * g.c + c) * g.h * g.w..][..g.h * g.w];
            let o = &mut out[n * l..][..l];
            for oh in 0..g.oh {
                let ih = ((row0 + oh) * g.stride + ki) as isize - g.pad as isize;
                let orow = &mut o[oh * g.ow..][..g.ow];
                if ih < 0 || ih >= g.h as isize {
                    orow.fill(0.0);
                    continue;
                }
                let src = &plane[ih as usize * g.w..][..g.w];
                let (lo, hi) = valid_range(g.ow, g.stride, kj, g.pad, g.w);
                orow[..lo].fill(0.0);
                orow[hi..].fill(0.0);
                if lo < hi {
                    let first = lo * g.stride + kj - g.pad;
                    gather_every(&mut orow[lo..hi], &src[first..], g.stride);
                }
            }
        }
    });
}

/// `o[j] = src[stride * j]`: a copy for stride 1, the stride known to the
/// compiler for 2 (the common strides of convolutions and pooling).
#[inline(always)]
fn gather_every(o: &mut [f32], src: &[f32], stride: usize) {
    let n = o.len();
    if n == 0 {
        return;
    }
    match stride {
        1 => o.copy_from_slice(&src[..n]),
        2 => gather_strided::<2>(o, &src[..2 * (n - 1) + 1]),
        s => o
            .iter_mut()
            .zip(src.iter().step_by(s))
            .for_each(|(o, v)| *o = *v),
    }
}

/// `o[j] = src[S * j]`, with the stride known to the compiler.
#[inline(always)]
fn gather_strided<const S: usize>(o: &mut [f32], src: &[f32]) {
    let n = o.len();
    assert!(n == 0 || src.len() > S * (n - 1));
    let mut chunks = o.chunks_exact_mut(8);
    let mut j = 0;
    for c in &mut chunks {
        let s = &src[S * j..S * j + S * 7 + 1];
        for (k, v) in c.iter_mut().enumerate() {
            *v = s[S * k];
        }
        j += 8;
    }
    for (k, v) in chunks.into_remainder().iter_mut().enumerate() {
        *v = src[S * (j + k)];
    }
}

/// Output columns `[lo, hi)` whose input column `ow * stride + k - pad`
/// lies in `0..w`.
#[inline(always)]
fn valid_range(ow: usize, stride: usize, k: usize, pad: usize, w: usize) -> (usize, usize) {
    // ow * stride + k >= pad  and  ow * stride + k - pad < w.
    let lo = if k >= pad {
        0
    } else {
        (pad - k).div_ceil(stride)
    };
    let hi = if w + pad > k {
        ((w + pad - k - 1) / stride + 1).min(ow)
    } else {
        0
    };
    (lo.min(hi), hi)
}

/// Folds `cols` back and adds into `dx` (NCHW): the adjoint of [`im2col`].
/// Each input value takes its terms in kernel-offset order, whichever
/// form runs.
pub(crate) fn col2im_add(cols: &[f32], g: &Window, dx: &mut [f32]) {
    // The masked add is slower than row-wise adds on wide rows, faster on
    // narrow ones, where each row's add is short.
    if g.stride == 1 && g.ow == g.w && g.w <= 8 {
        col2im_add_shifted(cols, g, dx);
    } else {
        col2im_add_by_rows(cols, g, dx);
    }
}

/// [`col2im_add`] for stride 1 and the output as wide as the input (a
/// narrow one): a
/// kernel offset's terms are one shifted add over its valid rows, the
/// columns outside the input masked out (the shift lands them in a
/// neighbouring row).
fn col2im_add_shifted(cols: &[f32], g: &Window, dx: &mut [f32]) {
    let (l, nl, kk, w, hw) = (g.l(), g.n * g.l(), g.kh * g.kw, g.w, g.h * g.w);
    // Per kernel offset: valid rows, the shift, the column mask over the
    // plane (none when every column is valid).
    let taps: Vec<(std::ops::Range<usize>, isize, Option<Vec<bool>>)> = (0..kk)
        .map(|k| {
            let (ki, kj) = (k / g.kw, k % g.kw);
            let (rlo, rhi) = valid_range(g.oh, 1, ki, g.pad, g.h);
            let (lo, hi) = valid_range(g.ow, 1, kj, g.pad, g.w);
            let mask =
                (lo > 0 || hi < w).then(|| (0..l).map(|i| (lo..hi).contains(&(i % w))).collect());
            let shift = (ki as isize - g.pad as isize) * w as isize + kj as isize - g.pad as isize;
            (rlo..rhi, shift, mask)
        })
        .collect();
    for_chunks(dx, hw, |nc, plane| {
        let (n, c) = (nc / g.c, nc % g.c);
        for (k, (rows, shift, mask)) in taps.iter().enumerate() {
            if rows.is_empty() {
                continue;
            }
            let band = rows.start * w..rows.end * w;
            let src = &cols[(c * kk + k) * nl + n * l..][band.clone()];
            // Clipped to the plane: what falls outside it is masked out.
            let (skip, from, m) = clip_shifted(band.start as isize + shift, src.len(), hw);
            let (src, dst) = (&src[skip..skip + m], &mut plane[from..from + m]);
            match mask {
                None => dst.iter_mut().zip(src).for_each(|(d, v)| *d += v),
                Some(mask) => {
                    let mask = &mask[band.start + skip..][..m];
                    for ((d, v), &keep) in dst.iter_mut().zip(src).zip(mask) {
                        *d = if keep { *d + v } else { *d };
                    }
                }
            }
        }
    });
}

/// [`col2im_add`] one output row at a time: the general form.
fn col2im_add_by_rows(cols: &[f32], g: &Window, dx: &mut [f32]) {
    let (l, nl, kk) = (g.l(), g.n * g.l(), g.kh * g.kw);
    // Parallel over channels: a channel owns its kernel rows and its planes.
    // dx is NCHW, so a channel's planes are strided; work per (n, c) plane.
    for_chunks(dx, g.h * g.w, |nc, plane| {
        let (n, c) = (nc / g.c, nc % g.c);
        for k in 0..kk {
            let (ki, kj) = (k / g.kw, k % g.kw);
            let src = &cols[(c * kk + k) * nl + n * l..][..l];
            let (lo, hi) = valid_range(g.ow, g.stride, kj, g.pad, g.w);
            if lo >= hi {
                continue;
            }
            let first = lo * g.stride + kj - g.pad;
            for oh in 0..g.oh {
                let ih = (oh * g.stride + ki) as isize - g.pad as isize;
                if ih < 0 || ih >= g.h as isize {
                    continue;
                }
                let drow = &mut plane[ih as usize * g.w..][..g.w];
                let srow = &src[oh * g.ow..][..g.ow];
                if g.stride == 1 {
                    for (d, v) in drow[first..first + (hi - lo)].iter_mut().zip(&srow[lo..hi]) {
                        *d += v;
                    }
                } else if g.stride == 2 {
                    add_every_other(&mut drow[first..], &srow[lo..hi]);
                } else {
                    for (d, v) in drow[first..]
                        .iter_mut()
                        .step_by(g.stride)
                        .zip(&srow[lo..hi])
                    {
                        *d += v;
                    }
                }
            }
        }
    });
}

/// `d[2 t] += v[t]` for every `t < v.len()` (`d` at least `2 v.len() - 1`
/// long), as contiguous vector adds: the values in between get `-0.0`
/// added, which leaves every value's bits as they are (`-0.0` included),
/// so the result is that of the strided adds.
fn add_every_other(d: &mut [f32], v: &[f32]) {
    struct Every<'a> {
        d: &'a mut [f32],
        v: &'a [f32],
    }
    impl pulp::WithSimd for Every<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) {
            let Some((&last, v)) = self.v.split_last() else {
                return;
            };
            let m = v.len();
            // Not a constant, or the add of -0.0 would be folded away and
            // the stores left strided.
            let nz = std::hint::black_box(-0.0f32);
            let (pairs, rest) = self.d.split_at_mut(2 * m);
            for (dd, &x) in pairs.chunks_exact_mut(2).zip(v) {
                dd[0] += x;
                dd[1] += nz;
            }
            rest[0] += last;
        }
    }
    pulp::Arch::new().dispatch(Every { d, v });
}

/// Max pooling (padding counts as -inf); writes the flat input index of
/// each maximum into `arg` (first maximum in row-major window order on
/// ties, as PyTorch; NaN wins and propagates). Separable: a maximum over
/// each row's window columns, then one over the window rows, which the
/// compiler vectorises across the output row.
///
/// Without `arg` (no gradient to route), only the values are formed.
pub(crate) fn max_pool(x: &[f32], g: &Window, y: &mut [f32], arg: Option<&mut [u32]>) {
    let l = g.l();
    match arg {
        Some(a) => max_pool_planes::<true>(x, g, y.chunks_mut(l).zip(a.chunks_mut(l))),
        None => max_pool_planes::<false>(
            x,
            g,
            y.chunks_mut(l)
                .zip(std::iter::repeat_with(<&mut [u32]>::default)),
        ),
    }
}

/// [`max_pool`] over its (output plane, index plane) pairs; the index
/// planes are empty and untouched unless `ARG`.
fn max_pool_planes<'a, const ARG: bool>(
    x: &[f32],
    g: &Window,
    planes: impl Iterator<Item = (&'a mut [f32], &'a mut [u32])>,
) {
    let hw = g.h * g.w;
    let run = |rows: &mut RowMax, (nc, (yp, ap)): (usize, (&mut [f32], &mut [u32]))| {
        let plane = &x[nc * hw..][..hw];
        // In runs without an early exit, so that the test vectorises.
        let nan = plane
            .chunks(256)
            .any(|c| c.iter().fold(false, |a, v| a | v.is_nan()));
        if nan {
            max_pool_plane::<ARG>(plane, nc, g, yp, ap, rows, |v, best| {
                v > best || (v.is_nan() && !best.is_nan())
            });
        } else {
            max_pool_plane::<ARG>(plane, nc, g, yp, ap, rows, |v, best| v > best);
        }
    };
    let planes = planes.enumerate();
    if crate::threads() == 1 {
        let mut rows = RowMax::default();
        planes.for_each(|p| run(&mut rows, p));
    } else {
        planes
            .collect::<Vec<_>>()
            .into_par_iter()
            .for_each_init(RowMax::default, run);
    }
}

/// `a` when `take`, else `b`, by indexing: the compiler keeps it a
/// select (an `if` whose operand is a load becomes a branch, which
/// mispredicts on the maxima of noisy data).
#[inline(always)]
fn max_by<T: Copy>(take: bool, a: T, b: T) -> T {
    [b, a][usize::from(take)]
}

/// The row pass's scratch of [`max_pool_plane`], reused from plane to
/// plane: per input row, the best value over each output column's window
/// and the column it is at.
#[derive(Default)]
struct RowMax {
    best: Vec<f32>,
    at: Vec<u32>,
    /// One window column's inputs across the output row.
    cand: Vec<f32>,
    /// Per window column, the output columns whose window reaches it.
    ranges: Vec<(usize, usize)>,
}

/// One plane of [`max_pool`]; `gt(v, best)`: `v` replaces `best`. The
/// indices are tracked (and `ap` written) only when `ARG`.
#[inline(always)]
fn max_pool_plane<const ARG: bool>(
    plane: &[f32],
    nc: usize,
    g: &Window,
    yp: &mut [f32],
    ap: &mut [u32],
    rows: &mut RowMax,
    gt: impl Fn(f32, f32) -> bool,
) {
    let hw = g.h * g.w;
    let RowMax {
        best: hv,
        at: hc,
        cand,
        ranges,
    } = rows;
    hv.resize(g.h * g.ow, 0.0);
    if ARG {
        hc.resize(g.h * g.ow, 0);
    }
    cand.resize(g.ow, 0.0);
    ranges.clear();
    ranges.extend((0..g.kw).map(|kj| valid_range(g.ow, g.stride, kj, g.pad, g.w)));
    // Row pass: per input row, the best over each output column's window,
    // one window column at a time across the whole output row (in window
    // order: on ties the first stays). Each window starts at -inf on its
    // first real column, which a -inf input then keeps. The candidates are
    // gathered first so that the comparisons run on contiguous lanes, as
    // selects: maxima of noisy data are unpredictable.
    for r in 0..g.h {
        let row = &plane[r * g.w..][..g.w];
        let bv = &mut hv[r * g.ow..][..g.ow];
        bv.fill(f32::NEG_INFINITY);
        if ARG {
            for (ow, c) in hc[r * g.ow..][..g.ow].iter_mut().enumerate() {
                *c = (ow * g.stride).saturating_sub(g.pad) as u32;
            }
        }
        for (kj, &(lo, hi)) in ranges.iter().enumerate() {
            if lo >= hi {
                continue;
            }
            let first = lo * g.stride + kj - g.pad;
            let cv = &mut cand[lo..hi];
            gather_every(cv, &row[first..], g.stride);
            if ARG {
                let bc = &mut hc[r * g.ow..][lo..hi];
                let (step, first) = (g.stride as u32, first as u32);
                let lanes = bv[lo..hi].iter_mut().zip(bc).zip(cv.iter());
                for (k, ((b, c), &v)) in lanes.enumerate() {
                    let take = gt(v, *b);
                    let (nb, nc) = (
                        max_by(take, v, *b),
                        max_by(take, first + k as u32 * step, *c),
                    );
                    *b = nb;
                    *c = nc;
                }
            } else {
                for (b, &v) in bv[lo..hi].iter_mut().zip(cv.iter()) {
                    *b = max_by(gt(v, *b), v, *b);
                }
            }
        }
    }
    // Column pass over the window rows, whole output rows at a time.
    for oh in 0..g.oh {
        let r0 = (oh * g.stride).saturating_sub(g.pad);
        let r1 = (oh * g.stride + g.kh).saturating_sub(g.pad).min(g.h);
        let yrow = &mut yp[oh * g.ow..][..g.ow];
        yrow.copy_from_slice(&hv[r0 * g.ow..][..g.ow]);
        if !ARG {
            for r in r0 + 1..r1 {
                for (y, &v) in yrow.iter_mut().zip(&hv[r * g.ow..][..g.ow]) {
                    *y = max_by(gt(v, *y), v, *y);
                }
            }
            continue;
        }
        let arow = &mut ap[oh * g.ow..][..g.ow];
        for (a, &c) in arow.iter_mut().zip(&hc[r0 * g.ow..][..g.ow]) {
            *a = (r0 * g.w) as u32 + c;
        }
        for r in r0 + 1..r1 {
            let (vr, cr) = (&hv[r * g.ow..][..g.ow], &hc[r * g.ow..][..g.ow]);
            let rb = (r * g.w) as u32;
            let lanes = yrow.iter_mut().zip(arow.iter_mut()).zip(vr.iter().zip(cr));
            for ((y, a), (&v, &c)) in lanes {
                let take = gt(v, *y);
                let (ny, na) = (max_by(take, v, *y), max_by(take, rb + c, *a));
                *y = ny;
                *a = na;
            }
        }
        let base = (nc * hw) as u32;
        arow.iter_mut().for_each(|a| *a += base);
    }
}

/// `out[i] = f(a[i])`, in parallel chunks when threads allow.
pub(crate) fn map1(out: &mut [f32], a: &[f32], f: impl Fn(f32) -> f32 + Sync + Send) {
    zip2(out, a, |o, v| *o = f(v));
}

/// `g(&mut out[i], a[i])` for every `i`, in parallel chunks when threads
/// allow and the data is large.
pub(crate) fn zip2(out: &mut [f32], a: &[f32], g: impl Fn(&mut f32, f32) + Sync + Send) {
    const CHUNK: usize = 1 << 15;
    if crate::threads() == 1 || out.len() < 2 * CHUNK {
        out.iter_mut().zip(a).for_each(|(o, &v)| g(o, v));
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .for_each(|(o, a)| o.iter_mut().zip(a).for_each(|(o, &v)| g(o, v)));
    }
}

/// `out[i] = f(a[i], b[i])`, in parallel chunks when threads allow.
pub(crate) fn map2(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    f: impl Fn(f32, f32) -> f32 + Sync + Send,
) {
    zip3(out, a, b, |o, p, q| *o = f(p, q));
}

/// `acc[i] += f(a[i], b[i])`, in parallel chunks when threads allow.
pub(crate) fn acc2(
    acc: &mut [f32],
    a: &[f32],
    b: &[f32],
    f: impl Fn(f32, f32) -> f32 + Sync + Send,
) {
    zip3(acc, a, b, |o, p, q| *o += f(p, q));
}

/// `g(&mut out[i], a[i], b[i])` for every `i`, in parallel chunks when
/// threads allow and the data is large.
fn zip3(out: &mut [f32], a: &[f32], b: &[f32], g: impl Fn(&mut f32, f32, f32) + Sync + Send) {
    const CHUNK: usize = 1 << 15;
    let run = |o: &mut [f32], a: &[f32], b: &[f32]| {
        o.iter_mut()
            .zip(a)
            .zip(b)
            .for_each(|((o, &p), &q)| g(o, p, q));
    };
    if crate::threads() == 1 || out.len() < 2 * CHUNK {
        run(out, a, b);
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .zip(b.par_chunks(CHUNK))
            .for_each(|((o, a), b)| run(o, a, b));
    }
}

/// `dst (cols x rows) = srcᵀ`, `src` row-major `rows x cols`, in square
/// blocks whose rows on both sides stay in L1 while they are read and
/// written. (One pass down `src`'s rows writes `dst` one value per cache
/// line, `rows` values apart.)
///
/// # Panics
/// Slices shorter than the shapes say.
pub(crate) fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    const BLOCK: usize = 16;
    let (src, dst) = (&src[..rows * cols], &mut dst[..rows * cols]);
    for r0 in (0..rows).step_by(BLOCK) {
        let r1 = (r0 + BLOCK).min(rows);
        for c0 in (0..cols).step_by(BLOCK) {
            for c in c0..(c0 + BLOCK).min(cols) {
                let out = &mut dst[c * rows + r0..c * rows + r1];
                for (r, v) in (r0..r1).zip(out) {
                    *v = src[r * cols + c];
                }
            }
        }
    }
}

/// PyTorch's adaptive pooling bins: `[start, end)` of output `i` of `o`
/// over `n` inputs.
pub(crate) fn adaptive_bin(i: usize, o: usize, n: usize) -> (usize, usize) {
    ((i * n) / o, ((i + 1) * n).div_ceil(o))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Windows over 7 plane sizes (2 images, 3 channels), kernels 1-5,
    /// the given strides and paddings 0-3.
    fn windows(strides: std::ops::RangeInclusive<usize>) -> Vec<Window> {
        let sizes = [(7, 9), (8, 8), (5, 6), (16, 16), (4, 1), (1, 5), (13, 10)];
        let mut out = Vec::new();
        for (h, w) in sizes {
            for k in 1..=5 {
                for s in strides.clone() {
                    out.extend((0..=3).filter_map(|p| Window::new([2, 3, h, w], k, k, s, p)));
                }
            }
        }
        out
    }

    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits())
    }

    /// The blocked transpose against the plain definition, at shapes
    /// below, at and across the block's size.
    #[test]
    fn transpose_matches_its_definition() {
        for (rows, cols) in [
            (1, 1),
            (1, 37),
            (37, 1),
            (16, 16),
            (17, 33),
            (64, 288),
            (256, 45),
        ] {
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32 * 0.5 - 3.0).collect();
            let mut dst = vec![f32::NAN; rows * cols];
            transpose(&src, rows, cols, &mut dst);
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        dst[c * rows + r].to_bits(),
                        src[r * cols + c].to_bits(),
                        "{rows} x {cols}"
                    );
                }
            }
        }
    }

    /// `form(x, tile window, full output height, first row, cols)`
    /// against the row-by-row im2col, bit for bit, on each window whole
    /// and in tiles of 1, 2 and 3 output rows.
    fn matches_row_by_row(
        windows: Vec<Window>,
        form: impl Fn(&[f32], &Window, usize, usize, &mut [f32]),
    ) {
        for g in windows {
            let x: Vec<f32> = (0..g.n * g.c * g.h * g.w).map(|i| i as f32 + 0.5).collect();
            for tile in [g.oh, 1, 2, 3] {
                for r0 in (0..g.oh).step_by(tile) {
                    let rows = r0..(r0 + tile).min(g.oh);
                    let t = Window {
                        oh: rows.len(),
                        ..g
                    };
                    let len = g.ckk() * g.n * t.l();
                    let (mut a, mut b) = (vec![f32::NAN; len], vec![f32::NAN; len]);
                    form(&x, &t, g.oh, rows.start, &mut a);
                    im2col_by_rows(&x, &t, rows.start, &mut b);
                    assert!(same_bits(&a, &b), "{g:?} rows {rows:?}");
                }
            }
        }
    }

    /// The phase-plane im2col against the row-by-row one, on whole images
    /// and on tiles of output rows, at strides 1-3, odd and even sizes and
    /// paddings from none to wider than the kernel's half.
    #[test]
    fn shifted_im2col_matches_row_by_row() {
        let shifted: Vec<Window> = windows(1..=3).into_iter().filter(shifted_planes).collect();
        assert!(
            shifted.len() > 50,
            "{} windows took the shifted form",
            shifted.len()
        );
        matches_row_by_row(shifted, |x, t, oh, r0, out| {
            im2col_shifted(x, t, oh, r0, out)
        });
    }

    /// The table im2col against the row-by-row one, likewise, on the
    /// windows of at most [`TABLE_L`] output positions.
    #[test]
    fn table_im2col_matches_row_by_row() {
        let small: Vec<Window> = windows(1..=3)
            .into_iter()
            .filter(|g| g.l() <= TABLE_L)
            .collect();
        assert!(small.len() > 50, "{} windows took the table", small.len());
        matches_row_by_row(small, |x, t, _, r0, out| im2col_table(x, t, r0, out));
    }

    /// The shifted col2im against the row-by-row one, bit for bit, onto
    /// a gradient that already holds values (so the order of the terms
    /// shows), with infinities and NaNs among the terms.
    #[test]
    fn shifted_col2im_matches_row_by_row() {
        let same_width: Vec<Window> = windows(1..=1).into_iter().filter(|g| g.ow == g.w).collect();
        assert!(same_width.len() > 20, "{} windows", same_width.len());
        for g in same_width {
            let cols: Vec<f32> = (0..g.ckk() * g.n * g.l())
                .map(|i| match i % 97 {
                    5 => f32::INFINITY,
                    11 => f32::NAN,
                    v => (v as f32 * 0.37).sin() * 1e3,
                })
                .collect();
            let dx0: Vec<f32> = (0..g.n * g.c * g.h * g.w)
                .map(|i| (i as f32).cos())
                .collect();
            let (mut a, mut b) = (dx0.clone(), dx0);
            col2im_add_shifted(&cols, &g, &mut a);
            col2im_add_by_rows(&cols, &g, &mut b);
            assert!(same_bits(&a, &b), "{g:?}");
        }
    }

    /// The stride-2 adds of `add_every_other` against one strided add a
    /// value, on rows holding -0.0, NaN and infinities, at every length
    /// and offset up to 70.
    #[test]
    fn every_other_add_has_the_strided_adds_bits() {
        let value = |i: usize| match i % 13 {
            3 => -0.0,
            5 => f32::NAN,
            7 => f32::NEG_INFINITY,
            v => ((i * 7 + v) as f32 * 0.31).sin() * 1e2,
        };
        for m in 1..=70 {
            for off in 0..3 {
                let v: Vec<f32> = (0..m).map(|i| value(i + 3)).collect();
                let d0: Vec<f32> = (0..off + 2 * m + 2).map(value).collect();
                let mut want = d0.clone();
                for (t, &x) in v.iter().enumerate() {
                    want[off + 2 * t] += x;
                }
                let mut got = d0;
                add_every_other(&mut got[off..], &v);
                assert!(same_bits(&got, &want), "m {m}, offset {off}");
            }
        }
    }

    /// The separable pooling against a direct scan of each window in
    /// row-major order, on values with many ties and a few NaNs.
    #[test]
    fn max_pool_matches_direct_scan() {
        let mut state = 12345u32;
        let mut next = || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            state >> 8
        };
        for &(h, w, k, s, p) in &[
            (7, 9, 3, 2, 1),
            (8, 8, 2, 2, 0),
            (5, 6, 3, 1, 1),
            (9, 7, 4, 3, 2),
        ] {
            let (n, c) = (2, 3);
            let x: Vec<f32> = (0..n * c * h * w)
                .map(|_| match next() % 50 {
                    0 => f32::NAN,
                    v => (v % 4) as f32,
                })
                .collect();
            let g = Window::new([n, c, h, w], k, k, s, p).expect("window");
            let mut y = vec![0.0; n * c * g.l()];
            let mut arg = vec![0u32; y.len()];
            max_pool(&x, &g, &mut y, Some(&mut arg));
            let mut values = vec![0.0; y.len()];
            max_pool(&x, &g, &mut values, None);
            assert!(y
                .iter()
                .zip(&values)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
            for nc in 0..n * c {
                for oh in 0..g.oh {
                    for ow in 0..g.ow {
                        let (mut best, mut at) = (f32::NEG_INFINITY, usize::MAX);
                        for r in (oh * s) as isize - p as isize..(oh * s + k) as isize - p as isize
                        {
                            for q in
                                (ow * s) as isize - p as isize..(ow * s + k) as isize - p as isize
                            {
                                if r < 0 || q < 0 || r >= h as isize || q >= w as isize {
                                    continue;
                                }
                                let i = nc * h * w + r as usize * w + q as usize;
                                if best.is_nan() {
                                    continue;
                                }
                                if at == usize::MAX || x[i] > best || x[i].is_nan() {
                                    best = x[i];
                                    at = i;
                                }
                            }
                        }
                        let o = nc * g.l() + oh * g.ow + ow;
                        assert_eq!(
                            arg[o] as usize, at,
                            "window {nc},{oh},{ow} of {h}x{w} k{k} s{s} p{p}"
                        );
                        assert!(y[o] == best || (y[o].is_nan() && best.is_nan()));
                    }
                }
            }
        }
    }
}
