//! The world the agent explores: scenes loaded from meshes and floor plans or
//! generated procedurally, the agent's body and camera mount, and the RGB-D
//! raycaster.

mod agent_spec;
mod body;
mod bvh;
pub mod explorable;
pub mod floorplan;
pub mod mesh;
pub mod procgen;
pub mod render;
mod scene;

pub use agent_spec::{AgentError, AgentSpec};
pub use body::{Action, ActionConfig, AgentPose, MoveOutcome, World};
pub use render::{Camera, Frame, Hit, ParryCaster, Raycaster, RenderOptions};
pub use scene::{Bounds, Colors, MeshBuilder, Scene, SceneError, UpAxis};
