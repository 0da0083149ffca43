//! Mesh loaders: glTF / GLB (with node transforms, vertex colours, base
//! colours and base-colour textures sampled at the vertices), OBJ (+ MTL
//! diffuse colours) and PLY (vertex or face colours). Each returns a
//! validated [`Scene`] in our Y-up frame.

use std::path::Path;

use glam::{Mat4, Vec3};

use crate::scene::{Colors, Scene, SceneError, UpAxis};

/// Grey for surfaces without any colour information.
const DEFAULT_GREY: [u8; 3] = [180, 180, 180];

fn to_u8(c: f32) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0).round() as u8
}

fn finish(
    path: &Path,
    up: UpAxis,
    mut vertices: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    colors: Vec<[u8; 3]>,
) -> Result<Scene, SceneError> {
    for v in &mut vertices {
        *v = up.to_world(*v);
    }
    Scene::new(path, vertices, triangles, Colors::PerVertex(colors))
}

/// Refuses a PLY header whose element counts the file cannot hold (every
/// entry takes at least one byte): the parser would reserve memory for
/// them before reading any.
fn check_ply_counts(path: &Path, bytes: &[u8]) -> Result<(), SceneError> {
    let end = bytes
        .windows(10)
        .position(|w| w == b"end_header")
        .unwrap_or(bytes.len().min(64 << 10));
    let header = String::from_utf8_lossy(&bytes[..end]);
    let body = bytes.len() - end;
    for line in header.lines() {
        let mut it = line.split_whitespace();
        if it.next() != Some("element") {
            continue;
        }
        let (name, count) = (it.next().unwrap_or(""), it.next().unwrap_or(""));
        let n: u128 = count.parse().map_err(|_| {
            SceneError::parse(
                path,
                format!("PLY: element {name}: count {count:?} is not a number"),
            )
        })?;
        if n > body as u128 {
            return Err(SceneError::parse(
                path,
                format!("PLY: element {name} claims {n} entries, more than the file's {body} bytes after the header hold"),
            ));
        }
    }
    Ok(())
}

/// Runs a third-party parser over an untrusted file: a panic inside it
/// (an index out of bounds, an overflow on a malformed file) becomes a
/// parse error naming the file instead of ending the process.
fn guarded<T>(
    path: &Path,
    format: &str,
    f: impl FnOnce() -> Result<T, SceneError>,
) -> Result<T, SceneError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let why = p
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| p.downcast_ref::<&str>().copied())
            .unwrap_or("no message");
        Err(SceneError::parse(
            path,
            format!("{format}: the parser failed on malformed input ({why})"),
        ))
    })
}

fn read(path: &Path) -> Result<Vec<u8>, SceneError> {
    std::fs::read(path).map_err(|cause| SceneError::Io {
        path: path.to_path_buf(),
        cause,
    })
}

/// Loads an OBJ file (triangulating polygons); colours from the MTL diffuse
/// colour of each mesh's material, or from OBJ vertex colours when present.
pub fn load_obj(path: &Path, up: UpAxis) -> Result<Scene, SceneError> {
    if !path.exists() {
        read(path)?;
    }
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ignore_points: true,
        ignore_lines: true,
    };
    let (models, materials) = guarded(path, "OBJ", || {
        tobj::load_obj(path, &opts).map_err(|e| SceneError::parse(path, format!("OBJ: {e}")))
    })?;
    // A missing or broken MTL file is not fatal: surfaces fall back to grey.
    let materials = materials.unwrap_or_default();
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    let mut colors = Vec::new();
    for model in &models {
        let m = &model.mesh;
        let base = vertices.len() as u32;
        let n = m.positions.len() / 3;
        let diffuse = m
            .material_id
            .and_then(|id| materials.get(id))
            .and_then(|mat| mat.diffuse)
            .map(|d| d.map(to_u8))
            .unwrap_or(DEFAULT_GREY);
        for i in 0..n {
            vertices.push(Vec3::new(
                m.positions[3 * i],
                m.positions[3 * i + 1],
                m.positions[3 * i + 2],
            ));
            colors.push(if m.vertex_color.len() == 3 * n {
                [0, 1, 2].map(|k| to_u8(m.vertex_color[3 * i + k]))
            } else {
                diffuse
            });
        }
        for (t, tri) in m.indices.chunks_exact(3).enumerate() {
            for &i in tri {
                if i as usize >= n {
                    return Err(SceneError::BadIndex {
                        path: path.to_path_buf(),
                        triangle: triangles.len() + t,
                        index: i,
                        vertices: n,
                    });
                }
            }
            triangles.push([base + tri[0], base + tri[1], base + tri[2]]);
        }
    }
    finish(path, up, vertices, triangles, colors)
}

