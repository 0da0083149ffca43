//! Datasets (scenes with train / val / test splits), loaded scene assets with
//! their ground truth, and deterministic start poses.

use std::f32::consts::TAU;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::body::AgentPose;
use crate::explorable::{Footprint, Reachable, TopDown};
use crate::load::{is_scene_file, load_scene, LoadOptions};
use crate::procgen::{self, Family, SplitMix64};
use crate::render::Raycaster;
use crate::scene::{Scene, SceneError, UpAxis};

/// Where a scene comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum SceneSource {
    /// A scene file, relative to the manifest's folder (or absolute).
    File {
        /// The file.
        path: PathBuf,
        /// Up axis of a mesh file: `y` (default) or `z`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        up: Option<String>,
        /// Metres per pixel of a plain occupancy image.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        resolution_m: Option<f32>,
        /// Add a ground plane at this height, metres (models without a floor).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        ground_y: Option<f32>,
    },
    /// A procedural house.
    Procgen {
        /// `small` or `large`.
        family: String,
        /// Generator seed.
        seed: u64,
    },
}

/// One scene of a dataset. (Unknown keys are rejected by [`SceneSource`],
/// which receives every key but `id`.)
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneEntry {
    /// Unique id within the dataset.
    pub id: String,
    /// Its source.
    #[serde(flatten)]
    pub source: SceneSource,
}

/// Scene ids per split.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Splits {
    /// Training scenes.
    pub train: Vec<String>,
    /// Validation scenes.
    pub val: Vec<String>,
    /// Test scenes.
    pub test: Vec<String>,
}

/// A split name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Training.
    Train,
    /// Validation.
    Val,
    /// Test.
    Test,
    /// Every scene.
    All,
}

impl Split {
    /// Its name on the command line and in results: `train`, `val`,
    /// `test` or `all`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::All => "all",
        }
    }
}

impl std::str::FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "train" => Split::Train,
            "val" => Split::Val,
            "test" => Split::Test,
            "all" => Split::All,
            other => {
                return Err(format!(
                    "unknown split `{other}` (expected train, val, test or all)"
                ))
            }
        })
    }
}

/// A dataset manifest (`manifest.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dataset {
    /// Dataset name.
    pub name: String,
    /// Folder relative paths resolve against (not serialised).
    #[serde(skip)]
    pub root: PathBuf,
    /// The scenes.
    pub scenes: Vec<SceneEntry>,
    /// Splits by scene id.
    pub splits: Splits,
}

/// Names of the built-in datasets.
pub const BUILTIN: &[&str] = &[
    "procgen-small",
    "procgen-large",
    "procgen-furnished",
    "procgen-wide",
    "floorplans",
    "meshes",
];

/// Deterministic split of `n` sorted scenes: every 4th is test, every 8th
/// (offset 2) is val, the rest train.
fn split_ids(ids: &[String]) -> Splits {
    let mut s = Splits::default();
    for (i, id) in ids.iter().enumerate() {
        if i % 4 == 0 {
            s.test.push(id.clone());
        } else if i % 8 == 2 {
            s.val.push(id.clone());
        } else {
            s.train.push(id.clone());
        }
    }
    s
}

fn procgen_dataset(name: &str, family: Family, train: u64, val: u64, test: u64) -> Dataset {
    let entry = |seed: u64| SceneEntry {
        id: format!("{}-{seed:04}", family.name()),
        source: SceneSource::Procgen {
            family: family.name().into(),
            seed,
        },
    };
    let scenes: Vec<SceneEntry> = (0..train + val + test).map(entry).collect();
    let ids = |r: std::ops::Range<u64>| r.map(|s| entry(s).id).collect();
    Dataset {
        name: name.into(),
        root: PathBuf::new(),
        scenes,
        splits: Splits {
            train: ids(0..train),
            val: ids(train..train + val),
            test: ids(train + val..train + val + test),
        },
    }
}

