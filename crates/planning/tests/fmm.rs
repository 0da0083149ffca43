//! Fast marching: closed-form cases, windows, early stops, travel time and
//! errors. (Agreement with scikit-fmm on real grids is in `tests/`.)

use planning::{
    dilate_disk, DilateScratch, DistanceField, Fmm, Mask, Order, PlanError, Planner, PlannerConfig,
    SolveOptions, Stop, Window,
};

fn open_grid(rows: usize, cols: usize) -> Vec<bool> {
    vec![true; rows * cols]
}

/// Blocks the outline of the square with corners `(lo, lo)` and `(hi, hi)`.
fn square_wall(free: &mut [bool], cols: usize, lo: usize, hi: usize) {
    for i in lo..=hi {
        free[lo * cols + i] = false;
        free[hi * cols + i] = false;
        free[i * cols + lo] = false;
        free[i * cols + hi] = false;
    }
}

fn solve(
    free: &[bool],
    rows: usize,
    cols: usize,
    goals: &[(usize, usize)],
    opts: SolveOptions,
) -> DistanceField {
    let mut f = DistanceField::new();
    Fmm::new()
        .distance(
            &Mask::new(rows, cols, free).expect("shape"),
            goals,
            &opts,
            &mut f,
        )
        .expect("solve");
    f
}

#[test]
fn straight_lines_are_exact() {
    // Along a row or column from the goal, both orders give exactly |k| cells.
    let (rows, cols) = (41, 41);
    let free = open_grid(rows, cols);
    for order in [Order::First, Order::Second] {
        let f = solve(
            &free,
            rows,
            cols,
            &[(20, 20)],
            SolveOptions {
                order,
                ..Default::default()
            },
        );
        for k in 0..=20usize {
            assert!(
                (f.get(20, 20 + k).expect("reachable") - k as f64).abs() < 1e-12,
                "{order:?} k={k}"
            );
            assert!(
                (f.get(20 - k, 20).expect("reachable") - k as f64).abs() < 1e-12,
                "{order:?} k={k}"
            );
        }
    }
}

#[test]
fn second_order_is_closer_to_euclidean() {
    let (rows, cols) = (101, 101);
    let free = open_grid(rows, cols);
    let err = |order| {
        let f = solve(
            &free,
            rows,
            cols,
            &[(50, 50)],
            SolveOptions {
                order,
                ..Default::default()
            },
        );
        let mut worst: f64 = 0.0;
        for r in 0..rows {
            for c in 0..cols {
                let e = ((r as f64 - 50.0).powi(2) + (c as f64 - 50.0).powi(2)).sqrt();
                worst = worst.max((f.get(r, c).expect("reachable") - e).abs());
            }
        }
        worst
    };
    let (e1, e2) = (err(Order::First), err(Order::Second));
    assert!(e2 < e1, "second order {e2} vs first {e1}");
    assert!(e1 < 4.0 && e2 < 1.5, "errors {e1} {e2}");
}

#[test]
fn dx_scales_distances() {
    let (rows, cols) = (30, 30);
    let free = open_grid(rows, cols);
    let a = solve(&free, rows, cols, &[(3, 4)], SolveOptions::default());
    let b = solve(
        &free,
        rows,
        cols,
        &[(3, 4)],
        SolveOptions {
            dx: 0.05,
            ..Default::default()
        },
    );
    for (x, y) in a.data().iter().zip(b.data()) {
        assert!((x * 0.05 - y).abs() < 1e-9);
    }
}

#[test]
fn walls_block_and_enclosures_are_unreachable() {
    let (rows, cols) = (20, 20);
    let mut free = open_grid(rows, cols);
    // A closed box around (5, 5)..(8, 8).
    square_wall(&mut free, cols, 4, 9);
    let f = solve(&free, rows, cols, &[(15, 15)], SolveOptions::default());
    assert_eq!(f.get(6, 6), None, "inside the closed box");
    assert_eq!(f.get(4, 4), None, "obstacle");
    assert!(f.get(2, 2).is_some());
    // Going around a wall is longer than the straight line.
    let mut free = open_grid(rows, cols);
    for c in 0..15 {
        free[10 * cols + c] = false;
    }
    let f = solve(&free, rows, cols, &[(15, 2)], SolveOptions::default());
    assert!(f.get(5, 2).expect("reachable") > 20.0);
}

