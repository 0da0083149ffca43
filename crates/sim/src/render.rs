//! The RGB-D renderer: a pinhole camera raycast through a BVH in 4 x 4 ray
//! packets, 8 x 4 packets to a tile.
//!
//! Camera rays of one frame share their origin and are coherent, so a packet
//! of 16 neighbouring rays is tested against a node's box at once (plain
//! arrays that the compiler turns into SIMD), and a tile's 32 packets walk
//! the hierarchy together: a node is visited once for the packets that
//! enter its box, and a subtree is skipped for a packet when no ray of it
//! can hit it closer than its current hit. The triangle test hoists
//! everything that depends only on the shared origin out of the per-ray
//! loop, once per triangle for all of the tile's packets. The lane loops
//! are branch-free and compiled for the CPU's widest vectors at run time
//! (16 lanes are one AVX-512 register). Rays are not
//! normalised: the direction of pixel `(u, v)` has unit component along the
//! optical axis, so the ray parameter of a hit *is* the planar depth.
//!
//! [`ParryCaster`] renders the same frame through parry's `TriMesh` one ray at
//! a time: the reference the packet tracer is tested against, and the
//! baseline in `cargo xtask bench render`.

use glam::{Mat3, Vec3};
use mapping::{CameraPose, Intrinsics};
use parry3d::query::RayCast;
use rayon::prelude::*;

use crate::bvh::{Bvh, Node, MAX_DEPTH};
use crate::scene::{Colors, Scene};

/// One band's slices of the frame buffers: depth, triangle ids,
/// barycentrics, RGB.
type BandBufs<'a> = (
    ((&'a mut [f32], &'a mut [u32]), &'a mut [[f32; 2]]),
    &'a mut [u8],
);

/// Packet width and height in pixels.
const TW: usize = 4;
const TH: usize = 4;
const LANES: usize = TW * TH;
/// Hits closer than this (metres of planar depth) are ignored.
const NEAR: f32 = 1e-4;
/// Barycentric slack, so that rays through a shared edge hit one side.
const EDGE_EPS: f32 = 1e-6;
/// Triangle id of a pixel that hit nothing.
pub const NO_HIT: u32 = u32::MAX;

/// Whether a hit at `t` on triangle `id` replaces `best`: it is closer, or
/// as close and of a lower id. So among hits at the same distance (a ray
/// through a shared edge) the lowest id wins, whichever the walk meets
/// first, and the whole hit, not only its depth, is independent of the
/// walk's order. The packet test applies the same rule lane by lane.
#[inline(always)]
fn closer(t: f32, id: u32, best: &Hit) -> bool {
    t < best.t || (t == best.t && id < best.triangle && best.triangle != NO_HIT)
}

/// Camera model: image size, field of view and depth range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Horizontal field of view, radians (square pixels).
    pub hfov_rad: f32,
    /// Largest planar depth reported, metres; pixels with nothing closer
    /// read 0.
    pub max_depth_m: f32,
}

impl Default for Camera {
    /// 256 x 256, 90 degree HFOV, 10 m range (the project's sensor).
    fn default() -> Self {
        Camera {
            width: 256,
            height: 256,
            hfov_rad: std::f32::consts::FRAC_PI_2,
            max_depth_m: 10.0,
        }
    }
}

impl Camera {
    /// The pinhole intrinsics (pixel centres at +0.5).
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::from_hfov(self.width, self.height, self.hfov_rad)
    }
}

/// Caller-owned output buffers, row-major, row 0 at the top.
#[derive(Clone, Debug, Default)]
pub struct Frame {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Planar depth, metres; 0 where nothing was hit within range.
    pub depth: Vec<f32>,
    /// RGB, 3 bytes per pixel (filled only when asked for).
    pub rgb: Vec<u8>,
    /// Scene triangle hit per pixel, [`NO_HIT`] for none.
    pub triangle: Vec<u32>,
    bary: Vec<[f32; 2]>,
}

impl Frame {
    /// Buffers for a `width x height` image.
    pub fn new(width: usize, height: usize) -> Frame {
        let mut f = Frame::default();
        f.resize(width, height);
        f
    }

    /// Resizes the buffers (no allocation when the size is unchanged).
    pub fn resize(&mut self, width: usize, height: usize) {
        let n = width * height;
        self.width = width;
        self.height = height;
        self.depth.resize(n, 0.0);
        self.rgb.resize(3 * n, 0);
        self.triangle.resize(n, NO_HIT);
        self.bary.resize(n, [0.0; 2]);
    }
}

/// What to compute per frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RenderOptions {
    /// Shade RGB (depth and triangle ids are always written).
    pub rgb: bool,
    /// Trace bands of rows on rayon's thread pool.
    pub parallel: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            rgb: true,
            parallel: true,
        }
    }
}

/// A closest hit of one ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter of the hit (distance for a unit direction).
    pub t: f32,
    /// Scene triangle.
    pub triangle: u32,
    /// Barycentric weights of the second and third corner.
    pub uv: [f32; 2],
}

/// The packet raycaster over one scene.
#[derive(Clone, Debug)]
pub struct Raycaster {
    bvh: Bvh,
    /// Unit normal per scene triangle.
    normals: Vec<Vec3>,
    /// Per-triangle colour as f32 (zero for per-vertex colours).
    flat: Vec<[f32; 3]>,
    /// Trace with the x86-64 baseline's instructions even where wider
    /// vectors exist (for comparisons).
    baseline: bool,
    /// Levels a tile's frustum walks down: [`CUT_DEPTH`], or fewer so as
    /// to stay [`CUT_ABOVE_LEAVES`] above the deepest leaf.
    cut_depth: usize,
}

/// The per-frame ray basis: direction of pixel `(u, v)` is
/// `base + a * right + b * down` with `a = (u + 0.5 - cx) / fx`,
/// `b = (v + 0.5 - cy) / fy`.
#[derive(Clone, Copy)]
struct RayBasis {
    origin: Vec3,
    base: Vec3,
    right: Vec3,
    down: Vec3,
    k: Intrinsics,
}

impl RayBasis {
    fn new(camera: &Camera, pose: &CameraPose) -> RayBasis {
        let r: Mat3 = pose.rotation;
        RayBasis {
            origin: pose.position,
            base: -r.z_axis,
            right: r.x_axis,
            down: -r.y_axis,
            k: camera.intrinsics(),
        }
    }

    #[inline]
    fn dir(&self, u: usize, v: usize) -> Vec3 {
        self.dir_ab(self.a(u), self.b(v))
    }

    /// The right-hand factor of column `u`.
    #[inline(always)]
    fn a(&self, u: usize) -> f32 {
        (u as f32 + 0.5 - self.k.cx) / self.k.fx
    }

    /// The downward factor of row `v`.
    #[inline(always)]
    fn b(&self, v: usize) -> f32 {
        (v as f32 + 0.5 - self.k.cy) / self.k.fy
    }

    #[inline(always)]
    fn dir_ab(&self, a: f32, b: f32) -> Vec3 {
        self.base + a * self.right + b * self.down
    }
}

