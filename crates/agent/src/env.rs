//! The exploration environment: atomic actions in, observations and the
//! coverage reward out, over the simulator ([`sim::World`] and the
//! raycaster) and the map ([`mapping::MapState`]).

use std::sync::Arc;
use std::time::Instant;

use mapping::{BitGrid, CameraPose, Coverage, Intrinsics, MapConfig, MapError, MapState};
use serde::{Deserialize, Serialize};
use sim::{Action, ActionConfig, AgentPose, Camera, Frame, RenderOptions, SceneAsset, World};

const ZERO_COVERAGE: Coverage = Coverage::ZERO;

/// Sensor settings: depth for the map and RGB for the policy are rendered
/// separately, each at its own resolution.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Depth image width used for mapping, pixels.
    pub depth_width: usize,
    /// Depth image height used for mapping, pixels.
    pub depth_height: usize,
    /// RGB image width for the policy, pixels.
    pub rgb_width: usize,
    /// RGB image height for the policy, pixels.
    pub rgb_height: usize,
    /// Horizontal field of view, degrees (both images).
    pub hfov_deg: f32,
    /// Depth range of the sensor, metres (the map clips further at
    /// `MapConfig::max_range_m`).
    pub max_depth_m: f32,
    /// Render RGB after every atomic step (otherwise only on request, when a
    /// policy decides).
    pub rgb_every_step: bool,
}

impl Default for SensorConfig {
    /// The training defaults: 128 x 128 depth for the map (the paper's
    /// 256 x 256 frames are downscaled to 128 for the network anyway, and
    /// the map only uses depth up to 3.2 m), 128 x 128 RGB rendered when a
    /// policy decides, 90 degree HFOV, 10 m range.
    fn default() -> Self {
        SensorConfig {
            depth_width: 128,
            depth_height: 128,
            rgb_width: 128,
            rgb_height: 128,
            hfov_deg: 90.0,
            max_depth_m: 10.0,
            rgb_every_step: false,
        }
    }
}

impl SensorConfig {
    /// Full 256 x 256 RGB-D every step (the paper's simulator frames).
    pub fn full_256() -> Self {
        SensorConfig {
            depth_width: 256,
            depth_height: 256,
            rgb_width: 256,
            rgb_height: 256,
            rgb_every_step: true,
            ..Default::default()
        }
    }
}

/// Environment settings (the `[env]` table of a training config: every
/// field but the episode budget, which is the run's `episode_steps` or
/// the evaluation's `--steps`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// The map: size, cell, obstacle band, mapping range.
    pub map: MapConfig,
    /// Sensors.
    pub sensor: SensorConfig,
    /// Atomic action sizes.
    pub actions: ActionConfig,
    /// Episode budget, atomic steps.
    #[serde(skip)]
    pub max_steps: usize,
    /// A forward move shorter than this counts as a collision and marks the
    /// cells ahead as blocked, metres (Active Neural SLAM's 0.20).
    pub collision_threshold_m: f32,
    /// Obstacles lower than this are stepped over, metres.
    pub step_m: f32,
    /// What a step earns: `coverage` (the default: the increase of the
    /// explored part of the explorable area) or `known` (the paper's: the
    /// increase of the area known anywhere, free or obstacle, over the
    /// explorable area).
    #[serde(default, skip_serializing_if = "Reward::is_coverage")]
    pub reward: Reward,
}

/// What a step is rewarded with ([`EnvConfig::reward`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reward {
    /// Increase of explored explorable cells over the explorable cells.
    #[default]
    Coverage,
    /// Increase of cells known as free or obstacle, anywhere, over the
    /// explorable cells.
    Known,
}

impl Reward {
    /// Whether it is the default (`coverage`; left out of files).
    pub fn is_coverage(&self) -> bool {
        *self == Reward::Coverage
    }

    /// The reward of a step from `before` to `now`.
    pub fn of(self, now: &Coverage, before: &Coverage) -> f64 {
        match self {
            Reward::Coverage => now.reward_since(before),
            Reward::Known => now.known_reward_since(before),
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            map: MapConfig::default(),
            sensor: SensorConfig::default(),
            actions: ActionConfig::default(),
            max_steps: 1000,
            collision_threshold_m: 0.2,
            step_m: 0.1,
            reward: Reward::Coverage,
        }
    }
}

