//! Reading and writing NumPy `.npy` files (format version 1.0/2.0, C order,
//! little-endian), for the element types the project exchanges with peers.

use std::path::Path;

/// What can go wrong reading a `.npy` file.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    /// The file could not be read.
    #[error("{path}: cannot read")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a valid `.npy` of a supported kind.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong (names the header field).
        what: String,
    },
}

/// Element types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    /// `<f8`
    F64,
    /// `<f4`
    F32,
    /// `|u1`
    U8,
    /// `<i4`
    I32,
    /// `<i8`
    I64,
}

impl Dtype {
    fn descr(self) -> &'static str {
        match self {
            Dtype::F64 => "<f8",
            Dtype::F32 => "<f4",
            Dtype::U8 => "|u1",
            Dtype::I32 => "<i4",
            Dtype::I64 => "<i8",
        }
    }
    fn size(self) -> usize {
        match self {
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::U8 => 1,
        }
    }
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "<f8" => Dtype::F64,
            "<f4" => Dtype::F32,
            "|u1" | "<u1" => Dtype::U8,
            "|b1" => Dtype::U8,
            "<i4" => Dtype::I32,
            "<i8" => Dtype::I64,
            _ => return None,
        })
    }
}

/// A loaded array: shape and values converted to `f64`.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// Shape, C order.
    pub shape: Vec<usize>,
    /// The stored element type.
    pub dtype: Dtype,
    /// Values in C order, as `f64`.
    pub data: Vec<f64>,
}

/// Reads a `.npy` file.
pub fn read(path: &Path) -> Result<Array, NpyError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
        path: p.clone(),
        source,
    })?;
    parse(&bytes).map_err(|what| NpyError::Format { path: p, what })
}

/// Parses `.npy` bytes.
pub fn parse(bytes: &[u8]) -> Result<Array, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported format version {v}")),
    };
    let header = bytes.get(start..start + hlen).ok_or("truncated header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let field = |name: &str| -> Result<&str, String> {
        let key = format!("'{name}':");
        let at = header
            .find(&key)
            .ok_or(format!("header field `{name}` missing"))?;
        Ok(header[at + key.len()..].trim_start())
    };
    let descr = field("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or("header field `descr` malformed")?;
    let dtype =
        Dtype::parse(descr).ok_or(format!("header field `descr`: unsupported dtype {descr}"))?;
    if field("fortran_order")?.starts_with("True") {
        return Err("header field `fortran_order`: Fortran order is not supported".into());
    }
    let shape = field("shape")?;
    let shape = shape
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or("header field `shape` malformed")?;
    let shape: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("header field `shape`: bad dimension {s:?}"))
        })
        .collect::<Result<_, _>>()?;
    let count: usize = shape.iter().product();
    let body = &bytes[start + hlen..];
    if body.len() != count * dtype.size() {
        return Err(format!(
            "data holds {} bytes, shape {:?} of {descr} needs {}",
            body.len(),
            shape,
            count * dtype.size()
        ));
    }
    let data = match dtype {
        Dtype::F64 => body
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect(),
        Dtype::F32 => body
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")) as f64)
            .collect(),
        Dtype::I32 => body
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes(b.try_into().expect("4 bytes")) as f64)
            .collect(),
        Dtype::I64 => body
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")) as f64)
            .collect(),
        Dtype::U8 => body.iter().map(|&b| b as f64).collect(),
    };
    Ok(Array { shape, dtype, data })
}

/// Encodes values as a `.npy` (version 1.0) of the given element type.
pub fn encode(shape: &[usize], dtype: Dtype, data: &[f64]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}",
        dtype.descr(),
        shape_s
    );
    // Pad so that the data starts on a 64-byte boundary; header ends with '\n'.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * dtype.size());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in data {
        match dtype {
            Dtype::F64 => out.extend_from_slice(&v.to_le_bytes()),
            Dtype::F32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
            Dtype::I32 => out.extend_from_slice(&(v as i32).to_le_bytes()),
            Dtype::I64 => out.extend_from_slice(&(v as i64).to_le_bytes()),
            Dtype::U8 => out.push(v as u8),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let data = [1.5, f64::NAN, -3.0, 0.0, 7.25, 1e300];
        let bytes = encode(&[2, 3], Dtype::F64, &data);
        assert_eq!((bytes.len() - data.len() * 8) % 64, 0);
        let a = parse(&bytes).expect("parse");
        assert_eq!(a.shape, vec![2, 3]);
        assert!(a.data[1].is_nan());
        assert_eq!(a.data[5], 1e300);
    }

    #[test]
    fn rejects_truncated_data() {
        let mut bytes = encode(&[4], Dtype::F32, &[1.0, 2.0, 3.0, 4.0]);
        bytes.pop();
        let e = parse(&bytes).expect_err("truncated");
        assert!(e.contains("needs 16"), "{e}");
    }
}