/// One band's trace, run through `pulp` with the widest vector instructions
/// the CPU has (AVX-512, AVX2 + FMA, else the x86-64 baseline): the lane
/// loops of the box and triangle tests are plain arrays, which the compiler
/// vectorises for the instructions enabled where they are inlined.
struct TraceBand<'a> {
    caster: &'a Raycaster,
    basis: &'a RayBasis,
    max_depth: f32,
    v0: usize,
    w: usize,
    depth: &'a mut [f32],
    tri: &'a mut [u32],
    bary: &'a mut [[f32; 2]],
    /// The scene and the band's RGB, when it is shaded.
    shade: Option<(&'a Scene, &'a mut [u8])>,
}

impl pulp::WithSimd for TraceBand<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let b = self;
        b.caster
            .trace_band(b.basis, b.max_depth, b.v0, b.w, b.depth, b.tri, b.bary);
        if let Some((scene, rgb)) = b.shade {
            b.caster
                .shade_band(scene, b.basis, b.v0, b.w, b.tri, b.bary, rgb);
        }
    }
}

/// Per-packet ray state, structure of arrays.
#[derive(Clone, Copy)]
struct Packet {
    dx: [f32; LANES],
    dy: [f32; LANES],
    dz: [f32; LANES],
    ix: [f32; LANES],
    iy: [f32; LANES],
    iz: [f32; LANES],
    t: [f32; LANES],
    tri: [u32; LANES],
    u: [f32; LANES],
    v: [f32; LANES],
}

impl Packet {
    const BLANK: Packet = Packet {
        dx: [0.0; LANES],
        dy: [0.0; LANES],
        dz: [0.0; LANES],
        ix: [0.0; LANES],
        iy: [0.0; LANES],
        iz: [0.0; LANES],
        t: [0.0; LANES],
        tri: [NO_HIT; LANES],
        u: [0.0; LANES],
        v: [0.0; LANES],
    };
}

/// A triangle's terms for rays from one origin (see
/// [`Raycaster::prepare_tri`]).
#[derive(Clone, Copy)]
struct PreparedTri {
    e1: Vec3,
    e2: Vec3,
    /// Origin minus the first corner.
    s: Vec3,
    /// `s x e1`.
    q: Vec3,
    /// `e2 . q`: the hit distance times the determinant.
    t_num: f32,
    id: u32,
}

/// The set bits of `mask`, lowest first.
#[inline(always)]
fn bits(mut mask: Mask) -> impl Iterator<Item = usize> {
    std::iter::from_fn(move || {
        (mask != 0).then(|| {
            let j = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            j
        })
    })
}

/// A tile's packets across and down, traced together from one cut of the
/// hierarchy: packet `j` is column `j % TILE_COLS`, row `j / TILE_COLS`.
const TILE_COLS: usize = 8;
const TILE_ROWS: usize = 4;
const TILE: usize = TILE_COLS * TILE_ROWS;
/// A set of a tile's packets, one bit each.
type Mask = u32;
const _: () = assert!(TILE <= Mask::BITS as usize);
/// Image rows a band holds: one row of tiles.
const BAND_ROWS: usize = TH * TILE_ROWS;

/// Pixel of lane `lane` of packet `j` of a tile, from the tile's first
/// column and the band's first row.
#[inline(always)]
fn lane_pixel(j: usize, lane: usize) -> (usize, usize) {
    (
        (j % TILE_COLS) * TW + lane % TW,
        (j / TILE_COLS) * TH + lane / TW,
    )
}
/// Levels the tile's frustum walks down before its packets take over. With
/// tiles of four packets in a row on the dense office (437 824 triangles, one pose,
/// an instrumented build), the cut held about five subtrees and a packet's
/// box tests fell from 99 to 60.
const CUT_DEPTH: usize = 10;
/// The cut stays this many levels above the deepest leaf, so that on a
/// small scene the packets are not left a cut of near-leaves to test one
/// by one. On the 1 058-triangle house at 128 x 128 and 3.2 m, 6 and 8
/// gave 2-4 % over a cut to 10 levels, and 11 lost 18 %.
const CUT_ABOVE_LEAVES: usize = 6;

/// Bounds on a tile's rays: per axis, the range of the inverse direction
/// when all rays agree on its sign.
struct Frustum {
    lo: [f32; 3],
    hi: [f32; 3],
    bounded: [bool; 3],
    /// The tile's first ray, which orders the cut.
    first: [f32; 3],
    t_max: f32,
}

impl Frustum {
    /// The frustum of the rays of pixels `u0..=u1` x `v0..=v1`, the pixels a
    /// tile's lanes trace (those outside the image repeat the nearest).
    /// Each component of a computed direction `(base + a right) + b down`
    /// is monotone in `a` and in `b` (rounding is monotone), and `a` and
    /// `b` are monotone in the pixel, so the tile's components lie between
    /// those of its four corner rays. Where those are all of one sign, and
    /// not zero, `safe_inv` is monotone over them: the least and greatest
    /// inverse are then the corners', bit for bit. Otherwise the axis is
    /// left unbounded.
    #[inline(always)]
    fn of_tile(
        basis: &RayBasis,
        t_max: f32,
        (u0, u1): (usize, usize),
        (v0, v1): (usize, usize),
    ) -> Frustum {
        let corners =
            [(u0, v0), (u1, v0), (u0, v1), (u1, v1)].map(|(u, v)| basis.dir(u, v).to_array());
        let (mut lo, mut hi, mut bounded) = ([0.0; 3], [0.0; 3], [false; 3]);
        for a in 0..3 {
            let d = corners.map(|c| c[a]);
            let (dlo, dhi) = (
                d.into_iter().fold(f32::INFINITY, min),
                d.into_iter().fold(f32::NEG_INFINITY, max),
            );
            bounded[a] = dlo > 0.0 || dhi < 0.0;
            let inv = d.map(safe_inv);
            lo[a] = inv.into_iter().fold(f32::INFINITY, min);
            hi[a] = inv.into_iter().fold(f32::NEG_INFINITY, max);
        }
        Frustum {
            lo,
            hi,
            bounded,
            first: corners[0],
            t_max,
        }
    }

    /// False only when no ray of the tile enters the box before `t_max`.
    /// Each ray's slab distance `(plane - o) * inv` lies between the
    /// plane's products with the range's ends (rounding is monotone).
    #[inline(always)]
    fn may_enter(&self, o: Vec3, n: &Node) -> bool {
        let (mut tn, mut tf) = (0.0f32, self.t_max);
        for (a, o) in [o.x, o.y, o.z].into_iter().enumerate() {
            if !self.bounded[a] {
                continue;
            }
            let (l, h) = (n.min[a] - o, n.max[a] - o);
            let (p0, p1) = (l * self.lo[a], l * self.hi[a]);
            let (p2, p3) = (h * self.lo[a], h * self.hi[a]);
            tn = max(tn, min(min(p0, p1), min(p2, p3)));
            tf = min(tf, max(max(p0, p1), max(p2, p3)));
        }
        tn <= tf
    }
}

