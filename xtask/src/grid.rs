//! Occupancy grids from image or `.npy` files, for the planning commands.

use std::path::{Path, PathBuf};

use crate::npy;

/// What can go wrong loading a grid.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    /// The file does not exist or cannot be read.
    #[error("{}: cannot read grid", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The image is malformed or of an unsupported kind.
    #[error("{}: not a readable grid image: {why}", path.display())]
    Image {
        /// The file.
        path: PathBuf,
        /// What the decoder said.
        why: String,
    },
    /// A `.npy` grid is malformed.
    #[error(transparent)]
    Npy(#[from] npy::NpyError),
    /// The array is not two-dimensional.
    #[error("{}: grid must be 2-D, shape is {shape:?}", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// Its shape.
        shape: Vec<usize>,
    },
    /// The extension is not one the loader knows.
    #[error("{}: unknown grid format (expected .pgm, .png or .npy)", path.display())]
    Format {
        /// The file.
        path: PathBuf,
    },
}

/// A loaded occupancy grid: `free[r * cols + c]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Row-major free flags.
    pub free: Vec<bool>,
}

/// Loads a grid. Images (`.pgm`, `.png`, 8 or 16 bit grey): value 0 is an
/// obstacle, anything else free. `.npy` (integer or float): non-zero is an
/// obstacle (the peers' convention), zero free.
pub fn load(path: &Path) -> Result<Grid, GridError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("npy") => {
            let a = npy::read(path)?;
            let [rows, cols] = a.shape[..] else {
                return Err(GridError::Shape {
                    path: path.into(),
                    shape: a.shape,
                });
            };
            Ok(Grid {
                rows,
                cols,
                free: a.data.iter().map(|&v| v == 0.0).collect(),
            })
        }
        Some("pgm" | "pnm" | "png") => {
            let bytes = std::fs::read(path).map_err(|source| GridError::Io {
                path: path.into(),
                source,
            })?;
            let fmt = if ext.as_deref() == Some("png") {
                image::ImageFormat::Png
            } else {
                image::ImageFormat::Pnm
            };
            let img =
                image::load_from_memory_with_format(&bytes, fmt).map_err(|e| GridError::Image {
                    path: path.into(),
                    why: e.to_string(),
                })?;
            let grey = img.to_luma16();
            let (cols, rows) = (grey.width() as usize, grey.height() as usize);
            Ok(Grid {
                rows,
                cols,
                free: grey.as_raw().iter().map(|&v| v != 0).collect(),
            })
        }
        _ => Err(GridError::Format { path: path.into() }),
    }
}
