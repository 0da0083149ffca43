//! A physics-free environment for unit tests: a known grid of walls, an
//! agent that moves a cell-exact 0.25 m unless the disk it would occupy
//! touches a wall, and a sensor that explores every cell within range and
//! line of sight. It exercises the macro layer and the agents without a
//! renderer or rapier.

use mapping::{BitGrid, Coverage, Layer, MapConfig, MapState};
use sim::{Action, AgentPose};

use crate::env::{Env, EnvConfig, EnvError, Obs, StepInfo, StepResult};

/// Ground truth of a [`FakeEnv`]: walls in map cells.
#[derive(Clone, Debug)]
pub struct FakeWorld {
    /// Rows and columns (the map's size).
    pub size: usize,
    /// Row-major walls.
    pub walls: Vec<bool>,
}

impl FakeWorld {
    /// A rectangular room of `rows x cols` free cells centred in a map of
    /// `size`, with walls around it and, if `inner_wall`, a wall across the
    /// middle with a door of `door` cells.
    pub fn room(size: usize, rows: usize, cols: usize, inner_wall: bool, door: usize) -> FakeWorld {
        let mut walls = vec![true; size * size];
        let (r0, c0) = ((size - rows) / 2, (size - cols) / 2);
        for r in r0..r0 + rows {
            for c in c0..c0 + cols {
                walls[r * size + c] = false;
            }
        }
        if inner_wall {
            let mid = c0 + cols / 2;
            for r in r0..r0 + rows {
                let in_door = r >= r0 + (rows - door) / 2 && r < r0 + (rows + door) / 2;
                if !in_door {
                    walls[r * size + mid] = true;
                }
            }
        }
        FakeWorld { size, walls }
    }
}

/// The fake environment.
pub struct FakeEnv {
    cfg: EnvConfig,
    world: FakeWorld,
    map: MapState,
    explorable: BitGrid,
    pose: AgentPose,
    steps: usize,
    coverage: Coverage,
    /// Sensor range, cells.
    pub range_cells: f32,
    /// Agent radius, cells.
    pub radius_cells: f32,
}

impl FakeEnv {
    /// A fake environment over `world` (its size becomes the map size).
    pub fn new(mut cfg: EnvConfig, world: FakeWorld) -> Result<FakeEnv, EnvError> {
        cfg.map = MapConfig {
            size: world.size,
            ..cfg.map
        };
        let map = MapState::new(cfg.map, 0.0, 0.0)?;
        let n = world.size;
        Ok(FakeEnv {
            cfg,
            world,
            map,
            explorable: BitGrid::new(n, n),
            pose: AgentPose {
                x: 0.0,
                z: 0.0,
                yaw: 0.0,
            },
            steps: 0,
            coverage: Coverage::ZERO,
            range_cells: 50.0,
            radius_cells: 3.0,
        })
    }

    /// The explorable mask of the episode.
    pub fn explorable(&self) -> &BitGrid {
        &self.explorable
    }

    fn wall(&self, r: i64, c: i64) -> bool {
        let n = self.world.size as i64;
        r < 0 || c < 0 || r >= n || c >= n || self.world.walls[(r * n + c) as usize]
    }

    fn free_disk(&self, x: f32, z: f32) -> bool {
        let g = self.map.geometry();
        let (r, c) = g.cell_of(x, z);
        let k = self.radius_cells.ceil() as i64;
        (-k..=k).all(|dr| {
            (-k..=k).all(|dc| {
                (dr * dr + dc * dc) as f32 > self.radius_cells * self.radius_cells
                    || !self.wall(r + dr, c + dc)
            })
        })
    }

