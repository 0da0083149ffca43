//! Habitat PointNav episode files as an evaluation's episode list: the
//! starts they give (position and heading), the scenes they name resolved
//! to files under a scene folder, and the up axis from Habitat's own
//! configs (`<scene>.stage_config.json` beside a scene, else the nearest
//! `*.scene_dataset_config.json` above it).
//!
//! A Habitat `scene_id` is a path relative to Habitat's scene-dataset root
//! (`data/scene_datasets/gibson/Adrian.glb`, or `gibson/Adrian.glb`): it
//! is looked for under the scene folder as it is, then with its leading
//! folders dropped one at a time, so any folder of that tree will do.

use std::collections::HashMap;
use std::f32::consts::TAU;
use std::io::Read;
use std::path::{Path, PathBuf};

use glam::{Quat, Vec3};

use crate::body::AgentPose;
use crate::dataset::{Dataset, SceneEntry, SceneSource, Splits};
use crate::load::LoadOptions;
use crate::scene::{SceneError, UpAxis};

/// One start of a Habitat PointNav episode file.
#[derive(Clone, Debug, PartialEq)]
pub struct PointNavStart {
    /// Episode id.
    pub episode_id: String,
    /// Habitat's scene path (e.g. `data/scene_datasets/gibson/Adrian.glb`).
    pub scene_id: String,
    /// Start position, world frame (Habitat is Y up like us), metres.
    pub position: Vec3,
    /// Start pose on the floor.
    pub pose: AgentPose,
}

/// Reads a Habitat PointNav episode file (`.json.gz` or `.json`): scene id,
/// start position and start rotation (quaternion `[x, y, z, w]`) per episode.
pub fn load_pointnav(path: &Path) -> Result<Vec<PointNavStart>, SceneError> {
    let bytes = std::fs::read(path).map_err(|cause| SceneError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    let text = if bytes.starts_with(&[0x1f, 0x8b]) {
        let mut s = String::new();
        flate2::read::GzDecoder::new(bytes.as_slice())
            .read_to_string(&mut s)
            .map_err(|e| SceneError::parse(path, format!("gzip: {e}")))?;
        s
    } else {
        String::from_utf8(bytes).map_err(|_| SceneError::parse(path, "not UTF-8 JSON"))?
    };
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| SceneError::parse(path, format!("JSON: {e}")))?;
    let eps = json["episodes"]
        .as_array()
        .ok_or_else(|| SceneError::parse(path, "field `episodes` is missing or not a list"))?;
    eps.iter()
        .enumerate()
        .map(|(i, e)| {
            let nums = |k: &str, n: usize| -> Result<Vec<f32>, SceneError> {
                let a = e[k].as_array().filter(|a| a.len() == n).ok_or_else(|| {
                    SceneError::parse(
                        path,
                        format!("episodes[{i}].{k} must be a list of {n} numbers"),
                    )
                })?;
                a.iter()
                    .map(|v| v.as_f64().filter(|x| x.is_finite()).map(|x| x as f32))
                    .collect::<Option<Vec<f32>>>()
                    .ok_or_else(|| {
                        SceneError::parse(
                            path,
                            format!("episodes[{i}].{k} must be a list of {n} finite numbers"),
                        )
                    })
            };
            let p = nums("start_position", 3)?;
            let q = nums("start_rotation", 4)?;
            let scene_id = e["scene_id"].as_str().ok_or_else(|| {
                SceneError::parse(path, format!("episodes[{i}].scene_id is missing"))
            })?;
            let rot = Quat::from_xyzw(q[0], q[1], q[2], q[3]).normalize();
            // Heading of the rotated forward axis (-Z), projected on the floor.
            let f = rot * Vec3::NEG_Z;
            let yaw = (-f.x).atan2(-f.z).rem_euclid(TAU);
            let episode_id = match &e["episode_id"] {
                serde_json::Value::String(s) => s.clone(),
                serde_json::Value::Null => i.to_string(),
                v => v.to_string(),
            };
            Ok(PointNavStart {
                episode_id,
                scene_id: scene_id.into(),
                position: Vec3::new(p[0], p[1], p[2]),
                pose: AgentPose {
                    x: p[0],
                    z: p[2],
                    yaw,
                },
            })
        })
        .collect()
}

/// The evaluation's episode list from an episode file: the scenes it
/// names (a dataset whose every split holds them all, scenes in the order
/// of their first episode) and its starts.
#[derive(Clone, Debug)]
pub struct PointNavSet {
    /// The scenes, as files under the scene folder.
    pub dataset: Dataset,
    /// The starts kept, in file order.
    pub starts: Vec<PointNavEpisode>,
}

