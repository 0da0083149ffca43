//! Map layers as `f32` channels for the policy network.

use crate::bitgrid::BitGrid;
use crate::map::{Layer, MapState};
use crate::MapError;

/// How a block of `factor x factor` cells becomes one output value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pool {
    /// 1.0 if any cell of the block is set (keeps thin walls and frontiers).
    Max,
    /// Fraction of the block's cells that are set.
    Mean,
}

impl MapState {
    /// Writes the five layers (in [`Layer::ALL`] order) as `5 x (n / factor) x
    /// (n / factor)` channels (CHW, row-major) into `out`, pooling blocks of
    /// `factor x factor` cells. `factor` 1 exports at full size.
    ///
    /// # Errors
    /// If `factor` does not divide the map size or `out` has the wrong length.
    pub fn export_channels(
        &self,
        factor: usize,
        pool: Pool,
        out: &mut [f32],
    ) -> Result<(), MapError> {
        let n = self.geometry().rows;
        if factor == 0 || !n.is_multiple_of(factor) {
            return Err(MapError::Export(format!(
                "pool factor {factor} does not divide map size {n}"
            )));
        }
        let m = n / factor;
        if out.len() != Layer::ALL.len() * m * m {
            return Err(MapError::Export(format!(
                "output holds {} values, 5 x {m} x {m} = {} needed",
                out.len(),
                5 * m * m
            )));
        }
        for (i, layer) in Layer::ALL.into_iter().enumerate() {
            pool_layer(
                self.layer(layer),
                factor,
                pool,
                &mut out[i * m * m..(i + 1) * m * m],
            );
        }
        Ok(())
    }

    /// Writes an egocentric crop of the five layers: `5 x size x size` channels
    /// centred on world `(x, z)`, sampled with nearest-neighbour at `factor` cells
    /// per output pixel. With `yaw = Some(a)` the crop is rotated so that the
    /// agent's heading points up (towards row 0); with `None` it keeps the map's
    /// orientation. Outside the map reads as 0.
    ///
    /// # Errors
    /// If `out` has the wrong length or `size`/`factor` is 0.
    pub fn egocentric_crop(
        &self,
        x: f32,
        z: f32,
        yaw: Option<f32>,
        size: usize,
        factor: usize,
        out: &mut [f32],
    ) -> Result<(), MapError> {
        if size == 0 || factor == 0 {
            return Err(MapError::Export(format!(
                "crop size {size} and factor {factor} must be positive"
            )));
        }
        if out.len() != 5 * size * size {
            return Err(MapError::Export(format!(
                "output holds {} values, 5 x {size} x {size} = {} needed",
                out.len(),
                5 * size * size
            )));
        }
        let centre = self.geometry().to_grid(x, z);
        // Output pixel (i, j) -> offset from the centre in cells, before rotation:
        // up the image is "forward".
        let (s, c) = match yaw {
            Some(a) => a.sin_cos(),
            None => (0.0, 1.0),
        };
        let half = size as f32 * 0.5;
        for i in 0..size {
            for j in 0..size {
                // Egocentric: forward = -row, left = -col.
                let fwd = (half - (i as f32 + 0.5)) * factor as f32;
                let right = ((j as f32 + 0.5) - half) * factor as f32;
                // Forward on the map for yaw a is (drow, dcol) = (-cos a, -sin a);
                // right is (drow, dcol) = (-sin a, cos a).
                let dr = -c * fwd - s * right;
                let dc = -s * fwd + c * right;
                let (r, cc) = (
                    (centre.x + dr).floor() as i64,
                    (centre.y + dc).floor() as i64,
                );
                for (k, layer) in Layer::ALL.into_iter().enumerate() {
                    let v = self.layer(layer).get_checked(r, cc).unwrap_or(false);
                    out[k * size * size + i * size + j] = if v { 1.0 } else { 0.0 };
                }
            }
        }
        Ok(())
    }
}

/// Pools one layer into `out` (`(rows / factor) x (cols / factor)`).
pub fn pool_layer(grid: &BitGrid, factor: usize, pool: Pool, out: &mut [f32]) {
    let m = grid.cols() / factor;
    let mr = grid.rows() / factor;
    debug_assert_eq!(out.len(), mr * m);
    if factor == 1 {
        for r in 0..grid.rows() {
            for c in 0..grid.cols() {
                out[r * m + c] = if grid.get(r, c) { 1.0 } else { 0.0 };
            }
        }
        return;
    }
    out.fill(0.0);
    let norm = 1.0 / (factor * factor) as f32;
    for r in 0..mr * factor {
        let orow = &mut out[(r / factor) * m..(r / factor + 1) * m];
        for (w, &word) in grid.row_words(r).iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let b = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let c = w * 64 + b;
                if c / factor >= m {
                    continue;
                }
                match pool {
                    Pool::Max => orow[c / factor] = 1.0,
                    Pool::Mean => orow[c / factor] += norm,
                }
            }
        }
    }
}
