//! The agent's body and camera mount, read from a URDF (`data/agents/`).
//!
//! Layered like rapier's URDF loader: [`AgentSpec::from_file`] reads the file,
//! [`AgentSpec::from_urdf_str`] parses, [`AgentSpec::from_robot`] interprets a
//! parsed robot, so the pure part is testable without files. URDF frames are
//! Z up; heights below are along URDF +Z, which is world +Y.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use glam::{DMat3, DVec3};

/// Body and sensor mount of the agent.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentSpec {
    /// Robot name from the URDF.
    pub name: String,
    /// Radius of the body cylinder, metres.
    pub radius_m: f32,
    /// Height of the top of the body above the floor, metres.
    pub height_m: f32,
    /// Height of the camera centre above the floor, metres.
    pub camera_height_m: f32,
}

/// What can go wrong reading an agent description.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The file cannot be read.
    #[error("{}: cannot read agent description", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The URDF does not parse.
    #[error("{origin}: broken URDF: {why}")]
    Parse {
        /// File or source name.
        origin: String,
        /// The parser's message.
        why: String,
    },
    /// No link has a cylinder collision shape.
    #[error("{origin}: no link has a <collision> <cylinder> for the body")]
    NoBody {
        /// File or source name.
        origin: String,
    },
    /// No camera link.
    #[error("{origin}: no link named `camera_link` (or containing `camera`) for the camera mount")]
    NoCamera {
        /// File or source name.
        origin: String,
    },
    /// A number is out of range.
    #[error("{origin}: {field} = {value} is out of range ({why})")]
    BadValue {
        /// File or source name.
        origin: String,
        /// The element and attribute.
        field: String,
        /// The value.
        value: f64,
        /// The accepted range.
        why: &'static str,
    },
    /// The joints do not form a tree.
    #[error("{origin}: joints form a cycle through link `{link}`")]
    Cycle {
        /// File or source name.
        origin: String,
        /// A link on the cycle.
        link: String,
    },
}

impl AgentSpec {
    /// Reads a URDF file.
    pub fn from_file(path: &Path) -> Result<Self, AgentError> {
        let text = std::fs::read_to_string(path).map_err(|source| AgentError::Io {
            path: path.into(),
            source,
        })?;
        Self::from_urdf_str(&text, &path.display().to_string())
    }

    /// Parses URDF text; `origin` names it in errors.
    pub fn from_urdf_str(text: &str, origin: &str) -> Result<Self, AgentError> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| AgentError::Parse {
            origin: origin.into(),
            why: e.to_string(),
        })?;
        Self::from_robot(&robot, origin)
    }

    /// Interprets a parsed robot: the body is the first link with a collision
    /// cylinder (its axis along the link's Z), the camera is `camera_link` (or
    /// the first link whose name contains `camera`); heights are taken in the
    /// root link's frame, whose origin is on the floor.
    pub fn from_robot(robot: &urdf_rs::Robot, origin: &str) -> Result<Self, AgentError> {
        let err_origin = || origin.to_string();
        // child link -> (parent link, joint origin)
        let parents: HashMap<&str, (&str, &urdf_rs::Pose)> = robot
            .joints
            .iter()
            .map(|j| (j.child.link.as_str(), (j.parent.link.as_str(), &j.origin)))
            .collect();
        let to_root = |link: &str| -> Result<(DMat3, DVec3), AgentError> {
            let (mut rot, mut pos) = (DMat3::IDENTITY, DVec3::ZERO);
            let mut cur = link;
            for _ in 0..=robot.joints.len() {
                let Some((parent, pose)) = parents.get(cur) else {
                    return Ok((rot, pos));
                };
                let (r, t) = pose_transform(pose);
                // parent_T_child * (accumulated child_T_link)
                pos = r * pos + t;
                rot = r * rot;
                cur = parent;
            }
            Err(AgentError::Cycle {
                origin: err_origin(),
                link: link.into(),
            })
        };
        let check = |field: String, v: f64, why: &'static str, ok: bool| {
            if ok && v.is_finite() {
                Ok(v)
            } else {
                Err(AgentError::BadValue {
                    origin: err_origin(),
                    field,
                    value: v,
                    why,
                })
            }
        };
        let mut body = None;
        'links: for link in &robot.links {
            for col in &link.collision {
                if let urdf_rs::Geometry::Cylinder { radius, length } = col.geometry {
                    body = Some((link, col, radius, length));
                    break 'links;
                }
            }
        }
        let (link, col, radius, length) = body.ok_or_else(|| AgentError::NoBody {
            origin: err_origin(),
        })?;
        let radius = check(
            format!("link `{}` cylinder radius", link.name),
            radius,
            "a positive length in metres",
            radius > 0.0,
        )?;
        let length = check(
            format!("link `{}` cylinder length", link.name),
            length,
            "a positive length in metres",
            length > 0.0,
        )?;
        let (lrot, lpos) = to_root(&link.name)?;
        let (crot, cpos) = pose_transform(&col.origin);
        let centre = lpos + lrot * cpos;
        let axis = (lrot * crot) * DVec3::Z;
        let top = centre.z
            + 0.5 * length * axis.z.abs()
            + radius * (1.0 - axis.z * axis.z).max(0.0).sqrt();
        let camera = robot
            .links
            .iter()
            .find(|l| l.name == "camera_link")
            .or_else(|| robot.links.iter().find(|l| l.name.contains("camera")))
            .ok_or_else(|| AgentError::NoCamera {
                origin: err_origin(),
            })?;
        let (_, cam) = to_root(&camera.name)?;
        let cam_h = check(
            format!("link `{}` height", camera.name),
            cam.z,
            "above the floor",
            cam.z > 0.0,
        )?;
        let top = check(
            format!("link `{}` body top", link.name),
            top,
            "above the floor",
            top > 0.0,
        )?;
        Ok(Self {
            name: robot.name.clone(),
            radius_m: radius as f32,
            height_m: top as f32,
            camera_height_m: cam_h as f32,
        })
    }
}

