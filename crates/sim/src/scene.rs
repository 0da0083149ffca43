//! The one scene type every loader produces: an indexed triangle mesh in our
//! world frame (Y up, right-handed, metres) with surface colours.

use std::fmt;
use std::path::{Path, PathBuf};

use glam::Vec3;

/// Up axis of a source file, converted to our Y-up frame on load.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum UpAxis {
    /// Already Y up (glTF, Habitat's Gibson/MP3D `.glb`).
    #[default]
    Y,
    /// Z up (scans, ROS, Gazebo exports): `(x, y, z)` becomes `(x, z, -y)`,
    /// a rotation of -90 degrees about X, so handedness is kept.
    Z,
}

impl UpAxis {
    /// Converts a point from the source frame to ours.
    pub fn to_world(self, p: Vec3) -> Vec3 {
        match self {
            UpAxis::Y => p,
            UpAxis::Z => Vec3::new(p.x, p.z, -p.y),
        }
    }
}

impl std::str::FromStr for UpAxis {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "y" | "+y" => Ok(UpAxis::Y),
            "z" | "+z" => Ok(UpAxis::Z),
            other => Err(format!("unknown up axis `{other}` (expected `y` or `z`)")),
        }
    }
}

impl fmt::Display for UpAxis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            UpAxis::Y => "y",
            UpAxis::Z => "z",
        })
    }
}

/// Surface colours of a scene, sRGB 8 bit.
#[derive(Clone, Debug, PartialEq)]
pub enum Colors {
    /// One colour per triangle.
    PerTriangle(Vec<[u8; 3]>),
    /// One colour per vertex, interpolated across each triangle.
    PerVertex(Vec<[u8; 3]>),
}

/// Axis-aligned bounds, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    /// Smallest corner.
    pub min: Vec3,
    /// Largest corner.
    pub max: Vec3,
}

impl Bounds {
    /// The empty box (min = +inf, max = -inf).
    pub const EMPTY: Bounds = Bounds {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };

    /// Grows the box to contain `p`.
    pub fn grow(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }

    /// Box size along each axis.
    pub fn size(&self) -> Vec3 {
        self.max - self.min
    }

    /// Box centre.
    pub fn centre(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }
}

/// A triangle mesh in the world frame (Y up, metres), with colours.
///
/// Built only through [`Scene::new`], which validates: there is at least one
/// triangle, every coordinate is finite and every index is in range.
#[derive(Clone, Debug)]
pub struct Scene {
    name: String,
    vertices: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    colors: Colors,
    bounds: Bounds,
    floor_y: Option<f32>,
}

/// What can go wrong building or loading a scene. Every variant names the
/// file (or generator) it came from.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The file cannot be read.
    #[error("{}: cannot read: {cause}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause (in the message, not a separate source, so that an
        /// error chain does not print it twice).
        cause: std::io::Error,
    },
    /// The file does not parse in its format.
    #[error("{}: {what}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the field where there is one.
        what: String,
    },
    /// The file has no triangles.
    #[error("{}: the mesh is empty (no triangles)", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// A vertex coordinate is NaN or infinite.
    #[error("{}: vertex {index} is not finite ({value:?})", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// Index of the vertex.
        index: usize,
        /// Its coordinates.
        value: [f32; 3],
    },
    /// A triangle refers to a vertex that does not exist.
    #[error("{}: triangle {triangle} refers to vertex {index}, but there are {vertices} vertices", path.display())]
    BadIndex {
        /// The file.
        path: PathBuf,
        /// Index of the triangle.
        triangle: usize,
        /// The offending vertex index.
        index: u32,
        /// Number of vertices.
        vertices: usize,
    },
    /// The colour array does not match the triangles or vertices.
    #[error("{}: {what} colours for {expected} {what}, got {got}", path.display())]
    ColorCount {
        /// The file.
        path: PathBuf,
        /// `triangle` or `vertex`.
        what: &'static str,
        /// Number of triangles or vertices.
        expected: usize,
        /// Number of colours.
        got: usize,
    },
    /// The file extension is not a supported scene format.
    #[error("{}: unsupported scene format (expected .glb, .gltf, .obj, .ply, .yaml (ROS map), .json (HouseExpo) or an image with a resolution)", path.display())]
    Unsupported {
        /// The file.
        path: PathBuf,
    },
    /// A dataset split holds no scenes.
    #[error("dataset {dataset} has no scenes in split {split}")]
    EmptySplit {
        /// The dataset.
        dataset: String,
        /// The split's name.
        split: String,
    },
}

impl SceneError {
    /// A parse error for `path`.
    pub fn parse(path: &Path, what: impl Into<String>) -> Self {
        SceneError::Parse {
            path: path.to_path_buf(),
            what: what.into(),
        }
    }
}