    fn sense(&mut self) {
        let g = *self.map.geometry();
        let (r0, c0) = g.cell_of(self.pose.x, self.pose.z);
        let k = self.range_cells as i64;
        let mut seen = Vec::new();
        for dr in -k..=k {
            for dc in -k..=k {
                if (dr * dr + dc * dc) as f32 > self.range_cells * self.range_cells {
                    continue;
                }
                // Line of sight: march toward the cell, stop at the first wall.
                let steps = dr.abs().max(dc.abs()).max(1);
                let mut visible = true;
                for s in 1..steps {
                    let (r, c) = (r0 + dr * s / steps, c0 + dc * s / steps);
                    if self.wall(r, c) {
                        visible = false;
                        break;
                    }
                }
                if visible {
                    seen.push((r0 + dr, c0 + dc));
                }
            }
        }
        for (r, c) in seen {
            if !g.contains(r, c) {
                continue;
            }
            let (ru, cu) = (r as usize, c as usize);
            self.map.layer_mut(Layer::Explored).set(ru, cu);
            if self.wall(r, c) {
                self.map.layer_mut(Layer::Occupancy).set(ru, cu);
            }
        }
        self.map.update_frontier();
        self.map.set_agent(self.pose.x, self.pose.z);
        if let Ok(c) = self.map.coverage(&self.explorable) {
            self.coverage = c;
        }
    }

    fn obs(&self) -> Obs {
        Obs {
            pose: self.pose,
            step: self.steps,
            coverage: self.coverage,
        }
    }
}

impl Env for FakeEnv {
    type Episode = AgentPose;

    fn reset(&mut self, start: &AgentPose) -> Result<Obs, EnvError> {
        self.pose = *start;
        // The map is centred on the grid, not on the start, so that map
        // cells are world cells.
        let g = *self.map.geometry();
        let half = (g.rows / 2) as f32 * g.cell_m + 0.5 * g.cell_m;
        self.map.reset(g.origin_x + half, g.origin_z + half);
        // Explorable: free cells 4-connected to the start.
        let n = self.world.size;
        self.explorable = BitGrid::new(n, n);
        let (r, c) = self.map.geometry().cell_of(start.x, start.z);
        let mut stack = vec![(r, c)];
        while let Some((r, c)) = stack.pop() {
            if self.wall(r, c) || self.explorable.get(r as usize, c as usize) {
                continue;
            }
            self.explorable.set(r as usize, c as usize);
            stack.extend([(r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)]);
        }
        self.steps = 0;
        self.sense();
        Ok(self.obs())
    }

    fn step(&mut self, action: Action) -> StepResult {
        if self.done() {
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
        let a = self.cfg.actions;
        let mut moved = 0.0;
        let mut collided = false;
        match action {
            Action::TurnLeft => {
                self.pose.yaw = (self.pose.yaw + a.turn_rad).rem_euclid(std::f32::consts::TAU)
            }
            Action::TurnRight => {
                self.pose.yaw = (self.pose.yaw - a.turn_rad).rem_euclid(std::f32::consts::TAU)
            }
            Action::MoveForward => {
                let (dx, dz) = mapping::yaw_forward(self.pose.yaw);
                let (x, z) = (
                    self.pose.x + dx * a.forward_m,
                    self.pose.z + dz * a.forward_m,
                );
                if self.free_disk(x, z) {
                    self.pose.x = x;
                    self.pose.z = z;
                    moved = a.forward_m;
                } else {
                    collided = true;
                    let g = *self.map.geometry();
                    let r = (self.radius_cells + 1.0) * g.cell_m;
                    let cell = g.cell_of(self.pose.x + dx * r, self.pose.z + dz * r);
                    self.map.mark_collision([cell]);
                }
            }
        }
        self.steps += 1;
        self.sense();
        StepResult {
            obs: self.obs(),
            reward: self.cfg.reward.of(&self.coverage, &before),
            terminated: false,
            truncated: self.done(),
            info: StepInfo {
                action,
                collided,
                moved_m: moved,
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
        self.pose
    }

    fn steps(&self) -> usize {
        self.steps
    }

    fn config(&self) -> &EnvConfig {
        &self.cfg
    }
}

/// How a record names an episode on the fake environment: dataset `fake`,
/// start index 0.
pub fn episode_info<'a>(
    method: &'a str,
    scene: &'a str,
    start: AgentPose,
    explorable_m2: f64,
    seed: u64,
) -> crate::episode::EpisodeInfo<'a> {
    crate::episode::EpisodeInfo {
        method,
        dataset: "fake",
        scene,
        index: 0,
        seed,
        start,
        explorable_m2,
    }
}