impl Dataset {
    /// A built-in dataset; `data` is the project's `data/` folder (bundled
    /// real scenes live under `data/scenes/`).
    ///
    /// - `procgen-small`: 60 small houses (train 40, val 8, test 12);
    /// - `procgen-large`: 30 large houses (train 20, val 4, test 6);
    /// - `procgen-furnished`: 60 small houses furnished through the
    ///   interiors, with partitioned rooms (train 40, val 8, test 12);
    /// - `procgen-wide`: 14 buildings 45-80 m long, wider than the default
    ///   map (train 8, val 2, test 4);
    /// - `floorplans`: the bundled HouseExpo layouts and ROS maps;
    /// - `meshes`: the bundled glTF scenes (all in every split's test).
    pub fn builtin(name: &str, data: &Path) -> Result<Dataset, SceneError> {
        match name {
            "procgen-small" => Ok(procgen_dataset(name, Family::Small, 40, 8, 12)),
            "procgen-large" => Ok(procgen_dataset(name, Family::Large, 20, 4, 6)),
            "procgen-furnished" => Ok(procgen_dataset(name, Family::Furnished, 40, 8, 12)),
            "procgen-wide" => Ok(procgen_dataset(name, Family::Wide, 8, 2, 4)),
            "floorplans" => {
                let mut a =
                    Dataset::from_dir(&data.join("scenes/houseexpo"), &LoadOptions::default())?;
                let b = Dataset::from_dir(&data.join("scenes/ros"), &LoadOptions::default())?;
                let root = data.join("scenes");
                let mut scenes: Vec<SceneEntry> = Vec::new();
                for (ds, sub) in [(&mut a, "houseexpo"), (&mut b.clone(), "ros")] {
                    for e in ds.scenes.drain(..) {
                        if let SceneSource::File {
                            path,
                            up,
                            resolution_m,
                            ground_y,
                        } = e.source
                        {
                            scenes.push(SceneEntry {
                                id: e.id,
                                source: SceneSource::File {
                                    path: Path::new(sub).join(path),
                                    up,
                                    resolution_m,
                                    ground_y,
                                },
                            });
                        }
                    }
                }
                let ids: Vec<String> = scenes.iter().map(|s| s.id.clone()).collect();
                Ok(Dataset {
                    name: name.into(),
                    root,
                    splits: split_ids(&ids),
                    scenes,
                })
            }
            "meshes" => {
                let file =
                    |id: &str, f: &str, up: Option<&str>, ground_y: Option<f32>| SceneEntry {
                        id: id.into(),
                        source: SceneSource::File {
                            path: f.into(),
                            up: up.map(String::from),
                            resolution_m: None,
                            ground_y,
                        },
                    };
                // Habitat's simple_room stage is Z up (its stage config says
                // so); Gazebo models have their floor in a separate ground plane.
                let scenes = vec![
                    file("habitat-simple-room", "simple_room.glb", Some("z"), None),
                    file("habitat-stage-floor1", "stage_floor1.glb", None, None),
                    file(
                        "osrf-first-office",
                        "osrf_first_office.glb",
                        None,
                        Some(0.0),
                    ),
                ];
                let ids: Vec<String> = scenes.iter().map(|s| s.id.clone()).collect();
                Ok(Dataset {
                    name: name.into(),
                    root: data.join("scenes/meshes"),
                    splits: Splits {
                        train: Vec::new(),
                        val: Vec::new(),
                        test: ids,
                    },
                    scenes,
                })
            }
            other => Err(SceneError::parse(
                Path::new(other),
                format!("unknown dataset (built-in: {})", BUILTIN.join(", ")),
            )),
        }
    }