impl Scene {
    /// Validates and builds a scene. `origin` names the file or generator in
    /// errors and becomes the scene's name.
    pub fn new(
        origin: &Path,
        vertices: Vec<Vec3>,
        triangles: Vec<[u32; 3]>,
        colors: Colors,
    ) -> Result<Scene, SceneError> {
        let path = || origin.to_path_buf();
        if triangles.is_empty() {
            return Err(SceneError::Empty { path: path() });
        }
        let mut bounds = Bounds::EMPTY;
        for (index, v) in vertices.iter().enumerate() {
            if !v.is_finite() {
                return Err(SceneError::NonFinite {
                    path: path(),
                    index,
                    value: v.to_array(),
                });
            }
        }
        let n = vertices.len();
        for (t, tri) in triangles.iter().enumerate() {
            for &i in tri {
                if i as usize >= n {
                    return Err(SceneError::BadIndex {
                        path: path(),
                        triangle: t,
                        index: i,
                        vertices: n,
                    });
                }
                bounds.grow(vertices[i as usize]);
            }
        }
        let (what, expected, got) = match &colors {
            Colors::PerTriangle(c) => ("triangle", triangles.len(), c.len()),
            Colors::PerVertex(c) => ("vertex", n, c.len()),
        };
        if expected != got {
            return Err(SceneError::ColorCount {
                path: path(),
                what,
                expected,
                got,
            });
        }
        let name = origin
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| origin.display().to_string());
        Ok(Scene {
            name,
            vertices,
            triangles,
            colors,
            bounds,
            floor_y: None,
        })
    }

    /// Sets the floor height (metres, world Y) when the source knows it (floor
    /// plans, procedural houses, episode files); otherwise
    /// [`Scene::floor_y`] estimates it.
    pub fn with_floor_y(mut self, y: f32) -> Self {
        self.floor_y = Some(y);
        self
    }

    /// Adds a ground plane at height `y` (metres) under the whole scene,
    /// 1 m beyond its bounds, and takes it as the floor: for models whose
    /// floor lives elsewhere (Gazebo worlds put it in a separate ground
    /// plane).
    pub fn with_ground(mut self, y: f32) -> Self {
        let (lo, hi) = (self.bounds.min - Vec3::ONE, self.bounds.max + Vec3::ONE);
        let i = self.vertices.len() as u32;
        let quad = [
            Vec3::new(lo.x, y, lo.z),
            Vec3::new(hi.x, y, lo.z),
            Vec3::new(hi.x, y, hi.z),
            Vec3::new(lo.x, y, hi.z),
        ];
        for v in quad {
            self.bounds.grow(v);
        }
        self.vertices.extend(quad);
        self.triangles
            .extend([[i, i + 1, i + 2], [i, i + 2, i + 3]]);
        let grey = [150, 150, 150];
        match &mut self.colors {
            Colors::PerTriangle(c) => c.extend([grey; 2]),
            Colors::PerVertex(c) => c.extend([grey; 4]),
        }
        self.floor_y = Some(y);
        self
    }

    /// Renames the scene.
    pub fn with_name(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }

    /// Scene name (file stem or generator id).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Vertex positions, world frame, metres.
    pub fn vertices(&self) -> &[Vec3] {
        &self.vertices
    }

    /// Triangles as vertex indices (counter-clockwise is not assumed: the
    /// renderer and collisions treat triangles as two-sided).
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// Surface colours.
    pub fn colors(&self) -> &Colors {
        &self.colors
    }

    /// Bounds of the referenced vertices.
    pub fn bounds(&self) -> Bounds {
        self.bounds
    }

    /// The three corners of triangle `t`.
    pub fn corners(&self, t: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// Colour at barycentric `(u, v)` of triangle `t` (weights `1-u-v, u, v`
    /// on its three corners).
    pub fn color_at(&self, t: usize, u: f32, v: f32) -> [f32; 3] {
        match &self.colors {
            Colors::PerTriangle(c) => c[t].map(f32::from),
            Colors::PerVertex(c) => {
                let [a, b, d] = self.triangles[t].map(|i| c[i as usize].map(f32::from));
                let w = 1.0 - u - v;
                [0, 1, 2].map(|k| w * a[k] + u * b[k] + v * d[k])
            }
        }
    }

    /// Floor height, metres (world Y): the one set by the source, or else the
    /// height of the lowest horizontal surface that holds at least a
    /// quarter of the largest such surface's area (5 cm bins), which finds
    /// the ground floor of multi-storey scans and ignores small steps and
    /// furniture tops. Surfaces facing up (by winding) are preferred, so the
    /// top of a floor slab wins over its underside.
    pub fn floor_y(&self) -> f32 {
        if let Some(y) = self.floor_y {
            return y;
        }
        const BIN: f32 = 0.05;
        let lo = self.bounds.min.y;
        let bins = ((self.bounds.size().y / BIN) as usize + 1).min(1 << 16);
        let mut up = vec![0.0f32; bins];
        let mut down = vec![0.0f32; bins];
        let mut moment = vec![0.0f32; bins];
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.corners(t);
            let n = (b - a).cross(c - a);
            let len = n.length();
            if len <= 0.0 || n.y.abs() < 0.9 * len {
                continue;
            }
            let y = (a.y + b.y + c.y) / 3.0;
            let bin = (((y - lo) / BIN) as usize).min(bins - 1);
            moment[bin] += 0.5 * len * y;
            if n.y > 0.0 {
                up[bin] += 0.5 * len;
            } else {
                down[bin] += 0.5 * len;
            }
        }
        // Windings that face down as often as up carry no information.
        let (su, sd): (f32, f32) = (up.iter().sum(), down.iter().sum());
        let both: Vec<f32> = up.iter().zip(&down).map(|(a, b)| a + b).collect();
        let area = if su >= 0.25 * sd { &up } else { &both };
        let max = area.iter().copied().fold(0.0, f32::max);
        if max <= 0.0 {
            return lo;
        }
        let bin = area.iter().position(|&a| a >= 0.25 * max).unwrap_or(0);
        // Area-weighted mean height of that bin's surfaces.
        if both[bin] > 0.0 {
            moment[bin] / both[bin]
        } else {
            lo + (bin as f32 + 0.5) * BIN
        }
    }

    /// Total surface area of the triangles, m2.
    pub fn surface_area(&self) -> f32 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.corners(t);
                0.5 * (b - a).cross(c - a).length()
            })
            .sum()
    }
}

