//! The exploration map: five packed layers plus the frontier blacklist and the
//! collision layer, updated from depth images.

use glam::Vec2;

use crate::bitgrid::{dilate_row3, BitGrid};
use crate::geometry::{ceil_i64, floor_i64, CameraPose, GridGeometry, Intrinsics};
use crate::MapError;

/// Map parameters. Defaults: 512 x 512 cells of 5 cm (25.6 m square), growing
/// in steps of 512 up to 2048 (102.4 m) for a larger scene, obstacles between
/// 0.2 m above the floor and 1.5 m, depth used up to 3.2 m.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// Cells per side (the map is square).
    pub size: usize,
    /// Cells per side a map may grow to, in multiples of `size` (the
    /// largest that is at most this), for a scene wider than `size` cells
    /// around its start ([`MapConfig::size_for`]); `size` itself: the map
    /// never grows.
    pub max_size: usize,
    /// Cell edge, metres.
    pub cell_m: f32,
    /// Points at least this high above the floor are obstacles, metres.
    pub obstacle_min_height_m: f32,
    /// Points above this height (the agent's height) are not obstacles, metres.
    pub obstacle_max_height_m: f32,
    /// Depth beyond this horizontal distance from the camera is clipped: the ray
    /// counts as free up to it and marks no obstacle, metres.
    pub max_range_m: f32,
    /// Radius of the disk marked in the current-location layer, cells.
    pub location_radius_cells: u32,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            size: 512,
            max_size: 2048,
            cell_m: 0.05,
            obstacle_min_height_m: 0.2,
            obstacle_max_height_m: 1.5,
            max_range_m: 3.2,
            location_radius_cells: 2,
        }
    }
}

impl MapConfig {
    /// Checks every field; the error names the field.
    pub fn validate(&self) -> Result<(), MapError> {
        let bad = |field: &'static str, why: String| Err(MapError::Config { field, why });
        if self.size == 0 || self.size > 16384 {
            return bad("size", format!("{} cells, expected 1..=16384", self.size));
        }
        if self.max_size < self.size || self.max_size > 16384 {
            return bad(
                "max_size",
                format!(
                    "{} cells, expected at least size ({}) and at most 16384",
                    self.max_size, self.size
                ),
            );
        }
        if !(self.cell_m.is_finite() && self.cell_m > 0.0) {
            return bad(
                "cell_m",
                format!("{} m, expected a positive number", self.cell_m),
            );
        }
        if !(self.obstacle_min_height_m.is_finite() && self.obstacle_max_height_m.is_finite())
            || self.obstacle_min_height_m >= self.obstacle_max_height_m
        {
            return bad(
                "obstacle_min_height_m",
                format!(
                    "obstacle band [{}, {}] m is empty or not finite",
                    self.obstacle_min_height_m, self.obstacle_max_height_m
                ),
            );
        }
        if !(self.max_range_m.is_finite() && self.max_range_m > 0.0) {
            return bad(
                "max_range_m",
                format!("{} m, expected a positive number", self.max_range_m),
            );
        }
        Ok(())
    }
}

impl MapConfig {
    /// Cells per side of a map centred on the start that reaches
    /// `half_extent_m` in every direction: `size`, or the smallest multiple
    /// of it that covers that far, up to `max_size` (beyond which the map
    /// is the window around the start).
    pub fn size_for(&self, half_extent_m: f32) -> usize {
        let need = if half_extent_m.is_finite() {
            (2.0 * half_extent_m.max(0.0) / self.cell_m).ceil() as usize
        } else {
            usize::MAX
        };
        let size = self.size.max(1);
        let most = (self.max_size / size).max(1);
        need.div_ceil(size).clamp(1, most) * size
    }
}

/// The five layers of the map, in the channel order of the network input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Layer {
    /// Obstacles seen by the camera (or met by a collision).
    Occupancy,
    /// Cells seen at least once.
    Explored,
    /// Cells the agent has stood on.
    Trajectory,
    /// The agent's current cell (a small disk).
    Location,
    /// Explored free cells next to unexplored ones, less the blacklist.
    Frontier,
}

impl Layer {
    /// All layers in channel order.
    pub const ALL: [Layer; 5] = [
        Layer::Occupancy,
        Layer::Explored,
        Layer::Trajectory,
        Layer::Location,
        Layer::Frontier,
    ];
    /// Layer name, as used in recordings and figures.
    pub fn name(self) -> &'static str {
        match self {
            Layer::Occupancy => "occupancy",
            Layer::Explored => "explored",
            Layer::Trajectory => "trajectory",
            Layer::Location => "location",
            Layer::Frontier => "frontier",
        }
    }
}

/// Counts from one depth update.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpdateStats {
    /// Pixels with a usable depth (finite, > 0, with a world point that `f32`
    /// holds).
    pub valid_pixels: usize,
    /// Pixels that fell in the obstacle band inside the map and range.
    pub obstacle_points: usize,
    /// Cells newly marked explored.
    pub newly_explored: usize,
}

