//! 2D floor plans extruded to 3D: ROS map_server maps (image + yaml),
//! HouseExpo outline polygons, plain occupancy images with a resolution.
//!
//! Every plan becomes an [`OccupancyGrid`] (solid / free cells on the floor),
//! and [`extrude`] turns a grid into walls along every solid/free boundary
//! (merged into runs, so a straight wall is one quad), plus a floor and a
//! ceiling. Unknown cells of SLAM maps count as solid: the agent cannot go
//! where the map does not say it is free.

use std::path::{Path, PathBuf};

use glam::Vec3;

use crate::scene::{MeshBuilder, Scene, SceneError};

/// Options for extruding floor plans.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FloorPlanOptions {
    /// Wall (and ceiling) height, metres.
    pub wall_height_m: f32,
    /// Cell size for rasterising polygon plans (HouseExpo), metres.
    pub raster_cell_m: f32,
}

impl Default for FloorPlanOptions {
    fn default() -> Self {
        FloorPlanOptions {
            wall_height_m: 2.5,
            raster_cell_m: 0.05,
        }
    }
}

/// A top-down grid of solid / free cells. Cell `(row, col)` spans world
/// `x in [x0 + col * cell, x0 + (col + 1) * cell]`,
/// `z in [z0 + row * cell, ...]` (rows run along +Z).
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyGrid {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Cell size, metres.
    pub cell_m: f32,
    /// World x of the grid's first column edge, metres.
    pub x0: f32,
    /// World z of the grid's first row edge, metres.
    pub z0: f32,
    /// Row-major: true = solid (wall, obstacle or unknown).
    pub solid: Vec<bool>,
    /// Optional row-major label per cell (room id) choosing the colour of the
    /// walls that face it.
    pub label: Option<Vec<u16>>,
}

/// Wall colours by label, and the floor and ceiling colours.
#[derive(Clone, Debug)]
pub struct Palette {
    /// Wall colour for a free cell's label (cycled).
    pub walls: Vec<[u8; 3]>,
    /// Floor colour.
    pub floor: [u8; 3],
    /// Ceiling colour.
    pub ceiling: [u8; 3],
}

impl Default for Palette {
    fn default() -> Self {
        Palette {
            walls: vec![
                [205, 200, 185],
                [170, 190, 210],
                [210, 180, 160],
                [185, 210, 175],
            ],
            floor: [140, 110, 80],
            ceiling: [235, 235, 235],
        }
    }
}

impl OccupancyGrid {
    fn is_solid(&self, r: isize, c: isize) -> bool {
        r < 0
            || c < 0
            || r as usize >= self.rows
            || c as usize >= self.cols
            || self.solid[r as usize * self.cols + c as usize]
    }

    fn label_at(&self, r: isize, c: isize) -> u16 {
        match &self.label {
            Some(l) if !self.is_solid(r, c) => l[r as usize * self.cols + c as usize],
            _ => 0,
        }
    }

    /// Number of free cells.
    pub fn free_cells(&self) -> usize {
        self.solid.iter().filter(|s| !**s).count()
    }
}