#[test]
fn several_goals_take_the_nearest() {
    let (rows, cols) = (10, 50);
    let free = open_grid(rows, cols);
    let f = solve(
        &free,
        rows,
        cols,
        &[(5, 0), (5, 49)],
        SolveOptions::default(),
    );
    assert!((f.get(5, 10).expect("r") - 10.0).abs() < 1e-12);
    assert!((f.get(5, 40).expect("r") - 9.0).abs() < 1e-12);
}

#[test]
fn window_matches_full_solve_inside_when_walls_enclose_it() {
    // With the window's border cells being obstacles anyway, a windowed solve
    // equals the full solve inside the window and is unreachable outside.
    let (rows, cols) = (60, 60);
    let mut free = open_grid(rows, cols);
    square_wall(&mut free, cols, 10, 40);
    let full = solve(&free, rows, cols, &[(20, 20)], SolveOptions::default());
    let win = Window {
        row0: 10,
        col0: 10,
        rows: 31,
        cols: 31,
    };
    let w = solve(
        &free,
        rows,
        cols,
        &[(20, 20)],
        SolveOptions {
            window: Some(win),
            ..Default::default()
        },
    );
    for r in 0..rows {
        for c in 0..cols {
            if win.contains(r, c) {
                assert_eq!(w.get(r, c), full.get(r, c), "({r}, {c})");
            } else {
                assert_eq!(w.get(r, c), None);
            }
        }
    }
    // Window around two cells, clipped to the grid.
    let around = Window::around(&[(2, 3), (7, 50)], 5, rows, cols).expect("window");
    assert_eq!(
        around,
        Window {
            row0: 0,
            col0: 0,
            rows: 13,
            cols: 56
        }
    );
}

/// A field reused across solves of different windows, full solves and
/// reshapes among them, holds what a fresh field gets from each solve:
/// nothing of an earlier window survives outside the current one.
#[test]
fn a_reused_field_holds_only_the_last_solve() {
    let (rows, cols) = (70, 90);
    let mut free = open_grid(rows, cols);
    square_wall(&mut free, cols, 20, 45);
    let mask = Mask::new(rows, cols, &free).expect("shape");
    let small = open_grid(30, 40);
    let small_mask = Mask::new(30, 40, &small).expect("shape");
    let mut fmm = Fmm::new();
    let mut reused = DistanceField::new();
    let windows = [
        Some(Window::around(&[(5, 5), (15, 30)], 4, rows, cols).expect("window")),
        Some(Window::around(&[(50, 60), (65, 85)], 3, rows, cols).expect("window")),
        Some(Window::around(&[(50, 60), (65, 85)], 3, rows, cols).expect("window")),
        None,
        Some(Window::around(&[(10, 70), (30, 88)], 2, rows, cols).expect("window")),
        Some(Window::around(&[(3, 3), (9, 9)], 1, 30, 40).expect("window")),
        Some(Window::around(&[(12, 50), (14, 52)], 6, rows, cols).expect("window")),
    ];
    for (k, window) in windows.into_iter().enumerate() {
        let (m, goal) = if k == 5 {
            (&small_mask, (5, 5))
        } else {
            let w = window.unwrap_or(Window::full(rows, cols));
            (&mask, (w.row0 + 1, w.col0 + 1))
        };
        let opts = SolveOptions {
            window,
            ..Default::default()
        };
        let mut fresh = DistanceField::new();
        fmm.distance(m, &[goal], &opts, &mut fresh).expect("solve");
        fmm.distance(m, &[goal], &opts, &mut reused).expect("solve");
        assert!(fresh.data().iter().any(|v| v.is_finite()), "solve {k}");
        assert_eq!(reused, fresh, "solve {k}");
    }
}

