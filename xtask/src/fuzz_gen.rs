//! Structure-aware inputs for `cargo xtask fuzz`, built from arbitrary
//! bytes with the `arbitrary` crate's `Unstructured`. The JSON and TOML
//! formats (HouseExpo, Habitat episodes, glTF's JSON chunk, a safetensors
//! header and its run description, the training configuration) start from
//! a bundled seed's tree, whose nodes are replaced, dropped, repeated and
//! retyped; meshes (OBJ, PLY), ROS map descriptions and map images are
//! generated whole. Every container is framed correctly (GLB chunk
//! lengths, the safetensors header size, PLY element counts, PNG chunk
//! CRCs), so the inputs reach what a loader does past its framing: the
//! element counts, indices, sizes and values it has to check.

use arbitrary::{Result, Unstructured};

/// Extreme numbers, as text.
pub(crate) const NUMBERS: &[&str] = &[
    "0",
    "-1",
    "1e308",
    "-1e308",
    "1e-320",
    "NaN",
    "inf",
    "99999999999",
    "4294967296",
    "-2147483649",
    "0.0000001",
    "184467440737095516150",
];

/// A structure-aware input for `target` from `u`'s bytes, its tree
/// formats derived from one of `seeds`.
///
/// # Errors
/// `u` ran out of bytes or the seed does not parse (the caller then
/// mutates a seed instead).
pub fn generate(target: &str, u: &mut Unstructured<'_>, seeds: &[Vec<u8>]) -> Result<Vec<u8>> {
    let seed = u.choose(seeds)?;
    match target {
        "glb" => glb(u, seed),
        "obj" => Ok(obj(u)?.into_bytes()),
        "ply" => ply(u),
        "ros-yaml" => Ok(ros_yaml(u)?.into_bytes()),
        "ros-image" => png(u),
        "houseexpo" | "pointnav" => json_text(u, seed).map(String::into_bytes),
        "checkpoint" => safetensors(u, seed),
        "toml" => toml_text(u, seed).map(String::into_bytes),
        _ => Err(arbitrary::Error::IncorrectFormat),
    }
}

/// A number as text: an extreme one, an arbitrary integer or float, or a
/// small count.
fn number(u: &mut Unstructured<'_>) -> Result<String> {
    Ok(match u.int_in_range(0..=4)? {
        0 => (*u.choose(NUMBERS)?).to_string(),
        1 => u.arbitrary::<i64>()?.to_string(),
        2 => {
            let f = u.arbitrary::<f64>()?;
            if f.is_finite() {
                format!("{f:e}")
            } else {
                (*u.choose(NUMBERS)?).to_string()
            }
        }
        3 => u.int_in_range(0..=10u32)?.to_string(),
        _ => format!(
            "{}.{}",
            u.int_in_range(-50..=50i32)?,
            u.int_in_range(0..=99u32)?
        ),
    })
}

/// A short arbitrary string (any characters) or a long run of one.
fn string(u: &mut Unstructured<'_>) -> Result<String> {
    Ok(if u.ratio(1, 8)? {
        "x".repeat(u.int_in_range(256..=70_000usize)?)
    } else {
        let s: String = u.arbitrary()?;
        s.chars().take(64).collect()
    })
}

/// A JSON tree whose numbers are kept as text, so that extreme and
/// non-JSON numbers (NaN, 1e999) can be written.
#[derive(Clone, Debug)]
enum Node {
    /// A number, `true`, `false` or `null`, as written.
    Raw(String),
    Str(String),
    Arr(Vec<Node>),
    Obj(Vec<(String, Node)>),
}

impl Node {
    fn of(v: &serde_json::Value) -> Node {
        use serde_json::Value as V;
        match v {
            V::Null => Node::Raw("null".into()),
            V::Bool(b) => Node::Raw(b.to_string()),
            V::Number(n) => Node::Raw(n.to_string()),
            V::String(s) => Node::Str(s.clone()),
            V::Array(a) => Node::Arr(a.iter().map(Node::of).collect()),
            V::Object(o) => Node::Obj(o.iter().map(|(k, v)| (k.clone(), Node::of(v))).collect()),
        }
    }