/// Extrudes a grid: a wall quad along every run of solid/free cell edges
/// (coloured by the free side's label), one floor and one ceiling quad over
/// the grid's extent. Adds to `mesh`.
pub fn extrude_into(
    grid: &OccupancyGrid,
    height: f32,
    palette: &Palette,
    floor: bool,
    mesh: &mut MeshBuilder,
) {
    let cell = grid.cell_m;
    let x = |c: usize| grid.x0 + c as f32 * cell;
    let z = |r: usize| grid.z0 + r as f32 * cell;
    let color = |l: u16| palette.walls[l as usize % palette.walls.len().max(1)];
    // Horizontal edges: between row r-1 and r, at z(r).
    for r in 0..=grid.rows {
        let mut run: Option<(usize, (bool, u16))> = None;
        for c in 0..=grid.cols {
            let key = if c < grid.cols {
                let (a, b) = (
                    grid.is_solid(r as isize - 1, c as isize),
                    grid.is_solid(r as isize, c as isize),
                );
                if a == b {
                    None
                } else {
                    let free_row = if a { r as isize } else { r as isize - 1 };
                    Some((a, grid.label_at(free_row, c as isize)))
                }
            } else {
                None
            };
            if run.map(|(_, k)| Some(k)) != Some(key) {
                if let Some((start, (_, l))) = run {
                    mesh.wall((x(start), z(r)), (x(c), z(r)), 0.0, height, color(l));
                }
                run = key.map(|k| (c, k));
            }
        }
    }
    // Vertical edges: between column c-1 and c, at x(c).
    for c in 0..=grid.cols {
        let mut run: Option<(usize, (bool, u16))> = None;
        for r in 0..=grid.rows {
            let key = if r < grid.rows {
                let (a, b) = (
                    grid.is_solid(r as isize, c as isize - 1),
                    grid.is_solid(r as isize, c as isize),
                );
                if a == b {
                    None
                } else {
                    let free_col = if a { c as isize } else { c as isize - 1 };
                    Some((a, grid.label_at(r as isize, free_col)))
                }
            } else {
                None
            };
            if run.map(|(_, k)| Some(k)) != Some(key) {
                if let Some((start, (_, l))) = run {
                    mesh.wall((x(c), z(start)), (x(c), z(r)), 0.0, height, color(l));
                }
                run = key.map(|k| (r, k));
            }
        }
    }
    let (x1, z1) = (x(grid.cols), z(grid.rows));
    if floor {
        mesh.horizontal(0.0, (grid.x0, grid.z0), (x1, z1), palette.floor);
    }
    mesh.horizontal(height, (grid.x0, grid.z0), (x1, z1), palette.ceiling);
}

/// Extrudes a grid into a scene with the default palette; the floor is at
/// y = 0.
pub fn extrude(
    grid: &OccupancyGrid,
    origin: &Path,
    opts: &FloorPlanOptions,
) -> Result<Scene, SceneError> {
    if grid.free_cells() == 0 {
        return Err(SceneError::parse(
            origin,
            "the floor plan has no free cells",
        ));
    }
    let mut mesh = MeshBuilder::default();
    extrude_into(
        grid,
        opts.wall_height_m,
        &Palette::default(),
        true,
        &mut mesh,
    );
    Ok(mesh.build(origin)?.with_floor_y(0.0))
}

fn read_text(path: &Path) -> Result<String, SceneError> {
    std::fs::read_to_string(path).map_err(|cause| SceneError::Io {
        path: path.to_path_buf(),
        cause,
    })
}

