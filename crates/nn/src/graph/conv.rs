//! 2-d convolution: im2col and one matrix product per image (or one over the
//! batch for small outputs), its row-tiled and threaded forms, the form
//! without a column matrix for short reductions, and its backward.

use super::norm::{BnInputs, Folded};
use super::*;

/// One image of a convolution: `yn` (`[O, L]`) from `xn` (`[C, H, W]`),
/// the weight `wv` and the bias (added while the output is in cache, and
/// then `after`), in tiles of `tile` output rows; `cols` holds
/// `ckk x tile ow` values, `part` `o x tile ow` (unused when one tile
/// covers the image).
#[allow(clippy::too_many_arguments)]
fn conv_image(
    xn: &[f32],
    wv: &[f32],
    (bias, after): (Option<&[f32]>, Option<&Folded>),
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
        if let Some(b) = bias {
            add_bias(yn, b, l);
        }
        if let Some(f) = after {
            f.planes(yn, l);
        }
        return;
    }
    for r0 in (0..one.oh).step_by(tile) {
        let r1 = (r0 + tile).min(one.oh);
        let nc = (r1 - r0) * one.ow;
        let p = &mut part[..o * nc];
        conv_tile(xn, wv, one, o, r0..r1, cols, p);
        for (oc, src) in p.chunks(nc).enumerate() {
            let dst = &mut yn[oc * l + r0 * one.ow..][..nc];
            match bias {
                Some(b) => dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v + b[oc]),
                None => dst.copy_from_slice(src),
            }
            if let Some(f) = after {
                f.apply(oc, dst);
            }
        }
    }
}

/// Whether [`conv_image_direct`] takes a convolution: a kernel of more
/// than one offset at strides up to 4, on a CPU the short-reduction
/// kernel is written for, whose reduction is one part of that kernel's
/// ([`crate::small_k::MAX_K`]), or two on output rows at least
/// [`LONG_DIRECT_OW`] wide.
fn direct(win: &Window) -> bool {
    let k = win.ckk();
    win.kh * win.kw > 1
        && win.stride <= 4
        && (k <= crate::small_k::MAX_K
            || (k <= 2 * crate::small_k::MAX_K && win.ow >= LONG_DIRECT_OW))
        && crate::small_k::available()
}

/// The narrowest output rows for which a reduction of two parts of the
/// short-reduction kernel (321-640: a 3 x 3 kernel over 64 channels)
/// goes without a column matrix. From 32 columns on it was 0-17 % faster
/// than im2col and faer's product (the im2col's 10-22 % saved); at 16 it
/// was 10 % slower, and three parts or more (1 152 and up) were 0-25 %
/// slower at every width.
const LONG_DIRECT_OW: usize = 32;

/// Bytes of one band of [`conv_image_direct`]'s phase planes: half of one
/// core's L2 on this machine kind, so the band's rows stay in cache while
/// every output row that reads them is formed.
const PHASE_BAND: usize = 1 << 19;