/// One start of a [`PointNavSet`].
#[derive(Clone, Debug, PartialEq)]
pub struct PointNavEpisode {
    /// Position of its scene in the set's dataset.
    pub scene: usize,
    /// Its index among its scene's starts (file order).
    pub index: usize,
    /// Its position in the file's `episodes` list.
    pub file_index: usize,
    /// The start as read.
    pub start: PointNavStart,
}

/// Paper protocols over Habitat's PointNav v1 episode files: the file
/// under Habitat's `data` folder, the scene folder, and how many scenes
/// and starts per scene the protocol takes (the paper's section 4:
/// "14 test scenes ... 71 different 2D rotations and initial locations
/// of agent for Gibson. In Matterport3D, there are 18 test scenes ...
/// and each one has 51 different rotations").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PaperSplit {
    /// Name (`gibson-val`, `mp3d-test`).
    pub name: &'static str,
    /// The episode file, relative to Habitat's `data` folder.
    pub episodes: &'static str,
    /// The scene folder, relative to it.
    pub scenes: &'static str,
    /// Scenes the file must name.
    pub scene_count: usize,
    /// Starts taken per scene (the first in file order).
    pub per_scene: usize,
}

/// The paper's two evaluation splits.
pub const PAPER_SPLITS: [PaperSplit; 2] = [
    PaperSplit {
        name: "gibson-val",
        episodes: "datasets/pointnav/gibson/v1/val/val.json.gz",
        scenes: "scene_datasets/gibson",
        scene_count: 14,
        per_scene: 71,
    },
    PaperSplit {
        name: "mp3d-test",
        episodes: "datasets/pointnav/mp3d/v1/test/test.json.gz",
        scenes: "scene_datasets/mp3d",
        scene_count: 18,
        per_scene: 51,
    },
];

impl PaperSplit {
    /// The split called `name`.
    ///
    /// # Errors
    /// No such split (the message lists them).
    pub fn named(name: &str) -> Result<PaperSplit, String> {
        PAPER_SPLITS
            .iter()
            .find(|p| p.name == name)
            .copied()
            .ok_or_else(|| {
                let names: Vec<&str> = PAPER_SPLITS.iter().map(|p| p.name).collect();
                format!("unknown paper split `{name}` (known: {})", names.join(", "))
            })
    }
}

/// Where `scene_id` is under `dir`: the path as it is, then with leading
/// folders dropped one at a time. Returns the path relative to `dir`, or
/// the candidates tried.
fn resolve_scene(dir: &Path, scene_id: &str) -> Result<PathBuf, Vec<PathBuf>> {
    let parts: Vec<&str> = scene_id
        .split(['/', '\\'])
        .filter(|p| !p.is_empty() && *p != ".")
        .collect();
    let mut tried = Vec::new();
    for k in 0..parts.len() {
        let rel: PathBuf = parts[k..].iter().collect();
        if dir.join(&rel).is_file() {
            return Ok(rel);
        }
        tried.push(dir.join(rel));
    }
    Err(tried)
}

/// A scene file's name up to its first dot (`A.basis.glb` gives `A`): its
/// id, and the stem of its `<stem>.stage_config.json`.
fn scene_stem(path: &Path) -> String {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    name.split('.').next().unwrap_or_default().to_string()
}

/// Reads the `up` vector at `field` of a Habitat config (`[0, 1, 0]` or
/// `[0, 0, 1]`); `None` when the config has no such field.
fn config_up(path: &Path, field: &[&str]) -> Result<Option<UpAxis>, SceneError> {
    let text = std::fs::read_to_string(path).map_err(|cause| SceneError::Io {
        path: path.to_path_buf(),
        cause,
    })?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| SceneError::parse(path, format!("JSON: {e}")))?;
    let v = field.iter().fold(&json, |v, k| &v[*k]);
    if v.is_null() {
        return Ok(None);
    }
    let name = field.join(".");
    let up: Option<Vec<f64>> = v
        .as_array()
        .filter(|a| a.len() == 3)
        .and_then(|a| a.iter().map(serde_json::Value::as_f64).collect());
    match up.as_deref() {
        Some([x, y, z]) if *x == 0.0 && *y == 1.0 && *z == 0.0 => Ok(Some(UpAxis::Y)),
        Some([x, y, z]) if *x == 0.0 && *y == 0.0 && *z == 1.0 => Ok(Some(UpAxis::Z)),
        _ => Err(SceneError::parse(
            path,
            format!("{name}: expected [0, 1, 0] or [0, 0, 1], got {v}"),
        )),
    }
}