fn load_gray(path: &Path) -> Result<image::GrayImage, SceneError> {
    let bytes = std::fs::read(path).map_err(|cause| SceneError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    let img = image::load_from_memory(&bytes)
        .map_err(|e| SceneError::parse(path, format!("image: {e}")))?;
    Ok(img.to_luma8())
}

/// Reads a plain occupancy image: dark pixels (< 128) are solid, light ones
/// free; `cell_m` metres per pixel; row 0 at the north (smallest z).
pub fn load_occupancy_image(
    path: &Path,
    cell_m: f32,
    opts: &FloorPlanOptions,
) -> Result<Scene, SceneError> {
    if !(cell_m.is_finite() && cell_m > 0.0) {
        return Err(SceneError::parse(
            path,
            format!("resolution {cell_m} must be a positive number of metres per pixel"),
        ));
    }
    let img = load_gray(path)?;
    let grid = OccupancyGrid {
        rows: img.height() as usize,
        cols: img.width() as usize,
        cell_m,
        x0: 0.0,
        z0: 0.0,
        solid: img.pixels().map(|p| p.0[0] < 128).collect(),
        label: None,
    };
    extrude(&grid, path, opts)
}

/// A ROS map_server map: the yaml's fields.
#[derive(Clone, Debug, PartialEq)]
pub struct RosMap {
    /// The image, resolved against the yaml's folder.
    pub image: PathBuf,
    /// Metres per pixel.
    pub resolution: f32,
    /// Pose of the lower-left pixel in the map frame: x, y (metres), yaw (radians).
    pub origin: [f32; 3],
    /// Invert the image's meaning.
    pub negate: bool,
    /// Occupancy probability above which a pixel is an obstacle.
    pub occupied_thresh: f32,
    /// Occupancy probability below which a pixel is free.
    pub free_thresh: f32,
}

impl RosMap {
    /// Parses a map_server yaml.
    pub fn read(path: &Path) -> Result<RosMap, SceneError> {
        use yaml_rust2::{Yaml, YamlLoader};
        let text = read_text(path)?;
        let docs = YamlLoader::load_from_str(&text)
            .map_err(|e| SceneError::parse(path, format!("yaml: {e}")))?;
        let doc = docs
            .first()
            .ok_or_else(|| SceneError::parse(path, "yaml: empty document"))?;
        let num = |y: &Yaml| y.as_f64().or_else(|| y.as_i64().map(|i| i as f64));
        let field = |k: &str| -> Result<f64, SceneError> {
            match &doc[k] {
                Yaml::BadValue => Err(SceneError::parse(path, format!("field `{k}` is missing"))),
                y => num(y)
                    .ok_or_else(|| SceneError::parse(path, format!("field `{k}` is not a number"))),
            }
        };
        let opt = |k: &str, default: f64| -> Result<f64, SceneError> {
            match &doc[k] {
                Yaml::BadValue => Ok(default),
                _ => field(k),
            }
        };
        let image = doc["image"]
            .as_str()
            .ok_or_else(|| SceneError::parse(path, "field `image` is missing or not a string"))?;
        let resolution = field("resolution")? as f32;
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(SceneError::parse(
                path,
                format!("field `resolution` = {resolution} must be positive"),
            ));
        }
        let origin = match &doc["origin"] {
            Yaml::Array(a) if a.len() == 3 => {
                let mut o = [0.0f32; 3];
                for (k, y) in a.iter().enumerate() {
                    o[k] = num(y).filter(|v| v.is_finite()).ok_or_else(|| {
                        SceneError::parse(
                            path,
                            format!("field `origin[{k}]` is not a finite number"),
                        )
                    })? as f32;
                }
                o
            }
            Yaml::BadValue => [0.0; 3],
            _ => {
                return Err(SceneError::parse(
                    path,
                    "field `origin` must be a list [x, y, yaw]",
                ))
            }
        };
        let negate = match &doc["negate"] {
            Yaml::Boolean(b) => *b,
            Yaml::BadValue => false,
            y => {
                num(y).ok_or_else(|| SceneError::parse(path, "field `negate` must be 0 or 1"))?
                    != 0.0
            }
        };
        let occupied_thresh = opt("occupied_thresh", 0.65)? as f32;
        let free_thresh = opt("free_thresh", 0.196)? as f32;
        if !(0.0..=1.0).contains(&free_thresh)
            || !(0.0..=1.0).contains(&occupied_thresh)
            || free_thresh > occupied_thresh
        {
            return Err(SceneError::parse(
                path,
                format!("fields `free_thresh` = {free_thresh} and `occupied_thresh` = {occupied_thresh} must satisfy 0 <= free <= occupied <= 1"),
            ));
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        Ok(RosMap {
            image: dir.join(image),
            resolution,
            origin,
            negate,
            occupied_thresh,
            free_thresh,
        })
    }
}

/// Loads a ROS map (yaml + image) and extrudes it. The map frame is Z up
/// (x east, y north); it becomes world `(x, -y)` on the floor, with the yaml
/// origin's translation and yaw applied.
pub fn load_ros_map(yaml: &Path, opts: &FloorPlanOptions) -> Result<Scene, SceneError> {
    let map = RosMap::read(yaml)?;
    if !map.image.exists() {
        return Err(SceneError::parse(
            yaml,
            format!(
                "field `image` points to {}, which does not exist",
                map.image.display()
            ),
        ));
    }
    let img = load_gray(&map.image)?;
    let (rows, cols) = (img.height() as usize, img.width() as usize);
    let solid = img
        .pixels()
        .map(|p| {
            let v = f32::from(p.0[0]) / 255.0;
            let occ = if map.negate { v } else { 1.0 - v };
            // Occupied and unknown are both solid; only free is walkable.
            occ >= map.free_thresh
        })
        .collect();
    // Build in the map's own frame with the lower-left pixel at the origin:
    // map (mx, my) = world (x, -z), image row 0 at my = rows * res.
    let grid = OccupancyGrid {
        rows,
        cols,
        cell_m: map.resolution,
        x0: 0.0,
        z0: -(rows as f32) * map.resolution,
        solid,
        label: None,
    };
    let scene = extrude(&grid, yaml, opts)?;
    let [ox, oy, yaw] = map.origin;
    let (s, c) = yaw.sin_cos();
    let vertices = scene
        .vertices()
        .iter()
        .map(|v| {
            let (mx, my) = (v.x, -v.z);
            let (wx, wy) = (ox + c * mx - s * my, oy + s * mx + c * my);
            Vec3::new(wx, v.y, -wy)
        })
        .collect();
    Ok(Scene::new(
        yaml,
        vertices,
        scene.triangles().to_vec(),
        scene.colors().clone(),
    )?
    .with_floor_y(0.0))
}

/// Loads a HouseExpo JSON layout: the outline polygon `verts` (metres, y
/// along image rows, becomes world +Z), optional `holes` (solid inside) and
/// `extra_components` (more free polygons), rasterised at
/// `opts.raster_cell_m` and extruded.
pub fn load_houseexpo(path: &Path, opts: &FloorPlanOptions) -> Result<Scene, SceneError> {
    let text = read_text(path)?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| SceneError::parse(path, format!("JSON: {e}")))?;
    let polygon = |v: &serde_json::Value, field: &str| -> Result<Vec<[f64; 2]>, SceneError> {
        let arr = v.as_array().ok_or_else(|| {
            SceneError::parse(
                path,
                format!("field `{field}` must be a list of [x, y] points"),
            )
        })?;
        arr.iter()
            .enumerate()
            .map(|(i, p)| match p.as_array().map(Vec::as_slice) {
                Some([x, y]) => match (x.as_f64(), y.as_f64()) {
                    (Some(x), Some(y)) if x.is_finite() && y.is_finite() => Ok([x, y]),
                    _ => Err(SceneError::parse(
                        path,
                        format!("field `{field}[{i}]` is not a pair of finite numbers"),
                    )),
                },
                _ => Err(SceneError::parse(
                    path,
                    format!("field `{field}[{i}]` is not an [x, y] pair"),
                )),
            })
            .collect()
    };
    let outline = polygon(
        json.get("verts")
            .ok_or_else(|| SceneError::parse(path, "field `verts` is missing"))?,
        "verts",
    )?;
    if outline.len() < 3 {
        return Err(SceneError::parse(
            path,
            "field `verts` needs at least 3 points",
        ));
    }
    let list = |field: &str| -> Result<Vec<Vec<[f64; 2]>>, SceneError> {
        match json.get(field) {
            None | Some(serde_json::Value::Null) => Ok(Vec::new()),
            Some(serde_json::Value::Array(a)) => a
                .iter()
                .enumerate()
                .map(|(i, p)| polygon(p, &format!("{field}[{i}]")))
                .collect(),
            Some(_) => Err(SceneError::parse(
                path,
                format!("field `{field}` must be a list of polygons"),
            )),
        }
    };
    let holes = list("holes")?;
    let extra = list("extra_components")?;
    let cell = f64::from(opts.raster_cell_m);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in outline.iter().chain(extra.iter().flatten()) {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // One solid cell of margin all round.
    let (x0, z0) = (lo[0] - cell, lo[1] - cell);
    // Sized in floating point first: a far-flung vertex must not overflow
    // the cell count. At most 16 M cells (a 200 m square at 5 cm), which
    // also bounds the time a hostile file can take.
    let (w, d) = ((hi[0] - x0) / cell + 1.0, (hi[1] - z0) / cell + 1.0);
    if !(w.is_finite() && d.is_finite() && w.ceil() * d.ceil() <= f64::from(16u32 << 20)) {
        return Err(SceneError::parse(
            path,
            format!(
                "field `verts` spans {:.0} x {:.0} m ({:.3e} x {:.3e} cells), too large to rasterise",
                hi[1] - lo[1],
                hi[0] - lo[0],
                d.ceil(),
                w.ceil()
            ),
        ));
    }
    let (cols, rows) = (w.ceil() as usize, d.ceil() as usize);
    let mut solid = vec![true; rows * cols];
    // Row by row (scanlines): each polygon's edge crossings once a row, so
    // the time is rows x vertices + cells, not cells x vertices.
    let xs: Vec<f64> = (0..cols).map(|c| x0 + (c as f64 + 0.5) * cell).collect();
    let (mut crossings, mut row_in, mut row_free) =
        (Vec::new(), vec![false; cols], vec![false; cols]);
    for r in 0..rows {
        let z = z0 + (r as f64 + 0.5) * cell;
        row_free.fill(false);
        for poly in std::iter::once(&outline).chain(extra.iter()) {
            inside_row(poly, z, &xs, &mut crossings, &mut row_in);
            for (f, &i) in row_free.iter_mut().zip(&row_in) {
                *f |= i;
            }
        }
        for h in &holes {
            inside_row(h, z, &xs, &mut crossings, &mut row_in);
            for (f, &i) in row_free.iter_mut().zip(&row_in) {
                *f &= !i;
            }
        }
        for (s, &f) in solid[r * cols..(r + 1) * cols].iter_mut().zip(&row_free) {
            *s = !f;
        }
    }
    let grid = OccupancyGrid {
        rows,
        cols,
        cell_m: opts.raster_cell_m,
        x0: x0 as f32,
        z0: z0 as f32,
        solid,
        label: None,
    };
    extrude(&grid, path, opts)
}

/// [`inside`] for the points `(x, z)` of one row, `xs` ascending: the
/// edges crossing the row are found once, and a point is inside where an
/// odd number of crossings lie to its right (the same expression and
/// comparison as [`inside`], so the same answer bit for bit).
fn inside_row(poly: &[[f64; 2]], z: f64, xs: &[f64], crossings: &mut Vec<f64>, out: &mut [bool]) {
    crossings.clear();
    // An empty polygon (a `holes` entry of no points) encloses nothing.
    let Some(mut j) = poly.len().checked_sub(1) else {
        out.fill(false);
        return;
    };
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > z) != (b[1] > z) {
            crossings.push((b[0] - a[0]) * (z - a[1]) / (b[1] - a[1]) + a[0]);
        }
        j = i;
    }
    crossings.sort_by(f64::total_cmp);
    // `left`: crossings at or left of x (x < crossing fails for them).
    let mut left = 0;
    for (o, &x) in out.iter_mut().zip(xs) {
        while left < crossings.len() && crossings[left] <= x {
            left += 1;
        }
        *o = (crossings.len() - left) % 2 == 1;
    }
}