/// Each byte's eight bits as cells, lowest bit first.
const BYTE_CELLS: [[bool; 8]; 256] = {
    let mut t = [[false; 8]; 256];
    let mut b = 0;
    while b < 256 {
        let mut j = 0;
        while j < 8 {
            t[b][j] = (b >> j) & 1 == 1;
            j += 1;
        }
        b += 1;
    }
    t
};

/// The exploration map of one episode.
///
/// Invariants: every layer has the shape of `geometry`; `frontier` is only
/// current after [`MapState::update_frontier`] (which [`MapState::integrate_depth`]
/// calls).
#[derive(Clone, Debug)]
pub struct MapState {
    config: MapConfig,
    geometry: GridGeometry,
    occupancy: BitGrid,
    explored: BitGrid,
    trajectory: BitGrid,
    location: BitGrid,
    frontier: BitGrid,
    blacklist: BitGrid,
    collision: BitGrid,
    // Scratch for frontier extraction: horizontally dilated unexplored rows.
    scratch_rows: Vec<u64>,
    // Whether the frontier layer may disagree with the others outside the
    // rows a depth update touches (after `layer_mut`): the next update then
    // recomputes all of it.
    frontier_stale: bool,
    // Scratch for one depth image's pass: per column, the ray slope and the
    // farthest floor-plane point; per pixel of a row, its obstacle cell.
    scratch_rays: RowRays,
}

/// One depth image's per-column state and one row's obstacle cells, a lane
/// per pixel.
#[derive(Clone, Debug, Default)]
struct RowRays {
    /// `(u + 0.5 - cx) / fx` per column.
    dir_u: Vec<f32>,
    /// The farthest floor-plane point of the column so far (world x and z)
    /// and its squared distance from the camera; -1 while it has none.
    fan_x: Vec<f32>,
    fan_z: Vec<f32>,
    fan_d2: Vec<f32>,
    /// The same, as the next row leaves it. Each row reads one set and
    /// writes every lane of the other, so no store is conditional (masked
    /// stores are slow on some CPUs).
    next: [Vec<f32>; 3],
    /// The row's obstacle cells: continuous grid row, or -1 for none, and
    /// column.
    cell_r: Vec<f32>,
    cell_c: Vec<f32>,
    /// One fan triangle's column range per grid row.
    span_lo: Vec<f32>,
    span_hi: Vec<f32>,
}

impl RowRays {
    fn prepare(&mut self, k: &Intrinsics) {
        let w = k.width;
        self.dir_u.clear();
        self.dir_u
            .extend((0..w).map(|u| (u as f32 + 0.5 - k.cx) / k.fx));
        for (b, fill) in [
            (&mut self.fan_x, 0.0),
            (&mut self.fan_z, 0.0),
            (&mut self.fan_d2, -1.0),
        ] {
            b.clear();
            b.resize(w, fill);
        }
        for b in &mut self.next {
            b.resize(w, 0.0);
        }
        for b in [&mut self.cell_r, &mut self.cell_c] {
            b.resize(w, 0.0);
        }
    }

    /// The farthest floor-plane point of column `u`, if it has one.
    fn fan_end(&self, u: usize) -> Option<Vec2> {
        (self.fan_d2[u] >= 0.0).then(|| Vec2::new(self.fan_x[u], self.fan_z[u]))
    }
}

/// One depth image's pass over its pixels, run through `pulp` with the
/// widest vector instructions the CPU has: each row is one branch-free loop
/// over plain arrays, which the compiler vectorises for the instructions
/// enabled where it is inlined, then a scalar loop sets the row's obstacle
/// cells. The operations are those of `Intrinsics::unproject`, glam's
/// `Mat3 * Vec3 + Vec3`, `Vec2::length` and `cell_of`, in their order and
/// without fused multiply-adds, so every value is the one a pixel-by-pixel
/// loop gets.
struct DepthPass<'a> {
    depth: &'a [f32],
    k: &'a Intrinsics,
    pose: &'a CameraPose,
    floor_y: f32,
    /// Whether a 0 (nothing within the traced depth) is free space out to
    /// the range.
    free_when_empty: bool,
    config: &'a MapConfig,
    geometry: GridGeometry,
    rays: &'a mut RowRays,
    occupancy: &'a mut BitGrid,
    stats: &'a mut UpdateStats,
}

