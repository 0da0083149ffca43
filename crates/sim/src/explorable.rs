//! Ground truth for coverage: where the agent can stand, seen from above.
//!
//! A cell is *navigable* when there is floor under it (a downward probe hits
//! a surface within the step height of the floor) and no geometry within the
//! agent's body height band is closer than the agent's radius. The
//! *explorable* area of an episode is the navigable cells reachable from its
//! start (4-connected), like Habitat's navmesh eroded by the agent radius.

use glam::Vec3;
use mapping::{BitGrid, GridGeometry};
use planning::{dilate_disk, DilateScratch};

use crate::render::Raycaster;
use crate::scene::Scene;

/// The agent's footprint for navigability.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    /// Body radius, metres.
    pub radius_m: f32,
    /// Body height, metres.
    pub height_m: f32,
    /// Obstacles lower than this above the floor are stepped over, metres.
    pub step_m: f32,
}

impl Default for Footprint {
    fn default() -> Self {
        Footprint {
            radius_m: 0.18,
            height_m: 1.5,
            step_m: 0.1,
        }
    }
}

/// A world-aligned top-down grid of the scene with its navigable cells.
#[derive(Clone, Debug)]
pub struct TopDown {
    /// Placement of the grid on the floor plane.
    pub geometry: GridGeometry,
    /// Floor height, metres.
    pub floor_y: f32,
    /// Row-major: floor present and nothing within the body band.
    pub floor: Vec<bool>,
    /// Row-major: some geometry within the body band over the cell.
    pub obstacle: Vec<bool>,
    /// Row-major: the agent's centre may be here.
    pub navigable: Vec<bool>,
}

/// Cells reachable from a start, in a [`TopDown`] grid.
#[derive(Clone, Debug)]
pub struct Reachable {
    /// Row-major mask over the top-down grid.
    pub mask: Vec<bool>,
    /// Number of reachable cells.
    pub cells: usize,
    /// Their area, m2.
    pub area_m2: f64,
}

impl TopDown {
    /// Rasterises `scene` at `cell_m` metres per cell (the map's cell size,
    /// normally 0.05).
    pub fn compute(
        scene: &Scene,
        caster: &Raycaster,
        footprint: &Footprint,
        cell_m: f32,
    ) -> TopDown {
        let b = scene.bounds();
        let margin = 2.0 * cell_m;
        let cols = (((b.max.x - b.min.x) + 2.0 * margin) / cell_m)
            .ceil()
            .max(1.0) as usize;
        let rows = (((b.max.z - b.min.z) + 2.0 * margin) / cell_m)
            .ceil()
            .max(1.0) as usize;
        let geometry = GridGeometry {
            rows,
            cols,
            cell_m,
            origin_x: b.min.x - margin,
            origin_z: b.min.z - margin,
        };
        let floor_y = scene.floor_y();
        let lo = floor_y + footprint.step_m;
        let hi = floor_y + footprint.height_m;
        let mut obstacle = vec![false; rows * cols];
        for t in 0..scene.triangles().len() {
            let poly = clip_to_band(scene.corners(t), lo, hi);
            if poly.len() >= 2 {
                raster_conservative(&poly, &geometry, &mut obstacle);
            }
        }
        // Floor probes from just below the step height, straight down.
        let mut floor = vec![false; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                let (x, z) = geometry.cell_centre(r, c);
                let origin = Vec3::new(x, lo, z);
                floor[r * cols + c] = caster
                    .cast(origin, Vec3::NEG_Y, footprint.step_m + 0.15)
                    .is_some();
            }
        }
        let blocked: Vec<bool> = obstacle
            .iter()
            .zip(&floor)
            .map(|(&o, &f)| o || !f)
            .collect();
        let mut dilated = vec![false; rows * cols];
        // Cell centres closer than the radius to a blocked cell's centre are
        // out; half a cell more accounts for the blocked cell's extent.
        let radius_cells = footprint.radius_m / cell_m + 0.5;
        dilate_disk(
            &blocked,
            rows,
            cols,
            radius_cells,
            &mut DilateScratch::default(),
            &mut dilated,
        );
        let navigable = dilated.iter().map(|d| !d).collect();
        TopDown {
            geometry,
            floor_y,
            floor,
            obstacle,
            navigable,
        }
    }

    /// The navigable cell nearest to world `(x, z)` within `max_m` metres.
    pub fn nearest_navigable(&self, x: f32, z: f32, max_m: f32) -> Option<(usize, usize)> {
        let g = &self.geometry;
        let (r0, c0) = g.cell_of(x, z);
        let k = (max_m / g.cell_m).ceil() as i64;
        let mut best: Option<(i64, (usize, usize))> = None;
        for r in r0 - k..=r0 + k {
            for c in c0 - k..=c0 + k {
                if !g.contains(r, c) || !self.navigable[r as usize * g.cols + c as usize] {
                    continue;
                }
                let d = (r - r0).pow(2) + (c - c0).pow(2);
                if d <= k * k && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, (r as usize, c as usize)));
                }
            }
        }
        best.map(|(_, rc)| rc)
    }

    /// Navigable cells 4-connected to `start` (row, col).
    pub fn reachable_from(&self, start: (usize, usize)) -> Reachable {
        let (rows, cols) = (self.geometry.rows, self.geometry.cols);
        let mut mask = vec![false; rows * cols];
        let s = start.0 * cols + start.1;
        let mut cells = 0;
        if start.0 < rows && start.1 < cols && self.navigable[s] {
            let mut stack = vec![s];
            mask[s] = true;
            while let Some(i) = stack.pop() {
                cells += 1;
                let (r, c) = (i / cols, i % cols);
                let mut visit = |j: usize| {
                    if self.navigable[j] && !mask[j] {
                        mask[j] = true;
                        stack.push(j);
                    }
                };
                if r > 0 {
                    visit(i - cols);
                }
                if r + 1 < rows {
                    visit(i + cols);
                }
                if c > 0 {
                    visit(i - 1);
                }
                if c + 1 < cols {
                    visit(i + 1);
                }
            }
        }
        Reachable {
            mask,
            cells,
            area_m2: cells as f64 * f64::from(self.geometry.cell_area_m2()),
        }
    }

    /// The largest 4-connected navigable component.
    pub fn largest_component(&self) -> Reachable {
        let mut seen = vec![false; self.navigable.len()];
        let mut best: Option<Reachable> = None;
        let cols = self.geometry.cols;
        for i in 0..self.navigable.len() {
            if !self.navigable[i] || seen[i] {
                continue;
            }
            let comp = self.reachable_from((i / cols, i % cols));
            for (s, &m) in seen.iter_mut().zip(&comp.mask) {
                *s |= m;
            }
            if best.as_ref().is_none_or(|b| comp.cells > b.cells) {
                best = Some(comp);
            }
        }
        best.unwrap_or(Reachable {
            mask: vec![false; self.navigable.len()],
            cells: 0,
            area_m2: 0.0,
        })
    }

    /// Resamples a mask of this grid into a map grid (nearest cell centre);
    /// map cells outside this grid are false.
    pub fn to_map(&self, mask: &[bool], map: &GridGeometry) -> BitGrid {
        let mut out = BitGrid::new(map.rows, map.cols);
        let g = &self.geometry;
        for r in 0..map.rows {
            for c in 0..map.cols {
                let (x, z) = map.cell_centre(r, c);
                let (gr, gc) = g.cell_of(x, z);
                if g.contains(gr, gc) && mask[gr as usize * g.cols + gc as usize] {
                    out.set(r, c);
                }
            }
        }
        out
    }
}