#[test]
fn early_stops_keep_solved_values_exact() {
    let (rows, cols) = (80, 80);
    let free = open_grid(rows, cols);
    let full = solve(&free, rows, cols, &[(40, 40)], SolveOptions::default());
    let narrow = solve(
        &free,
        rows,
        cols,
        &[(40, 40)],
        SolveOptions {
            stop: Stop::Narrow(10.0),
            ..Default::default()
        },
    );
    let reached = solve(
        &free,
        rows,
        cols,
        &[(40, 40)],
        SolveOptions {
            stop: Stop::Reached {
                cell: (40, 60),
                margin: 3.0,
            },
            ..Default::default()
        },
    );
    for r in 0..rows {
        for c in 0..cols {
            let v = full.get(r, c).expect("reachable");
            match narrow.get(r, c) {
                Some(n) => assert_eq!(n, v),
                None => assert!(v > 10.0 - 1e-9),
            }
            if v <= 10.0 {
                assert_eq!(narrow.get(r, c), Some(v));
            }
            match reached.get(r, c) {
                Some(x) => assert_eq!(x, v),
                None => assert!(v > 20.0),
            }
            if v <= 23.0 {
                assert_eq!(reached.get(r, c), Some(v), "({r}, {c}) within margin");
            }
        }
    }
}

#[test]
fn uniform_speed_travel_time_is_distance_over_speed() {
    let (rows, cols) = (40, 40);
    let free = open_grid(rows, cols);
    let d = solve(&free, rows, cols, &[(10, 10)], SolveOptions::default());
    let speed = vec![2.0; rows * cols];
    let mut t = DistanceField::new();
    Fmm::new()
        .travel_time(
            &Mask::new(rows, cols, &free).expect("shape"),
            &speed,
            &[(10, 10)],
            &SolveOptions::default(),
            &mut t,
        )
        .expect("solve");
    for (a, b) in d.data().iter().zip(t.data()) {
        assert!((a / 2.0 - b).abs() < 1e-9, "{a} {b}");
    }
}

#[test]
fn slow_band_is_avoided() {
    // Half speed in the lower half: travel along the fast row is quicker.
    let (rows, cols) = (20, 60);
    let free = open_grid(rows, cols);
    let speed: Vec<f64> = (0..rows * cols)
        .map(|i| if i / cols >= 10 { 0.5 } else { 1.0 })
        .collect();
    let mut t = DistanceField::new();
    Fmm::new()
        .travel_time(
            &Mask::new(rows, cols, &free).expect("shape"),
            &speed,
            &[(5, 0)],
            &SolveOptions::default(),
            &mut t,
        )
        .expect("solve");
    assert!((t.get(5, 59).expect("r") - 59.0).abs() < 1e-9);
    assert!(
        t.get(15, 59).expect("r") < 59.0 * 2.0,
        "goes around the slow band"
    );
    assert!(t.get(15, 59).expect("r") > 59.0);
    // A zero speed is an obstacle.
    let mut zero = speed.clone();
    zero[5 * cols + 30] = 0.0;
    Fmm::new()
        .travel_time(
            &Mask::new(rows, cols, &free).expect("shape"),
            &zero,
            &[(5, 0)],
            &SolveOptions::default(),
            &mut t,
        )
        .expect("solve");
    assert_eq!(t.get(5, 30), None);
}