impl pulp::WithSimd for DepthPass<'_> {
    /// The least and greatest grid row of an obstacle cell it set.
    type Output = Option<(usize, usize)>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> Option<(usize, usize)> {
        let DepthPass {
            depth,
            k,
            pose,
            floor_y,
            free_when_empty,
            config,
            geometry: g,
            rays,
            occupancy,
            stats,
        } = self;
        let cam = Vec2::new(pose.position.x, pose.position.z);
        let range = config.max_range_m;
        let (hmin, hmax) = (config.obstacle_min_height_m, config.obstacle_max_height_m);
        let (rx, ry, rz) = (
            pose.rotation.x_axis,
            pose.rotation.y_axis,
            pose.rotation.z_axis,
        );
        let pos = pose.position;
        // Exact: the map is at most 16 384 cells a side.
        let (rows, cols) = (g.rows as f32, g.cols as f32);
        let n = k.width;
        let RowRays {
            dir_u,
            fan_x,
            fan_z,
            fan_d2,
            next,
            cell_r,
            cell_c,
            ..
        } = rays;
        let [next_x, next_z, next_d2] = next;
        let dir_u = &dir_u[..n];
        let mut held = (&mut fan_x[..n], &mut fan_z[..n], &mut fan_d2[..n]);
        let mut out = (&mut next_x[..n], &mut next_z[..n], &mut next_d2[..n]);
        let (cell_r, cell_c) = (&mut cell_r[..n], &mut cell_c[..n]);
        let (mut valid, mut obstacles) = (0u32, 0usize);
        let (mut row_lo, mut row_hi) = (usize::MAX, 0);
        for v in 0..k.height {
            let row = &depth[v * n..(v + 1) * n];
            let dir_v = -(v as f32 + 0.5 - k.cy) / k.fy;
            let (fan_x, fan_z, fan_d2) = (&*held.0, &*held.1, &*held.2);
            let (new_x, new_z, new_d2) = (&mut *out.0, &mut *out.1, &mut *out.2);
            let mut row_obstacles = 0u32;
            for u in 0..n {
                // Nothing within the traced depth, which reaches past the
                // range: any depth beyond the range gives the ray's free
                // extent (only its direction matters there).
                let d0 = row[u];
                let d = if d0 == 0.0 && free_when_empty {
                    2.0 * range
                } else {
                    d0
                };
                let (x, y, z) = (dir_u[u] * d, dir_v * d, -d);
                let wx = rx.x * x + ry.x * y + rz.x * z + pos.x;
                let wy = rx.y * x + ry.y * y + rz.y * z + pos.y;
                let wz = rx.z * x + ry.z * y + rz.z * z + pos.z;
                let (fx, fz) = (wx - cam.x, wz - cam.y);
                let r = (fx * fx + fz * fz).sqrt();
                // A depth so large that its point overflows `f32` (`r` is
                // then infinite or NaN) has no usable direction either.
                // Bitwise `&`: no branch per lane.
                let ok = d.is_finite() & (d > 0.0) & r.is_finite();
                valid += u32::from(ok);
                // Beyond the range the ray ends at the range, with no
                // obstacle; `cam + (p - cam) * (range / r)`.
                let far = r > range;
                let s = range / r;
                let (ex, ez) = if far {
                    (cam.x + fx * s, cam.y + fz * s)
                } else {
                    (wx, wz)
                };
                let (ecx, ecz) = (ex - cam.x, ez - cam.y);
                let e2 = ecx * ecx + ecz * ecz;
                // The column keeps its farthest end: a new one unless the
                // held one is at least as far (both are finite where `ok`).
                // The held values are read whatever `take` says, so the
                // selects compile to blends, not masked loads and stores.
                let (hx, hz, hd2) = (fan_x[u], fan_z[u], fan_d2[u]);
                let take = ok & (hd2 < e2);
                new_x[u] = if take { ex } else { hx };
                new_z[u] = if take { ez } else { hz };
                new_d2[u] = if take { e2 } else { hd2 };
                let h = wy - floor_y;
                // The cell is the floor of the continuous row and column,
                // inside the map exactly when they lie in `[0, rows)` and
                // `[0, cols)` (the sizes are integers); NaN fails the tests.
                let (gr, gc) = ((wz - g.origin_z) / g.cell_m, (wx - g.origin_x) / g.cell_m);
                let cell = ok
                    & !far
                    & (h >= hmin)
                    & (h <= hmax)
                    & (gr >= 0.0)
                    & (gr < rows)
                    & (gc >= 0.0)
                    & (gc < cols);
                cell_r[u] = if cell { gr } else { -1.0 };
                cell_c[u] = gc;
                row_obstacles += u32::from(cell);
            }
            obstacles += row_obstacles as usize;
            for (&r, &c) in cell_r.iter().zip(cell_c.iter()) {
                if r >= 0.0 {
                    // Truncation is the floor for these non-negative values.
                    let r = r as usize;
                    occupancy.set(r, c as usize);
                    row_lo = row_lo.min(r);
                    row_hi = row_hi.max(r);
                }
            }
            std::mem::swap(&mut held, &mut out);
        }
        stats.valid_pixels += valid as usize;
        stats.obstacle_points += obstacles;
        // The last row wrote the second set.
        if k.height % 2 == 1 {
            std::mem::swap(fan_x, next_x);
            std::mem::swap(fan_z, next_z);
            std::mem::swap(fan_d2, next_d2);
        }
        (obstacles > 0).then_some((row_lo, row_hi))
    }
}

impl MapState {
    /// An empty map centred on world `(x, z)` (the agent's start).
    pub fn new(config: MapConfig, centre_x: f32, centre_z: f32) -> Result<Self, MapError> {
        config.validate()?;
        let n = config.size;
        let geometry = GridGeometry::centred_on(n, n, config.cell_m, centre_x, centre_z);
        let g = || BitGrid::new(n, n);
        Ok(Self {
            config,
            geometry,
            occupancy: g(),
            explored: g(),
            trajectory: g(),
            location: g(),
            frontier: g(),
            blacklist: g(),
            collision: g(),
            scratch_rows: vec![0; 4 * n.div_ceil(64)],
            frontier_stale: false,
            scratch_rays: RowRays::default(),
        })
    }

