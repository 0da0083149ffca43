//! Steepest descent on a distance field, from the agent towards the goal.

use crate::DistanceField;

/// The result of a descent.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Descent {
    /// Cells visited, starting cell first.
    pub path: Vec<(usize, usize)>,
    /// Length of the path, cells (diagonal steps count sqrt 2).
    pub length: f64,
    /// Whether the path ends on a goal cell (value 0).
    pub reached_goal: bool,
}

impl Descent {
    /// The last cell of the path: the short-term waypoint.
    pub fn waypoint(&self) -> Option<(usize, usize)> {
        self.path.last().copied()
    }
}

/// Follows the steepest descent of `field` over the 8-neighbourhood from
/// `start`, for at most `max_length` cells of path, and returns the path. Each
/// step moves to the neighbour with the largest decrease per unit length
/// (diagonals only when both adjacent side cells are finite, so the path never
/// cuts an obstacle corner); it stops at a goal (value 0), at a local minimum, or
/// when the length is used up. An unreachable start gives the start alone.
pub fn descend(field: &DistanceField, start: (usize, usize), max_length: f64, out: &mut Descent) {
    out.path.clear();
    out.length = 0.0;
    out.reached_goal = false;
    let (mut r, mut c) = (start.0 as i64, start.1 as i64);
    let mut cur = field.at(r, c);
    if !cur.is_finite() {
        out.path.push(start);
        return;
    }
    out.path.push(start);
    const DIAG: f64 = std::f64::consts::SQRT_2;
    let steps: [(i64, i64, f64); 8] = [
        (-1, 0, 1.0),
        (1, 0, 1.0),
        (0, -1, 1.0),
        (0, 1, 1.0),
        (-1, -1, DIAG),
        (-1, 1, DIAG),
        (1, -1, DIAG),
        (1, 1, DIAG),
    ];
    while cur > 0.0 && out.length < max_length {
        let mut best: Option<(i64, i64, f64, f64)> = None;
        for &(dr, dc, len) in &steps {
            let v = field.at(r + dr, c + dc);
            if !v.is_finite() {
                continue;
            }
            if dr != 0
                && dc != 0
                && !(field.at(r + dr, c).is_finite() && field.at(r, c + dc).is_finite())
            {
                continue;
            }
            let slope = (cur - v) / len;
            if slope > 0.0 && best.is_none_or(|b| slope > b.2) {
                best = Some((dr, dc, slope, len));
            }
        }
        let Some((dr, dc, _, len)) = best else { break };
        r += dr;
        c += dc;
        cur = field.at(r, c);
        out.length += len;
        out.path.push((r as usize, c as usize));
    }
    out.reached_goal = cur == 0.0;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Fmm, Mask, SolveOptions};

    #[test]
    fn descends_around_a_wall_to_the_goal() {
        let (rows, cols) = (30, 30);
        let mut free = vec![true; rows * cols];
        // A wall across row 15 with a gap at the right.
        for c in 0..25 {
            free[15 * cols + c] = false;
        }
        let mask = Mask::new(rows, cols, &free).expect("shape");
        let mut field = DistanceField::new();
        Fmm::new()
            .distance(&mask, &[(25, 5)], &SolveOptions::default(), &mut field)
            .expect("solve");
        let mut d = Descent::default();
        descend(&field, (5, 5), 1e9, &mut d);
        assert!(d.reached_goal);
        assert_eq!(d.waypoint(), Some((25, 5)));
        // The path goes through the gap and never touches the wall.
        assert!(d.path.iter().all(|&(r, c)| free[r * cols + c]));
        assert!(d.path.iter().any(|&(r, c)| r == 15 && c >= 25));
        // Its length is close to the geodesic distance.
        let geo = field.get(5, 5).expect("reachable");
        assert!(
            d.length >= geo * 0.95 && d.length <= geo * 1.15,
            "path {} vs field {geo}",
            d.length
        );
    }

    #[test]
    fn lookahead_limits_the_path() {
        let (rows, cols) = (10, 40);
        let free = vec![true; rows * cols];
        let mask = Mask::new(rows, cols, &free).expect("shape");
        let mut field = DistanceField::new();
        Fmm::new()
            .distance(&mask, &[(5, 39)], &SolveOptions::default(), &mut field)
            .expect("solve");
        let mut d = Descent::default();
        descend(&field, (5, 0), 10.0, &mut d);
        assert!(!d.reached_goal);
        assert_eq!(d.waypoint(), Some((5, 10)));
    }
}