/// Sets up the packets of the tile whose first column is `t0`, in a band of
/// `rows` rows from image row `v0`, and returns the mask of those with a
/// lane in the image. Lanes outside the image start beyond reach (`t` of
/// -1) with the ray of the nearest pixel, so they hit nothing and keep the
/// tile's bounds tight.
#[inline(always)]
fn fill_tile(
    basis: &RayBasis,
    max_depth: f32,
    v0: usize,
    rows: usize,
    w: usize,
    t0: usize,
    ps: &mut [Packet; TILE],
) -> Mask {
    let mut inside_any: Mask = 0;
    for (j, p) in ps.iter_mut().enumerate() {
        for lane in 0..LANES {
            let (du, dv) = lane_pixel(j, lane);
            let u = t0 + du;
            let inside = u < w && dv < rows;
            let d = basis.dir(u.min(w - 1), (v0 + dv).min(v0 + rows - 1));
            p.dx[lane] = d.x;
            p.dy[lane] = d.y;
            p.dz[lane] = d.z;
            p.ix[lane] = safe_inv(d.x);
            p.iy[lane] = safe_inv(d.y);
            p.iz[lane] = safe_inv(d.z);
            p.t[lane] = if inside { max_depth } else { -1.0 };
            p.tri[lane] = NO_HIT;
            inside_any |= Mask::from(inside) << j;
        }
    }
    inside_any
}

/// The last image column the lanes of the tile from column `t0` trace
/// (they repeat it past the image's edge).
#[inline(always)]
fn tile_end(t0: usize, w: usize) -> usize {
    (t0 + TILE_COLS * TW - 1).min(w - 1)
}

/// The scene's colours per vertex, when it is coloured so.
fn vertex_colours(scene: &Scene) -> Option<&[[u8; 3]]> {
    match scene.colors() {
        Colors::PerVertex(c) => Some(c.as_slice()),
        Colors::PerTriangle(_) => None,
    }
}

/// Pixels per run of [`Raycaster::shade_band`]'s vector pass.
const SHADE_RUN: usize = 64;

/// One run of pixels to shade, structure of arrays: normals, the hit
/// triangle's colours at its three corners and the hit's barycentric
/// coordinates (all zero for pixels without a hit).
struct ShadeRun {
    n: [[f32; SHADE_RUN]; 3],
    /// Corner, channel, pixel.
    c: [[[f32; SHADE_RUN]; 3]; 3],
    uv: [[f32; SHADE_RUN]; 2],
}

impl ShadeRun {
    /// The bytes of the run's first `len` pixels, columns from `col0` in a
    /// row of downward factor `b`, into `rgb` (3 bytes a pixel).
    #[inline(always)]
    fn shade(&self, basis: &RayBasis, col0: usize, b: f32, len: usize, rgb: &mut [u8]) {
        let mut out = [[0.0f32; SHADE_RUN]; 3];
        let (o, r, d) = (basis.base, basis.right, basis.down);
        for j in 0..SHADE_RUN {
            let a = basis.a(col0 + j);
            let dx = (o.x + a * r.x) + b * d.x;
            let dy = (o.y + a * r.y) + b * d.y;
            let dz = (o.z + a * r.z) + b * d.z;
            let dot = (self.n[0][j] * dx + self.n[1][j] * dy) + self.n[2][j] * dz;
            let len = ((dx * dx + dy * dy) + dz * dz).sqrt();
            let shade = 0.3 + 0.7 * dot.abs() / len;
            let (u, v) = (self.uv[0][j], self.uv[1][j]);
            let wa = 1.0 - u - v;
            let c = &self.c;
            for k in 0..3 {
                let colour = wa * c[0][k][j] + u * c[1][k][j] + v * c[2][k][j];
                out[k][j] = (colour * shade + 0.5).min(255.0);
            }
        }
        for (j, px) in rgb.chunks_exact_mut(3).take(len).enumerate() {
            for k in 0..3 {
                px[k] = out[k][j] as u8;
            }
        }
    }
}