/// Accumulates triangles and colours for scenes built in code (floor-plan
/// extrusion, procedural houses).
#[derive(Clone, Debug, Default)]
pub struct MeshBuilder {
    vertices: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    colors: Vec<[u8; 3]>,
}

impl MeshBuilder {
    /// Adds a quad `a b c d` (in order around its boundary) as two triangles.
    pub fn quad(&mut self, [a, b, c, d]: [Vec3; 4], color: [u8; 3]) {
        let i = self.vertices.len() as u32;
        self.vertices.extend([a, b, c, d]);
        self.triangles.push([i, i + 1, i + 2]);
        self.triangles.push([i, i + 2, i + 3]);
        self.colors.extend([color, color]);
    }

    /// Adds a horizontal rectangle at height `y` spanning `[x0, x1] x [z0, z1]`.
    pub fn horizontal(
        &mut self,
        y: f32,
        (x0, z0): (f32, f32),
        (x1, z1): (f32, f32),
        color: [u8; 3],
    ) {
        self.quad(
            [
                Vec3::new(x0, y, z0),
                Vec3::new(x1, y, z0),
                Vec3::new(x1, y, z1),
                Vec3::new(x0, y, z1),
            ],
            color,
        );
    }

    /// Adds a vertical wall from `(x0, z0)` to `(x1, z1)` between heights
    /// `y0` and `y1`.
    pub fn wall(
        &mut self,
        (x0, z0): (f32, f32),
        (x1, z1): (f32, f32),
        y0: f32,
        y1: f32,
        color: [u8; 3],
    ) {
        self.quad(
            [
                Vec3::new(x0, y0, z0),
                Vec3::new(x1, y0, z1),
                Vec3::new(x1, y1, z1),
                Vec3::new(x0, y1, z0),
            ],
            color,
        );
    }

    /// Adds an axis-aligned box (all six faces).
    pub fn cuboid(&mut self, min: Vec3, max: Vec3, color: [u8; 3]) {
        let (a, b) = (min, max);
        self.wall((a.x, a.z), (b.x, a.z), a.y, b.y, color);
        self.wall((b.x, a.z), (b.x, b.z), a.y, b.y, color);
        self.wall((b.x, b.z), (a.x, b.z), a.y, b.y, color);
        self.wall((a.x, b.z), (a.x, a.z), a.y, b.y, color);
        self.horizontal(b.y, (a.x, a.z), (b.x, b.z), color);
        self.horizontal(a.y, (a.x, a.z), (b.x, b.z), color);
    }

    /// Number of triangles so far.
    pub fn len(&self) -> usize {
        self.triangles.len()
    }

    /// True when nothing was added.
    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// Finishes into a validated scene.
    pub fn build(self, origin: &Path) -> Result<Scene, SceneError> {
        Scene::new(
            origin,
            self.vertices,
            self.triangles,
            Colors::PerTriangle(self.colors),
        )
    }
}
