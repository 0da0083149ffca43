//! The world the agent explores: scenes loaded from meshes and floor plans or
//! generated procedurally, the agent's body and camera mount, and the RGB-D
//! raycaster.
//!
//! Status: not yet implemented. This crate will hold the scene loaders (glTF,
//! OBJ, PLY, ROS maps, HouseExpo JSON), the procedural house generator, the
//! rapier-backed agent body and the packet raycaster; see
//! `docs/ARCHITECTURE.md`.