/// The up axis Habitat's configs give the scene file `rel` under `dir`:
/// its `<stem>.stage_config.json`, else the first
/// `*.scene_dataset_config.json` in its folder or a folder above it (up to
/// `dir`) that says; `None` when none does.
fn habitat_up(
    dir: &Path,
    rel: &Path,
    cache: &mut HashMap<PathBuf, Option<UpAxis>>,
) -> Result<Option<UpAxis>, SceneError> {
    let file = dir.join(rel);
    let stem = scene_stem(&file);
    let stage = file.with_file_name(format!("{stem}.stage_config.json"));
    if stage.is_file() {
        if let Some(up) = config_up(&stage, &["up"])? {
            return Ok(Some(up));
        }
    }
    let mut folder = file.parent().map(Path::to_path_buf);
    while let Some(f) = folder {
        if let Some(up) = cache.get(&f) {
            return Ok(*up);
        }
        let mut configs: Vec<PathBuf> = std::fs::read_dir(&f)
            .map(|d| {
                d.flatten()
                    .map(|e| e.path())
                    .filter(|p| {
                        p.file_name().is_some_and(|n| {
                            n.to_string_lossy().ends_with(".scene_dataset_config.json")
                        })
                    })
                    .collect()
            })
            .unwrap_or_default();
        configs.sort();
        let mut found = None;
        for c in &configs {
            if let Some(up) = config_up(c, &["stages", "default_attributes", "up"])? {
                found = Some(up);
                break;
            }
        }
        if found.is_some() {
            cache.insert(f, found);
            return Ok(found);
        }
        if f == dir || !f.starts_with(dir) {
            break;
        }
        folder = f.parent().map(Path::to_path_buf);
    }
    Ok(None)
}

