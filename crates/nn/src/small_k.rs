//! A matrix product for convolutions with a short reduction (few input
//! channels): `dst (m x n) = a (m x k) * b (k x n)`, all row-major, in
//! register blocks of 8 rows of `a` by 48 columns of `b` with AVX-512
//! (2 by 32 with AVX2).
//! Each column block of `b` is packed into one contiguous panel, which
//! every row block then reads; faer's general kernel is far from its peak
//! at these shapes (k = 45 and 288 in the map encoder's first two layers,
//! 147 in ResNet18's stem). Over a table of rows (a convolution without a
//! column matrix) a longer reduction runs in parts of [`MAX_K`], each
//! part's sums added to those before. Sequential: callers parallelise
//! over tiles or images.
//! Written once over `pulp`'s vector types: AVX-512 and AVX2 + FMA from
//! one source, chosen at run time.

use pulp::{Simd, WithSimd};

/// Reductions up to this length take the dense product [`gemm`] (when
/// the CPU has AVX-512 or AVX2 with FMA; longer ones go to faer), and
/// [`gemm_rows`] in one part; its longer ones run in parts of this length.
pub(crate) const MAX_K: usize = 320;

/// `dst = a * b` through the kernel. Returns `false`, leaving `dst`
/// untouched, where the kernel does not apply (no vector unit it is
/// written for, `k` above [`MAX_K`], or an empty product); the caller then
/// uses the general product.
///
/// # Panics
/// Slices shorter than the shapes say.
pub(crate) fn gemm(dst: &mut [f32], m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> bool {
    if m == 0 || n == 0 || k == 0 || k > MAX_K {
        return false;
    }
    assert!(dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    pulp::Arch::new().dispatch(Product {
        dst: Strided {
            data: &mut dst[..m * n],
            ldd: n,
        },
        m,
        n,
        k,
        a: &a[..m * k],
        b: &b[..k * n],
        rows: Dense(n),
        bias: None,
        in_place: false,
    })
}

/// `dst = a * b + bias` through the kernel, where row `p` of `b` is
/// `b[rows[p]..][..n]` (rows anywhere in `b`, such as the shifted rows of
/// a convolution's padded input planes) and row `i` of `dst` is
/// `dst.row(i)[..n]` (rows `ldd` apart in one slice, or each in a slice of
/// its own); `bias[i]` is added to row `i` after the product (the bits of
/// adding it to the product's values). Returns `false`, leaving `dst`
/// untouched, where the kernel does not apply (no vector unit it is
/// written for, or an empty product).
///
/// The reduction's length is `rows.len()`, of any length: beyond
/// [`MAX_K`], in parts.
///
/// # Panics
/// Slices shorter than the shapes say, a row of `b` past its end.
pub(crate) fn gemm_rows(
    dst: impl RowsMut,
    m: usize,
    n: usize,
    a: &[f32],
    b: &[f32],
    rows: &[usize],
    bias: Option<&[f32]>,
) -> bool {
    let k = rows.len();
    if m == 0 || n == 0 || k == 0 {
        return false;
    }
    assert!(dst.holds(m, n) && a.len() >= m * k);
    assert!(rows.iter().all(|&r| r + n <= b.len()));
    assert!(bias.is_none_or(|v| v.len() >= m));
    pulp::Arch::new().dispatch(Product {
        dst,
        m,
        n,
        k,
        a: &a[..m * k],
        b,
        rows,
        bias,
        in_place: true,
    })
}

/// Where the rows of a product's output lie.
pub(crate) trait RowsMut {
    /// Row `i` from its first value on.
    fn row(&mut self, i: usize) -> &mut [f32];
    /// Whether rows `0..m` each hold `n` values.
    fn holds(&self, m: usize, n: usize) -> bool;
}

/// Rows `ldd` apart in one slice.
pub(crate) struct Strided<'a> {
    pub(crate) data: &'a mut [f32],
    pub(crate) ldd: usize,
}

impl RowsMut for Strided<'_> {
    #[inline(always)]
    fn row(&mut self, i: usize) -> &mut [f32] {
        &mut self.data[i * self.ldd..]
    }
    fn holds(&self, m: usize, n: usize) -> bool {
        self.ldd >= n && self.data.len() >= (m - 1) * self.ldd + n
    }
}

