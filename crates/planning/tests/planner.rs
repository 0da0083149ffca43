//! The planner's solve window is an optimisation only: it must not change
//! whether a goal is reachable.

use planning::{Planner, PlannerConfig};

/// A 60 x 60 grid with a wall across column 30 from row 0 to row 54: the
/// only way from the left half to the right half passes below row 54.
fn walled() -> (Vec<bool>, usize, usize) {
    let (rows, cols) = (60, 60);
    let mut blocked = vec![false; rows * cols];
    for r in 0..55 {
        blocked[r * cols + 30] = true;
    }
    (blocked, rows, cols)
}

#[test]
fn windowed_plan_finds_a_detour_that_leaves_the_window() {
    let (blocked, rows, cols) = walled();
    let (agent, goal) = ((10, 20), (10, 40));
    let base = PlannerConfig {
        agent_radius_cells: 1.0,
        ..PlannerConfig::default()
    };
    let mut full = Planner::new(base);
    let want = full.plan(&blocked, rows, cols, agent, goal).expect("plan");
    let d_full = want.distance.expect("reachable round the wall's end");
    // The detour goes down to row ~56 and back: far longer than the
    // straight 20 cells, and far outside a 5-cell window round the two.
    assert!(d_full > 80.0, "detour length {d_full}");
    let mut windowed = Planner::new(PlannerConfig {
        window_margin: Some(5),
        ..base
    });
    let got = windowed
        .plan(&blocked, rows, cols, agent, goal)
        .expect("plan");
    let d = got
        .distance
        .expect("the window must not make the goal unreachable");
    assert!((d - d_full).abs() < 1e-9, "windowed {d} vs full {d_full}");
    assert_eq!(got.waypoint, want.waypoint);
}

#[test]
fn windowed_plan_still_reports_a_truly_unreachable_goal() {
    let (mut blocked, rows, cols) = walled();
    for r in 55..rows {
        blocked[r * cols + 30] = true;
    }
    let mut windowed = Planner::new(PlannerConfig {
        window_margin: Some(5),
        agent_radius_cells: 1.0,
        ..PlannerConfig::default()
    });
    let got = windowed
        .plan(&blocked, rows, cols, (10, 20), (10, 40))
        .expect("plan");
    assert_eq!(got.distance, None);
    assert_eq!(got.waypoint, None);
}