#[inline(always)]
fn min(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn max(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Reciprocal that maps 0 to a huge finite value of the same sign, so slab
/// tests never see `0 * inf`.
#[inline(always)]
fn safe_inv(x: f32) -> f32 {
    if x.abs() < 1e-20 {
        1e20f32.copysign(x)
    } else {
        1.0 / x
    }
}

impl Raycaster {
    /// Builds the hierarchy for a scene.
    pub fn new(scene: &Scene) -> Raycaster {
        let corners: Vec<[Vec3; 3]> = (0..scene.triangles().len())
            .map(|t| scene.corners(t))
            .collect();
        let normals = corners
            .iter()
            .map(|[a, b, c]| (*b - *a).cross(*c - *a).normalize_or_zero())
            .collect();
        let flat = match scene.colors() {
            Colors::PerTriangle(c) => c.iter().map(|c| c.map(f32::from)).collect(),
            Colors::PerVertex(_) => vec![[0.0; 3]; corners.len()],
        };
        let bvh = Bvh::build(&corners);
        let cut_depth = bvh.depth().saturating_sub(CUT_ABOVE_LEAVES).min(CUT_DEPTH);
        Raycaster {
            bvh,
            normals,
            flat,
            baseline: false,
            cut_depth,
        }
    }

    /// The same caster tracing with the instruction-set baseline only, not
    /// the widest vectors the CPU has. Each lane computes the same
    /// operations in the same order either way (no fused multiply-adds), so
    /// the frames are bit-identical; this exists to check that and to time
    /// the difference.
    pub fn with_baseline_vectors(mut self) -> Raycaster {
        self.baseline = true;
        self
    }

    /// Number of BVH nodes (for reports).
    pub fn node_count(&self) -> usize {
        self.bvh.nodes.len()
    }

    /// Bytes the caster holds: hierarchy, triangles, normals and colours.
    pub fn memory_bytes(&self) -> usize {
        use std::mem::size_of_val;
        size_of_val(self.bvh.nodes.as_slice())
            + size_of_val(self.bvh.tris.as_slice())
            + size_of_val(self.normals.as_slice())
            + size_of_val(self.flat.as_slice())
    }

    /// Renders depth (and RGB if asked) for a camera at `pose` into `frame`,
    /// resizing it to the camera's image size if needed.
    pub fn render(
        &self,
        scene: &Scene,
        camera: &Camera,
        pose: &CameraPose,
        opts: RenderOptions,
        frame: &mut Frame,
    ) {
        frame.resize(camera.width, camera.height);
        let basis = RayBasis::new(camera, pose);
        let w = camera.width;
        let band = BAND_ROWS * w;
        let max_depth = camera.max_depth_m;
        let work = |(bi, (((depth, tri), bary), rgb)): (usize, BandBufs<'_>)| {
            let band = TraceBand {
                caster: self,
                basis: &basis,
                max_depth,
                v0: bi * BAND_ROWS,
                w,
                depth,
                tri,
                bary,
                shade: opts.rgb.then_some((scene, rgb)),
            };
            if self.baseline {
                pulp::Simd::vectorize(pulp::Scalar::new(), band);
            } else {
                pulp::Arch::new().dispatch(band);
            }
        };
        let Frame {
            depth,
            rgb,
            triangle,
            bary,
            ..
        } = frame;
        if opts.parallel {
            depth
                .par_chunks_mut(band)
                .zip(triangle.par_chunks_mut(band))
                .zip(bary.par_chunks_mut(band))
                .zip(rgb.par_chunks_mut(3 * band))
                .enumerate()
                .for_each(work);
        } else {
            depth
                .chunks_mut(band)
                .zip(triangle.chunks_mut(band))
                .zip(bary.chunks_mut(band))
                .zip(rgb.chunks_mut(3 * band))
                .enumerate()
                .for_each(work);
        }
    }

    /// Traces one band of up to `BAND_ROWS` rows starting at image row `v0`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn trace_band(
        &self,
        basis: &RayBasis,
        max_depth: f32,
        v0: usize,
        w: usize,
        depth: &mut [f32],
        tri: &mut [u32],
        bary: &mut [[f32; 2]],
    ) {
        let rows = depth.len() / w;
        let mut ps = [Packet::BLANK; TILE];
        // At most one node of a cut lies on each path from the root.
        let mut cut = [0u32; 1 << CUT_DEPTH];
        for t0 in (0..w).step_by(TW * TILE_COLS) {
            let live = fill_tile(basis, max_depth, v0, rows, w, t0, &mut ps);
            let f = Frustum::of_tile(basis, max_depth, (t0, tile_end(t0, w)), (v0, v0 + rows - 1));
            let roots = self.tile_cut(basis.origin, &f, &mut cut);
            self.trace_tile(basis.origin, &mut ps, live, &cut[..roots]);
            for j in bits(live) {
                let p = &ps[j];
                for lane in 0..LANES {
                    let (du, dv) = lane_pixel(j, lane);
                    let u = t0 + du;
                    if u >= w || dv >= rows {
                        continue;
                    }
                    let i = dv * w + u;
                    let hit = p.tri[lane] != NO_HIT;
                    depth[i] = if hit { p.t[lane] } else { 0.0 };
                    tri[i] = p.tri[lane];
                    bary[i] = [p.u[lane], p.v[lane]];
                }
            }
        }
    }

    /// Writes the subtrees a tile's packets start from into `cut` and
    /// returns their number: the nodes `cut_depth` levels down (or leaves
    /// above that) whose boxes the tile's frustum may enter, in the order a
    /// walk nearest first along the tile's first ray meets them. A box no
    /// ray enters holds no hit, so the packets find the hits a walk from
    /// the root finds.
    fn tile_cut(&self, o: Vec3, f: &Frustum, cut: &mut [u32; 1 << CUT_DEPTH]) -> usize {
        let nodes = &self.bvh.nodes;
        let mut len = 0;
        let mut stack = [(0u32, 0u32); CUT_DEPTH + 1];
        let mut sp = 0usize;
        if f.may_enter(o, &nodes[0]) {
            stack[0] = (0, 0);
            sp = 1;
        }
        while sp > 0 {
            sp -= 1;
            let (ni, d) = stack[sp];
            let node = &nodes[ni as usize];
            if node.count != 0 || d as usize >= self.cut_depth {
                cut[len] = ni;
                len += 1;
                continue;
            }
            let l = node.first;
            let neg = f.first[node.axis as usize] < 0.0;
            let (near, far) = if neg { (l + 1, l) } else { (l, l + 1) };
            for c in [far, near] {
                if f.may_enter(o, &nodes[c as usize]) {
                    stack[sp] = (c, d + 1);
                    sp += 1;
                }
            }
        }
        len
    }

    /// Walks the subtrees at `roots` in turn with all of a tile's packets
    /// together, keeping each lane's closest hit. A node is visited once
    /// for every packet that enters its box (the set is a bit mask), and
    /// its children are tested for those packets only: a box none of a
    /// packet's lanes enters before its current closest hit holds no
    /// closer hit for it. Each node's load, its order and its stack entry
    /// are shared by the tile, and the packets' tests at a node are
    /// independent of each other.
    #[inline(always)]
    fn trace_tile(&self, o: Vec3, ps: &mut [Packet; TILE], live: Mask, roots: &[u32]) {
        let nodes = &self.bvh.nodes;
        // Near child first, by the tile's first ray along the split axis
        // (the rays of a tile almost always agree).
        let first = [ps[0].dx[0], ps[0].dy[0], ps[0].dz[0]];
        let entering = |ps: &[Packet], mask: Mask, ni: usize| {
            let mut m: Mask = 0;
            for j in bits(mask) {
                m |= Mask::from(self.packet_hits_box(o, &ps[j], ni)) << j;
            }
            m
        };
        let mut stack: [(u32, Mask); 2 * MAX_DEPTH + 2] = [(0, 0); 2 * MAX_DEPTH + 2];
        for &root in roots {
            let mut mask = entering(ps, live, root as usize);
            if mask == 0 {
                continue;
            }
            let mut ni = root as usize;
            let mut sp = 0usize;
            'walk: loop {
                let node = &nodes[ni];
                if node.count == 0 {
                    let l = node.first as usize;
                    self.prefetch_below(l);
                    self.prefetch_below(l + 1);
                    let ml = entering(ps, mask, l);
                    let mr = entering(ps, mask, l + 1);
                    let (near, far, mn, mf) = if first[node.axis as usize] < 0.0 {
                        (l + 1, l, mr, ml)
                    } else {
                        (l, l + 1, ml, mr)
                    };
                    if mn != 0 {
                        if mf != 0 {
                            stack[sp] = (far as u32, mf);
                            sp += 1;
                        }
                        (ni, mask) = (near, mn);
                        continue;
                    }
                    if mf != 0 {
                        (ni, mask) = (far, mf);
                        continue;
                    }
                } else {
                    let start = node.first as usize;
                    for k in start..start + node.count as usize {
                        let tri = self.prepare_tri(o, k);
                        for j in bits(mask) {
                            Self::packet_hits(&tri, &mut ps[j]);
                        }
                    }
                }
                // Pop the next node that some packet can still reach.
                loop {
                    if sp == 0 {
                        break 'walk;
                    }
                    sp -= 1;
                    let (n, m) = stack[sp];
                    let m = entering(ps, m, n as usize);
                    if m != 0 {
                        (ni, mask) = (n as usize, m);
                        break;
                    }
                }
            }
        }
    }

    /// Asks the cache for what a visit to node `ni` reads after its box:
    /// its children's boxes, or its triangles. Issued as a node's children
    /// are tested, so a child's next level is on its way while the tests
    /// run (the dense scan's nodes and triangles take tens of MB, far past
    /// L2).
    #[inline(always)]
    fn prefetch_below(&self, ni: usize) {
        let Some(n) = self.bvh.nodes.get(ni) else {
            return;
        };
        let at = n.first as usize;
        if n.count == 0 {
            // Two 36-byte siblings: two cache lines at most.
            planning::prefetch(self.bvh.nodes.get(at));
            planning::prefetch(self.bvh.nodes.get(at + 1));
        } else {
            // 40-byte triangles: one line for every one and a half.
            for k in (at..at + n.count as usize).step_by(2) {
                planning::prefetch(self.bvh.tris.get(k));
            }
        }
    }

    /// True when some lane's ray enters node `ni`'s box before its current
    /// closest hit.
    #[inline(always)]
    fn packet_hits_box(&self, o: Vec3, p: &Packet, ni: usize) -> bool {
        let n = &self.bvh.nodes[ni];
        let (lx, ly, lz) = (n.min[0] - o.x, n.min[1] - o.y, n.min[2] - o.z);
        let (hx, hy, hz) = (n.max[0] - o.x, n.max[1] - o.y, n.max[2] - o.z);
        let mut any = 0u32;
        for i in 0..LANES {
            let (ax, bx) = (lx * p.ix[i], hx * p.ix[i]);
            let (ay, by) = (ly * p.iy[i], hy * p.iy[i]);
            let (az, bz) = (lz * p.iz[i], hz * p.iz[i]);
            let tn = max(max(min(ax, bx), min(ay, by)), max(min(az, bz), 0.0));
            let tf = min(min(max(ax, bx), max(ay, by)), min(max(az, bz), p.t[i]));
            any |= (tn <= tf) as u32;
        }
        any != 0
    }

    /// Möller-Trumbore against all lanes, with the origin-only terms hoisted.
    #[cfg(test)]
    fn packet_hits_tri(&self, o: Vec3, p: &mut Packet, k: usize) {
        Self::packet_hits(&self.prepare_tri(o, k), p);
    }

    /// Triangle `k`'s terms that depend on the origin only, shared by
    /// every ray from it.
    #[inline(always)]
    fn prepare_tri(&self, o: Vec3, k: usize) -> PreparedTri {
        let tr = &self.bvh.tris[k];
        let (e1, e2) = (Vec3::from(tr.e1), Vec3::from(tr.e2));
        let s = o - Vec3::from(tr.v0);
        let q = s.cross(e1);
        PreparedTri {
            e1,
            e2,
            s,
            q,
            t_num: e2.dot(q),
            id: tr.id,
        }
    }

    /// Möller-Trumbore of a prepared triangle against all lanes.
    #[inline(always)]
    fn packet_hits(tr: &PreparedTri, p: &mut Packet) {
        let PreparedTri {
            e1,
            e2,
            s,
            q,
            t_num,
            ..
        } = *tr;
        // The tests first, into locals; the packet only where some lane
        // hits, which most tests miss.
        let (mut tt, mut uu, mut vv) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
        let (mut ok, mut tie) = ([false; LANES], [false; LANES]);
        for i in 0..LANES {
            let (dx, dy, dz) = (p.dx[i], p.dy[i], p.dz[i]);
            // pv = d x e2
            let px = dy * e2.z - dz * e2.y;
            let py = dz * e2.x - dx * e2.z;
            let pz = dx * e2.y - dy * e2.x;
            let det = e1.x * px + e1.y * py + e1.z * pz;
            let inv = 1.0 / det;
            let u = (s.x * px + s.y * py + s.z * pz) * inv;
            let v = (dx * q.x + dy * q.y + dz * q.z) * inv;
            let t = t_num * inv;
            // Bitwise `&`, not `&&`: no branch per lane, so the loop vectorises.
            let inside = (det != 0.0)
                & (u >= -EDGE_EPS)
                & (v >= -EDGE_EPS)
                & (u + v <= 1.0 + EDGE_EPS)
                & (t > NEAR);
            ok[i] = inside & (t < p.t[i]);
            tie[i] = inside & (t == p.t[i]);
            (tt[i], uu[i], vv[i]) = (t, u, v);
        }
        if !ok.iter().chain(&tie).fold(false, |a, &b| a | b) {
            return;
        }
        // A hit as close as the held one replaces it where its id is lower
        // ([`closer`]). Ties are rare: the lane loop above stays in floats.
        for i in 0..LANES {
            let held = p.tri[i];
            ok[i] |= tie[i] & (tr.id < held) & (held != NO_HIT);
        }
        for i in 0..LANES {
            let ok = ok[i];
            // The closest hit as a minimum rather than a select on the
            // held value, the same bits: where `ok`, `t <= p.t[i]`.
            p.t[i] = min(if ok { tt[i] } else { f32::INFINITY }, p.t[i]);
            p.u[i] = if ok { uu[i] } else { p.u[i] };
            p.v[i] = if ok { vv[i] } else { p.v[i] };
            p.tri[i] = if ok { tr.id } else { p.tri[i] };
        }
    }

    /// RGB for one band: surface colour times a headlight shading
    /// `0.3 + 0.7 |n . d| / |d|`; black where nothing was hit.
    ///
    /// Row by row, in runs of [`SHADE_RUN`] pixels: a scalar pass gathers
    /// each pixel's normal and colour (zero where nothing was hit, which
    /// shades to black), then a branch-free pass over the run forms the
    /// ray, the shading and the bytes on vector lanes. The arithmetic is
    /// [`Raycaster::shade_pixel`]'s, operation for operation.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn shade_band(
        &self,
        scene: &Scene,
        basis: &RayBasis,
        v0: usize,
        w: usize,
        tri: &[u32],
        bary: &[[f32; 2]],
        rgb: &mut [u8],
    ) {
        let per_vertex = vertex_colours(scene);
        let mut run = ShadeRun {
            n: [[0.0; SHADE_RUN]; 3],
            c: [[[0.0; SHADE_RUN]; 3]; 3],
            uv: [[0.0; SHADE_RUN]; 2],
        };
        let rows = tri.chunks(w).zip(bary.chunks(w)).zip(rgb.chunks_mut(3 * w));
        for (r, ((tri, bary), rgb)) in rows.enumerate() {
            let b = basis.b(v0 + r);
            let parts = tri
                .chunks(SHADE_RUN)
                .zip(bary.chunks(SHADE_RUN))
                .zip(rgb.chunks_mut(3 * SHADE_RUN));
            for (k, ((tri, bary), rgb)) in parts.enumerate() {
                // Neighbouring pixels mostly see the same triangle: gather
                // its normal and corner colours only when it changes.
                let (mut last, mut nrm, mut corners) = (NO_HIT, Vec3::ZERO, [[0.0f32; 3]; 3]);
                for (j, (&t, &[u, v])) in tri.iter().zip(bary).enumerate() {
                    if t != last {
                        (nrm, corners) = if t == NO_HIT {
                            (Vec3::ZERO, [[0.0; 3]; 3])
                        } else {
                            (
                                self.normals[t as usize],
                                self.corner_colours(scene, per_vertex, t),
                            )
                        };
                        last = t;
                    }
                    run.n[0][j] = nrm.x;
                    run.n[1][j] = nrm.y;
                    run.n[2][j] = nrm.z;
                    for (q, corner) in corners.iter().enumerate() {
                        for (ch, &value) in corner.iter().enumerate() {
                            run.c[q][ch][j] = value;
                        }
                    }
                    // Flat colours mix with weights 1, 0, 0: the colour itself.
                    let mixed = per_vertex.is_some() && t != NO_HIT;
                    run.uv[0][j] = if mixed { u } else { 0.0 };
                    run.uv[1][j] = if mixed { v } else { 0.0 };
                }
                run.shade(basis, k * SHADE_RUN, b, tri.len(), rgb);
            }
        }
    }

    /// A hit triangle's colours at its three corners: its vertices', or
    /// its own colour at the first corner (and zero at the others) when
    /// the scene is coloured per triangle.
    #[inline(always)]
    fn corner_colours(
        &self,
        scene: &Scene,
        per_vertex: Option<&[[u8; 3]]>,
        t: u32,
    ) -> [[f32; 3]; 3] {
        match per_vertex {
            None => [self.flat[t as usize], [0.0; 3], [0.0; 3]],
            Some(c) => scene.triangles()[t as usize].map(|k| c[k as usize].map(f32::from)),
        }
    }

    /// One hit pixel's colour, pixel by pixel: the formula
    /// [`Raycaster::shade_band`] computes on vector lanes.
    #[cfg(test)]
    fn shade_pixel(
        &self,
        scene: &Scene,
        per_vertex: Option<&[[u8; 3]]>,
        t: u32,
        [u, v]: [f32; 2],
        d: Vec3,
        px: &mut [u8],
    ) {
        // |n . d| / |d|: no normalised vector.
        let shade = 0.3 + 0.7 * self.normals[t as usize].dot(d).abs() / d.length();
        let c = match per_vertex {
            None => self.flat[t as usize],
            Some(c) => {
                let [a, b, e] = scene.triangles()[t as usize].map(|k| c[k as usize]);
                let wa = 1.0 - u - v;
                [0, 1, 2].map(|k| wa * f32::from(a[k]) + u * f32::from(b[k]) + v * f32::from(e[k]))
            }
        };
        for k in 0..3 {
            px[k] = (c[k] * shade + 0.5).min(255.0) as u8;
        }
    }

    /// Closest hit of one ray `origin + t dir` with `t` in `(0, t_max)`; for
    /// scene queries (floor probes, tests), not for images.
    pub fn cast(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<Hit> {
        let inv = Vec3::new(safe_inv(dir.x), safe_inv(dir.y), safe_inv(dir.z));
        let mut best = Hit {
            t: t_max,
            triangle: NO_HIT,
            uv: [0.0; 2],
        };
        let mut stack = [0u32; 2 * MAX_DEPTH + 2];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let n = &self.bvh.nodes[stack[sp] as usize];
            let lo = (Vec3::from(n.min) - origin) * inv;
            let hi = (Vec3::from(n.max) - origin) * inv;
            let tn = lo.min(hi).max_element().max(0.0);
            let tf = lo.max(hi).min_element().min(best.t);
            if tn > tf {
                continue;
            }
            if n.count == 0 {
                stack[sp] = n.first;
                stack[sp + 1] = n.first + 1;
                sp += 2;
                continue;
            }
            for tr in &self.bvh.tris[n.first as usize..(n.first + n.count) as usize] {
                let (e1, e2) = (Vec3::from(tr.e1), Vec3::from(tr.e2));
                let pv = dir.cross(e2);
                let det = e1.dot(pv);
                if det == 0.0 {
                    continue;
                }
                let inv_det = 1.0 / det;
                let s = origin - Vec3::from(tr.v0);
                let u = s.dot(pv) * inv_det;
                let q = s.cross(e1);
                let v = dir.dot(q) * inv_det;
                let t = e2.dot(q) * inv_det;
                if u >= -EDGE_EPS
                    && v >= -EDGE_EPS
                    && u + v <= 1.0 + EDGE_EPS
                    && t > NEAR
                    && closer(t, tr.id, &best)
                {
                    best = Hit {
                        t,
                        triangle: tr.id,
                        uv: [u, v],
                    };
                }
            }
        }
        (best.triangle != NO_HIT).then_some(best)
    }
}