/// Rotation (URDF fixed-axis roll-pitch-yaw: `Rz(yaw) Ry(pitch) Rx(roll)`) and
/// translation of a URDF pose.
fn pose_transform(p: &urdf_rs::Pose) -> (DMat3, DVec3) {
    let [r, pi, y] = p.rpy.0;
    let rot = DMat3::from_rotation_z(y) * DMat3::from_rotation_y(pi) * DMat3::from_rotation_x(r);
    (rot, DVec3::from_array(p.xyz.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    const BUNDLED: &str = include_str!("../../../data/agents/agent.urdf");

    #[test]
    fn bundled_agent_has_the_reference_dimensions() {
        let a = AgentSpec::from_urdf_str(BUNDLED, "agent.urdf").expect("bundled URDF");
        assert_eq!(a.name, "explorer");
        assert!((a.radius_m - 0.18).abs() < 1e-6);
        assert!((a.height_m - 1.5).abs() < 1e-6);
        assert!((a.camera_height_m - 1.25).abs() < 1e-6);
    }

    #[test]
    fn joint_chains_compose() {
        // Camera on a mast that is itself raised and tilted: heights add, and a
        // pitched mast lowers what sits on it.
        let urdf = r#"<robot name="r">
          <link name="base"><collision><origin xyz="0 0 0.4"/><geometry><cylinder radius="0.2" length="0.8"/></geometry></collision></link>
          <link name="mast"/><link name="camera_link"/>
          <joint name="a" type="fixed"><parent link="base"/><child link="mast"/><origin xyz="0 0 0.5" rpy="0 1.5707963267948966 0"/></joint>
          <joint name="b" type="fixed"><parent link="mast"/><child link="camera_link"/><origin xyz="-0.3 0 0"/></joint>
        </robot>"#;
        let a = AgentSpec::from_urdf_str(urdf, "mast.urdf").expect("parse");
        // Pitch +90 degrees maps the mast's -X onto +Z: 0.5 + 0.3.
        assert!(
            (a.camera_height_m - 0.8).abs() < 1e-6,
            "{}",
            a.camera_height_m
        );
        assert!((a.height_m - 0.8).abs() < 1e-6);
    }

    #[test]
    fn broken_descriptions_are_typed_errors() {
        let e = AgentSpec::from_urdf_str("<robot name='x'><link name='a'>", "cut.urdf")
            .expect_err("truncated");
        assert!(
            matches!(e, AgentError::Parse { .. }) && e.to_string().contains("cut.urdf"),
            "{e}"
        );
        let no_body = "<robot name='x'><link name='camera_link'/></robot>";
        assert!(matches!(
            AgentSpec::from_urdf_str(no_body, "b.urdf"),
            Err(AgentError::NoBody { .. })
        ));
        let no_cam = "<robot name='x'><link name='b'><collision><geometry><cylinder radius='0.2' length='1'/></geometry></collision></link></robot>";
        assert!(matches!(
            AgentSpec::from_urdf_str(no_cam, "c.urdf"),
            Err(AgentError::NoCamera { .. })
        ));
        let bad = "<robot name='x'><link name='b'><collision><geometry><cylinder radius='-0.2' length='1'/></geometry></collision></link><link name='camera_link'/>
                   <joint name='j' type='fixed'><parent link='b'/><child link='camera_link'/><origin xyz='0 0 1'/></joint></robot>";
        let e = AgentSpec::from_urdf_str(bad, "d.urdf").expect_err("negative radius");
        assert!(e.to_string().contains("radius"), "{e}");
        let e = AgentSpec::from_file(Path::new("/nonexistent/agent.urdf")).expect_err("missing");
        assert!(e.to_string().contains("/nonexistent/agent.urdf"), "{e}");
    }
}