impl EnvConfig {
    /// Checks every field; the error names it as in the `[env]` table
    /// (`map.size`, `sensor.hfov_deg`, ...).
    ///
    /// # Errors
    /// The first field out of range.
    pub fn validate(&self) -> Result<(), EnvError> {
        self.map.validate()?;
        let s = &self.sensor;
        for (field, v) in [
            ("sensor.depth_width", s.depth_width),
            ("sensor.depth_height", s.depth_height),
            ("sensor.rgb_width", s.rgb_width),
            ("sensor.rgb_height", s.rgb_height),
        ] {
            if v == 0 || v > 4096 {
                return Err(EnvError::Config {
                    field,
                    value: v.to_string(),
                    why: "pixels, expected 1..=4096",
                });
            }
        }
        if !(s.hfov_deg > 0.0 && s.hfov_deg < 180.0) {
            return Err(EnvError::Config {
                field: "sensor.hfov_deg",
                value: s.hfov_deg.to_string(),
                why: "degrees, expected (0, 180)",
            });
        }
        if s.max_depth_m.is_nan() || s.max_depth_m <= 0.0 {
            return Err(EnvError::Config {
                field: "sensor.max_depth_m",
                value: s.max_depth_m.to_string(),
                why: "metres, expected > 0",
            });
        }
        if self.max_steps == 0 {
            return Err(EnvError::Config {
                field: "max_steps",
                value: "0".into(),
                why: "expected at least 1",
            });
        }
        let a = &self.actions;
        if !(a.forward_m.is_finite() && a.forward_m > 0.0 && a.forward_m <= 2.0) {
            return Err(EnvError::Config {
                field: "actions.forward_m",
                value: a.forward_m.to_string(),
                why: "metres, expected (0, 2]",
            });
        }
        if !(a.turn_rad.is_finite() && a.turn_rad > 0.0 && a.turn_rad <= std::f32::consts::PI) {
            return Err(EnvError::Config {
                field: "actions.turn_rad",
                value: a.turn_rad.to_string(),
                why: "radians, expected (0, pi]",
            });
        }
        for (field, v) in [
            ("collision_threshold_m", self.collision_threshold_m),
            ("step_m", self.step_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(EnvError::Config {
                    field,
                    value: v.to_string(),
                    why: "metres, expected at least 0",
                });
            }
        }
        Ok(())
    }
}

/// A light observation; images and map layers are read from the
/// environment ([`Env::map`], [`ExploreEnv::depth`], [`ExploreEnv::rgb`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obs {
    /// Agent pose.
    pub pose: AgentPose,
    /// Atomic steps taken in this episode.
    pub step: usize,
    /// Coverage so far.
    pub coverage: Coverage,
}

/// Extra facts about a step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    /// The action taken.
    pub action: Action,
    /// The move hit something (forward moves shorter than the collision
    /// threshold).
    pub collided: bool,
    /// Distance moved, metres.
    pub moved_m: f32,
}

/// Result of one atomic step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// The observation after the step.
    pub obs: Obs,
    /// Increase of the covered fraction of the explorable area.
    pub reward: f64,
    /// The episode ended by itself (never, for exploration).
    pub terminated: bool,
    /// The step budget is used up.
    pub truncated: bool,
    /// Extra facts.
    pub info: StepInfo,
}

/// What an environment offers the macro-actions and policies.
pub trait Env {
    /// What `reset` starts from.
    type Episode;
    /// Starts an episode.
    fn reset(&mut self, episode: &Self::Episode) -> Result<Obs, EnvError>;
    /// Applies one atomic action. After truncation, further steps change
    /// nothing and report `truncated` again.
    fn step(&mut self, action: Action) -> StepResult;
    /// The agent's map.
    fn map(&self) -> &MapState;
    /// The agent's map, for blacklisting goals.
    fn map_mut(&mut self) -> &mut MapState;
    /// The agent's pose.
    fn pose(&self) -> AgentPose;
    /// Atomic steps taken.
    fn steps(&self) -> usize;
    /// Settings.
    fn config(&self) -> &EnvConfig;
    /// Whether the budget is used up.
    fn done(&self) -> bool {
        self.steps() >= self.config().max_steps
    }
}

