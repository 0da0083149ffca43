//! How map cells relate to the world frame, and the pinhole camera model.
//!
//! World frame: Y up, right-handed, metres. The map is a top-down grid over the
//! floor plane: column index grows with world `x`, row index grows with world
//! `z`. Seen from above that is the usual image layout (row 0 at the top), and
//! yaw 0 (looking along -Z) points "up" the image.

use glam::{Mat3, Vec2, Vec3};

/// Placement of a `rows x cols` grid of square cells on the floor plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridGeometry {
    /// Number of rows (along world +Z).
    pub rows: usize,
    /// Number of columns (along world +X).
    pub cols: usize,
    /// Edge length of a cell, metres.
    pub cell_m: f32,
    /// World `x` of the left edge of column 0, metres.
    pub origin_x: f32,
    /// World `z` of the top edge of row 0, metres.
    pub origin_z: f32,
}

impl GridGeometry {
    /// A grid whose centre cell `(rows / 2, cols / 2)` has its centre at world `(x, z)`.
    pub fn centred_on(rows: usize, cols: usize, cell_m: f32, x: f32, z: f32) -> Self {
        let origin_x = x - (cols / 2) as f32 * cell_m - 0.5 * cell_m;
        let origin_z = z - (rows / 2) as f32 * cell_m - 0.5 * cell_m;
        Self {
            rows,
            cols,
            cell_m,
            origin_x,
            origin_z,
        }
    }

    /// The (possibly outside) cell `(row, col)` containing world `(x, z)`.
    #[inline]
    pub fn cell_of(&self, x: f32, z: f32) -> (i64, i64) {
        (
            floor_i64((z - self.origin_z) / self.cell_m),
            floor_i64((x - self.origin_x) / self.cell_m),
        )
    }

    /// Continuous map coordinates `(row, col)` of world `(x, z)`, in cells;
    /// cell `(r, c)` spans `[r, r + 1) x [c, c + 1)`.
    #[inline]
    pub fn to_grid(&self, x: f32, z: f32) -> Vec2 {
        Vec2::new(
            (z - self.origin_z) / self.cell_m,
            (x - self.origin_x) / self.cell_m,
        )
    }

    /// World `(x, z)` of the centre of cell `(row, col)`.
    #[inline]
    pub fn cell_centre(&self, row: usize, col: usize) -> (f32, f32) {
        (
            self.origin_x + (col as f32 + 0.5) * self.cell_m,
            self.origin_z + (row as f32 + 0.5) * self.cell_m,
        )
    }

    /// Whether the signed cell lies in the grid.
    #[inline]
    pub fn contains(&self, row: i64, col: i64) -> bool {
        row >= 0 && col >= 0 && (row as usize) < self.rows && (col as usize) < self.cols
    }

    /// Area of one cell, square metres.
    pub fn cell_area_m2(&self) -> f32 {
        self.cell_m * self.cell_m
    }
}

/// `x.floor() as i64`, exactly (NaN gives 0, out-of-range values saturate),
/// without a call to `floorf`: the x86-64 baseline has no rounding
/// instruction. For `|x| < 2^23` the truncation is exact in `f32`, and
/// larger floats are integers already.
#[inline(always)]
pub(crate) fn floor_i64(x: f32) -> i64 {
    let t = x as i64;
    t.saturating_sub(i64::from(t as f32 > x))
}

/// `x.ceil() as i64`, exactly, as [`floor_i64`].
#[inline(always)]
pub(crate) fn ceil_i64(x: f32) -> i64 {
    let t = x as i64;
    t.saturating_add(i64::from((t as f32) < x))
}

/// Pinhole intrinsics in pixels. Pixel `(u, v)` (column, row from the top-left)
/// has its centre at `(u + 0.5, v + 0.5)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
}

impl Intrinsics {
    /// Square pixels, centred principal point, horizontal field of view `hfov_rad`.
    pub fn from_hfov(width: usize, height: usize, hfov_rad: f32) -> Self {
        let fx = 0.5 * width as f32 / (0.5 * hfov_rad).tan();
        Self {
            width,
            height,
            fx,
            fy: fx,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
        }
    }