#[test]
fn bad_requests_are_typed_errors() {
    let (rows, cols) = (10, 10);
    let mut free = open_grid(rows, cols);
    free[3 * cols + 3] = false;
    let mask = Mask::new(rows, cols, &free).expect("shape");
    let mut f = DistanceField::new();
    let mut fmm = Fmm::new();
    let opts = SolveOptions::default();
    assert_eq!(
        fmm.distance(&mask, &[], &opts, &mut f),
        Err(PlanError::NoGoal)
    );
    assert!(matches!(
        fmm.distance(&mask, &[(10, 0)], &opts, &mut f),
        Err(PlanError::GoalOutside { .. })
    ));
    assert_eq!(
        fmm.distance(&mask, &[(3, 3)], &opts, &mut f),
        Err(PlanError::GoalBlocked { goal: (3, 3) })
    );
    let w = SolveOptions {
        window: Some(Window {
            row0: 5,
            col0: 5,
            rows: 5,
            cols: 5,
        }),
        ..Default::default()
    };
    assert!(matches!(
        fmm.distance(&mask, &[(0, 0)], &w, &mut f),
        Err(PlanError::GoalOutsideWindow { .. })
    ));
    let w = SolveOptions {
        window: Some(Window {
            row0: 50,
            col0: 5,
            rows: 5,
            cols: 5,
        }),
        ..Default::default()
    };
    assert!(matches!(
        fmm.distance(&mask, &[(0, 0)], &w, &mut f),
        Err(PlanError::EmptyWindow(_))
    ));
    let bad_dx = SolveOptions {
        dx: f64::NAN,
        ..Default::default()
    };
    assert!(matches!(
        fmm.distance(&mask, &[(0, 0)], &bad_dx, &mut f),
        Err(PlanError::BadParameter { name: "dx", .. })
    ));
    assert!(matches!(
        Mask::new(3, 3, &free),
        Err(PlanError::Shape { .. })
    ));
    assert!(matches!(
        fmm.travel_time(&mask, &[1.0; 5], &[(0, 0)], &opts, &mut f),
        Err(PlanError::Shape { .. })
    ));
    // The workspace is still usable after errors.
    fmm.distance(&mask, &[(0, 0)], &opts, &mut f)
        .expect("solve");
    assert!((f.get(0, 9).expect("r") - 9.0).abs() < 1e-12);
}

#[test]
fn planner_goes_around_dilated_obstacles() {
    let (rows, cols) = (60, 60);
    let mut blocked = vec![false; rows * cols];
    // A wall with a door 10 cells wide at columns 40..50.
    for c in 0..60 {
        if !(40..50).contains(&c) {
            blocked[30 * cols + c] = true;
        }
    }
    let mut planner = Planner::new(PlannerConfig {
        agent_radius_cells: 3.0,
        lookahead_cells: 1e9,
        ..Default::default()
    });
    let plan = planner
        .plan(&blocked, rows, cols, (10, 10), (50, 10))
        .expect("plan");
    assert!(plan.reaches_goal);
    // The path stays at least the agent radius from the wall: it uses the
    // door's middle part, columns 43..=46.
    for &(r, c) in planner.path() {
        if r == 30 {
            assert!((43..=46).contains(&c), "crossing at column {c}");
        }
    }
    // A door narrower than the agent closes the way.
    for c in 40..50 {
        if c != 45 {
            blocked[30 * cols + c] = true;
        }
    }
    let plan = planner
        .plan(&blocked, rows, cols, (10, 10), (50, 10))
        .expect("plan");
    assert_eq!(plan.distance, None);
    // Dilation itself: unknown (unblocked) cells stay free.
    let mut out = vec![false; rows * cols];
    dilate_disk(
        &blocked,
        rows,
        cols,
        3.0,
        &mut DilateScratch::default(),
        &mut out,
    );
    assert!(out[33 * cols + 20] && !out[34 * cols + 20]);
}

proptest::proptest! {
    /// A first-order narrow-band solve inside `Window::narrow_reach` gives
    /// the field of the same solve over the whole grid, value for value, on
    /// grids with and without obstacles and at any cell size.
    #[test]
    fn a_narrow_solve_in_its_reach_is_the_full_one(
        cells in proptest::collection::vec(proptest::bool::weighted(0.85), 41 * 53),
        source in (0usize..41, 0usize..53),
        band in 0.0f64..40.0,
        dx in proptest::sample::select(vec![0.5f64, 1.0, 1.7]),
        open in proptest::bool::ANY,
    ) {
        let (rows, cols) = (41, 53);
        let mut free = if open { open_grid(rows, cols) } else { cells };
        free[source.0 * cols + source.1] = true;
        let opts = SolveOptions { order: Order::First, dx, stop: Stop::Narrow(band), ..Default::default() };
        let full = solve(&free, rows, cols, &[source], opts);
        let window = Window::narrow_reach(source, band, dx, rows, cols);
        proptest::prop_assert!(window.is_some());
        let windowed = solve(&free, rows, cols, &[source], SolveOptions { window, ..opts });
        for r in 0..rows {
            for c in 0..cols {
                proptest::prop_assert_eq!(windowed.get(r, c), full.get(r, c), "cell ({}, {})", r, c);
            }
        }
    }
}