    /// Every supported scene file in `dir` (not recursive), sorted by name,
    /// split deterministically (every 4th test, every 8th from the 3rd val).
    pub fn from_dir(dir: &Path, opts: &LoadOptions) -> Result<Dataset, SceneError> {
        let rd = std::fs::read_dir(dir).map_err(|cause| SceneError::Io {
            path: dir.to_path_buf(),
            cause,
        })?;
        let mut files: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && is_scene_file(p, opts))
            .collect();
        files.sort();
        let scenes: Vec<SceneEntry> = files
            .iter()
            .map(|p| SceneEntry {
                id: p
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                source: SceneSource::File {
                    path: p.file_name().map(PathBuf::from).unwrap_or_default(),
                    up: opts.up.map(|u| u.to_string()),
                    resolution_m: opts.image_resolution_m,
                    ground_y: opts.ground_y,
                },
            })
            .collect();
        if scenes.is_empty() {
            return Err(SceneError::parse(
                dir,
                "no supported scene files in this folder",
            ));
        }
        let ids: Vec<String> = scenes.iter().map(|s| s.id.clone()).collect();
        Ok(Dataset {
            name: dir
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "scenes".into()),
            root: dir.to_path_buf(),
            splits: split_ids(&ids),
            scenes,
        })
    }

    /// Reads a manifest; relative scene paths resolve against its folder.
    /// Every split entry must name a scene.
    pub fn from_manifest(path: &Path) -> Result<Dataset, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|cause| SceneError::Io {
            path: path.to_path_buf(),
            cause,
        })?;
        let mut ds: Dataset = serde_json::from_str(&text)
            .map_err(|e| SceneError::parse(path, format!("manifest: {e}")))?;
        ds.root = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        for (split, ids) in [
            ("train", &ds.splits.train),
            ("val", &ds.splits.val),
            ("test", &ds.splits.test),
        ] {
            for id in ids {
                if !ds.scenes.iter().any(|s| &s.id == id) {
                    return Err(SceneError::parse(
                        path,
                        format!("splits.{split}: `{id}` is not a scene id"),
                    ));
                }
            }
        }
        Ok(ds)
    }

    /// Resolves a name: a built-in dataset, a manifest `.json`, or a folder
    /// of scene files.
    pub fn open(
        name_or_path: &str,
        data: &Path,
        opts: &LoadOptions,
    ) -> Result<Dataset, SceneError> {
        if BUILTIN.contains(&name_or_path) {
            return Dataset::builtin(name_or_path, data);
        }
        let p = Path::new(name_or_path);
        if p.is_dir() {
            Dataset::from_dir(p, opts)
        } else if p.is_file() {
            Dataset::from_manifest(p)
        } else {
            Err(SceneError::parse(
                p,
                format!(
                    "not a built-in dataset ({}), a manifest or a folder",
                    BUILTIN.join(", ")
                ),
            ))
        }
    }

    /// The scenes of a split, in manifest order.
    pub fn split(&self, split: Split) -> Vec<&SceneEntry> {
        let ids = match split {
            Split::Train => &self.splits.train,
            Split::Val => &self.splits.val,
            Split::Test => &self.splits.test,
            Split::All => return self.scenes.iter().collect(),
        };
        self.scenes.iter().filter(|s| ids.contains(&s.id)).collect()
    }

    /// Loads the scenes of a split with their ground truth for an agent of
    /// `footprint` on a map of `cell_m` cells, in parallel, in split order.
    ///
    /// # Errors
    /// An empty split, or a scene that does not load (naming its file).
    pub fn load_assets(
        &self,
        split: Split,
        footprint: &Footprint,
        cell_m: f32,
    ) -> Result<Vec<std::sync::Arc<SceneAsset>>, SceneError> {
        use rayon::prelude::*;
        let entries = self.split(split);
        if entries.is_empty() {
            return Err(SceneError::EmptySplit {
                dataset: self.name.clone(),
                split: split.name().into(),
            });
        }
        entries
            .par_iter()
            .map(|e| {
                let scene = self.load(e)?;
                Ok(std::sync::Arc::new(SceneAsset::new(
                    scene, footprint, cell_m,
                )?))
            })
            .collect()
    }

    /// Loads one scene of this dataset.
    pub fn load(&self, entry: &SceneEntry) -> Result<Scene, SceneError> {
        match &entry.source {
            SceneSource::File {
                path,
                up,
                resolution_m,
                ground_y,
            } => {
                let full = if path.is_absolute() {
                    path.clone()
                } else {
                    self.root.join(path)
                };
                let up =
                    match up {
                        Some(u) => Some(u.parse::<UpAxis>().map_err(|why| {
                            SceneError::parse(&full, format!("field `up`: {why}"))
                        })?),
                        None => None,
                    };
                let opts = LoadOptions {
                    up,
                    image_resolution_m: *resolution_m,
                    ground_y: *ground_y,
                    ..Default::default()
                };
                Ok(load_scene(&full, &opts)?.with_name(entry.id.clone()))
            }
            SceneSource::Procgen { family, seed } => {
                let fam = match family.as_str() {
                    "small" => Family::Small,
                    "large" => Family::Large,
                    "furnished" => Family::Furnished,
                    "wide" => Family::Wide,
                    other => {
                        return Err(SceneError::parse(
                            Path::new(&entry.id),
                            format!(
                            "field `family`: unknown `{other}` (small, large, furnished or wide)"
                        ),
                        ))
                    }
                };
                Ok(procgen::generate(fam, *seed)?
                    .scene
                    .with_name(entry.id.clone()))
            }
        }
    }

    /// Writes the manifest as JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// A loaded scene with everything episodes need: the raycaster, the