/// Errors of an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The map configuration is invalid.
    #[error(transparent)]
    Map(#[from] MapError),
    /// The scene cannot be used.
    #[error(transparent)]
    Scene(#[from] sim::SceneError),
    /// A configuration value is out of range.
    #[error("environment config: {field} = {value} ({why})")]
    Config {
        /// The field.
        field: &'static str,
        /// Its value.
        value: String,
        /// What is accepted.
        why: &'static str,
    },
}

impl EnvError {
    /// For a configuration error, the field's dotted key as in a config
    /// file (`env.sensor.hfov_deg`, `env.map.max_range_m`) and what is
    /// wrong with its value; `None` for other errors. Training and
    /// evaluation both name bad fields with it.
    pub fn config_key(&self) -> Option<(String, String)> {
        match self {
            EnvError::Config { field, value, why } => {
                Some((format!("env.{field}"), format!("{value}: {why}")))
            }
            EnvError::Map(MapError::Config { field, why }) => {
                Some((format!("env.map.{field}"), why.clone()))
            }
            _ => None,
        }
    }
}

/// One episode of [`ExploreEnv`]: a loaded scene and a start pose.
#[derive(Clone)]
pub struct Episode {
    /// The scene with its ground truth.
    pub scene: Arc<SceneAsset>,
    /// Start pose.
    pub start: AgentPose,
}

/// Time spent per part of the environment since the last reset, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EnvTimings {
    /// Moving the body (rapier).
    pub physics_s: f64,
    /// Rendering depth for the map (and RGB with it when both images share
    /// the camera).
    pub depth_s: f64,
    /// Rendering RGB.
    pub rgb_s: f64,
    /// Integrating depth, frontier refresh, coverage.
    pub map_s: f64,
}

/// The exploration environment on a simulated scene.
pub struct ExploreEnv {
    timings: EnvTimings,
    cfg: EnvConfig,
    scene: Option<Arc<SceneAsset>>,
    world: Option<World>,
    spec: sim::AgentSpec,
    map: MapState,
    explorable: BitGrid,
    depth_cam: Camera,
    rgb_cam: Camera,
    depth: Frame,
    rgb: Frame,
    steps: usize,
    coverage: Coverage,
    forward_actions: usize,
    path_m: f64,
}

impl ExploreEnv {
    /// An environment for an agent described by `spec`.
    pub fn new(cfg: EnvConfig, spec: sim::AgentSpec) -> Result<ExploreEnv, EnvError> {
        cfg.validate()?;
        let s = &cfg.sensor;
        let cam = |w, h| Camera {
            width: w,
            height: h,
            hfov_rad: s.hfov_deg.to_radians(),
            max_depth_m: s.max_depth_m,
        };
        let map = MapState::new(cfg.map, 0.0, 0.0)?;
        let n = cfg.map.size;
        let (depth_cam, rgb_cam) = (
            cam(s.depth_width, s.depth_height),
            cam(s.rgb_width, s.rgb_height),
        );
        // When one pass renders both images, the depth frame is the RGB one
        // and the RGB frame stays empty (a render would size it).
        let rgb = if s.rgb_every_step && rgb_cam == depth_cam {
            Frame::default()
        } else {
            Frame::new(s.rgb_width, s.rgb_height)
        };
        Ok(ExploreEnv {
            timings: EnvTimings::default(),
            depth_cam,
            rgb_cam,
            depth: Frame::new(s.depth_width, s.depth_height),
            rgb,
            cfg,
            scene: None,
            world: None,
            spec,
            map,
            explorable: BitGrid::new(n, n),
            steps: 0,
            coverage: ZERO_COVERAGE,
            forward_actions: 0,
            path_m: 0.0,
        })
    }

    /// Time per part since the last reset.
    pub fn timings(&self) -> EnvTimings {
        self.timings
    }

    /// The current scene.
    pub fn scene(&self) -> Option<&Arc<SceneAsset>> {
        self.scene.as_ref()
    }

    /// The explorable mask of this episode, in map cells.
    pub fn explorable(&self) -> &BitGrid {
        &self.explorable
    }

    /// The last depth frame (mapping resolution, planar metres). Unless it
    /// doubles as the RGB frame, it is traced only up to the map's range
    /// (`MapConfig::max_range_m`), and pixels with nothing closer read 0.
    pub fn depth(&self) -> &Frame {
        &self.depth
    }