/// The cells of `win` that a 4-connected flood from `goals` through free
/// cells reaches.
fn flood(free: &[bool], cols: usize, win: Window, goals: &[(usize, usize)]) -> Vec<bool> {
    let mut seen = vec![false; free.len()];
    let mut stack: Vec<(usize, usize)> = goals.to_vec();
    while let Some((r, c)) = stack.pop() {
        if !win.contains(r, c) || !free[r * cols + c] || seen[r * cols + c] {
            continue;
        }
        seen[r * cols + c] = true;
        for (dr, dc) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
            let (nr, nc) = (r as i64 + dr, c as i64 + dc);
            if nr >= 0 && nc >= 0 {
                stack.push((nr as usize, nc as usize));
            }
        }
    }
    seen
}

proptest::proptest! {
    /// Grids of any shape down to one cell wide, free cells and goals on
    /// every edge, windows clipped to the grid, both orders, distance and
    /// travel time (some speeds zero): a cell's value is finite exactly when
    /// a flood from the goals through free cells of the window reaches it,
    /// goals are 0, and no value is negative. The solver reads without
    /// bounds checks near the padded grid's edge; in the tests' builds each
    /// of those reads is a debug assertion.
    #[test]
    fn values_are_finite_exactly_where_a_flood_reaches(
        rows in 1usize..12,
        cols in 1usize..12,
        cells in proptest::collection::vec(proptest::bool::weighted(0.8), 144),
        speeds in proptest::collection::vec(proptest::sample::select(vec![0.0f64, 0.5, 1.0, 3.0]), 144),
        goal_picks in proptest::collection::vec((0usize..12, 0usize..12), 1..4),
        corner in (0usize..12, 0usize..12),
        size in (1usize..13, 1usize..13),
        windowed in proptest::bool::ANY,
        second in proptest::bool::ANY,
        travel in proptest::bool::ANY,
    ) {
        let n = rows * cols;
        let mut free = cells[..n].to_vec();
        let speed: Vec<f64> = speeds[..n].to_vec();
        let goals: Vec<(usize, usize)> = goal_picks.iter().map(|&(r, c)| (r % rows, c % cols)).collect();
        let win = if windowed {
            let (r0, c0) = (corner.0 % rows, corner.1 % cols);
            Window { row0: r0, col0: c0, rows: size.0.min(rows - r0), cols: size.1.min(cols - c0) }
        } else {
            Window::full(rows, cols)
        };
        let goals: Vec<(usize, usize)> = goals.into_iter().filter(|&(r, c)| win.contains(r, c)).collect();
        proptest::prop_assume!(!goals.is_empty());
        for &(r, c) in &goals {
            free[r * cols + c] = true;
        }
        // A travel-time obstacle is a zero speed as well as a blocked cell.
        let open: Vec<bool> = (0..n).map(|i| free[i] && (!travel || speed[i] > 0.0 || goals.contains(&(i / cols, i % cols)))).collect();
        let speed: Vec<f64> = (0..n).map(|i| if open[i] { speed[i].max(0.5) } else { speed[i] }).collect();
        let opts = SolveOptions {
            order: if second { Order::Second } else { Order::First },
            window: windowed.then_some(win),
            ..Default::default()
        };
        let mask = Mask::new(rows, cols, &free).expect("shape");
        let mut field = DistanceField::new();
        let mut fmm = Fmm::new();
        if travel {
            fmm.travel_time(&mask, &speed, &goals, &opts, &mut field).expect("solve");
        } else {
            fmm.distance(&mask, &goals, &opts, &mut field).expect("solve");
        }
        let reached = flood(if travel { &open } else { &free }, cols, win, &goals);
        for r in 0..rows {
            for c in 0..cols {
                let v = field.at(r as i64, c as i64);
                proptest::prop_assert_eq!(v.is_finite(), reached[r * cols + c], "cell ({}, {}): {}", r, c, v);
                proptest::prop_assert!(v >= 0.0);
            }
        }
        for &(r, c) in &goals {
            proptest::prop_assert_eq!(field.get(r, c), Some(0.0));
        }
    }
}