    /// Clears every layer and recentres the map on world `(x, z)`; keeps buffers.
    pub fn reset(&mut self, centre_x: f32, centre_z: f32) {
        let n = self.config.size;
        self.geometry = GridGeometry::centred_on(n, n, self.config.cell_m, centre_x, centre_z);
        for l in [
            &mut self.occupancy,
            &mut self.explored,
            &mut self.trajectory,
            &mut self.location,
            &mut self.frontier,
            &mut self.blacklist,
            &mut self.collision,
        ] {
            l.clear_all();
        }
        self.frontier_stale = false;
    }

    /// The map's parameters.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }
    /// Where the map lies in the world.
    pub fn geometry(&self) -> &GridGeometry {
        &self.geometry
    }
    /// One of the five layers.
    pub fn layer(&self, layer: Layer) -> &BitGrid {
        match layer {
            Layer::Occupancy => &self.occupancy,
            Layer::Explored => &self.explored,
            Layer::Trajectory => &self.trajectory,
            Layer::Location => &self.location,
            Layer::Frontier => &self.frontier,
        }
    }
    /// Frontier cells that failed as goals; excluded from the frontier layer.
    pub fn blacklist(&self) -> &BitGrid {
        &self.blacklist
    }
    /// Cells marked blocked after collisions (kept apart from seen obstacles).
    pub fn collision(&self) -> &BitGrid {
        &self.collision
    }

    /// Whether a cell is an obstacle for planning: seen occupied or collided.
    #[inline]
    pub fn is_blocked(&self, r: usize, c: usize) -> bool {
        self.occupancy.get(r, c) || self.collision.get(r, c)
    }

    /// The planning obstacles of a run of row `r`'s cells:
    /// `out[k] = self.is_blocked(r, c0 + k)`, read 64 cells at a time.
    ///
    /// # Panics
    /// If the run leaves the grid.
    pub fn blocked_row(&self, r: usize, c0: usize, out: &mut [bool]) {
        assert!(
            c0 + out.len() <= self.geometry.cols,
            "blocked_row: columns {c0}..{} past {}",
            c0 + out.len(),
            self.geometry.cols
        );
        for (k, chunk) in out.chunks_mut(64).enumerate() {
            let c = c0 + 64 * k;
            let bits = self.occupancy.bits_from(r, c) | self.collision.bits_from(r, c);
            // Whole bytes as 8-byte moves (a slice of unknown length would
            // be a call to `memcpy`), then the last few cells bit by bit.
            let done = chunk.len() / 8 * 8;
            let mut eights = chunk.chunks_exact_mut(8);
            for (j, eight) in (&mut eights).enumerate() {
                let eight: &mut [bool; 8] = eight.try_into().expect("chunks of 8");
                *eight = BYTE_CELLS[usize::from((bits >> (8 * j)) as u8)];
            }
            for (i, cell) in eights.into_remainder().iter_mut().enumerate() {
                *cell = (bits >> (done + i)) & 1 == 1;
            }
        }
    }

    /// Integrates one depth image (planar depth, metres, row-major, 0 or
    /// non-finite = no return) taken from `pose`, with the floor at world height
    /// `floor_y`. Marks obstacle points, explores the floor-plane fan swept by the
    /// rays, then refreshes the frontier.
    ///
    /// # Errors
    /// If `depth.len()` does not match the intrinsics.
    pub fn integrate_depth(
        &mut self,
        depth: &[f32],
        k: &Intrinsics,
        pose: &CameraPose,
        floor_y: f32,
    ) -> Result<UpdateStats, MapError> {
        self.integrate_depth_traced(depth, k, pose, floor_y, 0.0)
    }

    /// [`MapState::integrate_depth`] for a depth image whose 0 means "no
    /// surface within `traced_m` metres" (a ray tracer's convention, as
    /// `sim`'s renderer): when `traced_m` reaches the map's range, such a
    /// ray saw free space out to the range, and explores it; otherwise it
    /// is no return. Non-finite values are no return either way.
    ///
    /// # Errors
    /// If `depth.len()` does not match the intrinsics.
    pub fn integrate_depth_traced(
        &mut self,
        depth: &[f32],
        k: &Intrinsics,
        pose: &CameraPose,
        floor_y: f32,
        traced_m: f32,
    ) -> Result<UpdateStats, MapError> {
        if depth.len() != k.width * k.height {
            return Err(MapError::DepthSize {
                got: depth.len(),
                width: k.width,
                height: k.height,
            });
        }
        let mut stats = UpdateStats::default();
        self.scratch_rays.prepare(k);
        let obstacle_rows = pulp::Arch::new().dispatch(DepthPass {
            depth,
            k,
            pose,
            floor_y,
            free_when_empty: traced_m >= self.config.max_range_m,
            config: &self.config,
            geometry: self.geometry,
            rays: &mut self.scratch_rays,
            occupancy: &mut self.occupancy,
            stats: &mut stats,
        });
        let cam = Vec2::new(pose.position.x, pose.position.z);
        // Only the frontier rows of the obstacle cells (a cell's own
        // occupancy) and of the fan and the rows beside it (the explored
        // cells around) can change.
        let fan_rows = self.fan_rows(cam);
        let dirty = match (obstacle_rows, fan_rows) {
            (Some((a, b)), Some((c, d))) => Some((a.min(c), b.max(d))),
            (one, other) => one.or(other),
        };
        if let Some((r0, r1)) = fan_rows {
            let before = self.explored.count_ones_in_rows(r0, r1);
            self.fill_fan(cam);
            stats.newly_explored = self.explored.count_ones_in_rows(r0, r1) - before;
        }
        if self.frontier_stale {
            self.update_frontier();
        } else if let Some((r0, r1)) = dirty {
            self.refresh_frontier(r0, r1);
        }
        Ok(stats)
    }

