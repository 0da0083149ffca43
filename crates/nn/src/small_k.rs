//! A matrix product for convolutions with a short reduction (few input
//! channels): `dst (m x n) = a (m x k) * b (k x n)`, all row-major, in
//! register blocks of 8 rows of `a` by 48 columns of `b` with AVX-512.
//! The column matrix `b` is read as it is laid out by im2col, without
//! packing; faer's packed kernel is far from its peak at these shapes
//! (k = 45 and 288 in the map encoder's first two layers, 147 in
//! ResNet18's stem). Sequential: callers parallelise over tiles or images.
//! Written once over `pulp`'s vector types: AVX-512 and AVX2 + FMA from
//! one source, chosen at run time.

use pulp::{Simd, WithSimd};

/// Reductions up to this length take the kernel (when the CPU has
/// AVX-512 or AVX2 with FMA); longer ones go to faer.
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
        dst: &mut dst[..m * n],
        m,
        n,
        k,
        a: &a[..m * k],
        b: &b[..k * n],
    })
}

struct Product<'a> {
    dst: &'a mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &'a [f32],
    b: &'a [f32],
}

impl WithSimd for Product<'_> {
    type Output = bool;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> bool {
        // Accumulators: rows x 3 vectors, within the register file (32
        // registers with AVX-512, 16 with AVX2).
        match S::F32_LANES {
            16 => self.run::<S, 8>(simd),
            8 => self.run::<S, 4>(simd),
            _ => return false,
        }
        true
    }
}

impl Product<'_> {
    /// Column blocks of 3 vectors outside, row blocks inside, so a block
    /// of `b` (k x 3 vectors) is reused from cache by every row block.
    #[inline(always)]
    fn run<S: Simd, const R: usize>(mut self, simd: S) {
        let nb = 3 * S::F32_LANES;
        let mut j = 0;
        while j < self.n {
            let w = (self.n - j).min(nb);
            let mut r = 0;
            while r + R <= self.m {
                self.block::<S, R>(simd, r, j, w);
                r += R;
            }
            while r < self.m {
                self.block::<S, 1>(simd, r, j, w);
                r += 1;
            }
            j += nb;
        }
    }

    /// Rows `r..r + R`, columns `j..j + w` of `dst`.
    #[inline(always)]
    fn block<S: Simd, const R: usize>(&mut self, simd: S, r: usize, j: usize, w: usize) {
        let (n, k, lanes) = (self.n, self.k, S::F32_LANES);
        let (a, b) = (self.a, self.b);
        let rows: [&[f32]; R] = std::array::from_fn(|i| &a[(r + i) * k..][..k]);
        let mut acc = [[simd.splat_f32s(0.0); 3]; R];
        let full = w == 3 * lanes;
        for p in 0..k {
            let seg = &b[p * n + j..][..w];
            let bv: [S::f32s; 3] = if full {
                let (v, _) = S::as_simd_f32s(seg);
                [v[0], v[1], v[2]]
            } else {
                std::array::from_fn(|q| simd.partial_load_f32s(seg.get(q * lanes..).unwrap_or(&[])))
            };
            for (row, ar) in acc.iter_mut().zip(&rows) {
                let av = simd.splat_f32s(ar[p]);
                for (c, v) in row.iter_mut().zip(bv) {
                    *c = simd.mul_add_e_f32s(av, v, *c);
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            let d = &mut self.dst[(r + i) * n + j..][..w];
            for (q, v) in row.iter().enumerate() {
                if let Some(part) = d.get_mut(q * lanes..) {
                    simd.partial_store_f32s(part, *v);
                }
            }
        }
    }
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
    /// never takes through `gemm`, against faer.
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
            let mut d = vec![0.0; m * n];
            let applied = pulp::Simd::vectorize(
                v3,
                Product {
                    dst: &mut d,
                    m,
                    n,
                    k,
                    a: &a,
                    b: &b,
                },
            );
            assert!(applied);
            let mut want = vec![0.0; m * n];
            crate::kernels::gemm(&mut want, m, n, k, &a, false, &b, false, false);
            for (g, w) in d.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                    "{m}x{n}x{k}: {g} vs {w}"
                );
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