/// One image of a convolution without a column matrix, in bands of output
/// rows: the rows of the input's padded phase planes the band reads
/// (`kernels::padded_phases`), then per output row one product of the
/// weight with the rows of those planes that row reads
/// (`small_k::gemm_rows`), the bias added as the product is stored. With
/// threads and at least 8 output rows for each, the rows are split between
/// them (each thread forms its own bands' planes and writes its rows of
/// every channel plane), else the output channels. The values are those of
/// im2col and the same kernel, bias added after, whichever the split;
/// `after` goes over each band's rows once they are formed.
fn conv_image_direct(
    xn: &[f32],
    wv: &[f32],
    (bias, after): (Option<&[f32]>, Option<&Folded>),
    one: &Window,
    o: usize,
    yn: &mut [f32],
) {
    use rayon::prelude::*;
    let l = one.l();
    if let Some(share) = row_shares(one) {
        // An equal share of the output rows to each thread, its rows of
        // every channel plane taken from each plane.
        let d = Direct::new(one, share);
        let mut parts: Vec<Vec<&mut [f32]>> = Vec::new();
        for plane in yn.chunks_mut(l) {
            for (t, rows) in plane.chunks_mut(share * one.ow).enumerate() {
                if t == parts.len() {
                    parts.push(Vec::with_capacity(o));
                }
                parts[t].push(rows);
            }
        }
        parts
            .into_par_iter()
            .enumerate()
            .for_each(|(t, mut planes)| {
                crate::sequential(|| {
                    with_direct_buffer(d.need, |ph| {
                        let r0 = t * share;
                        let r1 = (r0 + share).min(one.oh);
                        for b0 in (r0..r1).step_by(d.band) {
                            let b1 = (b0 + d.band).min(r1);
                            crate::kernels::padded_phases(xn, one, b0..b0 + d.bh, ph);
                            let out = Out::Each(&mut planes, r0);
                            d.product(ph, (wv, bias), one, b0..b1, 0..o, out);
                            if let Some(f) = after {
                                let band = (b0 - r0) * one.ow..(b1 - r0) * one.ow;
                                for (c, p) in planes.iter_mut().enumerate() {
                                    f.apply(c, &mut p[band.clone()]);
                                }
                            }
                        }
                    });
                });
            });
        return;
    }
    let d = Direct::new(one, one.oh);
    let parts = crate::kernel_threads().min(o.div_ceil(8));
    // Channels per part in multiples of 8, a multiple of the kernel's row
    // block with either vector width.
    let per = o.div_ceil(parts).next_multiple_of(8);
    with_direct_buffer(d.need, |ph| {
        for r0 in (0..one.oh).step_by(d.band) {
            let r1 = (r0 + d.band).min(one.oh);
            crate::kernels::padded_phases(xn, one, r0..r0 + d.bh, ph);
            let planes: &[f32] = ph;
            let run = |co: usize, y: &mut [f32]| {
                let m = y.len() / l;
                d.product(
                    planes,
                    (wv, bias),
                    one,
                    r0..r1,
                    co..co + m,
                    Out::Strided(&mut *y, l),
                );
                if let Some(f) = after {
                    for (ci, p) in y.chunks_mut(l).enumerate() {
                        f.apply(co + ci, &mut p[r0 * one.ow..r1 * one.ow]);
                    }
                }
            };
            if parts > 1 {
                yn.par_chunks_mut(per * l)
                    .enumerate()
                    .for_each(|(i, y)| crate::sequential(|| run(i * per, y)));
            } else {
                run(0, yn);
            }
        }
    });
}

/// The band geometry of [`conv_image_direct`] for one image.
struct Direct {
    /// Output rows per band.
    band: usize,
    /// Phase rows a band holds (`band` plus the kernel's reach).
    bh: usize,
    /// Values of one band's phase planes.
    need: usize,
    /// Width of a phase plane.
    pw: usize,
    /// Where each reduction index's value for the band's first output
    /// row's first column lies in the band's planes.
    off: Vec<usize>,
}

impl Direct {
    /// Bands of at most `most` rows.
    fn new(one: &Window, most: usize) -> Self {
        let (s, (_, pw)) = (one.stride, crate::kernels::phase_dims(one));
        let (kk, reach) = (one.kh * one.kw, (one.kh - 1) / s);
        let row_bytes = 4 * one.c * s * s * pw;
        let band = (PHASE_BAND / row_bytes.max(1))
            .saturating_sub(reach)
            .clamp(1, most.clamp(1, one.oh));
        // Always `bh` phase rows, so that `off` holds for every band (rows
        // past the planes' end are zeros).
        let bh = band + reach;
        let off = (0..one.ckk())
            .map(|q| {
                let (c, ki, kj) = (q / kk, (q % kk) / one.kw, q % one.kw);
                ((c * s + ki % s) * s + kj % s) * bh * pw + (ki / s) * pw + kj / s
            })
            .collect();
        Direct {
            band,
            bh,
            need: one.c * s * s * bh * pw,
            pw,
            off,
        }
    }