    /// The grid rows the fan of the current column ends may mark, and one
    /// beyond each way, clipped to the grid; `None` when no column has an
    /// end. The fan marks cells between the camera's row and the ends'
    /// rows only.
    fn fan_rows(&self, cam: Vec2) -> Option<(usize, usize)> {
        let rays = &self.scratch_rays;
        let g = &self.geometry;
        let row = |z: f32| (z - g.origin_z) / g.cell_m;
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for (&z, &d2) in rays.fan_z.iter().zip(&rays.fan_d2) {
            if d2 >= 0.0 {
                let r = row(z);
                lo = lo.min(r);
                hi = hi.max(r);
            }
        }
        if lo > hi || g.rows == 0 {
            return None;
        }
        let c = row(cam.y);
        let last = (g.rows - 1) as f32;
        let (lo, hi) = (lo.min(c).floor() - 1.0, hi.max(c).floor() + 1.0);
        // NaN and rows wholly off the grid mark nothing.
        if !(lo <= last && hi >= 0.0) {
            return None;
        }
        Some((lo.max(0.0) as usize, hi.min(last) as usize))
    }

    /// Explores the cells covered by the fan of triangles (camera, end of column
    /// `u`, end of column `u + 1`), plus the cells along every column's ray.
    fn fill_fan(&mut self, cam: Vec2) {
        let rays = &mut self.scratch_rays;
        let rows = self.geometry.rows;
        for b in [&mut rays.span_lo, &mut rays.span_hi] {
            b.resize(rows, 0.0);
        }
        pulp::Arch::new().dispatch(FanFill {
            geometry: self.geometry,
            cam,
            rays,
            explored: &mut self.explored,
        });
    }

    /// Marks the agent at world `(x, z)`: its cell joins the trajectory and the
    /// location layer becomes a disk around it.
    pub fn set_agent(&mut self, x: f32, z: f32) {
        let (r, c) = self.geometry.cell_of(x, z);
        self.trajectory.set_checked(r, c);
        self.location.clear_all();
        self.location
            .set_disk(r, c, self.config.location_radius_cells);
    }

    /// Marks cells as blocked after a collision (they count as obstacles for
    /// planning and are never frontiers).
    pub fn mark_collision(&mut self, cells: impl IntoIterator<Item = (i64, i64)>) {
        for (r, c) in cells {
            self.collision.set_checked(r, c);
        }
        self.update_frontier();
    }

    /// Adds a cell to the frontier blacklist (and refreshes the frontier).
    pub fn blacklist_cell(&mut self, r: usize, c: usize) {
        if r < self.geometry.rows && c < self.geometry.cols {
            self.blacklist.set(r, c);
            self.frontier.clear(r, c);
        }
    }

    /// Blacklists every cell within `radius` cells of `(r, c)`.
    pub fn blacklist_disk(&mut self, r: usize, c: usize, radius: u32) {
        self.blacklist.set_disk(r as i64, c as i64, radius);
        self.update_frontier();
    }

    /// Recomputes the frontier layer with word-wide operations: explored, not
    /// blocked, not blacklisted, and 8-adjacent to an unexplored cell. Cells
    /// outside the map count as explored (the map edge is no frontier).
    pub fn update_frontier(&mut self) {
        if self.geometry.rows > 0 {
            self.refresh_frontier(0, self.geometry.rows - 1);
        }
        self.frontier_stale = false;
    }

    /// [`MapState::update_frontier`] for rows `r0..=r1` only.
    fn refresh_frontier(&mut self, r0: usize, r1: usize) {
        let n = self.geometry.rows;
        let wpr = self.explored.words_per_row();
        // scratch: three dilated-unexplored rows (a ring indexed by row % 3),
        // then one row of plain unexplored bits.
        let rows = &mut self.scratch_rows;
        rows.resize(4 * wpr, 0);
        let (ring, inv) = rows.split_at_mut(3 * wpr);
        let explored = &self.explored;
        let mut dilate_into = |r: usize, ring: &mut [u64]| {
            let src = explored.row_words(r);
            for w in 0..wpr {
                inv[w] = !src[w] & explored.word_mask(w);
            }
            let s = r % 3;
            dilate_row3(inv, &mut ring[s * wpr..(s + 1) * wpr]);
        };
        if r0 > 0 {
            dilate_into(r0 - 1, ring);
        }
        dilate_into(r0, ring);
        for r in r0..=r1.min(n - 1) {
            if r + 1 < n {
                dilate_into(r + 1, ring);
            }
            let (cur, prev, next) = (r % 3, (r + 2) % 3, (r + 1) % 3);
            let out = self.frontier.row_words_mut(r);
            for w in 0..wpr {
                let mut near = ring[cur * wpr + w];
                if r > 0 {
                    near |= ring[prev * wpr + w];
                }
                if r + 1 < n {
                    near |= ring[next * wpr + w];
                }
                let free = self.explored.row_words(r)[w]
                    & !self.occupancy.row_words(r)[w]
                    & !self.collision.row_words(r)[w]
                    & !self.blacklist.row_words(r)[w];
                out[w] = free & near;
            }
        }
    }

