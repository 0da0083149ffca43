//! The local controller and progress monitoring.

/// An atomic motion command.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Command {
    /// Move forward one step.
    Forward,
    /// Turn left (counter-clockwise seen from above, +yaw) one turn step.
    TurnLeft,
    /// Turn right (-yaw) one turn step.
    TurnRight,
}

/// Wraps an angle to `(-pi, pi]`.
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let mut a = a % TAU;
    if a > PI {
        a -= TAU;
    } else if a <= -PI {
        a += TAU;
    }
    a
}

/// The local controller: from the agent at floor position `(x, z)` with `yaw`
/// (0 looks along -Z, positive turns left), turn toward `waypoint` when it is
/// more than half a `turn_step` (radians) off the heading, else move forward.
pub fn steer(x: f32, z: f32, yaw: f32, waypoint: (f32, f32), turn_step: f32) -> Command {
    let (dx, dz) = (waypoint.0 - x, waypoint.1 - z);
    if dx == 0.0 && dz == 0.0 {
        return Command::Forward;
    }
    // Heading that looks at the waypoint: forward(yaw) = (-sin yaw, -cos yaw).
    let want = (-dx).atan2(-dz);
    let diff = wrap_angle(want - yaw);
    if diff > 0.5 * turn_step {
        Command::TurnLeft
    } else if diff < -0.5 * turn_step {
        Command::TurnRight
    } else {
        Command::Forward
    }
}

/// Verdict of a [`ProgressMonitor`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    /// Getting closer.
    Moving,
    /// No progress over the monitor's window: give the goal up.
    Stalled,
    /// The goal cannot be reached from the agent's cell.
    Unreachable,
}

/// Detects a goal that makes no progress: the agent's geodesic distance to it
/// has not improved on its best by `min_progress` within `window` observations.
#[derive(Clone, Debug)]
pub struct ProgressMonitor {
    window: u32,
    min_progress: f64,
    best: f64,
    since_best: u32,
}

impl ProgressMonitor {
    /// A monitor that allows `window` steps without `min_progress` gain.
    pub fn new(window: u32, min_progress: f64) -> Self {
        Self {
            window,
            min_progress,
            best: f64::INFINITY,
            since_best: 0,
        }
    }

    /// Forgets the history (a new goal).
    pub fn reset(&mut self) {
        self.best = f64::INFINITY;
        self.since_best = 0;
    }

    /// Records the agent's current distance to the goal (`None` = unreachable).
    pub fn observe(&mut self, distance: Option<f64>) -> Progress {
        let Some(d) = distance.filter(|d| d.is_finite()) else {
            return Progress::Unreachable;
        };
        if d <= self.best - self.min_progress || !self.best.is_finite() {
            self.best = d;
            self.since_best = 0;
            return Progress::Moving;
        }
        self.since_best += 1;
        if self.since_best >= self.window {
            Progress::Stalled
        } else {
            Progress::Moving
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_2;

    const TURN: f32 = 10.0 * std::f32::consts::PI / 180.0;

    #[test]
    fn turns_toward_waypoint() {
        // Facing -Z; a waypoint straight ahead, to the left (-X) and to the right.
        assert_eq!(steer(0.0, 0.0, 0.0, (0.0, -1.0), TURN), Command::Forward);
        assert_eq!(steer(0.0, 0.0, 0.0, (-1.0, 0.0), TURN), Command::TurnLeft);
        assert_eq!(steer(0.0, 0.0, 0.0, (1.0, 0.0), TURN), Command::TurnRight);
        // Just inside half a turn step: forward; just outside: turn.
        let a = 0.4 * TURN;
        assert_eq!(
            steer(0.0, 0.0, 0.0, (-a.sin(), -a.cos()), TURN),
            Command::Forward
        );
        let a = 0.6 * TURN;
        assert_eq!(
            steer(0.0, 0.0, 0.0, (-a.sin(), -a.cos()), TURN),
            Command::TurnLeft
        );
        // Facing -X after a quarter turn left, a waypoint at -X is ahead.
        assert_eq!(
            steer(2.0, 1.0, FRAC_PI_2, (0.0, 1.0), TURN),
            Command::Forward
        );
        // Behind: turn the shorter way (wrap-around).
        assert_eq!(steer(0.0, 0.0, 3.0, (0.1, 1.0), TURN), Command::TurnLeft);
    }

    #[test]
    fn monitor_flags_stalls_and_unreachable() {
        let mut m = ProgressMonitor::new(3, 0.5);
        assert_eq!(m.observe(Some(10.0)), Progress::Moving);
        assert_eq!(m.observe(Some(9.0)), Progress::Moving);
        assert_eq!(m.observe(Some(8.9)), Progress::Moving);
        assert_eq!(m.observe(Some(8.8)), Progress::Moving);
        assert_eq!(m.observe(Some(8.7)), Progress::Stalled);
        assert_eq!(m.observe(None), Progress::Unreachable);
        m.reset();
        assert_eq!(m.observe(Some(100.0)), Progress::Moving);
    }
}
