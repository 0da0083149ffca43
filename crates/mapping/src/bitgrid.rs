//! A square-or-rectangular grid of bits, packed 64 to a word, row-major.
//!
//! Every row starts on a word boundary (`words_per_row` words per row) and the
//! padding bits past the last column are always zero: operations that could set
//! them (`not`, shifts) mask them off again, so `count_ones` and word-wise
//! comparisons are exact.

/// A packed bit grid of `rows x cols` cells; bit `c % 64` of word `c / 64` of a
/// row holds column `c`.
#[derive(Clone, PartialEq, Eq)]
pub struct BitGrid {
    rows: usize,
    cols: usize,
    words_per_row: usize,
    words: Vec<u64>,
}

impl std::fmt::Debug for BitGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "BitGrid({}x{}, {} set)",
            self.rows,
            self.cols,
            self.count_ones()
        )
    }
}

impl BitGrid {
    /// An all-zero grid.
    pub fn new(rows: usize, cols: usize) -> Self {
        let words_per_row = cols.div_ceil(64);
        Self {
            rows,
            cols,
            words_per_row,
            words: vec![0; rows * words_per_row],
        }
    }

    /// A grid from a row-major slice of booleans (`cells.len() == rows * cols`).
    ///
    /// # Panics
    /// If the slice length does not match.
    #[track_caller]
    pub fn from_bools(rows: usize, cols: usize, cells: &[bool]) -> Self {
        assert_eq!(
            cells.len(),
            rows * cols,
            "BitGrid::from_bools: {} cells for {rows}x{cols}",
            cells.len()
        );
        let mut g = Self::new(rows, cols);
        for r in 0..rows {
            for c in 0..cols {
                if cells[r * cols + c] {
                    g.set(r, c);
                }
            }
        }
        g
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// Words (u64) per row.
    pub fn words_per_row(&self) -> usize {
        self.words_per_row
    }
    /// All words, row-major.
    pub fn words(&self) -> &[u64] {
        &self.words
    }
    /// The words of one row.
    pub fn row_words(&self, r: usize) -> &[u64] {
        &self.words[r * self.words_per_row..(r + 1) * self.words_per_row]
    }
    /// The words of one row, mutable. Callers must keep the padding bits zero.
    pub fn row_words_mut(&mut self, r: usize) -> &mut [u64] {
        &mut self.words[r * self.words_per_row..(r + 1) * self.words_per_row]
    }

    /// Mask of the valid bits of word `w` of a row.
    #[inline]
    pub fn word_mask(&self, w: usize) -> u64 {
        let last = self.words_per_row - 1;
        if w < last || self.cols.is_multiple_of(64) {
            u64::MAX
        } else {
            (1u64 << (self.cols % 64)) - 1
        }
    }

    /// Whether `(r, c)` lies inside the grid (signed coordinates allowed).
    #[inline]
    pub fn contains(&self, r: i64, c: i64) -> bool {
        r >= 0 && c >= 0 && (r as usize) < self.rows && (c as usize) < self.cols
    }

    /// The bit at `(r, c)`. Panics when outside (debug) — use [`BitGrid::get_checked`].
    #[inline]
    pub fn get(&self, r: usize, c: usize) -> bool {
        debug_assert!(r < self.rows && c < self.cols);
        (self.words[r * self.words_per_row + c / 64] >> (c % 64)) & 1 == 1
    }

    /// The 64 bits of row `r` from column `c` on: bit `k` holds column
    /// `c + k`, and columns past the row's end read as zero.
    ///
    /// # Panics
    /// If `r` is not a row or `c` is past the row's end.
    #[inline]
    pub fn bits_from(&self, r: usize, c: usize) -> u64 {
        assert!(
            r < self.rows && c < self.cols,
            "bits_from({r}, {c}) on {}x{}",
            self.rows,
            self.cols
        );
        let row = self.row_words(r);
        let (w, s) = (c / 64, c % 64);
        let lo = row[w] >> s;
        match row.get(w + 1) {
            Some(&hi) if s > 0 => lo | (hi << (64 - s)),
            _ => lo,
        }
    }

    /// The bit at signed `(r, c)`; `None` outside the grid.
    #[inline]
    pub fn get_checked(&self, r: i64, c: i64) -> Option<bool> {
        self.contains(r, c)
            .then(|| self.get(r as usize, c as usize))
    }

    /// Sets the bit at `(r, c)`.
    #[inline]
    pub fn set(&mut self, r: usize, c: usize) {
        debug_assert!(r < self.rows && c < self.cols);
        self.words[r * self.words_per_row + c / 64] |= 1u64 << (c % 64);
    }

    /// Clears the bit at `(r, c)`.
    #[inline]
    pub fn clear(&mut self, r: usize, c: usize) {
        debug_assert!(r < self.rows && c < self.cols);
        self.words[r * self.words_per_row + c / 64] &= !(1u64 << (c % 64));
    }

    /// Sets the bit at signed `(r, c)` if it lies inside; returns whether it did.
    #[inline]
    pub fn set_checked(&mut self, r: i64, c: i64) -> bool {
        let inside = self.contains(r, c);
        if inside {
            self.set(r as usize, c as usize);
        }
        inside
    }

    /// Sets columns `c0..=c1` of row `r`, clipped to the grid.
    pub fn set_span(&mut self, r: i64, c0: i64, c1: i64) {
        if r < 0 || r as usize >= self.rows {
            return;
        }
        let c0 = c0.max(0);
        let c1 = c1.min(self.cols as i64 - 1);
        if c0 > c1 {
            return;
        }
        let (c0, c1) = (c0 as usize, c1 as usize);
        let row = r as usize * self.words_per_row;
        let (w0, w1) = (c0 / 64, c1 / 64);
        let lo = u64::MAX << (c0 % 64);
        let hi = u64::MAX >> (63 - c1 % 64);
        if w0 == w1 {
            self.words[row + w0] |= lo & hi;
        } else {
            self.words[row + w0] |= lo;
            for w in &mut self.words[row + w0 + 1..row + w1] {
                *w = u64::MAX;
            }
            self.words[row + w1] |= hi;
        }
    }

    /// Sets every cell whose centre lies within `radius` cells of the centre
    /// of `(r, c)`, clipped to the grid.
    pub fn set_disk(&mut self, r: i64, c: i64, radius: u32) {
        let rad = radius as i64;
        for dr in -rad..=rad {
            let half = (((rad * rad - dr * dr) as f64).sqrt()).floor() as i64;
            self.set_span(r + dr, c - half, c + half);
        }
    }

    /// Clears every bit.
    pub fn clear_all(&mut self) {
        self.words.fill(0);
    }

    /// Sets every bit (padding stays zero).
    pub fn set_all(&mut self) {
        for r in 0..self.rows {
            for w in 0..self.words_per_row {
                let m = self.word_mask(w);
                self.words[r * self.words_per_row + w] = m;
            }
        }
    }

    /// Number of set bits.
    pub fn count_ones(&self) -> usize {
        count_words(&self.words, &self.words, |a, _| a)
    }

    /// Number of set bits in rows `r0..=r1` (clipped to the grid).
    pub fn count_ones_in_rows(&self, r0: usize, r1: usize) -> usize {
        let end = (r1.saturating_add(1)).min(self.rows) * self.words_per_row;
        let start = (r0 * self.words_per_row).min(end);
        let words = &self.words[start..end];
        count_words(words, words, |a, _| a)
    }

    /// Number of bits set in both `self` and `other`.
    ///
    /// # Panics
    /// If the shapes differ.
    #[track_caller]
    pub fn count_and(&self, other: &BitGrid) -> usize {
        self.assert_same_shape(other, "count_and");
        count_words(&self.words, &other.words, |a, b| a & b)
    }

    /// Number of cells set in `self` or in `other`.
    #[track_caller]
    pub fn count_or(&self, other: &BitGrid) -> usize {
        self.assert_same_shape(other, "count_or");
        count_words(&self.words, &other.words, |a, b| a | b)
    }

    /// `self |= other`.
    #[track_caller]
    pub fn or_assign(&mut self, other: &BitGrid) {
        self.assert_same_shape(other, "or_assign");
        for (a, b) in self.words.iter_mut().zip(&other.words) {
            *a |= b;
        }
    }

    /// `self &= !other`.
    #[track_caller]
    pub fn and_not_assign(&mut self, other: &BitGrid) {
        self.assert_same_shape(other, "and_not_assign");
        for (a, b) in self.words.iter_mut().zip(&other.words) {
            *a &= !b;
        }
    }

    /// Iterates over the `(row, col)` of every set bit, row-major.
    pub fn iter_ones(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let wpr = self.words_per_row;
        self.words.iter().enumerate().flat_map(move |(i, &w)| {
            let (r, wc) = (i / wpr, i % wpr);
            BitIter(w).map(move |b| (r, wc * 64 + b as usize))
        })
    }

    #[track_caller]
    fn assert_same_shape(&self, other: &BitGrid, op: &str) {
        assert!(
            self.rows == other.rows && self.cols == other.cols,
            "BitGrid::{op}: shapes differ, {}x{} vs {}x{}",
            self.rows,
            self.cols,
            other.rows,
            other.cols
        );
    }
}

struct BitIter(u64);

impl Iterator for BitIter {
    type Item = u32;
    #[inline]
    fn next(&mut self) -> Option<u32> {
        if self.0 == 0 {
            None
        } else {
            let b = self.0.trailing_zeros();
            self.0 &= self.0 - 1;
            Some(b)
        }
    }
}

/// Horizontal 3-wide dilation of one packed row: bit `c` of the result is set
/// when any of bits `c-1, c, c+1` is set. Carries cross word boundaries.
pub(crate) fn dilate_row3(src: &[u64], dst: &mut [u64]) {
    let n = src.len();
    for w in 0..n {
        let x = src[w];
        let from_left = if w > 0 { src[w - 1] >> 63 } else { 0 };
        let from_right = if w + 1 < n { src[w + 1] << 63 } else { 0 };
        dst[w] = x | (x << 1) | from_left | (x >> 1) | from_right;
    }
}

/// The set bits of `op(a[i], b[i])` over the words, counted in code
/// compiled for the CPU's vector and `popcnt` instructions (`pulp`); the
/// x86-64 baseline has no `popcnt`.
#[inline]
fn count_words(a: &[u64], b: &[u64], op: impl Fn(u64, u64) -> u64) -> usize {
    struct Count<'a, F> {
        a: &'a [u64],
        b: &'a [u64],
        op: F,
    }
    impl<F: Fn(u64, u64) -> u64> pulp::WithSimd for Count<'_, F> {
        type Output = usize;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) -> usize {
            let op = &self.op;
            self.a
                .iter()
                .zip(self.b)
                .map(|(&a, &b)| op(a, b).count_ones() as usize)
                .sum()
        }
    }
    pulp::Arch::new().dispatch(Count { a, b, op })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_get_and_count() {
        let mut g = BitGrid::new(3, 130);
        g.set(0, 0);
        g.set(1, 63);
        g.set(1, 64);
        g.set(2, 129);
        assert!(g.get(1, 63) && g.get(1, 64) && g.get(2, 129) && !g.get(2, 128));
        assert_eq!(g.count_ones(), 4);
        assert_eq!(
            g.iter_ones().collect::<Vec<_>>(),
            vec![(0, 0), (1, 63), (1, 64), (2, 129)]
        );
        g.clear(1, 64);
        assert_eq!(g.count_ones(), 3);
    }

    #[test]
    fn set_all_keeps_padding_zero() {
        let mut g = BitGrid::new(2, 70);
        g.set_all();
        assert_eq!(g.count_ones(), 140);
    }

    #[test]
    fn spans_match_per_cell_sets() {
        for (c0, c1) in [
            (-5, 3),
            (0, 0),
            (10, 200),
            (63, 64),
            (64, 127),
            (60, 60),
            (5, 2),
            (128, 300),
        ] {
            let mut a = BitGrid::new(1, 150);
            a.set_span(0, c0, c1);
            let mut b = BitGrid::new(1, 150);
            for c in c0..=c1 {
                b.set_checked(0, c);
            }
            assert_eq!(a, b, "span {c0}..={c1}");
        }
    }

    #[test]
    fn row_dilation_crosses_words() {
        let src = [1u64 << 63, 1u64];
        let mut dst = [0u64; 2];
        dilate_row3(&src, &mut dst);
        assert_eq!(dst[0], (1u64 << 63) | (1u64 << 62) | (1u64 << 63));
        assert_eq!(dst[1] & 0b111, 0b011 | 0b001);
        assert_eq!(dst[1], 0b11);
        assert_eq!(dst[0], 0b11u64 << 62);
    }
}