    /// Number of explored cells.
    pub fn explored_cells(&self) -> usize {
        self.explored.count_ones()
    }

    /// Coverage against an explorable mask of the map's shape.
    ///
    /// # Errors
    /// If the mask's shape differs from the map's.
    pub fn coverage(&self, explorable: &BitGrid) -> Result<Coverage, MapError> {
        if explorable.rows() != self.geometry.rows || explorable.cols() != self.geometry.cols {
            return Err(MapError::MaskShape {
                got: (explorable.rows(), explorable.cols()),
                want: (self.geometry.rows, self.geometry.cols),
            });
        }
        let total = explorable.count_ones();
        let covered = self.explored.count_and(explorable);
        let known = self.explored.count_or(&self.occupancy);
        let cell = self.geometry.cell_area_m2() as f64;
        Ok(Coverage {
            covered_cells: covered,
            explorable_cells: total,
            ratio: if total == 0 {
                0.0
            } else {
                covered as f64 / total as f64
            },
            covered_m2: covered as f64 * cell,
            explorable_m2: total as f64 * cell,
            known_cells: known,
        })
    }

    /// Test and tooling access to the raw layers, mutable.
    #[doc(hidden)]
    pub fn layer_mut(&mut self, layer: Layer) -> &mut BitGrid {
        self.frontier_stale = true;
        match layer {
            Layer::Occupancy => &mut self.occupancy,
            Layer::Explored => &mut self.explored,
            Layer::Trajectory => &mut self.trajectory,
            Layer::Location => &mut self.location,
            Layer::Frontier => &mut self.frontier,
        }
    }
}

/// Explored area measured against the explorable area.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Coverage {
    /// Explorable cells that are explored.
    pub covered_cells: usize,
    /// Explorable cells in all.
    pub explorable_cells: usize,
    /// `covered / explorable` in `[0, 1]` (0 for an empty mask).
    pub ratio: f64,
    /// Covered area, square metres.
    pub covered_m2: f64,
    /// Explorable area, square metres.
    pub explorable_m2: f64,
    /// Cells known anywhere on the map: explored, or seen as an obstacle
    /// (the paper's "new explored area can either be free space or
    /// obstacles").
    pub known_cells: usize,
}

impl Coverage {
    /// Nothing explored of nothing.
    pub const ZERO: Coverage = Coverage {
        covered_cells: 0,
        explorable_cells: 0,
        ratio: 0.0,
        covered_m2: 0.0,
        explorable_m2: 0.0,
        known_cells: 0,
    };

    /// The paper's per-step reward: increase of the known area (free or
    /// obstacle, anywhere) over the explorable area since `previous`.
    pub fn known_reward_since(&self, previous: &Coverage) -> f64 {
        if self.explorable_cells == 0 {
            0.0
        } else {
            (self.known_cells as f64 - previous.known_cells as f64) / self.explorable_cells as f64
        }
    }

    /// The per-step reward: increase of explored area over explorable area since
    /// `previous`.
    pub fn reward_since(&self, previous: &Coverage) -> f64 {
        if self.explorable_cells == 0 {
            0.0
        } else {
            (self.covered_cells as f64 - previous.covered_cells as f64)
                / self.explorable_cells as f64
        }
    }
}

/// The explored fan of one depth image, run through `pulp` like
/// [`DepthPass`]: a triangle (camera, end of column `u`, end of column
/// `u + 1`) for each pair of columns with ends, then the cells along every
/// column's ray.
struct FanFill<'a> {
    geometry: GridGeometry,
    /// The camera, world `(x, z)`.
    cam: Vec2,
    rays: &'a mut RowRays,
    explored: &'a mut BitGrid,
}

impl pulp::WithSimd for FanFill<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let FanFill {
            geometry: g,
            cam,
            rays,
            explored,
        } = self;
        let to_grid = |p: Vec2| g.to_grid(p.x, p.y);
        let c = to_grid(cam);
        let n = rays.fan_d2.len();
        for u in 1..n {
            if let (Some(a), Some(b)) = (rays.fan_end(u - 1), rays.fan_end(u)) {
                let spans = (&mut rays.span_lo[..], &mut rays.span_hi[..]);
                fill_triangle(explored, c, to_grid(a), to_grid(b), spans);
            }
        }
        for u in 0..n {
            if let Some(e) = rays.fan_end(u) {
                draw_segment(explored, c, to_grid(e));
            }
        }
    }
}

