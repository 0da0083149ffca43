//! The agent's body in a rapier world: a kinematic cylinder (from the URDF)
//! moved by the atomic actions with rapier's character controller, which
//! stops at walls and slides along them.

use std::f32::consts::TAU;

use glam::Vec3;
use mapping::{yaw_forward, CameraPose};
use rapier3d::control::{CharacterLength, KinematicCharacterController};
use rapier3d::prelude::*;

use crate::agent_spec::AgentSpec;
use crate::scene::{Scene, SceneError};

/// The atomic actions (Habitat's and Active Neural SLAM's).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Action {
    /// Move forward by [`ActionConfig::forward_m`].
    MoveForward,
    /// Turn left (counter-clockwise seen from above) by [`ActionConfig::turn_rad`].
    TurnLeft,
    /// Turn right by [`ActionConfig::turn_rad`].
    TurnRight,
}

/// Sizes of the atomic actions.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionConfig {
    /// Forward step, metres.
    pub forward_m: f32,
    /// Turn step, radians.
    pub turn_rad: f32,
}

impl Default for ActionConfig {
    /// 0.25 m and 10 degrees.
    fn default() -> Self {
        ActionConfig {
            forward_m: 0.25,
            turn_rad: 10f32.to_radians(),
        }
    }
}

/// Agent pose on the floor.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgentPose {
    /// World x, metres.
    pub x: f32,
    /// World z, metres.
    pub z: f32,
    /// Heading, radians: 0 looks along -Z, positive turns left; kept in `[0, 2 pi)`.
    pub yaw: f32,
}

/// What a move did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MoveOutcome {
    /// Distance actually travelled, metres.
    pub moved_m: f32,
    /// The move touched an obstacle and was shortened or deflected.
    pub collided: bool,
}

/// The physics world: the scene as a static triangle-mesh collider and the
/// agent as a kinematic cylinder.
pub struct World {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    agent: RigidBodyHandle,
    shape: Cylinder,
    controller: KinematicCharacterController,
    spec: AgentSpec,
    floor_y: f32,
    /// Lift of the cylinder's bottom above the floor, metres.
    step_m: f32,
    pose: AgentPose,
}

impl World {
    /// Builds the world for `scene` with the agent body of `spec`; the
    /// cylinder's bottom clears the floor by `step_m` (obstacles lower than
    /// that are stepped over).
    pub fn new(scene: &Scene, spec: &AgentSpec, step_m: f32) -> Result<World, SceneError> {
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let mut broad_phase = BroadPhaseBvh::new();
        let params = IntegrationParameters::default();
        let mesh = ColliderBuilder::trimesh(scene.vertices().to_vec(), scene.triangles().to_vec())
            .map_err(|e| {
                SceneError::parse(
                    std::path::Path::new(scene.name()),
                    format!("collision mesh: {e}"),
                )
            })?
            .build();
        let h = colliders.insert(mesh);
        let aabb = colliders[h].compute_aabb();
        broad_phase.set_aabb(&params, h, aabb);
        let half = 0.5 * (spec.height_m - step_m).max(0.05);
        let agent = bodies.insert(RigidBodyBuilder::kinematic_position_based().build());
        let shape = Cylinder::new(half, spec.radius_m);
        let ch = colliders.insert_with_parent(
            ColliderBuilder::cylinder(half, spec.radius_m).build(),
            agent,
            &mut bodies,
        );
        let aabb = colliders[ch].compute_aabb();
        broad_phase.set_aabb(&params, ch, aabb);
        let controller = KinematicCharacterController {
            up: Vector::Y,
            offset: CharacterLength::Absolute(0.005),
            slide: true,
            autostep: None,
            snap_to_ground: None,
            ..Default::default()
        };
        let mut world = World {
            bodies,
            colliders,
            broad_phase,
            narrow_phase: NarrowPhase::new(),
            agent,
            shape,
            controller,
            spec: spec.clone(),
            floor_y: scene.floor_y(),
            step_m,
            pose: AgentPose {
                x: 0.0,
                z: 0.0,
                yaw: 0.0,
            },
        };
        world.place(world.pose);
        Ok(world)
    }

    fn body_pose(&self, p: &AgentPose) -> Pose {
        let half = self.shape.half_height;
        Pose::from_translation(Vec3::new(p.x, self.floor_y + self.step_m + half, p.z))
    }

    fn place(&mut self, p: AgentPose) {
        let pose = self.body_pose(&p);
        self.bodies[self.agent].set_position(pose, false);
        self.pose = p;
    }

    /// Teleports the agent (episode start).
    pub fn reset(&mut self, pose: AgentPose) {
        let yaw = pose.yaw.rem_euclid(TAU);
        self.place(AgentPose { yaw, ..pose });
    }

    /// Current pose.
    pub fn pose(&self) -> AgentPose {
        self.pose
    }

    /// Floor height, metres.
    pub fn floor_y(&self) -> f32 {
        self.floor_y
    }

    /// The agent description.
    pub fn spec(&self) -> &AgentSpec {
        &self.spec
    }

    /// The camera's pose (level, at the URDF's camera height).
    pub fn camera_pose(&self) -> CameraPose {
        let p = self.pose;
        CameraPose::from_yaw(
            Vec3::new(p.x, self.floor_y + self.spec.camera_height_m, p.z),
            p.yaw,
        )
    }

    /// Whether the body overlaps the scene at `pose` (a bad start).
    pub fn collides_at(&self, pose: AgentPose) -> bool {
        let qp = self.broad_phase.as_query_pipeline(
            self.narrow_phase.query_dispatcher(),
            &self.bodies,
            &self.colliders,
            QueryFilter::default().exclude_rigid_body(self.agent),
        );
        let hit = qp
            .intersect_shape(self.body_pose(&pose), &self.shape)
            .next()
            .is_some();
        hit
    }

    /// Applies one atomic action.
    pub fn act(&mut self, action: Action, cfg: &ActionConfig) -> MoveOutcome {
        match action {
            Action::TurnLeft | Action::TurnRight => {
                let s = if action == Action::TurnLeft {
                    1.0
                } else {
                    -1.0
                };
                self.pose.yaw = (self.pose.yaw + s * cfg.turn_rad).rem_euclid(TAU);
                MoveOutcome {
                    moved_m: 0.0,
                    collided: false,
                }
            }
            Action::MoveForward => self.translate(cfg.forward_m),
        }
    }

    fn translate(&mut self, dist: f32) -> MoveOutcome {
        let (dx, dz) = yaw_forward(self.pose.yaw);
        let desired = Vec3::new(dx * dist, 0.0, dz * dist);
        let start = self.body_pose(&self.pose);
        let mut collided = false;
        let moved = {
            let qp = self.broad_phase.as_query_pipeline(
                self.narrow_phase.query_dispatcher(),
                &self.bodies,
                &self.colliders,
                QueryFilter::default().exclude_rigid_body(self.agent),
            );
            self.controller
                .move_shape(1.0, &qp, &self.shape, &start, desired, |_| collided = true)
                .translation
        };
        let horizontal = Vec3::new(moved.x, 0.0, moved.z);
        let moved_m = horizontal.length();
        collided |= (horizontal - desired).length() > 1e-3;
        let p = AgentPose {
            x: self.pose.x + horizontal.x,
            z: self.pose.z + horizontal.z,
            yaw: self.pose.yaw,
        };
        self.place(p);
        MoveOutcome { moved_m, collided }
    }
}
