//! The world the agent explores.
//!
//! - [`Scene`]: one triangle-mesh type in our Y-up frame, produced by the
//!   loaders ([`load_scene`]: glTF/GLB, OBJ, PLY, ROS maps, HouseExpo JSON,
//!   occupancy images) and by the procedural house generator ([`procgen`]).
//! - [`explorable`]: the top-down ground truth (navigable floor reachable
//!   from a start) that coverage is measured against.
//! - [`World`]: the agent body (from its URDF, [`AgentSpec`]) as a rapier
//!   kinematic cylinder moved by the atomic actions with wall sliding.
//! - [`Raycaster`]: the RGB-D renderer, 4 x 4 ray packets through our own
//!   BVH; [`ParryCaster`] is the parry-based reference it is tested against.
//! - [`dataset`]: datasets with splits, deterministic start poses.
//! - [`pointnav`]: Habitat PointNav episode files as episode lists, their
//!   scenes resolved under a folder, the up axis from Habitat's configs.

mod agent_spec;
mod body;
mod bvh;
pub mod dataset;
pub mod explorable;
pub mod floorplan;
mod load;
pub mod mesh;
pub mod pointnav;
pub mod procgen;
pub mod render;
mod scene;

pub use agent_spec::{AgentError, AgentSpec};
pub use body::{Action, ActionConfig, AgentPose, MoveOutcome, World};
pub use dataset::{Dataset, SceneAsset, Split};
pub use explorable::{Footprint, TopDown};
pub use load::{is_scene_file, load_scene, LoadOptions, SCENE_EXTENSIONS};
pub use render::{Camera, Frame, Hit, ParryCaster, Raycaster, RenderOptions};
pub use scene::{Bounds, Colors, MeshBuilder, Scene, SceneError, UpAxis};