/// Row `i` at `from` in slice `i` (say one thread's share of each channel
/// plane of a convolution's output).
pub(crate) struct Each<'a, 'b> {
    pub(crate) rows: &'a mut [&'b mut [f32]],
    pub(crate) from: usize,
}

impl RowsMut for Each<'_, '_> {
    #[inline(always)]
    fn row(&mut self, i: usize) -> &mut [f32] {
        &mut self.rows[i][self.from..]
    }
    fn holds(&self, m: usize, n: usize) -> bool {
        self.rows.len() >= m && self.rows[..m].iter().all(|r| r.len() >= self.from + n)
    }
}

/// The most bytes of `b` one column block may span for a product over a
/// table of rows to read them where they lie: two thirds of this machine
/// kind's 48 KiB L1, so the block stays in it while every row block reads
/// it (up to 170 rows at 48 columns). Packing a panel there costs more
/// than it saves: reading in place was 2-19 % faster at 45 rows (the map
/// encoder's first layer) and 6-9 % at 147 (ResNet18's stem); at 288
/// packing was 3-8 % faster.
const IN_PLACE_BYTES: usize = 32 << 10;

/// Vectors of columns in the register block with AVX-512 and with AVX2.
const VECS_512: usize = 3;
const VECS_256: usize = 4;

/// Columns of the kernel's register block on this CPU (48 with AVX-512,
/// 32 with AVX2); a product's last block of columns is computed whole.
pub(crate) fn block_cols() -> usize {
    match lanes() {
        16 => VECS_512 * 16,
        8 => VECS_256 * 8,
        l => l,
    }
}

/// Whether the kernel runs on this CPU (AVX-512, or AVX2 with FMA).
pub(crate) fn available() -> bool {
    matches!(lanes(), 8 | 16)
}

/// f32 lanes of the widest vectors `pulp` finds on this CPU.
fn lanes() -> usize {
    struct Lanes;
    impl WithSimd for Lanes {
        type Output = usize;
        #[inline(always)]
        fn with_simd<S: Simd>(self, _: S) -> usize {
            S::F32_LANES
        }
    }
    pulp::Arch::new().dispatch(Lanes)
}

/// Where row `p` of the product's right-hand matrix starts.
trait RowStart: Copy {
    fn at(self, p: usize) -> usize;
}

/// Rows `n` apart: a dense row-major matrix.
#[derive(Clone, Copy)]
struct Dense(usize);

impl RowStart for Dense {
    #[inline(always)]
    fn at(self, p: usize) -> usize {
        p * self.0
    }
}

impl RowStart for &[usize] {
    #[inline(always)]
    fn at(self, p: usize) -> usize {
        self[p]
    }
}

struct Product<'a, R, D> {
    dst: D,
    m: usize,
    n: usize,
    k: usize,
    a: &'a [f32],
    b: &'a [f32],
    rows: R,
    bias: Option<&'a [f32]>,
    /// Whether full column blocks of `b` may be read where they lie (a
    /// table of rows: a convolution's phase planes), not packed first.
    in_place: bool,
}

impl<R: RowStart, D: RowsMut> WithSimd for Product<'_, R, D> {
    type Output = bool;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> bool {
        // Accumulators: rows x vectors, with the vectors of `b` and one
        // broadcast within the register file (32 registers with AVX-512:
        // 8 x 3 + 3 + 1; 16 with AVX2: 2 x 4 + 4 + 1; 4 x 3 + 3 + 1
        // leaves the compiler none and it spills, and measured slowest of
        // 4 x 3, 6 x 2, 3 x 3, 4 x 2, 5 x 2, 2 x 4 and 3 x 4).
        match S::F32_LANES {
            16 => self.run::<S, 8, VECS_512>(simd),
            8 => self.run::<S, 2, VECS_256>(simd),
            _ => return false,
        }
        true
    }
}