/// top-down ground truth and its largest navigable component.
pub struct SceneAsset {
    /// The scene.
    pub scene: Scene,
    /// Its raycaster.
    pub caster: Raycaster,
    /// Top-down grid at the map's cell size.
    pub topdown: TopDown,
    /// The largest 4-connected navigable component (where starts are drawn).
    pub component: Reachable,
}

/// FNV-1a of a string, for per-scene seeds.
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

impl SceneAsset {
    /// Builds the raycaster and the ground truth; fails when the scene has
    /// no navigable floor for the footprint.
    pub fn new(scene: Scene, footprint: &Footprint, cell_m: f32) -> Result<SceneAsset, SceneError> {
        let caster = Raycaster::new(&scene);
        let topdown = TopDown::compute(&scene, &caster, footprint, cell_m);
        let component = topdown.largest_component();
        if component.cells == 0 {
            return Err(SceneError::parse(
                Path::new(scene.name()),
                format!(
                    "no navigable floor for an agent of radius {} m (floor at y = {:.2} m)",
                    footprint.radius_m, topdown.floor_y
                ),
            ));
        }
        Ok(SceneAsset {
            scene,
            caster,
            topdown,
            component,
        })
    }

    /// `k` start poses, deterministic in `(seed, scene name)`: cells drawn
    /// uniformly from the largest navigable component, yaw uniform.
    pub fn start_poses(&self, seed: u64, k: usize) -> Vec<AgentPose> {
        let mut rng = SplitMix64::new(seed ^ fnv1a(self.scene.name()));
        let cells: Vec<usize> = self
            .component
            .mask
            .iter()
            .enumerate()
            .filter(|(_, &m)| m)
            .map(|(i, _)| i)
            .collect();
        let g = &self.topdown.geometry;
        (0..k)
            .map(|_| {
                let i = cells[rng.int(0, cells.len() as i64 - 1) as usize];
                let (x, z) = g.cell_centre(i / g.cols, i % g.cols);
                AgentPose {
                    x,
                    z,
                    yaw: rng.unit() * TAU,
                }
            })
            .collect()
    }

    /// `pose` where the agent can stand: as it is when its cell is
    /// navigable, else moved to the centre of the nearest navigable cell
    /// within `max_m` metres (heading kept); `None` when there is none.
    /// Starts given from outside (an episode file) go through this, since
    /// another simulator's notion of navigable differs at the edges.
    pub fn place_start(&self, pose: AgentPose, max_m: f32) -> Option<AgentPose> {
        let g = &self.topdown.geometry;
        let (r, c) = g.cell_of(pose.x, pose.z);
        if g.contains(r, c) && self.topdown.navigable[r as usize * g.cols + c as usize] {
            return Some(pose);
        }
        let (r, c) = self.topdown.nearest_navigable(pose.x, pose.z, max_m)?;
        let (x, z) = g.cell_centre(r, c);
        Some(AgentPose { x, z, ..pose })
    }

    /// Explorable area of an episode starting at `start`, in a map grid.
    pub fn explorable_in(
        &self,
        start: &AgentPose,
        map: &mapping::GridGeometry,
    ) -> (mapping::BitGrid, f64) {
        let g = &self.topdown.geometry;
        let (r, c) = g.cell_of(start.x, start.z);
        let reach = if g.contains(r, c) {
            self.topdown.reachable_from((r as usize, c as usize))
        } else {
            self.topdown.reachable_from((usize::MAX, usize::MAX))
        };
        let mask = self.topdown.to_map(&reach.mask, map);
        let area = mask.count_ones() as f64 * f64::from(map.cell_area_m2());
        (mask, area)
    }
}
