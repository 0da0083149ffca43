//! Top-down exploration maps for an RGB-D agent.
//!
//! A [`MapState`] holds the five layers of the paper's map input -- occupancy,
//! explored, trajectory, current location and frontier -- as packed bits
//! ([`BitGrid`]), plus the frontier blacklist and a collision layer. It is
//! updated from one depth image at a time ([`MapState::integrate_depth`]): pixels
//! become camera-frame points, then world points, then cells; points between the
//! obstacle heights mark occupancy, and the floor-plane fan swept by the rays is
//! explored. Frontiers are extracted with word-wide bit operations, coverage is
//! measured against an explorable mask, and the layers export as `f32` channels
//! for the network, at full size, pooled, or as an egocentric crop.
//!
//! This crate is pure computation: it knows nothing about files, scenes,
//! physics or tensors.

mod bitgrid;
mod export;
mod geometry;
mod map;
pub mod synthetic;

pub use bitgrid::BitGrid;
pub use export::{pool_layer, Pool};
pub use geometry::{yaw_forward, CameraPose, GridGeometry, Intrinsics};
pub use map::{Coverage, Layer, MapConfig, MapState, UpdateStats};

/// What can go wrong when building or updating a map.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MapError {
    /// A configuration field is out of range.
    #[error("map config: field `{field}`: {why}")]
    Config {
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        why: String,
    },
    /// The depth buffer does not match the intrinsics.
    #[error("depth image has {got} pixels, intrinsics say {width} x {height}")]
    DepthSize {
        /// Pixels given.
        got: usize,
        /// Width from the intrinsics.
        width: usize,
        /// Height from the intrinsics.
        height: usize,
    },
    /// The explorable mask does not have the map's shape.
    #[error("explorable mask is {got:?} cells, map is {want:?}")]
    MaskShape {
        /// Mask shape `(rows, cols)`.
        got: (usize, usize),
        /// Map shape `(rows, cols)`.
        want: (usize, usize),
    },
    /// Export parameters do not fit the map.
    #[error("export: {0}")]
    Export(String),
}