impl<R: RowStart, D: RowsMut> Product<'_, R, D> {
    /// Column blocks of `V` vectors outside, row blocks inside: a block
    /// of `b` (k x V vectors) is first packed into one contiguous panel,
    /// then reused from cache by every row block; the rows left over take
    /// one block of their own size. Read in place, the rows of `b` lie a
    /// row of the column matrix apart, a stride that maps them onto a
    /// few sets of the L1 cache, which then cannot hold the block (20
    /// GFLOP/s on AVX2 at the map encoder's shapes, unpacked).
    #[inline(always)]
    fn run<S: Simd, const RB: usize, const V: usize>(mut self, simd: S) {
        let nb = V * S::F32_LANES;
        thread_local! {
            static PANEL: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
        }
        let mut panel = PANEL.take();
        let most = self.k.min(MAX_K);
        panel.resize(most * nb, 0.0);
        let in_place = self.in_place && most * nb * 4 <= IN_PLACE_BYTES;
        let mut j = 0;
        while j < self.n {
            let w = (self.n - j).min(nb);
            let mut k0 = 0;
            while k0 < self.k {
                let kc = (self.k - k0).min(MAX_K);
                let part = Part {
                    k0,
                    kc,
                    first: k0 == 0,
                    last: k0 + kc == self.k,
                };
                k0 += kc;
                if in_place && w == nb {
                    self.blocks::<S, RB, V, true>(simd, &[], part, j, w);
                    continue;
                }
                let panel = &mut panel[..kc * nb];
                for (p, dst) in panel.chunks_exact_mut(nb).enumerate() {
                    let src = &self.b[self.rows.at(part.k0 + p) + j..];
                    if w == nb {
                        // A copy of known length, as vector moves: a call to
                        // `memmove` costs more than the copy at this size.
                        dst.copy_from_slice(&src[..nb]);
                    } else {
                        dst[..w].copy_from_slice(&src[..w]);
                        dst[w..].fill(0.0);
                    }
                }
                self.blocks::<S, RB, V, false>(simd, panel, part, j, w);
            }
            j += nb;
        }
        PANEL.set(panel);
    }

    /// Every row of the column block at `j`, as [`Product::block`]: blocks
    /// of `RB` rows, then the rows left over in one block of their own
    /// size.
    #[inline(always)]
    fn blocks<S: Simd, const RB: usize, const V: usize, const IN_PLACE: bool>(
        &mut self,
        simd: S,
        panel: &[f32],
        part: Part,
        j: usize,
        w: usize,
    ) {
        let mut r = 0;
        while r + RB <= self.m {
            self.block::<S, RB, V, IN_PLACE>(simd, panel, part, r, j, w);
            r += RB;
        }
        match self.m - r {
            0 => {}
            1 => self.block::<S, 1, V, IN_PLACE>(simd, panel, part, r, j, w),
            2 => self.block::<S, 2, V, IN_PLACE>(simd, panel, part, r, j, w),
            3 => self.block::<S, 3, V, IN_PLACE>(simd, panel, part, r, j, w),
            4 => self.block::<S, 4, V, IN_PLACE>(simd, panel, part, r, j, w),
            _ => {
                while r < self.m {
                    self.block::<S, 1, V, IN_PLACE>(simd, panel, part, r, j, w);
                    r += 1;
                }
            }
        }
    }

    /// Rows `r..r + RB`, columns `j..j + w` of `dst`, from the packed
    /// panel of `b`'s columns `j..j + w` (`k x V` vectors, zero past `w`),
    /// or (`IN_PLACE`, a full block: `w` is `V` vectors) from `b`'s rows
    /// where they lie, `panel` unused.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn block<S: Simd, const RB: usize, const V: usize, const IN_PLACE: bool>(
        &mut self,
        simd: S,
        panel: &[f32],
        part: Part,
        r: usize,
        j: usize,
        w: usize,
    ) {
        let (k, kc, lanes) = (self.k, part.kc, S::F32_LANES);
        let a = self.a;
        let rows: [&[f32]; RB] = std::array::from_fn(|i| &a[(r + i) * k + part.k0..][..kc]);
        let mut acc = [[simd.splat_f32s(0.0); V]; RB];
        let mut step = |p: usize, bv: &[S::f32s]| {
            for (row, ar) in acc.iter_mut().zip(&rows) {
                let av = simd.splat_f32s(ar[p]);
                for (c, v) in row.iter_mut().zip(bv) {
                    *c = simd.mul_add_e_f32s(av, *v, *c);
                }
            }
        };
        if IN_PLACE {
            for p in 0..kc {
                let at = self.rows.at(part.k0 + p) + j;
                step(p, S::as_simd_f32s(&self.b[at..][..V * lanes]).0);
            }
        } else {
            let (panel, _) = S::as_simd_f32s(&panel[..kc * V * lanes]);
            for (p, bv) in panel.chunks_exact(V).enumerate() {
                step(p, bv);
            }
        }
        for (i, row) in acc.iter().enumerate() {
            let d = &mut self.dst.row(r + i)[j..][..w];
            let add = self
                .bias
                .filter(|_| part.last)
                .map(|v| simd.splat_f32s(v[r + i]));
            for (q, v) in row.iter().enumerate() {
                let full = (q + 1) * lanes <= w;
                let Some(out) = d.get_mut(q * lanes..) else {
                    continue;
                };
                let mut v = *v;
                if !part.first {
                    // The parts before's sum, then this part's.
                    let before = if full {
                        S::as_simd_f32s(&out[..lanes]).0[0]
                    } else {
                        simd.partial_load_f32s(out)
                    };
                    v = simd.add_f32s(before, v);
                }
                if let Some(bv) = add {
                    v = simd.add_f32s(v, bv);
                }
                if full {
                    S::as_mut_simd_f32s(&mut out[..lanes]).0[0] = v;
                } else {
                    simd.partial_store_f32s(out, v);
                }
            }
        }
    }
}