/// The episode list of `file` over the scenes under `dir`: at most
/// `per_scene` starts per scene (the first in file order; `None`: all).
/// The up axis of a mesh is `opts.up` when given, else what Habitat's
/// configs say, else the loader's default (glTF is Y up). The dataset is
/// named `<dir's name>-<file's name without .json.gz>`.
///
/// # Errors
/// The file does not parse, names a scene that is not under `dir`
/// (naming the episode and the paths tried), or a config's `up` is not an
/// axis.
pub fn pointnav_set(
    file: &Path,
    dir: &Path,
    opts: &LoadOptions,
    per_scene: Option<usize>,
) -> Result<PointNavSet, SceneError> {
    let all = load_pointnav(file)?;
    if all.is_empty() {
        return Err(SceneError::parse(file, "`episodes` is empty"));
    }
    let mut scenes: Vec<SceneEntry> = Vec::new();
    let mut by_id: HashMap<String, usize> = HashMap::new();
    let mut counts: Vec<usize> = Vec::new();
    let mut cache = HashMap::new();
    let mut starts = Vec::new();
    for (i, s) in all.into_iter().enumerate() {
        let scene = match by_id.get(&s.scene_id) {
            Some(&k) => k,
            None => {
                let rel = resolve_scene(dir, &s.scene_id).map_err(|tried| {
                    let tried: Vec<String> =
                        tried.iter().map(|p| p.display().to_string()).collect();
                    SceneError::parse(
                        file,
                        format!(
                            "episodes[{i}].scene_id `{}`: no such file under {} (tried {})",
                            s.scene_id,
                            dir.display(),
                            tried.join(", ")
                        ),
                    )
                })?;
                let up = match opts.up {
                    Some(up) => Some(up),
                    None => habitat_up(dir, &rel, &mut cache)?,
                };
                let mut id = scene_stem(&rel);
                if scenes.iter().any(|e| e.id == id) {
                    // Two folders with a scene of one name: the path names it.
                    id = rel
                        .with_extension("")
                        .to_string_lossy()
                        .replace(['/', '\\'], "-");
                }
                scenes.push(SceneEntry {
                    id,
                    source: SceneSource::File {
                        path: rel,
                        up: up.map(|u| u.to_string()),
                        resolution_m: opts.image_resolution_m,
                        ground_y: opts.ground_y,
                    },
                });
                counts.push(0);
                by_id.insert(s.scene_id.clone(), scenes.len() - 1);
                scenes.len() - 1
            }
        };
        if per_scene.is_some_and(|k| counts[scene] >= k) {
            continue;
        }
        starts.push(PointNavEpisode {
            scene,
            index: counts[scene],
            file_index: i,
            start: s,
        });
        counts[scene] += 1;
    }
    let ids: Vec<String> = scenes.iter().map(|s| s.id.clone()).collect();
    let name = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let file_name = name(file);
    let stem = file_name
        .strip_suffix(".json.gz")
        .or_else(|| file_name.strip_suffix(".json"))
        .unwrap_or(&file_name);
    let dir_name = match name(dir) {
        n if n.is_empty() => "scenes".to_string(),
        n => n,
    };
    Ok(PointNavSet {
        dataset: Dataset {
            name: format!("{dir_name}-{stem}"),
            root: dir.to_path_buf(),
            splits: Splits {
                train: ids.clone(),
                val: ids.clone(),
                test: ids,
            },
            scenes,
        },
        starts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes `text` to `dir/rel`, making its folders.
    fn put(dir: &Path, rel: &str, text: &str) -> PathBuf {
        let p = dir.join(rel);
        std::fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
        std::fs::write(&p, text).expect("write");
        p
    }

    fn episodes(ids: &[&str]) -> String {
        let eps: Vec<String> = ids
            .iter()
            .enumerate()
            .map(|(i, id)| {
                format!(
                    r#"{{"episode_id": {i}, "scene_id": "{id}", "start_position": [{i}, 0, 0], "start_rotation": [0, 0, 0, 1]}}"#
                )
            })
            .collect();
        format!(r#"{{"episodes": [{}]}}"#, eps.join(", "))
    }

    #[test]
    fn scenes_resolve_under_any_folder_of_habitats_tree_with_the_configs_up_axis() {
        let dir = testkit::tmp("pointnav-set");
        let root = dir.join("scene_datasets");
        put(&root, "mp3d/A/A.glb", "");
        put(&root, "mp3d/B/B.glb", "");
        put(&root, "other/A/A.glb", "");
        put(
            &root,
            "mp3d/mp3d.scene_dataset_config.json",
            r#"{"stages": {"default_attributes": {"up": [0, 0, 1], "front": [0, 1, 0]}}}"#,
        );
        let file = put(
            &dir,
            "test.json",
            &episodes(&[
                "mp3d/A/A.glb",
                "data/scene_datasets/mp3d/B/B.glb",
                "mp3d/A/A.glb",
                "other/A/A.glb",
                "mp3d/A/A.glb",
            ]),
        );
        let set = pointnav_set(&file, &root, &LoadOptions::default(), Some(2)).expect("set");
        assert_eq!(set.dataset.name, "scene_datasets-test");
        let ids: Vec<&str> = set.dataset.scenes.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(ids, ["A", "B", "other-A-A"]);
        let ups: Vec<Option<&str>> = set
            .dataset
            .scenes
            .iter()
            .map(|s| match &s.source {
                SceneSource::File { up, .. } => up.as_deref(),
                SceneSource::Procgen { .. } => None,
            })
            .collect();
        // mp3d's config says Z; `other` has none (the loader's Y).
        assert_eq!(ups, [Some("z"), Some("z"), None]);
        // Two starts of A at most; file positions and per-scene indices.
        let kept: Vec<(usize, usize, usize)> = set
            .starts
            .iter()
            .map(|e| (e.scene, e.index, e.file_index))
            .collect();
        assert_eq!(kept, [(0, 0, 0), (1, 0, 1), (0, 1, 2), (2, 0, 3)]);
        assert_eq!(set.starts[3].start.pose.x, 3.0);
        // --up wins over the config.
        let opts = LoadOptions {
            up: Some(UpAxis::Y),
            ..LoadOptions::default()
        };
        let set = pointnav_set(&file, &root, &opts, None).expect("set");
        assert_eq!(set.starts.len(), 5);
        assert!(set.dataset.scenes.iter().all(|s| matches!(
            &s.source,
            SceneSource::File { up: Some(u), .. } if u == "y"
        )));
        // A config whose up is not an axis is named with its field.
        put(
            &root,
            "mp3d/mp3d.scene_dataset_config.json",
            r#"{"stages": {"default_attributes": {"up": [1, 0, 0]}}}"#,
        );
        let e = pointnav_set(&file, &root, &LoadOptions::default(), None)
            .expect_err("bad up")
            .to_string();
        assert!(
            e.contains("mp3d.scene_dataset_config.json")
                && e.contains("stages.default_attributes.up"),
            "{e}"
        );
        // A scene that is not there names the episode and the paths tried.
        std::fs::remove_file(root.join("mp3d/mp3d.scene_dataset_config.json")).expect("rm");
        let file = put(
            &dir,
            "bad.json",
            &episodes(&["mp3d/A/A.glb", "gibson/C.glb"]),
        );
        let e = pointnav_set(&file, &root, &LoadOptions::default(), None)
            .expect_err("missing")
            .to_string();
        assert!(
            e.contains("bad.json")
                && e.contains("episodes[1].scene_id `gibson/C.glb`")
                && e.contains("C.glb, "),
            "{e}"
        );
        let file = put(&dir, "empty.json", r#"{"episodes": []}"#);
        assert!(pointnav_set(&file, &root, &LoadOptions::default(), None).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn paper_splits_are_named() {
        assert_eq!(
            PaperSplit::named("gibson-val").map(|p| (p.scene_count, p.per_scene)),
            Ok((14, 71))
        );
        assert_eq!(
            PaperSplit::named("mp3d-test").map(|p| (p.scene_count, p.per_scene)),
            Ok((18, 51))
        );
        assert!(PaperSplit::named("hm3d").is_err_and(|e| e.contains("gibson-val, mp3d-test")));
    }
}