    /// Renders RGB (policy resolution) for the current pose, if not rendered
    /// this step already, and returns it.
    pub fn rgb(&mut self) -> &Frame {
        if !self.cfg.sensor.rgb_every_step {
            self.render_rgb();
        }
        if self.one_pass() {
            &self.depth
        } else {
            &self.rgb
        }
    }

    /// Whether one pass renders both images every step (RGB every step, and
    /// the two cameras alike): the depth frame then holds the RGB too.
    fn one_pass(&self) -> bool {
        self.cfg.sensor.rgb_every_step && self.rgb_cam == self.depth_cam
    }

    /// Coverage so far.
    pub fn coverage(&self) -> Coverage {
        self.coverage
    }

    /// Forward actions taken (the paper's trajectory length).
    pub fn forward_actions(&self) -> usize {
        self.forward_actions
    }

    /// Distance travelled, metres.
    pub fn path_m(&self) -> f64 {
        self.path_m
    }

    /// The current camera pose.
    pub fn camera_pose(&self) -> Option<CameraPose> {
        self.world.as_ref().map(World::camera_pose)
    }

    fn render_rgb(&mut self) {
        let t = Instant::now();
        if let (Some(scene), Some(world)) = (&self.scene, &self.world) {
            let opts = RenderOptions {
                rgb: true,
                parallel: false,
            };
            scene.caster.render(
                &scene.scene,
                &self.rgb_cam,
                &world.camera_pose(),
                opts,
                &mut self.rgb,
            );
        }
        self.timings.rgb_s += t.elapsed().as_secs_f64();
    }

    /// Renders depth at the current pose and integrates it into the map.
    fn sense(&mut self) {
        let (Some(scene), Some(world)) = (&self.scene, &self.world) else {
            return;
        };
        let t = Instant::now();
        let pose = world.camera_pose();
        // One pass serves both images when they share the camera.
        let shared = self.one_pass();
        let opts = RenderOptions {
            rgb: shared,
            parallel: false,
        };
        // The map ignores everything beyond its range (a planar depth past
        // the range is past it horizontally too), so rays stop there unless
        // the frame is also the RGB image.
        let range = self.cfg.map.max_range_m;
        let limited = !shared && self.depth_cam.max_depth_m > range;
        let cam = if limited {
            Camera {
                max_depth_m: range,
                ..self.depth_cam
            }
        } else {
            self.depth_cam
        };
        scene
            .caster
            .render(&scene.scene, &cam, &pose, opts, &mut self.depth);
        let t1 = Instant::now();
        self.timings.depth_s += (t1 - t).as_secs_f64();
        let k: Intrinsics = self.depth_cam.intrinsics();
        // The renderer's 0 is "nothing within the traced depth"; traced to
        // the range (or beyond), such a ray saw free space out to it. The
        // frame and the intrinsics come from one camera, so their sizes
        // agree and the update cannot fail.
        let updated = self.map.integrate_depth_traced(
            &self.depth.depth,
            &k,
            &pose,
            world.floor_y(),
            cam.max_depth_m,
        );
        debug_assert!(updated.is_ok(), "depth frame and intrinsics disagree");
        let p = world.pose();
        self.map.set_agent(p.x, p.z);
        // Shapes match by construction.
        if let Ok(c) = self.map.coverage(&self.explorable) {
            self.coverage = c;
        }
        self.timings.map_s += t1.elapsed().as_secs_f64();
        if self.cfg.sensor.rgb_every_step && !shared {
            self.render_rgb();
        }
    }

    fn obs(&self) -> Obs {
        Obs {
            pose: self.pose(),
            step: self.steps,
            coverage: self.coverage,
        }
    }

    /// Marks the cells just ahead of the agent as blocked after a collision:
    /// an arc of +-30 degrees one cell beyond the body's radius.
    fn mark_collision_ahead(&mut self) {
        let p = self.pose();
        let g = *self.map.geometry();
        let r = self.spec.radius_m + g.cell_m;
        let cells: Vec<(i64, i64)> = [-30f32, -15.0, 0.0, 15.0, 30.0]
            .iter()
            .map(|d| {
                let (dx, dz) = mapping::yaw_forward(p.yaw + d.to_radians());
                g.cell_of(p.x + r * dx, p.z + r * dz)
            })
            .collect();
        self.map.mark_collision(cells);
    }
}

impl Env for ExploreEnv {
    type Episode = Episode;