    /// Output rows `rows` of channels `chans` from the band's planes
    /// (formed from row `rows.start`) into `out`. Rows `pw` apart in the
    /// planes, a run of [`Direct::joined`] output rows is one product over
    /// the span from the first's first column to the last's last, the
    /// `pw - ow` columns between two rows computed and dropped: a row
    /// narrower than a few of the kernel's column blocks would leave most
    /// of its last block empty. The values are those of one product a row.
    fn product(
        &self,
        planes: &[f32],
        (wv, bias): (&[f32], Option<&[f32]>),
        one: &Window,
        rows: std::ops::Range<usize>,
        chans: std::ops::Range<usize>,
        mut out: Out<'_, '_>,
    ) {
        use crate::small_k::{gemm_rows, Each, Strided};
        let (ckk, m, ow) = (one.ckk(), chans.len(), one.ow);
        let a = &wv[chans.start * ckk..][..m * ckk];
        let b = bias.map(|b| &b[chans]);
        let planes = &planes[..self.need];
        let mut at = self.off.clone();
        let joined = self.joined(ow, rows.len());
        let mut oi = rows.start;
        while oi < rows.end {
            let shift = (oi - rows.start) * self.pw;
            at.iter_mut()
                .zip(&self.off)
                .for_each(|(r, &f)| *r = f + shift);
            let run = joined.min(rows.end - oi);
            if run > 1 {
                let span = (run - 1) * self.pw + ow;
                with_span_buffer(m * span, |t| {
                    let dst = Strided { data: t, ldd: span };
                    let done = gemm_rows(dst, m, span, a, planes, &at, b);
                    debug_assert!(done);
                    for (c, sums) in t.chunks_exact(span).enumerate() {
                        for q in 0..run {
                            let src = &sums[q * self.pw..][..ow];
                            out.row(c, oi + q, ow)[..ow].copy_from_slice(src);
                        }
                    }
                });
                oi += run;
                continue;
            }
            let done = match &mut out {
                Out::Strided(y, ldd) => {
                    let data = &mut y[oi * ow..];
                    gemm_rows(Strided { data, ldd: *ldd }, m, ow, a, planes, &at, b)
                }
                Out::Each(y, first) => {
                    let from = (oi - *first) * ow;
                    gemm_rows(Each { rows: y, from }, m, ow, a, planes, &at, b)
                }
            };
            debug_assert!(done);
            oi += 1;
        }
    }

    /// Output rows of width `ow` one product takes together (of at most
    /// `most`): the run whose span, rounded up to the kernel's column
    /// blocks, wastes the smallest share of its columns, within
    /// [`SPAN_COLS`] columns; one row where a row alone uses at least
    /// [`ONE_ROW_USE`] of its blocks' columns (there the copy out of the
    /// span costs what the columns save: measured even at widths 128 and
    /// 256, and 25-40 % faster at 32 and 64).
    fn joined(&self, ow: usize, most: usize) -> usize {
        let nb = crate::small_k::block_cols();
        let used = |r: usize| {
            let span = (r - 1) * self.pw + ow;
            (r * ow) as f64 / span.next_multiple_of(nb) as f64
        };
        if used(1) >= ONE_ROW_USE {
            return 1;
        }
        let most = most
            .min((SPAN_COLS.saturating_sub(ow) / self.pw) + 1)
            .max(1);
        (1..=most).fold(1, |best, r| if used(r) > used(best) { r } else { best })
    }
}

/// The most columns of one product over several output rows' span in
/// [`Direct::product`]: its sums, a few hundred columns of every output
/// channel, stay in L2 until they are copied out.
const SPAN_COLS: usize = 512;

/// The share of its blocks' columns a row alone must use for
/// [`Direct::product`] to take it alone.
const ONE_ROW_USE: f64 = 0.8;

/// Where [`Direct::product`] puts output row `i` of channel `c`.
enum Out<'a, 'b> {
    /// At `c ldd + i ow` in one slice.
    Strided(&'a mut [f32], usize),
    /// At `(i - first) ow` in slice `c` (one thread's share of each
    /// channel plane, from row `first`).
    Each(&'a mut [&'b mut [f32]], usize),
}

impl Out<'_, '_> {
    /// Output row `i` (rows `ow` wide) of channel `c`, from its first
    /// value on.
    fn row(&mut self, c: usize, i: usize, ow: usize) -> &mut [f32] {
        match self {
            Out::Strided(y, ldd) => &mut y[c * *ldd + i * ow..],
            Out::Each(y, first) => &mut y[c][(i - *first) * ow..],
        }
    }
}

/// Runs `f` on this thread's buffer for [`conv_image_direct`], at least
/// `len` values (kept from call to call; `f` writes every value it reads).
/// Taken out while in use: `f` may wait on other threads' work, which may
/// convolve on this thread.
fn with_direct_buffer<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    with_buffer(&DIRECT_BUFFER, len, f)
}