/// Marks the cells whose centres lie in the triangle `(a, b, c)` (continuous
/// grid coordinates: `x` = row, `y` = column): in each grid row, those from
/// the least to the greatest column where the row's centre line crosses an
/// edge. The crossings are found an edge at a time over all the rows, on
/// vector lanes, into `spans` (at least the grid's rows long).
#[inline(always)]
fn fill_triangle(grid: &mut BitGrid, a: Vec2, b: Vec2, c: Vec2, spans: (&mut [f32], &mut [f32])) {
    let rmin = a.x.min(b.x).min(c.x);
    let rmax = a.x.max(b.x).max(c.x);
    let r0 = ceil_i64(rmin - 0.5).max(0);
    let r1 = floor_i64(rmax - 0.5).min(grid.rows() as i64 - 1);
    if r1 < r0 {
        return;
    }
    // Rows and their indices are below 2^24, so exact in `f32`.
    let n = (r1 - r0 + 1) as usize;
    let (lo, hi) = (&mut spans.0[..n], &mut spans.1[..n]);
    lo.fill(f32::INFINITY);
    hi.fill(f32::NEG_INFINITY);
    for (p, q) in [(a, b), (b, c), (c, a)] {
        let flat = (q.x - p.x).abs() < 1e-12;
        let (flat_lo, flat_hi) = (p.y.min(q.y), p.y.max(q.y));
        for i in 0..n {
            let y = (r0 as i32 + i as i32) as f32 + 0.5;
            let crosses = ((p.x <= y) & (q.x >= y)) | ((q.x <= y) & (p.x >= y));
            let t = (y - p.x) / (q.x - p.x);
            let col = p.y + t * (q.y - p.y);
            let (l, h) = if flat { (flat_lo, flat_hi) } else { (col, col) };
            // The crossings are finite, so the order of the minimums does
            // not matter. `f32::min` rather than a select on the held
            // value, which would compile to a masked store.
            lo[i] = lo[i].min(if crosses { l } else { f32::INFINITY });
            hi[i] = hi[i].max(if crosses { h } else { f32::NEG_INFINITY });
        }
    }
    // The cells whose centres lie in `[lo, hi]`, clipped to the grid, as
    // `set_span` clips them; a row without crossings gets an empty range.
    let last = (grid.cols() as f32 - 1.0).max(0.0);
    for (l, h) in lo.iter_mut().zip(hi.iter_mut()) {
        *l = (*l - 0.5).ceil().max(0.0);
        *h = (*h - 0.5).floor().min(last);
    }
    for (i, (&l, &h)) in lo.iter().zip(hi.iter()).enumerate() {
        if l <= h {
            grid.set_span(r0 + i as i64, l as i64, h as i64);
        }
    }
}