/// One part of the reduction, of at most [`MAX_K`] rows of `b`
/// (`k0..k0 + kc`): the first one's sums replace the destination's
/// values, each later one's are added to them, and the bias follows the
/// last.
#[derive(Clone, Copy)]
struct Part {
    k0: usize,
    kc: usize,
    first: bool,
    last: bool,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Rng;

    /// Against an f64 triple loop, at shapes with partial row and column
    /// blocks (and a masked block narrower than one vector).
    #[test]
    fn matches_a_direct_product_at_awkward_shapes() {
        let mut rng = Rng::new(3);
        for &(m, n, k) in &[
            (1, 1, 1),
            (8, 48, 45),
            (13, 101, 45),
            (32, 5, 288),
            (17, 97, 320),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.normal()).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.normal()).collect();
            let mut d = vec![f32::NAN; m * n + 7];
            if !gemm(&mut d, m, n, k, &a, &b) {
                assert!(!has_vector_unit(), "declined on a CPU it is written for");
                return;
            }
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = (0..k)
                        .map(|p| f64::from(a[i * k + p]) * f64::from(b[p * n + j]))
                        .sum();
                    let got = f64::from(d[i * n + j]);
                    assert!(
                        (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "{m}x{n}x{k} [{i},{j}]: {got} vs {want}"
                    );
                }
            }
            assert!(d[m * n..].iter().all(|v| v.is_nan()), "wrote past the end");
        }
    }

    /// The AVX2 path (4 rows of accumulators), which a CPU with AVX-512
    /// never takes through `gemm`, against faer: the right-hand matrix
    /// packed, and read in place.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_avx2_path_matches_faer() {
        let Some(v3) = pulp::x86::V3::try_new() else {
            return;
        };
        let mut rng = Rng::new(4);
        for &(m, n, k) in &[(13, 101, 45), (4, 24, 7), (9, 50, 288)] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.normal()).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.normal()).collect();
            let mut want = vec![0.0; m * n];
            crate::kernels::gemm(&mut want, m, n, k, &a, false, &b, false, false);
            for in_place in [false, true] {
                let mut d = vec![0.0; m * n];
                let applied = pulp::Simd::vectorize(
                    v3,
                    Product {
                        dst: Strided {
                            data: &mut d,
                            ldd: n,
                        },
                        m,
                        n,
                        k,
                        a: &a,
                        b: &b,
                        rows: Dense(n),
                        bias: None,
                        in_place,
                    },
                );
                assert!(applied);
                for (g, w) in d.iter().zip(&want) {
                    assert!(
                        (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                        "{m}x{n}x{k}, in place {in_place}: {g} vs {w}"
                    );
                }
            }
        }
    }

    fn has_vector_unit() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512f")
                || (std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma"))
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// Rows of `b` taken anywhere (overlapping, out of order), a strided
    /// destination and a bias: against an f64 triple loop, and leaving the
    /// destination's gaps untouched; then the same into rows of their own.
    #[test]
    fn takes_rows_from_a_table() {
        let mut rng = Rng::new(5);
        // The last two in parts of the reduction (MAX_K + MAX_K + 60; and
        // two parts ending in a column block narrower than a vector).
        for &(m, n, k, ldd) in &[
            (13, 101, 45, 130),
            (8, 24, 7, 24),
            (3, 5, 30, 9),
            (13, 101, 2 * MAX_K + 60, 130),
            (9, 53, 576, 60),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.normal()).collect();
            let b: Vec<f32> = (0..3 * n + k).map(|_| rng.normal()).collect();
            let rows: Vec<usize> = (0..k).map(|p| (p * 7919) % (2 * n + k)).collect();
            let bias: Vec<f32> = (0..m).map(|_| rng.normal()).collect();
            let mut d = vec![f32::NAN; (m - 1) * ldd + n];
            let strided = Strided { data: &mut d, ldd };
            if !gemm_rows(strided, m, n, &a, &b, &rows, Some(&bias)) {
                assert!(!has_vector_unit(), "declined on a CPU it is written for");
                return;
            }
            // Each row in a slice of its own, from an offset: the same bits.
            let from = 3;
            let mut own: Vec<Vec<f32>> = (0..m).map(|_| vec![f32::NAN; from + n + 2]).collect();
            let mut each: Vec<&mut [f32]> = own.iter_mut().map(|r| r.as_mut_slice()).collect();
            let each = Each {
                rows: &mut each,
                from,
            };
            assert!(gemm_rows(each, m, n, &a, &b, &rows, Some(&bias)));
            for (i, r) in own.iter().enumerate() {
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&r[from..from + n]), bits(&d[i * ldd..][..n]));
                assert!(r[..from].iter().chain(&r[from + n..]).all(|v| v.is_nan()));
            }
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = (0..k)
                        .map(|p| f64::from(a[i * k + p]) * f64::from(b[rows[p] + j]))
                        .sum::<f64>()
                        + f64::from(bias[i]);
                    let got = f64::from(d[i * ldd + j]);
                    assert!(
                        (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "{m}x{n}x{k} [{i},{j}]: {got} vs {want}"
                    );
                }
                if i + 1 < m {
                    assert!(d[i * ldd + n..(i + 1) * ldd].iter().all(|v| v.is_nan()));
                }
            }
        }
    }

    #[test]
    fn declines_long_reductions() {
        let mut d = vec![0.0; 4];
        assert!(!gemm(
            &mut d,
            2,
            2,
            MAX_K + 1,
            &vec![0.0; 2 * (MAX_K + 1)],
            &vec![0.0; 2 * (MAX_K + 1)]
        ));
    }
}