    fn write(&self, out: &mut String) {
        match self {
            Node::Raw(s) => out.push_str(s),
            Node::Str(s) => out.push_str(&serde_json::Value::from(s.as_str()).to_string()),
            Node::Arr(a) => {
                out.push('[');
                for (i, n) in a.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    n.write(out);
                }
                out.push(']');
            }
            Node::Obj(o) => {
                out.push('{');
                for (i, (k, n)) in o.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    out.push_str(&serde_json::Value::from(k.as_str()).to_string());
                    out.push(':');
                    n.write(out);
                }
                out.push('}');
            }
        }
    }

    fn text(&self) -> String {
        let mut s = String::new();
        self.write(&mut s);
        s
    }

    /// An arbitrary tree of at most `depth` levels.
    fn arbitrary(u: &mut Unstructured<'_>, depth: u32) -> Result<Node> {
        let top = if depth == 0 { 2 } else { 4 };
        Ok(match u.int_in_range(0..=top)? {
            0 => Node::Raw(number(u)?),
            1 => Node::Raw((*u.choose(&["true", "false", "null"])?).into()),
            2 => Node::Str(string(u)?),
            3 => {
                let n = u.int_in_range(0..=6usize)?;
                Node::Arr(
                    (0..n)
                        .map(|_| Node::arbitrary(u, depth - 1))
                        .collect::<Result<_>>()?,
                )
            }
            _ => {
                let n = u.int_in_range(0..=4usize)?;
                Node::Obj(
                    (0..n)
                        .map(|_| Ok((string(u)?, Node::arbitrary(u, depth - 1)?)))
                        .collect::<Result<_>>()?,
                )
            }
        })
    }

    /// Replaces, drops, repeats and retypes nodes throughout the tree.
    fn perturb(&mut self, u: &mut Unstructured<'_>, depth: u32) -> Result<()> {
        if u.ratio(1, 24)? {
            *self = Node::arbitrary(u, 2)?;
            return Ok(());
        }
        match self {
            Node::Raw(s) => {
                if u.ratio(1, 6)? {
                    *s = number(u)?;
                }
            }
            Node::Str(s) => {
                if u.ratio(1, 10)? {
                    *s = string(u)?;
                }
            }
            Node::Arr(a) => {
                if !a.is_empty() && u.ratio(1, 12)? {
                    let n = u.int_in_range(0..=a.len() - 1)?;
                    a.truncate(n);
                }
                if u.ratio(1, 12)? {
                    // Empty lists get members too (an empty polygon among them).
                    let extra = match a.first() {
                        Some(Node::Arr(_)) | None if u.ratio(1, 2)? => Node::Arr(Vec::new()),
                        _ => Node::arbitrary(u, 2)?,
                    };
                    a.push(extra);
                }
                if !a.is_empty() && u.ratio(1, 12)? {
                    let i = u.choose_index(a.len())?;
                    let k = u.int_in_range(1..=64usize)?;
                    let copy = a[i].clone();
                    a.splice(i..i, std::iter::repeat_n(copy, k));
                }
                if depth > 0 {
                    for n in a.iter_mut() {
                        if u.is_empty() {
                            break;
                        }
                        n.perturb(u, depth - 1)?;
                    }
                }
            }
            Node::Obj(o) => {
                if !o.is_empty() && u.ratio(1, 10)? {
                    let i = u.choose_index(o.len())?;
                    o.remove(i);
                }
                if !o.is_empty() && u.ratio(1, 20)? {
                    let i = u.choose_index(o.len())?;
                    let copy = o[i].clone();
                    o.push(copy);
                }
                if u.ratio(1, 20)? {
                    o.push((string(u)?, Node::arbitrary(u, 1)?));
                }
                if depth > 0 {
                    for (_, n) in o.iter_mut() {
                        if u.is_empty() {
                            break;
                        }
                        n.perturb(u, depth - 1)?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// The seed's JSON tree, perturbed.
fn json_text(u: &mut Unstructured<'_>, seed: &[u8]) -> Result<String> {
    let v: serde_json::Value =
        serde_json::from_slice(seed).map_err(|_| arbitrary::Error::IncorrectFormat)?;
    let mut n = Node::of(&v);
    n.perturb(u, 6)?;
    Ok(n.text())
}

/// A GLB: the seed's JSON chunk perturbed, its binary chunk kept, cut,
/// grown or overwritten, both framed with correct lengths (the total
/// length, rarely, wrong).
fn glb(u: &mut Unstructured<'_>, seed: &[u8]) -> Result<Vec<u8>> {
    let le = |b: &[u8], i: usize| -> Option<usize> {
        Some(u32::from_le_bytes(b.get(i..i + 4)?.try_into().ok()?) as usize)
    };
    let bad = arbitrary::Error::IncorrectFormat;
    let json_len = le(seed, 12).ok_or(bad)?;
    let json = seed.get(20..20 + json_len).ok_or(bad)?;
    let bin_at = 20 + json_len;
    let mut bin = match le(seed, bin_at) {
        Some(n) => seed.get(bin_at + 8..bin_at + 8 + n).ok_or(bad)?.to_vec(),
        None => Vec::new(),
    };
    let mut text = json_text(u, json)?.into_bytes();
    while !text.len().is_multiple_of(4) {
        text.push(b' ');
    }
    match u.int_in_range(0..=5)? {
        0 => bin.truncate(u.int_in_range(0..=bin.len())?),
        1 => bin.extend(std::iter::repeat_n(0, u.int_in_range(1..=4096usize)?)),
        2 => {
            for b in bin.iter_mut().take(256) {
                *b = u.arbitrary()?;
            }
        }
        _ => {}
    }
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + text.len() + if bin.is_empty() { 0 } else { 8 + bin.len() };
    let total = if u.ratio(1, 16)? {
        u.arbitrary::<u32>()? as usize
    } else {
        total
    };
    let mut out = Vec::with_capacity(total.min(1 << 20));
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(text.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&text);
    if !bin.is_empty() {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
    }
    Ok(out)
}

/// A safetensors file: the seed's header with its tensor entries
/// (dtype, shape, offsets) and its run description perturbed, under a
/// correct header length, with the data kept, cut or grown.
fn safetensors(u: &mut Unstructured<'_>, seed: &[u8]) -> Result<Vec<u8>> {
    let bad = arbitrary::Error::IncorrectFormat;
    let n = u64::from_le_bytes(seed.get(..8).ok_or(bad)?.try_into().map_err(|_| bad)?) as usize;
    let header = seed.get(8..8 + n).ok_or(bad)?;
    let mut data = seed.get(8 + n..).ok_or(bad)?.to_vec();
    let v: serde_json::Value = serde_json::from_slice(header).map_err(|_| bad)?;
    let mut node = Node::of(&v);
    // The run description is JSON inside a string: perturbed as a tree too.
    if let Node::Obj(o) = &mut node {
        for (k, meta) in o.iter_mut() {
            if k != "__metadata__" {
                continue;
            }
            if let Node::Obj(m) = meta {
                for (_, run) in m.iter_mut() {
                    if let Node::Str(s) = run {
                        if let Ok(r) = serde_json::from_str::<serde_json::Value>(s) {
                            let mut rn = Node::of(&r);
                            rn.perturb(u, 5)?;
                            *s = rn.text();
                        }
                    }
                }
            }
        }
    }
    node.perturb(u, 3)?;
    match u.int_in_range(0..=4)? {
        0 => data.truncate(u.int_in_range(0..=data.len())?),
        1 => data.extend(std::iter::repeat_n(7, u.int_in_range(1..=4096usize)?)),
        _ => {}
    }
    let text = node.text().into_bytes();
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(&data);
    Ok(out)
}

/// The seed's TOML tree perturbed: values replaced by others of any type
/// (including non-finite and extreme numbers), keys dropped and added.
fn toml_text(u: &mut Unstructured<'_>, seed: &[u8]) -> Result<String> {
    let bad = arbitrary::Error::IncorrectFormat;
    let text = std::str::from_utf8(seed).map_err(|_| bad)?;
    let mut t: toml::Table = text.parse().map_err(|_| bad)?;
    perturb_table(u, &mut t, 4)?;
    toml::to_string(&t).map_err(|_| bad)
}

fn toml_value(u: &mut Unstructured<'_>, depth: u32) -> Result<toml::Value> {
    use toml::Value as V;
    let top = if depth == 0 { 3 } else { 5 };
    Ok(match u.int_in_range(0..=top)? {
        0 => V::Integer(match u.int_in_range(0..=2)? {
            0 => *u.choose(&[0, -1, i64::MAX, i64::MIN, 1 << 40])?,
            1 => u.arbitrary()?,
            _ => u.int_in_range(0..=20)?,
        }),
        1 => V::Float(*u.choose(&[
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e308,
            -1e308,
            5e-324,
            0.0,
            -0.0,
        ])?),
        2 => V::Boolean(u.arbitrary()?),
        3 => V::String(string(u)?),
        4 => {
            let n = u.int_in_range(0..=5usize)?;
            V::Array(
                (0..n)
                    .map(|_| toml_value(u, depth - 1))
                    .collect::<Result<_>>()?,
            )
        }
        _ => {
            let mut t = toml::Table::new();
            for _ in 0..u.int_in_range(0..=3usize)? {
                t.insert(string(u)?, toml_value(u, depth - 1)?);
            }
            V::Table(t)
        }
    })
}

fn perturb_table(u: &mut Unstructured<'_>, t: &mut toml::Table, depth: u32) -> Result<()> {
    let keys: Vec<String> = t.keys().cloned().collect();
    for k in keys {
        if u.is_empty() {
            break;
        }
        if u.ratio(1, 16)? {
            t.remove(&k);
            continue;
        }
        let v = t.get_mut(&k).expect("a key of the table");
        match v {
            toml::Value::Table(sub) if depth > 0 && !u.ratio(1, 12)? => {
                perturb_table(u, sub, depth - 1)?
            }
            _ if u.ratio(1, 5)? => *v = toml_value(u, 2)?,
            _ => {}
        }
    }
    if u.ratio(1, 12)? {
        t.insert(string(u)?, toml_value(u, 2)?);
    }
    Ok(())
}

/// An OBJ of arbitrary vertices, normals, texture coordinates and faces
/// (indices out of range, negative, zero or huge among them), with
/// material and group lines.
fn obj(u: &mut Unstructured<'_>) -> Result<String> {
    let mut s = String::new();
    let n = u.int_in_range(0..=200usize)?;
    let index = |u: &mut Unstructured<'_>| -> Result<String> {
        Ok(match u.int_in_range(0..=5)? {
            0 => number(u)?,
            1 => format!("-{}", u.int_in_range(1..=10u32)?),
            _ => u.int_in_range(1..=12u32)?.to_string(),
        })
    };
    for _ in 0..n {
        match u.int_in_range(0..=9)? {
            0..=3 => {
                let k = u.int_in_range(2..=4)?;
                s.push('v');
                for _ in 0..k {
                    s.push(' ');
                    s.push_str(&number(u)?);
                }
            }
            4 => s.push_str(&format!("vn {} {} {}", number(u)?, number(u)?, number(u)?)),
            5 => s.push_str(&format!("vt {} {}", number(u)?, number(u)?)),
            6 | 7 => {
                s.push('f');
                for _ in 0..u.int_in_range(1..=6)? {
                    s.push(' ');
                    s.push_str(&match u.int_in_range(0..=3)? {
                        0 => index(u)?,
                        1 => format!("{}/{}", index(u)?, index(u)?),
                        2 => format!("{}//{}", index(u)?, index(u)?),
                        _ => format!("{}/{}/{}", index(u)?, index(u)?, index(u)?),
                    });
                }
            }
            8 => s.push_str(u.choose(&[
                "usemtl wall",
                "usemtl nothing",
                "mtllib box.mtl",
                "mtllib gone.mtl",
                "o a",
                "g b",
                "s off",
            ])?),
            _ => s.push_str(&string(u)?),
        }
        s.push('\n');
    }
    Ok(s)
}

/// A PLY with an arbitrary header (format, element counts up to 2^32 - 1,
/// property and list types) and a body of arbitrary values, whose length
/// fits the header or falls short of it.
fn ply(u: &mut Unstructured<'_>) -> Result<Vec<u8>> {
    const SCALARS: &[&str] = &[
        "char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "uint8",
        "int32", "uint32", "float32", "float64", "bogus",
    ];
    let format = *u.choose(&[
        "ascii",
        "binary_little_endian",
        "binary_big_endian",
        "binary_middle",
    ])?;
    let count = |u: &mut Unstructured<'_>| -> Result<u64> {
        Ok(match u.int_in_range(0..=5)? {
            0 => *u.choose(&[0u64, u64::from(u32::MAX), 1 << 31, 1 << 40])?,
            _ => u.int_in_range(0..=12u64)?,
        })
    };
    let (nv, nf) = (count(u)?, count(u)?);
    let mut h = format!("ply\nformat {format} 1.0\nelement vertex {nv}\n");
    let mut props = Vec::new();
    for name in ["x", "y", "z", "red", "green", "blue"] {
        if name.len() > 1 && u.ratio(1, 2)? {
            continue;
        }
        if u.ratio(1, 10)? {
            continue;
        }
        let ty = *u.choose(SCALARS)?;
        props.push(ty);
        h.push_str(&format!("property {ty} {name}\n"));
    }
    h.push_str(&format!("element face {nf}\n"));
    let (ct, it) = (*u.choose(SCALARS)?, *u.choose(SCALARS)?);
    h.push_str(&format!("property list {ct} {it} vertex_indices\n"));
    if u.ratio(1, 8)? {
        h.push_str(&format!("{}\n", string(u)?));
    }
    h.push_str("end_header\n");
    let mut out = h.into_bytes();
    if format == "ascii" {
        let mut body = String::new();
        for _ in 0..nv.min(16) {
            for _ in &props {
                body.push_str(&number(u)?);
                body.push(' ');
            }
            body.push('\n');
        }
        for _ in 0..nf.min(16) {
            let k = u.int_in_range(0..=5u32)?;
            body.push_str(&k.to_string());
            for _ in 0..k {
                body.push(' ');
                body.push_str(&u.int_in_range(0..=20u32)?.to_string());
            }
            body.push('\n');
        }
        out.extend_from_slice(body.as_bytes());
    } else {
        let n = u.int_in_range(0..=2048usize)?;
        out.extend_from_slice(u.bytes(n.min(u.len()))?);
    }
    Ok(out)
}

/// A ROS map description: its keys in any order, values of the right or
/// a wrong kind, keys missing, repeated or unknown, naming one of the two
/// images written beside it or another file.
fn ros_yaml(u: &mut Unstructured<'_>) -> Result<String> {
    let mut lines = Vec::new();
    let image = *u.choose(&[
        "building_31.png",
        "3_1_16_localization.png",
        "missing.png",
        "/",
        "",
    ])?;
    let triple = |u: &mut Unstructured<'_>| -> Result<String> {
        Ok(format!("[{}, {}, {}]", number(u)?, number(u)?, number(u)?))
    };
    let fields: [(&str, String); 7] = [
        ("image", image.to_string()),
        ("resolution", number(u)?),
        ("origin", triple(u)?),
        (
            "negate",
            (*u.choose(&["0", "1", "2", "true", "-1"])?).to_string(),
        ),
        ("occupied_thresh", number(u)?),
        ("free_thresh", number(u)?),
        (
            "mode",
            (*u.choose(&["trinary", "scale", "raw", "other"])?).to_string(),
        ),
    ];
    for (k, v) in fields {
        if u.ratio(1, 8)? {
            continue;
        }
        let v = if u.ratio(1, 10)? { string(u)? } else { v };
        lines.push(format!("{k}: {v}"));
        if u.ratio(1, 20)? {
            lines.push(format!("{k}: {}", number(u)?));
        }
    }
    if u.ratio(1, 10)? {
        lines.push(format!("{}: {}", string(u)?, number(u)?));
    }
    for i in (1..lines.len()).rev() {
        let j = u.int_in_range(0..=i)?;
        lines.swap(i, j);
    }
    Ok(lines.join("\n") + "\n")
}

/// A map image: a PNG of arbitrary size (up to 96 x 96) and colour type
/// with occupancy-like pixels, or one whose header claims a size far
/// beyond its data (CRCs correct, so the decoder reaches the size).
fn png(u: &mut Unstructured<'_>) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    if u.ratio(1, 6)? {
        let (w, h) = (
            *u.choose(&[1u32, 1 << 14, 99_999, u32::MAX >> 1])?,
            *u.choose(&[1u32, 1 << 14, 99_999, u32::MAX >> 1])?,
        );
        let chunk = |ty: &[u8], body: &[u8]| -> Vec<u8> {
            let mut crc = flate2::Crc::new();
            crc.update(ty);
            crc.update(body);
            let mut c = (body.len() as u32).to_be_bytes().to_vec();
            c.extend_from_slice(ty);
            c.extend_from_slice(body);
            c.extend_from_slice(&crc.sum().to_be_bytes());
            c
        };
        let mut ihdr = w.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&h.to_be_bytes());
        ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
        std::io::Write::write_all(&mut z, &[0u8; 64])
            .map_err(|_| arbitrary::Error::IncorrectFormat)?;
        let idat = z.finish().map_err(|_| arbitrary::Error::IncorrectFormat)?;
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        out.extend(chunk(b"IHDR", &ihdr));
        out.extend(chunk(b"IDAT", &idat));
        out.extend(chunk(b"IEND", &[]));
        return Ok(out);
    }
    let (w, h) = (u.int_in_range(1..=96u32)?, u.int_in_range(1..=96u32)?);
    let (ty, channels, wide) = *u.choose(&[
        (image::ExtendedColorType::L8, 1usize, false),
        (image::ExtendedColorType::La8, 2, false),
        (image::ExtendedColorType::Rgb8, 3, false),
        (image::ExtendedColorType::Rgba8, 4, false),
        (image::ExtendedColorType::L16, 1, true),
    ])?;
    let n = (w * h) as usize * channels * if wide { 2 } else { 1 };
    let mut px = Vec::with_capacity(n);
    for _ in 0..n {
        px.push(if u.is_empty() {
            254
        } else {
            *u.choose(&[0u8, 205, 254, 255, 100])?
        });
    }
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&px, w, h, ty)
        .map_err(|_| arbitrary::Error::IncorrectFormat)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_inputs_keep_their_framing() {
        let bytes: Vec<u8> = (0..20_000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        // A GLB's declared chunk length is its JSON chunk's.
        let seed =
            std::fs::read(crate::workspace_root().join("data/scenes/meshes/simple_room.glb"))
                .expect("seed");
        let mut u = Unstructured::new(&bytes);
        let g = glb(&mut u, &seed).expect("glb");
        let json_len = u32::from_le_bytes(g[12..16].try_into().expect("4 bytes")) as usize;
        assert_eq!(&g[16..20], b"JSON");
        assert!(20 + json_len <= g.len());
        // A PNG with a claimed huge size has valid chunks.
        let mut found = false;
        for k in 0..200 {
            let mut u = Unstructured::new(&bytes[k * 50..]);
            let p = png(&mut u).expect("png");
            assert_eq!(&p[..8], b"\x89PNG\r\n\x1a\n");
            found |= image::load_from_memory(&p).is_err();
        }
        assert!(found, "some claimed sizes are refused by the decoder");
        // A TOML tree stays TOML.
        let seed = std::fs::read(crate::workspace_root().join("configs/train.toml")).expect("seed");
        let t = toml_text(&mut Unstructured::new(&bytes[7..]), &seed).expect("toml");
        assert!(t.parse::<toml::Table>().is_ok(), "{t}");
    }
}
