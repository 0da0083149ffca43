//! One entry point for every supported scene file, chosen by extension.

use std::path::Path;

use crate::floorplan::{self, FloorPlanOptions};
use crate::mesh;
use crate::scene::{Scene, SceneError, UpAxis};

/// How to read a scene file.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LoadOptions {
    /// Up axis of mesh files (glTF is Y up by its specification; OBJ and PLY
    /// default to Y up too). Floor plans ignore it.
    pub up: Option<UpAxis>,
    /// Resolution of a plain occupancy image, metres per pixel (required for
    /// `.png` / `.pgm` files without a ROS yaml).
    pub image_resolution_m: Option<f32>,
    /// Wall height and rasterisation of floor plans.
    pub floor_plan: FloorPlanOptions,
    /// Add a ground plane at this height (metres, world Y) and take it as
    /// the floor: for models without one (Gazebo worlds).
    pub ground_y: Option<f32>,
}

/// File extensions [`load_scene`] understands.
pub const SCENE_EXTENSIONS: &[&str] = &["glb", "gltf", "obj", "ply", "yaml", "yml", "json"];

fn extension(path: &Path) -> String {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

/// Whether `path` is a scene file by its extension (images count only with
/// a resolution, and JSON only when it is not a manifest or stage config).
pub fn is_scene_file(path: &Path, opts: &LoadOptions) -> bool {
    let ext = extension(path);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if ext == "json" {
        return !name.ends_with("_config.json")
            && !name.ends_with(".info.json")
            && !name.starts_with("manifest");
    }
    SCENE_EXTENSIONS.contains(&ext.as_str())
        || (opts.image_resolution_m.is_some() && ["png", "pgm"].contains(&ext.as_str()))
}

/// Loads any supported scene: `.glb` / `.gltf`, `.obj`, `.ply`, a ROS map
/// `.yaml`, a HouseExpo `.json`, or an occupancy image (`.png`, `.pgm`) with
/// [`LoadOptions::image_resolution_m`].
pub fn load_scene(path: &Path, opts: &LoadOptions) -> Result<Scene, SceneError> {
    let up = opts.up.unwrap_or_default();
    let scene = match extension(path).as_str() {
        "glb" | "gltf" => mesh::load_gltf(path, up),
        "obj" => mesh::load_obj(path, up),
        "ply" => mesh::load_ply(path, up),
        "yaml" | "yml" => floorplan::load_ros_map(path, &opts.floor_plan),
        "json" => floorplan::load_houseexpo(path, &opts.floor_plan),
        "png" | "pgm" | "pnm" => match opts.image_resolution_m {
            Some(res) => floorplan::load_occupancy_image(path, res, &opts.floor_plan),
            None => Err(SceneError::parse(
                path,
                "an occupancy image needs a resolution (metres per pixel), or a ROS map yaml next to it",
            )),
        },
        _ => Err(SceneError::Unsupported { path: path.to_path_buf() }),
    }?;
    Ok(match opts.ground_y {
        Some(y) => scene.with_ground(y),
        None => scene,
    })
}
