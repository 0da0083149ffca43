//! Dilation of obstacles by a disk (the agent's footprint).

/// Reusable buffers of [`dilate_disk`].
#[derive(Default, Debug)]
pub struct DilateScratch {
    /// Per cell: horizontal distance to the nearest blocked cell of its row
    /// (saturating), in cells.
    run: Vec<u16>,
}

/// Grows the blocked cells by a disk of `radius` cells: `out[i]` becomes true
/// when some blocked cell lies within Euclidean distance `radius` (cell centre
/// to cell centre) of cell `i`. Unknown cells should be passed as not blocked
/// (optimistic planning). `blocked` and `out` are row-major `rows x cols`.
///
/// Cost: `O(rows * cols * (2 * radius + 1))`, no allocation once `scratch`
/// has grown.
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
    let rad = radius.max(0.0);
    let ri = rad.floor() as usize;
    let run = &mut scratch.run;
    run.clear();
    run.resize(rows * cols, u16::MAX);
    for r in 0..rows {
        let b = &blocked[r * cols..(r + 1) * cols];
        let h = &mut run[r * cols..(r + 1) * cols];
        let mut last: Option<usize> = None;
        for c in 0..cols {
            if b[c] {
                last = Some(c);
            }
            if let Some(l) = last {
                h[c] = (c - l).min(u16::MAX as usize) as u16;
            }
        }
        let mut next: Option<usize> = None;
        for c in (0..cols).rev() {
            if b[c] {
                next = Some(c);
            }
            if let Some(n) = next {
                h[c] = h[c].min((n - c).min(u16::MAX as usize) as u16);
            }
        }
    }
    // Half-widths of the disk per row offset.
    let r2 = rad * rad;
    let mut half = [0u16; 257];
    let ri = ri.min(256);
    for (dr, hw) in half.iter_mut().enumerate().take(ri + 1) {
        *hw = (r2 - (dr * dr) as f32).max(0.0).sqrt().floor() as u16;
    }
    for r in 0..rows {
        let lo = r.saturating_sub(ri);
        let hi = (r + ri).min(rows - 1);
        let o = &mut out[r * cols..(r + 1) * cols];
        o.fill(false);
        for rr in lo..=hi {
            let hw = half[r.abs_diff(rr)];
            let h = &run[rr * cols..(rr + 1) * cols];
            for (oc, &hc) in o.iter_mut().zip(h) {
                *oc |= hc <= hw;
            }
        }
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