/// Loads a PLY file (ASCII or binary): `vertex` elements with `x y z` and
/// optional `red green blue` (bytes or floats in 0..1), `face` elements with
/// `vertex_indices` (or `vertex_index`) lists, fanned into triangles, and
/// optional face colours.
pub fn load_ply(path: &Path, up: UpAxis) -> Result<Scene, SceneError> {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};

    let bytes = read(path)?;
    check_ply_counts(path, &bytes)?;
    let parser = Parser::<DefaultElement>::new();
    let ply = guarded(path, "PLY", || {
        parser
            .read_ply(&mut bytes.as_slice())
            .map_err(|e| SceneError::parse(path, format!("PLY: {e}")))
    })?;
    let number = |p: Option<&Property>| -> Option<f64> {
        Some(match p? {
            Property::Char(x) => f64::from(*x),
            Property::UChar(x) => f64::from(*x),
            Property::Short(x) => f64::from(*x),
            Property::UShort(x) => f64::from(*x),
            Property::Int(x) => f64::from(*x),
            Property::UInt(x) => f64::from(*x),
            Property::Float(x) => f64::from(*x),
            Property::Double(x) => *x,
            _ => return None,
        })
    };
    let channel = |p: Option<&Property>| -> Option<u8> {
        match p? {
            Property::Float(x) => Some(to_u8(*x)),
            Property::Double(x) => Some(to_u8(*x as f32)),
            other => number(Some(other)).map(|x| x.clamp(0.0, 255.0) as u8),
        }
    };
    let color_of = |e: &DefaultElement| -> Option<[u8; 3]> {
        Some([
            channel(e.get("red").or_else(|| e.get("r")))?,
            channel(e.get("green").or_else(|| e.get("g")))?,
            channel(e.get("blue").or_else(|| e.get("b")))?,
        ])
    };
    let verts = ply
        .payload
        .get("vertex")
        .ok_or_else(|| SceneError::parse(path, "PLY: no `vertex` element"))?;
    let mut vertices = Vec::with_capacity(verts.len());
    let mut vcolors = Vec::with_capacity(verts.len());
    for (i, v) in verts.iter().enumerate() {
        let coord = |k: &str| {
            number(v.get(k)).ok_or_else(|| {
                SceneError::parse(
                    path,
                    format!("PLY: vertex {i} has no numeric property `{k}`"),
                )
            })
        };
        vertices.push(Vec3::new(
            coord("x")? as f32,
            coord("y")? as f32,
            coord("z")? as f32,
        ));
        vcolors.push(color_of(v));
    }
    let faces = ply
        .payload
        .get("face")
        .map(Vec::as_slice)
        .unwrap_or_default();
    let mut triangles = Vec::with_capacity(faces.len());
    let mut fcolors = Vec::with_capacity(faces.len());
    for (f, face) in faces.iter().enumerate() {
        let idx: Vec<i64> = match face
            .get("vertex_indices")
            .or_else(|| face.get("vertex_index"))
        {
            Some(Property::ListInt(l)) => l.iter().map(|&x| i64::from(x)).collect(),
            Some(Property::ListUInt(l)) => l.iter().map(|&x| i64::from(x)).collect(),
            Some(Property::ListShort(l)) => l.iter().map(|&x| i64::from(x)).collect(),
            Some(Property::ListUShort(l)) => l.iter().map(|&x| i64::from(x)).collect(),
            Some(Property::ListUChar(l)) => l.iter().map(|&x| i64::from(x)).collect(),
            Some(Property::ListChar(l)) => l.iter().map(|&x| i64::from(x)).collect(),
            _ => {
                return Err(SceneError::parse(
                    path,
                    format!("PLY: face {f} has no integer list `vertex_indices`"),
                ))
            }
        };
        let to_u32 = |x: i64| {
            u32::try_from(x).map_err(|_| SceneError::BadIndex {
                path: path.to_path_buf(),
                triangle: f,
                index: u32::MAX,
                vertices: vertices.len(),
            })
        };
        if idx.len() >= 3 {
            let a = to_u32(idx[0])?;
            for k in 1..idx.len() - 1 {
                triangles.push([a, to_u32(idx[k])?, to_u32(idx[k + 1])?]);
                fcolors.push(color_of(face));
            }
        }
    }
    if vcolors.iter().all(Option::is_some)
        || fcolors.iter().any(Option::is_none)
        || fcolors.is_empty()
    {
        let colors = vcolors
            .into_iter()
            .map(|c| c.unwrap_or(DEFAULT_GREY))
            .collect();
        finish(path, up, vertices, triangles, colors)
    } else {
        for v in &mut vertices {
            *v = up.to_world(*v);
        }
        let colors = fcolors
            .into_iter()
            .map(|c| c.unwrap_or(DEFAULT_GREY))
            .collect();
        Scene::new(path, vertices, triangles, Colors::PerTriangle(colors))
    }
}