    fn reset(&mut self, ep: &Episode) -> Result<Obs, EnvError> {
        let same = self
            .scene
            .as_ref()
            .is_some_and(|s| Arc::ptr_eq(s, &ep.scene));
        if !same || self.world.is_none() {
            self.world = Some(World::new(&ep.scene.scene, &self.spec, self.cfg.step_m)?);
            self.scene = Some(ep.scene.clone());
        }
        if let Some(w) = &mut self.world {
            w.reset(ep.start);
        }
        // A scene that fits the configured map (its larger side within
        // it) keeps it, as the results so far were measured; a wider one
        // gets a map that reaches its far walls from the start (up to
        // `map.max_size`), so coverage counts the whole building.
        let b = ep.scene.scene.bounds();
        let side = (b.max.x - b.min.x).max(b.max.z - b.min.z);
        let m = &self.cfg.map;
        let n = if side <= m.size as f32 * m.cell_m {
            m.size
        } else {
            let half = (ep.start.x - b.min.x)
                .max(b.max.x - ep.start.x)
                .max(ep.start.z - b.min.z)
                .max(b.max.z - ep.start.z);
            // A cell of margin beyond the outer walls.
            m.size_for(half + m.cell_m)
        };
        if n != self.map.config().size {
            self.map = MapState::new(
                MapConfig {
                    size: n,
                    ..self.cfg.map
                },
                ep.start.x,
                ep.start.z,
            )?;
        }
        self.map.reset(ep.start.x, ep.start.z);
        let (mask, _) = ep.scene.explorable_in(&ep.start, self.map.geometry());
        self.explorable = mask;
        self.steps = 0;
        self.forward_actions = 0;
        self.path_m = 0.0;
        self.coverage = ZERO_COVERAGE;
        self.timings = EnvTimings::default();
        self.sense();
        Ok(self.obs())
    }

    fn step(&mut self, action: Action) -> StepResult {
        if self.done() || self.world.is_none() {
            return StepResult {
                obs: self.obs(),
                reward: 0.0,
                terminated: false,
                truncated: true,
                info: StepInfo {
                    action,
                    collided: false,
                    moved_m: 0.0,
                },
            };
        }
        let before = self.coverage;
        let t = Instant::now();
        let outcome = match &mut self.world {
            Some(w) => w.act(action, &self.cfg.actions),
            None => sim::MoveOutcome {
                moved_m: 0.0,
                collided: false,
            },
        };
        self.timings.physics_s += t.elapsed().as_secs_f64();
        self.steps += 1;
        let mut collided = false;
        if action == Action::MoveForward {
            self.forward_actions += 1;
            self.path_m += f64::from(outcome.moved_m);
            if outcome.moved_m < self.cfg.collision_threshold_m {
                collided = true;
                self.mark_collision_ahead();
            }
        }
        self.sense();
        StepResult {
            obs: self.obs(),
            reward: self.cfg.reward.of(&self.coverage, &before),
            terminated: false,
            truncated: self.done(),
            info: StepInfo {
                action,
                collided,
                moved_m: outcome.moved_m,
            },
        }
    }

    fn map(&self) -> &MapState {
        &self.map
    }

    fn map_mut(&mut self) -> &mut MapState {
        &mut self.map
    }

    fn pose(&self) -> AgentPose {
        self.world.as_ref().map(World::pose).unwrap_or(AgentPose {
            x: 0.0,
            z: 0.0,
            yaw: 0.0,
        })
    }

    fn steps(&self) -> usize {
        self.steps
    }

    fn config(&self) -> &EnvConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With one pass for both images, no second frame is held; with two
    /// cameras, the RGB frame has the RGB camera's size.
    #[test]
    fn the_rgb_frame_is_held_only_when_it_is_rendered_apart() {
        let spec = sim::AgentSpec::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/agents/agent.urdf"),
        )
        .expect("urdf");
        let one = ExploreEnv::new(
            EnvConfig {
                sensor: SensorConfig::full_256(),
                ..Default::default()
            },
            spec.clone(),
        )
        .expect("env");
        assert!(one.one_pass());
        assert_eq!((one.rgb.depth.len(), one.rgb.rgb.len()), (0, 0));
        let two = ExploreEnv::new(EnvConfig::default(), spec).expect("env");
        assert!(!two.one_pass());
        let s = SensorConfig::default();
        assert_eq!(two.rgb.rgb.len(), 3 * s.rgb_width * s.rgb_height);
    }
}