    /// The camera-frame point of pixel `(u, v)` at planar depth `d` metres.
    /// Camera frame (OpenGL): x right, y up, looking along -z.
    #[inline]
    pub fn unproject(&self, u: usize, v: usize, d: f32) -> Vec3 {
        Vec3::new(
            (u as f32 + 0.5 - self.cx) / self.fx * d,
            -(v as f32 + 0.5 - self.cy) / self.fy * d,
            -d,
        )
    }
}

/// Camera pose: camera-to-world rotation and the camera centre in the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraPose {
    /// Rotation taking camera-frame vectors to world-frame vectors.
    pub rotation: Mat3,
    /// Camera centre, world frame, metres.
    pub position: Vec3,
}

impl CameraPose {
    /// A level camera at `position` turned by `yaw` radians about +Y
    /// (yaw 0 looks along -Z, positive yaw turns left).
    pub fn from_yaw(position: Vec3, yaw: f32) -> Self {
        Self {
            rotation: Mat3::from_rotation_y(yaw),
            position,
        }
    }
}

/// Unit forward direction on the floor `(dx, dz)` for a yaw (0 looks along -Z,
/// positive turns left, counter-clockwise seen from above).
#[inline]
pub fn yaw_forward(yaw: f32) -> (f32, f32) {
    (-yaw.sin(), -yaw.cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_cell_is_centred() {
        let g = GridGeometry::centred_on(512, 512, 0.05, 1.0, -2.0);
        assert_eq!(g.cell_of(1.0, -2.0), (256, 256));
        let (x, z) = g.cell_centre(256, 256);
        assert!((x - 1.0).abs() < 1e-5 && (z + 2.0).abs() < 1e-5);
    }

    #[test]
    fn yaw_convention() {
        let (dx, dz) = yaw_forward(0.0);
        assert!(dx.abs() < 1e-6 && (dz + 1.0).abs() < 1e-6);
        // A quarter turn left faces -X.
        let (dx, dz) = yaw_forward(std::f32::consts::FRAC_PI_2);
        assert!((dx + 1.0).abs() < 1e-6 && dz.abs() < 1e-6);
        // The camera rotation agrees: its -Z axis is the forward direction.
        let pose = CameraPose::from_yaw(Vec3::ZERO, 0.7);
        let f = pose.rotation * Vec3::NEG_Z;
        let (dx, dz) = yaw_forward(0.7);
        assert!((f.x - dx).abs() < 1e-6 && (f.z - dz).abs() < 1e-6);
    }

    proptest::proptest! {
        #[test]
        fn floor_and_ceil_match_the_library(bits in proptest::prelude::any::<u32>()) {
            let x = f32::from_bits(bits);
            proptest::prop_assert_eq!(floor_i64(x), x.floor() as i64);
            proptest::prop_assert_eq!(ceil_i64(x), x.ceil() as i64);
        }
    }

    #[test]
    fn floor_and_ceil_at_the_edges() {
        for x in [
            0.0f32,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            8388607.5,
            -8388607.5,
            8388608.0,
            -8388609.0,
            9.3e18,
            -9.3e18,
            1e30,
            -1e30,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
        ] {
            assert_eq!(floor_i64(x), x.floor() as i64, "floor {x}");
            assert_eq!(ceil_i64(x), x.ceil() as i64, "ceil {x}");
        }
    }

    #[test]
    fn unproject_centre_ray() {
        let k = Intrinsics::from_hfov(256, 256, std::f32::consts::FRAC_PI_2);
        assert!((k.fx - 128.0).abs() < 1e-3);
        let p = k.unproject(255, 0, 2.0);
        // Right edge pixel at 90 degrees HFOV: x ~ d, up.
        assert!((p.x - 2.0 * 127.5 / 128.0).abs() < 1e-4 && p.y > 0.0 && p.z == -2.0);
    }
}