/// Loads a glTF 2.0 file (`.glb`, or `.gltf` with its buffers), applying
/// node transforms. Colour per vertex = material base colour x `COLOR_0` x
/// the base-colour texture sampled at `TEXCOORD_0` (nearest texel).
pub fn load_gltf(path: &Path, up: UpAxis) -> Result<Scene, SceneError> {
    // The glTF crates validate and read accessors themselves; malformed
    // files can make them panic, which becomes a parse error here.
    guarded(path, "glTF", || load_gltf_unguarded(path, up))
}

fn load_gltf_unguarded(path: &Path, up: UpAxis) -> Result<Scene, SceneError> {
    let bytes = read(path)?;
    let (doc, buffers, images) = if bytes.starts_with(b"glTF") {
        gltf::import_slice(&bytes)
    } else {
        gltf::import(path)
    }
    .map_err(|e| SceneError::parse(path, format!("glTF: {e}")))?;
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    let mut colors = Vec::new();
    let scene = doc.default_scene().or_else(|| doc.scenes().next());
    let mut stack: Vec<(gltf::Node, Mat4)> = match &scene {
        Some(s) => s.nodes().map(|n| (n, Mat4::IDENTITY)).collect(),
        None => doc.nodes().map(|n| (n, Mat4::IDENTITY)).collect(),
    };
    while let Some((node, parent)) = stack.pop() {
        let m = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        for child in node.children() {
            stack.push((child, m));
        }
        let Some(mesh) = node.mesh() else { continue };
        for prim in mesh.primitives() {
            if prim.mode() != gltf::mesh::Mode::Triangles {
                continue;
            }
            let reader = prim.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
            let Some(pos) = reader.read_positions() else {
                continue;
            };
            let base = vertices.len() as u32;
            vertices.extend(pos.map(|p| m.transform_point3(Vec3::from(p))));
            let n = vertices.len() - base as usize;
            let pbr = prim.material().pbr_metallic_roughness();
            let factor = pbr.base_color_factor();
            let vcol: Option<Vec<[f32; 4]>> =
                reader.read_colors(0).map(|c| c.into_rgba_f32().collect());
            let texture = pbr.base_color_texture().and_then(|info| {
                let img = images.get(info.texture().source().index())?;
                let uv: Vec<[f32; 2]> = reader
                    .read_tex_coords(info.tex_coord())
                    .map(|t| t.into_f32().collect())?;
                Some((img, uv))
            });
            for i in 0..n {
                let mut c = factor;
                if let Some(vc) = vcol.as_ref().and_then(|v| v.get(i)) {
                    for k in 0..4 {
                        c[k] *= vc[k];
                    }
                }
                if let Some((img, uv)) = &texture {
                    if let Some(t) = sample(img, uv.get(i).copied()) {
                        for k in 0..3 {
                            c[k] *= t[k];
                        }
                    }
                }
                colors.push([to_u8(c[0]), to_u8(c[1]), to_u8(c[2])]);
            }
            let mut push = |t: [u32; 3]| -> Result<(), SceneError> {
                for &i in &t {
                    if i as usize >= n {
                        return Err(SceneError::BadIndex {
                            path: path.to_path_buf(),
                            triangle: triangles.len(),
                            index: i,
                            vertices: n,
                        });
                    }
                }
                triangles.push(t.map(|i| base + i));
                Ok(())
            };
            match reader.read_indices() {
                Some(ix) => {
                    let ix: Vec<u32> = ix.into_u32().collect();
                    for t in ix.chunks_exact(3) {
                        push([t[0], t[1], t[2]])?;
                    }
                }
                None => {
                    for t in 0..n / 3 {
                        let t = t as u32 * 3;
                        push([t, t + 1, t + 2])?;
                    }
                }
            }
        }
    }
    finish(path, up, vertices, triangles, colors)
}

/// Nearest-texel sample of an image at `uv` (wrapping), RGB in 0..1.
fn sample(img: &gltf::image::Data, uv: Option<[f32; 2]>) -> Option<[f32; 3]> {
    use gltf::image::Format;
    let [u, v] = uv?;
    if img.width == 0 || img.height == 0 || !u.is_finite() || !v.is_finite() {
        return None;
    }
    let x = ((u - u.floor()) * img.width as f32) as usize % img.width as usize;
    let y = ((v - v.floor()) * img.height as f32) as usize % img.height as usize;
    let i = y * img.width as usize + x;
    let px = |stride: usize| img.pixels.get(stride * i..stride * i + 3);
    let rgb = match img.format {
        Format::R8G8B8 => px(3)?,
        Format::R8G8B8A8 => px(4)?,
        Format::R8 => {
            let g = *img.pixels.get(i)?;
            return Some([f32::from(g) / 255.0; 3]);
        }
        _ => return None,
    };
    Some([0, 1, 2].map(|k| f32::from(rgb[k]) / 255.0))
}
