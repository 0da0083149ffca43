//! Dilation of obstacles by a disk (the agent's footprint).

/// Reusable buffers of [`dilate_disk`].
#[derive(Default, Debug)]
pub struct DilateScratch {
    /// The blocked cells grown along their rows by the current half-width.
    wide: Vec<bool>,
}

/// Grows the blocked cells by a disk of `radius` cells: `out[i]` becomes true
/// when some blocked cell lies within Euclidean distance `radius` (cell centre
/// to cell centre) of cell `i`. Unknown cells should be passed as not blocked
/// (optimistic planning). `blocked` and `out` are row-major `rows x cols`.
///
/// The disk is a stack of row segments: the row `dr` away from the centre
/// spans `floor(sqrt(radius^2 - dr^2))` cells to each side. The blocked
/// cells are grown along their rows one cell at a time, and each time the
/// width reaches a row offset's half-width, the grown rows are ORed into the
/// output shifted by that offset up and down. Every pass is a run of whole
/// slices ORed together, with no branch per cell.
///
/// Cost: `O(rows * cols * (2 * radius + 1))` byte operations, no allocation
/// once `scratch` has grown.
///
/// # Panics
/// If the slices do not have `rows * cols` entries.
#[track_caller]
pub fn dilate_disk(
    blocked: &[bool],
    rows: usize,
    cols: usize,
    radius: f32,
    scratch: &mut DilateScratch,
    out: &mut [bool],
) {
    assert_eq!(
        blocked.len(),
        rows * cols,
        "dilate_disk: blocked has {} cells for {rows}x{cols}",
        blocked.len()
    );
    assert_eq!(
        out.len(),
        rows * cols,
        "dilate_disk: out has {} cells for {rows}x{cols}",
        out.len()
    );
    out.fill(false);
    if rows == 0 || cols == 0 {
        return;
    }
    let rad = radius.max(0.0);
    let r2 = rad * rad;
    // Row offsets past the grid reach no cell.
    let ri = (rad.floor() as usize).min(256).min(rows - 1);
    let half = |dr: usize| (r2 - (dr * dr) as f32).max(0.0).sqrt().floor() as usize;
    let wide = &mut scratch.wide;
    wide.clear();
    wide.extend_from_slice(blocked);
    let mut width = 0;
    // Half-widths grow as the offset shrinks, so the rows are grown once.
    for dr in (0..=ri).rev() {
        // Past the row's length, a wider segment covers nothing more.
        let hw = half(dr).min(cols - 1);
        while width < hw {
            width += 1;
            for (w, b) in wide.chunks_exact_mut(cols).zip(blocked.chunks_exact(cols)) {
                or_into(&mut w[width..], &b[..cols - width]);
                or_into(&mut w[..cols - width], &b[width..]);
            }
        }
        let shift = dr * cols;
        or_into(&mut out[shift..], &wide[..rows * cols - shift]);
        if dr > 0 {
            or_into(&mut out[..rows * cols - shift], &wide[shift..]);
        }
    }
}

/// `dst[i] |= src[i]`, over slices of the same length.
#[inline]
fn or_into(dst: &mut [bool], src: &[bool]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d |= s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn naive(blocked: &[bool], rows: usize, cols: usize, radius: f32) -> Vec<bool> {
        let mut out = vec![false; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                for rr in 0..rows {
                    for cc in 0..cols {
                        let d2 = (r as f32 - rr as f32).powi(2) + (c as f32 - cc as f32).powi(2);
                        if blocked[rr * cols + cc] && d2 <= radius * radius {
                            out[r * cols + c] = true;
                        }
                    }
                }
            }
        }
        out
    }

    proptest! {
        #[test]
        fn matches_brute_force(cells in proptest::collection::vec(proptest::bool::weighted(0.08), 17 * 13), radius in 0.0f32..5.0) {
            let (rows, cols) = (17, 13);
            let mut out = vec![false; rows * cols];
            dilate_disk(&cells, rows, cols, radius, &mut DilateScratch::default(), &mut out);
            prop_assert_eq!(out, naive(&cells, rows, cols, radius));
        }

        /// Any shape, thin ones included, and disks wider than the grid.
        #[test]
        fn matches_brute_force_at_any_shape(
            (rows, cols, cells) in (1usize..12, 1usize..12).prop_flat_map(|(r, c)| {
                (Just(r), Just(c), proptest::collection::vec(proptest::bool::weighted(0.05), r * c))
            }),
            radius in 0.0f32..14.0,
        ) {
            let mut scratch = DilateScratch::default();
            // Stale contents in the output and the scratch must not matter.
            let mut out = vec![true; rows * cols];
            dilate_disk(&vec![true; rows * cols], rows, cols, radius, &mut scratch, &mut out);
            dilate_disk(&cells, rows, cols, radius, &mut scratch, &mut out);
            prop_assert_eq!(out, naive(&cells, rows, cols, radius));
        }
    }

    #[test]
    fn single_obstacle_disk_area() {
        let (rows, cols) = (21, 21);
        let mut b = vec![false; rows * cols];
        b[10 * cols + 10] = true;
        let mut out = vec![false; rows * cols];
        dilate_disk(&b, rows, cols, 3.0, &mut DilateScratch::default(), &mut out);
        // Lattice points in a disk of radius 3: 29.
        assert_eq!(out.iter().filter(|&&x| x).count(), 29);
    }
}