/// Even-odd point-in-polygon test (the reference of [`inside_row`]).
#[cfg(test)]
fn inside(poly: &[[f64; 2]], p: [f64; 2]) -> bool {
    let mut odd = false;
    let Some(mut j) = poly.len().checked_sub(1) else {
        return false;
    };
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1])
            && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0]
        {
            odd = !odd;
        }
        j = i;
    }
    odd
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scanline_rows_agree_with_the_point_test_on_every_cell() {
        // A jagged polygon with collinear, repeated and far-flung vertices.
        // A small LCG (Knuth's MMIX constants), so the test needs no other module.
        let mut state = 7u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            state >> 33
        };
        for trial in 0..40 {
            let n = 3 + (next() % 40) as usize;
            let poly: Vec<[f64; 2]> = (0..n)
                .map(|i| {
                    let a = i as f64 / n as f64 * std::f64::consts::TAU;
                    let r = 1.0 + (next() % 1000) as f64 / 250.0;
                    let snap = |v: f64| {
                        if trial % 3 == 0 {
                            (v * 4.0).round() / 4.0
                        } else {
                            v
                        }
                    };
                    [snap(r * a.cos()), snap(r * a.sin())]
                })
                .collect();
            let xs: Vec<f64> = (0..200).map(|c| -5.0 + (c as f64 + 0.5) * 0.05).collect();
            let (mut buf, mut row) = (Vec::new(), vec![false; xs.len()]);
            for r in 0..200 {
                let z = -5.0 + (r as f64 + 0.5) * 0.05;
                inside_row(&poly, z, &xs, &mut buf, &mut row);
                for (c, &x) in xs.iter().enumerate() {
                    assert_eq!(row[c], inside(&poly, [x, z]), "trial {trial}, ({x}, {z})");
                }
            }
        }
    }
}