/// [`with_direct_buffer`] for the sums of [`Direct::product`] over a span
/// of output rows (`f` reads only values it wrote).
fn with_span_buffer<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    with_buffer(&SPAN_BUFFER, len, f)
}

/// Runs `f` on at least `len` values of this thread's buffer `key`.
fn with_buffer<R>(
    key: &'static std::thread::LocalKey<std::cell::RefCell<Vec<f32>>>,
    len: usize,
    f: impl FnOnce(&mut [f32]) -> R,
) -> R {
    let mut buf = key.take();
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    let r = f(&mut buf[..len]);
    key.set(buf);
    r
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

/// The fewest output positions for which one image's input-gradient
/// product on several threads splits its rows over the short-reduction
/// kernel (whose register block is 48 columns wide); smaller ones keep
/// faer's product, split inside.
const SPLIT_ROWS_COLS: usize = 256;

/// [`conv_gemm`] on the kernel threads, each taking an equal share of
/// `dst`'s rows (in multiples of 8, the short-reduction kernel's row
/// block) as one sequential product.
fn gemm_split_rows(dst: &mut [f32], m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) {
    use rayon::prelude::*;
    let rows = m
        .div_ceil(crate::kernel_threads())
        .next_multiple_of(8)
        .max(8);
    dst[..m * n]
        .par_chunks_mut(rows * n)
        .zip(a[..m * k].par_chunks(rows * k))
        .for_each(|(d, a)| crate::sequential(|| conv_gemm(d, d.len() / n, n, k, a, b)));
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
    (bias, after): (Option<&[f32]>, Option<&Folded>),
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
            let (dst, src) = (&mut yc[r.start * ow..][..nc], &tm[off + oc * nc..][..nc]);
            match bias {
                Some(b) => dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v + b[oc]),
                None => dst.copy_from_slice(src),
            }
            if let Some(f) = after {
                f.apply(oc, dst);
            }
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
    // the input gradient's product, when it applies: sequential products
    // (one thread, or groups of images each on its own), or one group on
    // several threads splitting the product's rows (outputs of at least
    // [`SPLIT_ROWS_COLS`] positions).
    let sequential_products = groups > 1 || crate::kernel_threads() == 1;
    let split_rows = !sequential_products && l >= SPLIT_ROWS_COLS && crate::small_k::available();
    let wt = (nx && o <= crate::small_k::MAX_K && (sequential_products || split_rows)).then(|| {
        let mut t = alloc_dirty(pool, &[ckk, o]);
        crate::kernels::transpose(wv, o, ckk, t.data_mut());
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
                    weight_grad(
                        &xd[n * chw..][..chw],
                        &one,
                        dy,
                        o,
                        c.data_mut(),
                        dw.data_mut(),
                    );
                }
                if let Some(dxg) = dxp.as_deref_mut() {
                    match &wt {
                        Some(t) if !split_rows => conv_gemm(c.data_mut(), ckk, l, o, t.data(), dy),
                        Some(t) => gemm_split_rows(c.data_mut(), ckk, l, o, t.data(), dy),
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

/// Adds one image's weight gradient, `dy (o x l) * colsᵀ`, to `dw`
/// (`o x ckk`), unfolding the input in tiles of output rows whose columns
/// stay in cache while they are multiplied (`cols` holds at least one
/// tile; with threads and room for a tile each, the rows are split
/// between them).
fn weight_grad(xn: &[f32], one: &Window, dy: &[f32], o: usize, cols: &mut [f32], dw: &mut [f32]) {
    use rayon::prelude::*;
    let (ckk, l, ow) = (one.ckk(), one.l(), one.ow);
    let tile = (COL_TILE / (ckk * ow).max(1)).clamp(1, one.oh);
    let tiles = |rows: std::ops::Range<usize>, tile: usize, cols: &mut [f32], dw: &mut [f32]| {
        for r0 in rows.clone().step_by(tile) {
            let r1 = (r0 + tile).min(rows.end);
            let nc = (r1 - r0) * ow;
            let c = &mut cols[..ckk * nc];
            im2col_rows(xn, one, r0..r1, c);
            gemm_add_abt(dw, o, ckk, nc, &dy[r0 * ow..], l, c);
        }
    };
    // A small gradient over many output rows (a first layer's): an equal
    // share of the rows to each thread, each thread's tiles into its own
    // partial gradient, the partials then added in thread order. One
    // product over all the rows' reduction, split inside, leaves the
    // threads waiting on each other.
    let threads = crate::kernel_threads();
    let split = row_shares(one)
        .map(|share| (share, tile.min(share)))
        .filter(|&(_, t)| o * ckk <= SPLIT_GRAD && cols.len() >= threads * ckk * t * ow);
    let Some((share, tile)) = split else {
        tiles(0..one.oh, tile, cols, dw);
        return;
    };
    let mut partials: Vec<Vec<f32>> = (1..threads).map(|_| vec![0.0; o * ckk]).collect();
    let mut parts: Vec<&mut [f32]> = std::iter::once(&mut dw[..o * ckk])
        .chain(partials.iter_mut().map(|p| &mut p[..]))
        .collect();
    parts
        .par_iter_mut()
        .zip(cols.par_chunks_mut(ckk * tile * ow))
        .enumerate()
        .for_each(|(t, (part, c))| {
            let rows = (t * share).min(one.oh)..((t + 1) * share).min(one.oh);
            crate::sequential(|| tiles(rows, tile, c, part));
        });
    for p in &partials {
        dw.iter_mut().zip(p).for_each(|(d, v)| *d += v);
    }
}

/// Output rows per thread when one image's rows are split between the
/// threads: with more than one thread and at least 8 rows for each.
fn row_shares(one: &Window) -> Option<usize> {
    let threads = crate::kernel_threads();
    (threads > 1 && one.oh >= 8 * threads).then(|| one.oh.div_ceil(threads))
}

/// The largest weight gradient (values) that [`weight_grad`] forms in
/// per-thread partials: beyond it, the product's output is large enough
/// for the general product to split well.
const SPLIT_GRAD: usize = 1 << 15;

/// Runs `run(first, images, buf)` on groups of the images of `y` (`len`
/// values each), one group per buffer of `bufs`: with more than one, the
/// groups run in parallel, each sequential inside.
fn for_image_groups<B: Send>(
    y: &mut [f32],
    len: usize,
    bufs: &mut [B],
    run: impl Fn(usize, &mut [f32], &mut B) + Sync,
) {
    use rayon::prelude::*;
    let per = (y.len() / len.max(1)).div_ceil(bufs.len().max(1)).max(1);
    match bufs {
        [] => {}
        [one] => run(0, y, one),
        _ => y
            .par_chunks_mut(per * len)
            .zip(bufs.par_iter_mut())
            .enumerate()
            .for_each(|(gi, (yc, buf))| crate::sequential(|| run(gi * per, yc, buf))),
    }
}

/// Adds `bias[c]` to every value of channel `c`'s planes (`l` values each)
/// of `y` (`[.., O, l]`).
fn add_bias(y: &mut [f32], bias: &[f32], l: usize) {
    let o = bias.len();
    for (i, plane) in y.chunks_mut(l).enumerate() {
        let bo = bias[i % o];
        plane.iter_mut().for_each(|v| *v += bo);
    }
}

thread_local! {
    /// [`conv_image_direct`]'s phase planes, kept per thread from call to
    /// call.
    static DIRECT_BUFFER: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// [`Direct::product`]'s sums over a span of output rows, likewise.
    static SPAN_BUFFER: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Values of the column matrix per forward tile (1 MiB of f32, half of
/// one core's 2 MiB L2 on this machine kind): the unfolded input of a tile is multiplied
/// while it is still in cache, and the tile's product is large enough for
/// the matrix kernel (a 256 KiB tile, one output row at ResNet18's widths,
/// was measured slower).
const COL_TILE: usize = 1 << 18;

/// The largest planes of one image (bytes) that [`Graph::conv_bn_chain`]
/// hands from one layer to the next image by image: twice one core's L2
/// on this machine kind. Larger ones would leave the cache before the
/// next layer reads them, as they do layer by layer.
const CHAIN_BYTES: usize = 1 << 21;

/// One layer of [`Graph::conv2d_batch_norm`] or [`Graph::conv_bn_chain`]: a convolution (weight `[O, C,
/// kh, kw]`, optional bias `[O]`, stride, zero padding) then batch norm,
/// and a ReLU with `relu`.
#[derive(Clone, Copy, Debug)]
pub struct ConvBn {
    /// The convolution's weight.
    pub weight: Var,
    /// Its bias.
    pub bias: Option<Var>,
    /// Stride.
    pub stride: usize,
    /// Zero padding on every side.
    pub pad: usize,
    /// The batch norm after it.
    pub bn: BnInputs,
    /// Whether a ReLU follows.
    pub relu: bool,
}

/// Whether a convolution runs image by image (large outputs, where one
/// product per image is efficient and needs no reordering) or as one
/// product over the batch (small outputs).
fn per_image(win: &Window) -> bool {
    win.n == 1 || win.l() >= 256
}

impl<'p> Graph<'p> {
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
        let (y, win) = self.conv_values(x, w, b, stride, pad, None)?;
        let grad = self.needs(x) || self.needs(w) || b.is_some_and(|b| self.needs(b));
        Ok(self.push(y, Op::Conv { x, w, b, win }, grad))
    }

    /// `layers` one after the other, each a [`Graph::conv2d_batch_norm`],
    /// with the same values. In evaluation mode, where no gradient flows
    /// back, the leading layers that take the form without a column
    /// matrix (two or more of them, each but the last with at most
    /// [`CHAIN_BYTES`] of output an image) run image by image: each image
    /// goes through all of them before the next starts, its planes between
    /// layers in one scratch buffer per layer that stays in cache, and only
    /// the last layer's output is kept. The rest run as
    /// [`Graph::conv2d_batch_norm`] does.
    ///
    /// # Errors
    /// As [`Graph::conv2d_batch_norm`].
    pub fn conv_bn_chain(&mut self, x: Var, layers: &[ConvBn]) -> Result<Var, NnError> {
        let mut y = x;
        let mut done = 0;
        let vars = layers
            .iter()
            .flat_map(|l| [l.weight, l.bn.weight, l.bn.bias].into_iter().chain(l.bias));
        if self.folds_bn(std::iter::once(x).chain(vars)) {
            let mut xs = self.dims4("conv2d", x)?;
            let mut run = Vec::new();
            for l in layers {
                let (win, o) = self.conv_window(xs, l.weight, l.bias, l.stride, l.pad)?;
                let fits = run
                    .last()
                    .is_none_or(|(w, o, _): &(Window, usize, Folded)| 4 * o * w.l() <= CHAIN_BYTES);
                if !(per_image(&win) && direct(&win) && fits) {
                    break;
                }
                run.push((win, o, self.folded_bn(&l.bn, o, l.relu)?));
                xs = [win.n, o, win.oh, win.ow];
            }
            if run.len() >= 2 {
                y = self.chain_direct(x, &layers[..run.len()], &run);
                done = run.len();
            }
        }
        for l in &layers[done..] {
            y = self.conv2d_batch_norm(y, *l)?;
        }
        Ok(y)
    }

    /// The image-by-image run of [`Graph::conv_bn_chain`]: `run` holds
    /// each layer's window (checked), output channels and folded batch
    /// norm. Groups of images on threads as [`Graph::conv2d`] has them, so
    /// each layer's values are those of its own op.
    fn chain_direct(&mut self, x: Var, layers: &[ConvBn], run: &[(Window, usize, Folded)]) -> Var {
        let (last, o) = match run.last() {
            Some((w, o, _)) => (*w, *o),
            None => return x,
        };
        let out = o * last.l();
        let mut y = self.alloc_dirty(&[last.n, o, last.oh, last.ow]);
        let inner = &run[..run.len() - 1];
        let mut bufs: Vec<Vec<Tensor>> = (0..crate::image_groups(last.n))
            .map(|_| {
                inner
                    .iter()
                    .map(|(w, o, _)| self.alloc_dirty(&[o * w.l()]))
                    .collect()
            })
            .collect();
        {
            let first = &run[0].0;
            let chw = first.c * first.h * first.w;
            let xd = self.value(x).data();
            let weights: Vec<(&[f32], Option<&[f32]>)> = layers
                .iter()
                .map(|l| {
                    let b = l.bias.map(|b| self.value(b).data());
                    (self.value(l.weight).data(), b)
                })
                .collect();
            let layer = |i: usize, input: &[f32], output: &mut [f32]| {
                let (win, o, after) = &run[i];
                let (wv, bias) = weights[i];
                let one = Window { n: 1, ..*win };
                conv_image_direct(input, wv, (bias, Some(after)), &one, *o, output);
            };
            for_image_groups(y.data_mut(), out, &mut bufs, |n0, yc, scratch| {
                for (j, yn) in yc.chunks_mut(out).enumerate() {
                    let xn = &xd[(n0 + j) * chw..][..chw];
                    for i in 0..scratch.len() {
                        let (before, rest) = scratch.split_at_mut(i);
                        let input = before.last().map_or(xn, |t| t.data());
                        layer(i, input, rest[0].data_mut());
                    }
                    layer(scratch.len(), scratch.last().map_or(xn, |t| t.data()), yn);
                }
            });
        }
        for t in bufs.into_iter().flatten() {
            self.free(t);
        }
        self.push(y, Op::Leaf, false)
    }

    /// The window of a convolution of an input of shape `xs` by `w` (and
    /// bias `b`), and its output channels, after checking their shapes.
    fn conv_window(
        &self,
        xs: [usize; 4],
        w: Var,
        b: Option<Var>,
        stride: usize,
        pad: usize,
    ) -> Result<(Window, usize), NnError> {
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
        Ok((win, ws[0]))
    }

    /// [`Graph::conv2d`]'s output and window, `after` applied to each
    /// block of the output once it is formed (bias included).
    pub(super) fn conv_values(
        &mut self,
        x: Var,
        w: Var,
        b: Option<Var>,
        stride: usize,
        pad: usize,
        after: Option<&Folded>,
    ) -> Result<(Tensor, Window), NnError> {
        let xs = self.dims4("conv2d", x)?;
        let (win, o) = self.conv_window(xs, w, b, stride, pad)?;
        let (ckk, l, nl) = (win.ckk(), win.l(), win.n * win.l());
        let mut y = self.alloc_dirty(&[win.n, o, win.oh, win.ow]);
        let threads = crate::kernel_threads();
        let cols = if per_image(&win) && direct(&win) {
            // Short reductions: no column matrix, the product reads the
            // input's padded phase planes; with threads, groups of images
            // in parallel (or one image's output channels split).
            let one = Window { n: 1, ..win };
            let chw = xs[1] * xs[2] * xs[3];
            let (xd, wv) = (self.value(x).data(), self.value(w).data());
            let bias = b.map(|b| self.value(b).data());
            let mut none = vec![(); crate::image_groups(win.n)];
            for_image_groups(y.data_mut(), o * l, &mut none, |n0, yc, ()| {
                for (j, yn) in yc.chunks_mut(o * l).enumerate() {
                    let n = n0 + j;
                    conv_image_direct(&xd[n * chw..][..chw], wv, (bias, after), &one, o, yn);
                }
            });
            Tensor::default()
        } else if win.n == 1 && threads > 1 && win.oh >= 2 {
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
                (b.map(|b| self.value(b).data()), after),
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
                let bias = b.map(|b| self.value(b).data());
                for_image_groups(y.data_mut(), o * l, &mut bufs, |n0, yc, (cols, part)| {
                    for (j, yn) in yc.chunks_mut(o * l).enumerate() {
                        let n = n0 + j;
                        conv_image(
                            &xd[n * chw..][..chw],
                            wv,
                            (bias, after),
                            &one,
                            o,
                            tile,
                            yn,
                            cols.data_mut(),
                            part.data_mut(),
                        );
                    }
                });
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
            if let Some(b) = b {
                add_bias(yd, self.value(b).data(), l);
            }
            if let Some(f) = after {
                f.planes(yd, l);
            }
            self.free(tmp);
            cols
        };
        if !cols.data().is_empty() {
            self.free(cols);
        }
        Ok((y, win))
    }
}

/// The backward of this file's ops.
pub(super) fn backward(c: &mut Back<'_>, op: &Op, gy: &Tensor) {
    let gyd = gy.data();
    let (nodes, params, pool, g) = (c.nodes, c.params, &mut *c.pool, &mut *c.g);
    let v = |x: Var| val(nodes, params, x);
    let needs = |x: Var| nodes[x.0].grad;
    if let Op::Conv { x, w, b, win } = op {
        let (o, ckk, l, nl) = (v(*w).shape()[0], win.ckk(), win.l(), win.n * win.l());
        if let Some(b) = b {
            if let Some(db) = slot(nodes, params, pool, g, *b) {
                // Each plane's sum in vector lanes, blocks added in f64
                // (in parallel when allowed), added in plane order.
                let sums = crate::kernels::plane_sums(gyd, l, |_, plane| {
                    crate::kernels::sum_f64(plane, |v| v)
                });
                for (p, s) in sums.into_iter().enumerate() {
                    db[p % o] += s as f32;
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
                    td[oc * nl + n * l..][..l].copy_from_slice(&gyd[(n * o + oc) * l..][..l]);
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Rng;

    /// The direct form gives the bits of im2col, the same kernel and the
    /// bias added after, over strides 1-4, paddings 0-3 (stride 2 at each),
    /// kernels 2-7, channel counts with partial row blocks, output rows
    /// taken alone and joined, and reductions of one part and of two.
    #[test]
    fn the_direct_form_has_the_bits_of_the_unfolded_one() {
        let mut rng = Rng::new(11);
        let geoms = [
            // c, h, w, o, k, stride, pad
            (5, 64, 62, 20, 3, 2, 1),
            (3, 33, 31, 9, 7, 2, 3),
            (2, 11, 13, 5, 5, 3, 2),
            (4, 17, 10, 17, 2, 1, 0),
            (1, 40, 33, 3, 4, 4, 3),
            (32, 20, 18, 8, 3, 2, 1),
            (6, 9, 9, 16, 3, 1, 1),
            // Stride 2 at even paddings, and an input column no output reads.
            (3, 21, 23, 8, 3, 2, 0),
            (2, 30, 29, 8, 5, 2, 2),
            (4, 17, 25, 8, 2, 2, 0),
            // Rows split between threads, shares shorter than a band.
            (2, 96, 40, 24, 3, 1, 1),
            // Several bands of output rows, the last one partial.
            (32, 200, 190, 8, 3, 2, 1),
            (3, 301, 300, 16, 7, 2, 3),
            // Rows narrow enough to be joined into one product: split
            // between threads, at stride 1, and over several bands.
            (3, 128, 64, 16, 3, 2, 1),
            (4, 40, 20, 8, 3, 1, 1),
            (32, 200, 60, 8, 3, 2, 1),
            // Reductions of two parts (576 and 360), at strides 2 and 1.
            (64, 64, 64, 9, 3, 2, 1),
            (40, 34, 40, 8, 3, 1, 1),
            // Two parts on rows too narrow: im2col.
            (64, 30, 30, 8, 3, 2, 1),
        ];
        for &(c, h, w, o, k, stride, pad) in &geoms {
            let win =
                Window::new([1, c, h, w], k, k, stride, pad).unwrap_or_else(|| panic!("window"));
            if !direct(&win) {
                assert!(!crate::small_k::available() || win.ckk() > crate::small_k::MAX_K);
                continue;
            }
            let x: Vec<f32> = (0..c * h * w).map(|_| rng.normal()).collect();
            let wv: Vec<f32> = (0..o * win.ckk()).map(|_| rng.normal()).collect();
            let bias: Vec<f32> = (0..o).map(|_| rng.normal()).collect();
            let l = win.l();
            let mut cols = vec![0.0; win.ckk() * l];
            im2col(&x, &win, &mut cols);
            let mut want = vec![0.0; o * l];
            // The same kernel over the column matrix's rows (in parts of
            // its reduction where it is long).
            let rows: Vec<usize> = (0..win.ckk()).map(|p| p * l).collect();
            let dst = crate::small_k::Strided {
                data: &mut want,
                ldd: l,
            };
            assert!(crate::small_k::gemm_rows(
                dst, o, l, &wv, &cols, &rows, None
            ));
            add_bias(&mut want, &bias, l);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            // One thread, then the rows or the channels split between two
            // and three (uneven shares).
            for threads in [1, 2, 3] {
                let mut got = vec![f32::NAN; o * l];
                let run = || {
                    crate::with_threads(threads, || {
                        conv_image_direct(&x, &wv, (Some(&bias), None), &win, o, &mut got)
                    })
                };
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap_or_else(|e| panic!("{e}"))
                    .install(run);
                assert_eq!(
                    bits(&got),
                    bits(&want),
                    "{c}x{h}x{w} -> {o}, k {k} s {stride} p {pad}, {threads} threads"
                );
            }
        }
    }
}