/// The part of a triangle with `lo <= y <= hi`, as a convex polygon.
fn clip_to_band(tri: [Vec3; 3], lo: f32, hi: f32) -> Vec<Vec3> {
    let mut poly: Vec<Vec3> = tri.to_vec();
    for (plane, keep_above) in [(lo, true), (hi, false)] {
        let inside = |p: &Vec3| {
            if keep_above {
                p.y >= plane
            } else {
                p.y <= plane
            }
        };
        let mut out = Vec::with_capacity(poly.len() + 2);
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            let (ia, ib) = (inside(&a), inside(&b));
            if ia {
                out.push(a);
            }
            if ia != ib {
                let t = (plane - a.y) / (b.y - a.y);
                out.push(a + (b - a) * t);
            }
        }
        poly = out;
        if poly.is_empty() {
            break;
        }
    }
    poly
}

/// Marks every cell whose square overlaps the polygon's projection on the
/// floor (separating-axis test; works for degenerate, zero-area polygons
/// such as vertical walls).
fn raster_conservative(poly: &[Vec3], g: &GridGeometry, out: &mut [bool]) {
    let pts: Vec<(f32, f32)> = poly
        .iter()
        .map(|p| ((p.x - g.origin_x) / g.cell_m, (p.z - g.origin_z) / g.cell_m))
        .collect();
    let (mut x0, mut x1, mut z0, mut z1) = (
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
    );
    for &(x, z) in &pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        z0 = z0.min(z);
        z1 = z1.max(z);
    }
    let c0 = (x0.floor() as i64).max(0);
    let c1 = (x1.floor() as i64).min(g.cols as i64 - 1);
    let r0 = (z0.floor() as i64).max(0);
    let r1 = (z1.floor() as i64).min(g.rows as i64 - 1);
    if c0 > c1 || r0 > r1 {
        return;
    }
    // Edge normals of the projected polygon.
    let mut axes: Vec<(f32, f32, f32, f32)> = Vec::with_capacity(pts.len());
    for i in 0..pts.len() {
        let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
        let (nx, nz) = (-(b.1 - a.1), b.0 - a.0);
        if nx * nx + nz * nz < 1e-12 {
            continue;
        }
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for &(x, z) in &pts {
            let d = nx * x + nz * z;
            lo = lo.min(d);
            hi = hi.max(d);
        }
        axes.push((nx, nz, lo, hi));
    }
    for r in r0..=r1 {
        for c in c0..=c1 {
            let (cx, cz) = (c as f32, r as f32);
            let overlaps = axes.iter().all(|&(nx, nz, lo, hi)| {
                // Project the unit cell [cx, cx+1] x [cz, cz+1].
                let base = nx * cx + nz * cz;
                let (a, b) = (nx.min(0.0) + nz.min(0.0), nx.max(0.0) + nz.max(0.0));
                base + b >= lo && base + a <= hi
            });
            if overlaps {
                out[r as usize * g.cols + c as usize] = true;
            }
        }
    }
}