/// Marks every cell the segment from `a` to `b` passes through (grid
/// coordinates), by exact grid traversal (Amanatides-Woo).
fn draw_segment(grid: &mut BitGrid, a: Vec2, b: Vec2) {
    let (mut r, mut c) = (floor_i64(a.x), floor_i64(a.y));
    let (rb, cb) = (floor_i64(b.x), floor_i64(b.y));
    let d = b - a;
    let step_r = if d.x > 0.0 { 1 } else { -1 };
    let step_c = if d.y > 0.0 { 1 } else { -1 };
    let t_delta_r = if d.x != 0.0 {
        (1.0 / d.x).abs()
    } else {
        f32::INFINITY
    };
    let t_delta_c = if d.y != 0.0 {
        (1.0 / d.y).abs()
    } else {
        f32::INFINITY
    };
    let next_r = if d.x > 0.0 {
        r as f32 + 1.0 - a.x
    } else {
        a.x - r as f32
    };
    let next_c = if d.y > 0.0 {
        c as f32 + 1.0 - a.y
    } else {
        a.y - c as f32
    };
    let mut t_max_r = if d.x != 0.0 {
        next_r * t_delta_r
    } else {
        f32::INFINITY
    };
    let mut t_max_c = if d.y != 0.0 {
        next_c * t_delta_c
    } else {
        f32::INFINITY
    };
    // Saturating: the ends may lie far outside the grid (the camera may).
    let max_steps = rb
        .saturating_sub(r)
        .saturating_abs()
        .saturating_add(cb.saturating_sub(c).saturating_abs())
        .saturating_add(2);
    for _ in 0..max_steps {
        grid.set_checked(r, c);
        if r == rb && c == cb {
            break;
        }
        // Selects rather than a branch: the choice alternates along a
        // diagonal and would be mispredicted.
        let along_r = t_max_r < t_max_c;
        r = r.wrapping_add(if along_r { step_r } else { 0 });
        c = c.wrapping_add(if along_r { 0 } else { step_c });
        t_max_r = if along_r {
            t_max_r + t_delta_r
        } else {
            t_max_r
        };
        t_max_c = if along_r {
            t_max_c
        } else {
            t_max_c + t_delta_c
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_map_grows_in_steps_of_its_size_up_to_its_cap() {
        let c = MapConfig::default();
        // 512 cells of 5 cm reach 12.8 m each way.
        assert_eq!(c.size_for(3.0), 512);
        assert_eq!(c.size_for(12.8), 512);
        assert_eq!(c.size_for(12.9), 1024);
        assert_eq!(c.size_for(30.0), 1536);
        assert_eq!(c.size_for(1e6), 2048);
        assert_eq!(c.size_for(f32::NAN), 2048);
        let fixed = MapConfig { max_size: 512, ..c };
        assert_eq!(fixed.size_for(30.0), 512);
        // Multiples of 512 up to 1000: 512 only.
        let odd = MapConfig {
            max_size: 1000,
            ..c
        };
        assert_eq!(odd.size_for(30.0), 512);
        for bad in [256, 20480] {
            let e = MapConfig { max_size: bad, ..c }
                .validate()
                .expect_err("bad max_size");
            assert!(e.to_string().contains("max_size"), "{e}");
        }
    }

    #[test]
    fn segment_is_connected_and_ends_right() {
        let mut g = BitGrid::new(20, 20);
        draw_segment(&mut g, Vec2::new(2.5, 3.5), Vec2::new(15.2, 11.7));
        assert!(g.get(2, 3) && g.get(15, 11));
        // 4-connected traversal: |dr| + |dc| + 1 cells.
        assert_eq!(g.count_ones(), 13 + 8 + 1);
    }

    #[test]
    fn triangle_fill_counts_centres() {
        let mut g = BitGrid::new(10, 10);
        // Right triangle with legs of 4 cells: centres strictly inside or on edges.
        let (mut lo, mut hi) = ([0.0; 10], [0.0; 10]);
        fill_triangle(
            &mut g,
            Vec2::new(0.0, 0.0),
            Vec2::new(4.0, 0.0),
            Vec2::new(0.0, 4.0),
            (&mut lo, &mut hi),
        );
        let mut want = 0;
        for r in 0..10 {
            for c in 0..10 {
                if (r as f32 + 0.5) + (c as f32 + 0.5) <= 4.0 {
                    want += 1;
                    assert!(g.get(r, c), "({r},{c}) missing");
                }
            }
        }
        assert_eq!(g.count_ones(), want);
    }

    /// The row-by-row formula [`fill_triangle`] computes an edge at a time:
    /// each row's least and greatest crossing of its centre line.
    fn fill_triangle_by_rows(grid: &mut BitGrid, a: Vec2, b: Vec2, c: Vec2) {
        let rmin = a.x.min(b.x).min(c.x);
        let rmax = a.x.max(b.x).max(c.x);
        let r0 = ceil_i64(rmin - 0.5).max(0);
        let r1 = floor_i64(rmax - 0.5).min(grid.rows() as i64 - 1);
        for r in r0..=r1 {
            let y = r as f32 + 0.5;
            let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
            for (p, q) in [(a, b), (b, c), (c, a)] {
                if (p.x <= y && q.x >= y) || (q.x <= y && p.x >= y) {
                    if (q.x - p.x).abs() < 1e-12 {
                        lo = lo.min(p.y.min(q.y));
                        hi = hi.max(p.y.max(q.y));
                    } else {
                        let t = (y - p.x) / (q.x - p.x);
                        let col = p.y + t * (q.y - p.y);
                        lo = lo.min(col);
                        hi = hi.max(col);
                    }
                }
            }
            if lo <= hi {
                grid.set_span(r, ceil_i64(lo - 0.5), floor_i64(hi - 0.5));
            }
        }
    }

    use proptest::prelude::*;

    proptest! {
        /// The triangle fill marks the cells of the row-by-row formula, for
        /// corners inside, on and outside the grid, flat edges and rows on
        /// cell centres included.
        #[test]
        fn the_triangle_fill_is_the_row_by_row_formula(
            corners in prop::collection::vec(
                prop_oneof![
                    3 => -20.0f32..60.0,
                    1 => (-20i32..60).prop_map(|k| k as f32 + 0.5),
                    1 => (-20i32..60).prop_map(|k| k as f32),
                ],
                6,
            ),
            vectorised in prop::bool::ANY,
        ) {
            let [a, b, c] = [0, 1, 2].map(|i| Vec2::new(corners[2 * i], corners[2 * i + 1]));
            let (mut want, mut got) = (BitGrid::new(40, 37), BitGrid::new(40, 37));
            fill_triangle_by_rows(&mut want, a, b, c);
            let (mut lo, mut hi) = ([0.0; 40], [0.0; 40]);
            if vectorised {
                struct Fill<'a>(&'a mut BitGrid, [Vec2; 3], &'a mut [f32], &'a mut [f32]);
                impl pulp::WithSimd for Fill<'_> {
                    type Output = ();
                    #[inline(always)]
                    fn with_simd<S: pulp::Simd>(self, _: S) {
                        let Fill(g, [a, b, c], lo, hi) = self;
                        fill_triangle(g, a, b, c, (lo, hi));
                    }
                }
                pulp::Arch::new().dispatch(Fill(&mut got, [a, b, c], &mut lo, &mut hi));
            } else {
                fill_triangle(&mut got, a, b, c, (&mut lo, &mut hi));
            }
            prop_assert_eq!(got, want);
        }
    }
}
