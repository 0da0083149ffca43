//! Analytic depth images of simple box rooms, for tests and benchmarks that
//! must not depend on the simulator.

use glam::Vec3;

use crate::geometry::{CameraPose, Intrinsics};

/// An axis-aligned room: floor at `y = 0`, ceiling at `height`, walls at the
/// given `x` and `z` bounds, with optional box obstacles inside.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxRoom {
    /// Minimum corner `(x, z)` of the room, metres.
    pub min: (f32, f32),
    /// Maximum corner `(x, z)` of the room, metres.
    pub max: (f32, f32),
    /// Ceiling height, metres.
    pub height: f32,
    /// Axis-aligned boxes `(min, max)` inside the room, metres.
    pub boxes: Vec<(Vec3, Vec3)>,
}

impl BoxRoom {
    /// The furnished 12 x 9 m room the mapping benches use: a low table, a
    /// desk and a tall cupboard.
    pub fn furnished() -> Self {
        Self {
            min: (-6.0, -4.5),
            max: (6.0, 4.5),
            height: 2.6,
            boxes: vec![
                (Vec3::new(-2.0, 0.0, -3.0), Vec3::new(-1.0, 0.8, -2.0)),
                (Vec3::new(1.5, 0.0, -1.5), Vec3::new(2.5, 1.0, 0.5)),
                (Vec3::new(-4.0, 0.0, 1.0), Vec3::new(-3.0, 2.0, 3.0)),
            ],
        }
    }

    /// Planar depth (metres) of every pixel, row-major, into `out`; 0 where the
    /// hit is farther than `max_range` along the ray.
    ///
    /// # Panics
    /// If `out` does not hold `width * height` values.
    #[track_caller]
    pub fn render_depth(&self, k: &Intrinsics, pose: &CameraPose, max_range: f32, out: &mut [f32]) {
        assert_eq!(
            out.len(),
            k.width * k.height,
            "BoxRoom::render_depth: output size"
        );
        let o = pose.position;
        for v in 0..k.height {
            for u in 0..k.width {
                // Direction whose camera-frame z is -1: the hit parameter is the planar depth.
                let d = pose.rotation * k.unproject(u, v, 1.0);
                let t = self.hit(o, d);
                out[v * k.width + u] = if t.is_finite() && t * d.length() <= max_range {
                    t
                } else {
                    0.0
                };
            }
        }
    }

    /// Smallest positive `t` with `o + t d` on a surface.
    fn hit(&self, o: Vec3, d: Vec3) -> f32 {
        let mut best = f32::INFINITY;
        let mut exit = |lo: f32, hi: f32, o: f32, d: f32| {
            if d > 0.0 {
                best = best.min((hi - o) / d);
            } else if d < 0.0 {
                best = best.min((lo - o) / d);
            }
        };
        exit(self.min.0, self.max.0, o.x, d.x);
        exit(0.0, self.height, o.y, d.y);
        exit(self.min.1, self.max.1, o.z, d.z);
        for (lo, hi) in &self.boxes {
            let inv = d.recip();
            let t0 = (*lo - o) * inv;
            let t1 = (*hi - o) * inv;
            let tmin = t0.min(t1).max_element();
            let tmax = t0.max(t1).min_element();
            if tmax >= tmin.max(0.0) && tmin > 0.0 {
                best = best.min(tmin);
            }
        }
        best
    }
}