/// Renders depth through parry's `TriMesh`, one ray per pixel: the
/// reference for [`Raycaster`] and the baseline it is benchmarked against.
pub struct ParryCaster {
    mesh: parry3d::shape::TriMesh,
}

impl ParryCaster {
    /// Builds parry's mesh (and its BVH) for a scene.
    pub fn new(scene: &Scene) -> Result<ParryCaster, parry3d::shape::TriMeshBuilderError> {
        let mesh =
            parry3d::shape::TriMesh::new(scene.vertices().to_vec(), scene.triangles().to_vec())?;
        Ok(ParryCaster { mesh })
    }

    /// Planar depth for every pixel (0 for no hit within range), row-major.
    pub fn render_depth(&self, camera: &Camera, pose: &CameraPose, depth: &mut Vec<f32>) {
        let basis = RayBasis::new(camera, pose);
        depth.clear();
        for v in 0..camera.height {
            for u in 0..camera.width {
                let ray = parry3d::query::Ray::new(basis.origin, basis.dir(u, v));
                let d = self
                    .mesh
                    .cast_local_ray(&ray, camera.max_depth_m, false)
                    .filter(|&t| t < camera.max_depth_m)
                    .unwrap_or(0.0);
                depth.push(d);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::path::Path;

    /// Values uniform in [0, 1) from `seed` (xorshift).
    fn uniform(seed: u64) -> impl FnMut() -> f32 {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    /// A soup of triangles around the origin, coloured per vertex or per
    /// triangle, from `seed`.
    fn soup(seed: u64, per_vertex: bool) -> Scene {
        let mut next = uniform(seed);
        let mut vertices = Vec::new();
        let mut triangles = Vec::new();
        for t in 0..60u32 {
            let c = Vec3::new(next() * 8.0 - 4.0, next() * 4.0 - 2.0, next() * 8.0 - 4.0);
            for _ in 0..3 {
                vertices.push(c + Vec3::new(next() - 0.5, next() - 0.5, next() - 0.5) * 3.0);
            }
            triangles.push([3 * t, 3 * t + 1, 3 * t + 2]);
        }
        let mut byte = || (next() * 256.0) as u8;
        let colors = if per_vertex {
            Colors::PerVertex(
                (0..vertices.len())
                    .map(|_| [byte(), byte(), byte()])
                    .collect(),
            )
        } else {
            Colors::PerTriangle(
                (0..triangles.len())
                    .map(|_| [byte(), byte(), byte()])
                    .collect(),
            )
        };
        Scene::new(Path::new("soup"), vertices, triangles, colors).expect("a valid soup")
    }

    /// `n` triangles up to 1 m across, scattered through a 12 m cube
    /// around the origin from `seed`: a tree deeper than [`CUT_DEPTH`].
    fn dense_soup(seed: u64, n: u32) -> Scene {
        let mut next = uniform(seed);
        let mut vertices = Vec::new();
        for _ in 0..n {
            let c = Vec3::new(next() - 0.5, next() - 0.5, next() - 0.5) * 12.0;
            for _ in 0..3 {
                vertices.push(c + Vec3::new(next() - 0.5, next() - 0.5, next() - 0.5));
            }
        }
        let triangles = (0..n).map(|t| [3 * t, 3 * t + 1, 3 * t + 2]).collect();
        let colors = Colors::PerTriangle(vec![[200, 100, 50]; n as usize]);
        Scene::new(Path::new("dense soup"), vertices, triangles, colors).expect("a valid soup")
    }

    /// Triangles in the soup of the cut's tests.
    const SOUP: u32 = 3000;

    /// The soup from `seed` and its caster, and a camera of `size` pixels
    /// at `at` turned by yaw, pitch and roll `ypr`.
    fn soup_view(
        seed: u64,
        (yaw, pitch, roll): (f32, f32, f32),
        (width, height): (usize, usize),
        (x, y, z): (f32, f32, f32),
    ) -> (Scene, Raycaster, Camera, CameraPose) {
        let scene = dense_soup(seed, SOUP);
        let caster = Raycaster::new(&scene);
        let camera = Camera {
            width,
            height,
            hfov_rad: 1.6,
            max_depth_m: 8.0,
        };
        let pose = CameraPose {
            rotation: Mat3::from_euler(glam::EulerRot::YXZ, yaw, pitch, roll),
            position: Vec3::new(x, y, z),
        };
        (scene, caster, camera, pose)
    }

    /// Calls `f` with each tile of the image, set up as the renderer sets
    /// it up: its first row, its rows, its first column, its packets and
    /// its frustum.
    fn tiles(
        camera: &Camera,
        pose: &CameraPose,
        mut f: impl FnMut(usize, usize, usize, &mut [Packet], &Frustum),
    ) {
        let basis = RayBasis::new(camera, pose);
        let mut ps = [Packet::BLANK; TILE];
        for v0 in (0..camera.height).step_by(BAND_ROWS) {
            let rows = (camera.height - v0).min(BAND_ROWS);
            for t0 in (0..camera.width).step_by(TW * TILE_COLS) {
                fill_tile(
                    &basis,
                    camera.max_depth_m,
                    v0,
                    rows,
                    camera.width,
                    t0,
                    &mut ps,
                );
                let end = tile_end(t0, camera.width);
                let frustum =
                    Frustum::of_tile(&basis, camera.max_depth_m, (t0, end), (v0, v0 + rows - 1));
                f(v0, rows, t0, &mut ps, &frustum);
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]

        /// A tile's frustum, from its four corner rays, has the bounds of
        /// all of its lanes' inverse directions, bit for bit, on each axis
        /// it bounds, and may enter
        /// every box that some lane of its packets enters, for every node
        /// of the tree: the cut drops no subtree that holds a hit.
        #[test]
        fn the_tile_frustum_misses_no_box_a_lane_enters(
            seed in 0u64..1000,
            ypr in (-3.2f32..3.2, -1.5f32..1.5, -0.5f32..0.5),
            size in (1usize..90, 1usize..40),
            at in (-4.0f32..4.0, -4.0f32..4.0, -4.0f32..4.0),
        ) {
            let (_, caster, camera, pose) = soup_view(seed, ypr, size, at);
            let (mut entered, mut missed, mut bounds) = (0usize, Vec::new(), Vec::new());
            tiles(&camera, &pose, |v0, _, t0, ps, f| {
                // The bounds are those of every lane's inverse, bit for bit.
                let scan = |k: usize| {
                    let all = ps.iter().flat_map(|p| [&p.ix, &p.iy, &p.iz][k].iter().copied());
                    let (lo, hi) = all.fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), x| {
                        (l.min(x), h.max(x))
                    });
                    (lo.to_bits(), hi.to_bits())
                };
                for k in 0..3 {
                    if f.bounded[k] && (f.lo[k].to_bits(), f.hi[k].to_bits()) != scan(k) {
                        bounds.push((k, t0, v0));
                    }
                }
                if f.first != [ps[0].dx[0], ps[0].dy[0], ps[0].dz[0]] {
                    bounds.push((3, t0, v0));
                }
                for (ni, n) in caster.bvh.nodes.iter().enumerate() {
                    if ps.iter().any(|p| caster.packet_hits_box(pose.position, p, ni)) {
                        entered += 1;
                        if !f.may_enter(pose.position, n) {
                            missed.push((ni, t0, v0));
                        }
                    }
                }
            });
            prop_assert!(entered > 0);
            prop_assert!(bounds.is_empty(), "(axis or 3 for the first ray, tile column, row): {:?}", bounds);
            prop_assert!(missed.is_empty(), "(node, tile column, row): {:?}", missed);
        }

        /// Every pixel's depth has the bits of the closest hit among all of
        /// the scene's triangles, each tried with the packets' own test:
        /// the cut, at any depth, the frustum and the tile's shared walk
        /// below it lose no hit and add none, over tiles cut by the
        /// image's edges and bands of several packet rows.
        #[test]
        fn packets_from_the_cut_find_the_closest_of_all_hits(
            seed in 0u64..1000,
            ypr in (-3.2f32..3.2, -1.5f32..1.5, -0.5f32..0.5),
            size in (1usize..90, 1usize..40),
            at in (-4.0f32..4.0, -4.0f32..4.0, -4.0f32..4.0),
            cut_depth in 0usize..=CUT_DEPTH,
        ) {
            let (scene, mut caster, camera, pose) = soup_view(seed, ypr, size, at);
            caster.cut_depth = cut_depth;
            let found = against_every_triangle(&scene, &caster, &camera, &pose);
            prop_assert!(found.hits > 0 || camera.width * camera.height < 64);
            prop_assert!(found.wrong.is_empty(), "(column, row, depth, closest, triangle, closest's): {:?}", found.wrong);
        }
    }

    /// A wall's end as floor plans make it: two axis-aligned triangles
    /// whose edges at `x = 0` and `y = 0` lie on the faces of their boxes,
    /// each given twice (as scans and merged plans do), so that every hit
    /// is tied with another at the same distance.
    fn wall_end() -> Scene {
        let vertices = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
        ];
        let triangles = vec![[0, 1, 2], [1, 3, 2], [0, 1, 2], [1, 3, 2]];
        let colors = Colors::PerTriangle(vec![[90, 90, 90]; 4]);
        Scene::new(Path::new("wall end"), vertices, triangles, colors).expect("a valid wall")
    }

    /// Renders the wall's end from `dist` metres, looking at the point
    /// `along` its edge at `x = 0` (or at `y = 0`) turned by yaw and pitch,
    /// with a field of view a few micrometres wide at the wall, and
    /// compares each pixel with the closest hit of every triangle tried
    /// with the packets' own test. Returns the pixels whose reference hit
    /// lies outside the triangles (in the slack) and the pixels that
    /// differ (column, row, depth, reference).
    fn edge_view(
        along: f32,
        edge_y: bool,
        (yaw, pitch): (f32, f32),
        dist: f32,
        (width, height): (usize, usize),
    ) -> (usize, Vec<Mismatch>) {
        let scene = wall_end();
        let caster = Raycaster::new(&scene);
        let aim = if edge_y {
            Vec3::new(along, 0.0, 0.0)
        } else {
            Vec3::new(0.0, along, 0.0)
        };
        let rotation = Mat3::from_euler(glam::EulerRot::YXZ, yaw, pitch, 0.0);
        let pose = CameraPose {
            rotation,
            position: aim + rotation.z_axis * dist,
        };
        let camera = Camera {
            width,
            height,
            hfov_rad: 4e-6 / dist,
            max_depth_m: 100.0,
        };
        let found = against_every_triangle(&scene, &caster, &camera, &pose);
        (found.outside, found.wrong)
    }

    /// A frame compared with the closest hits of every triangle.
    struct Found {
        /// Pixels whose reference hit something.
        hits: usize,
        /// Pixels whose reference hit lies outside its triangle (in the
        /// triangle test's slack).
        outside: usize,
        /// Pixels whose depth or triangle differs.
        wrong: Vec<Mismatch>,
    }

    /// A pixel that differs from the reference: (column, row, depth,
    /// reference depth, triangle, reference triangle).
    type Mismatch = (usize, usize, f32, f32, u32, u32);

    /// Renders the view and compares each pixel's depth bits and
    /// triangle with the closest hit among all of the scene's triangles,
    /// each tried with the packets' own test.
    fn against_every_triangle(
        scene: &Scene,
        caster: &Raycaster,
        camera: &Camera,
        pose: &CameraPose,
    ) -> Found {
        let mut frame = Frame::default();
        caster.render(scene, camera, pose, RenderOptions::default(), &mut frame);
        let mut found = Found {
            hits: 0,
            outside: 0,
            wrong: Vec::new(),
        };
        tiles(camera, pose, |v0, rows, t0, ps, _| {
            for (j, p) in ps.iter_mut().enumerate() {
                // Last to first: the reverse of the order a walk meets
                // them in, so that a hit that depends on the order shows.
                for k in (0..caster.bvh.tris.len()).rev() {
                    caster.packet_hits_tri(pose.position, p, k);
                }
                for lane in 0..LANES {
                    let (du, dv) = lane_pixel(j, lane);
                    let u = t0 + du;
                    if u >= camera.width || dv >= rows {
                        continue;
                    }
                    let hit = p.tri[lane] != NO_HIT;
                    found.hits += usize::from(hit);
                    found.outside += usize::from(hit && (p.u[lane] < 0.0 || p.v[lane] < 0.0));
                    let at = (v0 + dv) * camera.width + u;
                    let (got, got_tri) = (frame.depth[at], frame.triangle[at]);
                    let want = if hit { p.t[lane] } else { 0.0 };
                    // Beyond the depth range the frame keeps no triangle.
                    let want_tri = if want > 0.0 { p.tri[lane] } else { got_tri };
                    if got.to_bits() != want.to_bits() || got_tri != want_tri {
                        found.wrong.push((u, v0 + dv, got, want, got_tri, want_tri));
                    }
                }
            }
        });
        found
    }

    /// Head-on at a wall's end, the pixels within the triangle test's
    /// slack past the edge (outside the triangles' own bounds) see the
    /// wall, as trying every triangle does: the boxes reach past the
    /// slack, so no accepted hit is lost to a box test.
    #[test]
    fn hits_in_the_edge_slack_are_found() {
        for edge_y in [false, true] {
            let (outside, wrong) = edge_view(0.5, edge_y, (0.1, -0.05), 1.0, (24, 8));
            assert!(outside > 0, "no pixel reached into the slack");
            assert!(
                wrong.is_empty(),
                "(column, row, depth, closest, triangle, closest's): {wrong:?}"
            );
        }
    }

    /// A ray onto a triangle given twice gets the lower id from a single
    /// cast, from either side (the packets' rule is checked against every
    /// triangle above).
    #[test]
    fn ties_go_to_the_lowest_id() {
        let scene = wall_end();
        let caster = Raycaster::new(&scene);
        for (at, want) in [((0.25, 0.25), 0), ((0.75, 0.75), 1)] {
            for side in [1.0f32, -1.0] {
                let aim = Vec3::new(at.0, at.1, 0.0);
                let origin = aim + Vec3::new(0.3, -0.2, side);
                let hit = caster.cast(origin, aim - origin, 10.0).expect("the wall");
                assert_eq!(hit.triangle, want, "at {at:?} from z = {side}");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// As `hits_in_the_edge_slack_are_found`, from any side and
        /// distance, at any image size.
        #[test]
        fn edge_views_find_the_closest_of_all_hits(
            along in 0.05f32..0.95,
            edge_y in any::<bool>(),
            turn in (-1.2f32..1.2, -1.2f32..1.2),
            dist in 0.2f32..6.0,
            size in (1usize..24, 1usize..12),
        ) {
            let (_, wrong) = edge_view(along, edge_y, turn, dist, size);
            prop_assert!(wrong.is_empty(), "(column, row, depth, closest, triangle, closest's): {:?}", wrong);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// The vector pass of the shading gives every pixel the bytes of
        /// the pixel-by-pixel formula (black where nothing was hit), at any
        /// orientation and image size, on the widest vectors and on the
        /// baseline.
        #[test]
        fn shading_is_the_pixel_by_pixel_formula(
            seed in 0u64..1000,
            per_vertex in any::<bool>(),
            (yaw, pitch, roll) in (-3.2f32..3.2, -1.5f32..1.5, -0.5f32..0.5),
            (width, height) in (1usize..150, 1usize..40),
            baseline in any::<bool>(),
        ) {
            let scene = soup(seed, per_vertex);
            let mut caster = Raycaster::new(&scene);
            if baseline {
                caster = caster.with_baseline_vectors();
            }
            let camera = Camera { width, height, hfov_rad: 1.6, max_depth_m: 100.0 };
            let pose = CameraPose {
                rotation: Mat3::from_euler(glam::EulerRot::YXZ, yaw, pitch, roll),
                position: Vec3::new(0.1, 0.2, -0.3),
            };
            let mut frame = Frame::default();
            let opts = RenderOptions { rgb: true, ..RenderOptions::default() };
            caster.render(&scene, &camera, &pose, opts, &mut frame);
            let basis = RayBasis::new(&camera, &pose);
            let colours = vertex_colours(&scene);
            for v in 0..height {
                for u in 0..width {
                    let i = v * width + u;
                    let mut want = [0u8; 3];
                    let t = frame.triangle[i];
                    if t != NO_HIT {
                        caster.shade_pixel(&scene, colours, t, frame.bary[i], basis.dir(u, v), &mut want);
                    }
                    prop_assert_eq!(&frame.rgb[3 * i..3 * i + 3], &want[..], "pixel ({}, {})", u, v);
                }
            }
        }
    }
}
