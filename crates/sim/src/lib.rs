//! The world the agent explores: scenes loaded from meshes and floor plans or
//! generated procedurally, the agent's body and camera mount, and the RGB-D
//! raycaster.
//!
//! Status: the agent description ([`AgentSpec`], from a URDF) is in; scene
//! loaders (glTF, OBJ, PLY, ROS maps, HouseExpo JSON), the procedural house
//! generator, the rapier-backed body and the packet raycaster are to come
//! (see `docs/ARCHITECTURE.md`).

mod agent_spec;

pub use agent_spec::{AgentError, AgentSpec};
