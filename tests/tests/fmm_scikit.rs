//! Fast marching against scikit-fmm 2025.6.23 fields (`data/peers/fmm/`):
//! same reachable set, max abs difference below 1e-3 cells, both orders, both
//! grids; and on an obstacle-free grid no worse than scikit-fmm against the
//! exact Euclidean distance.

use std::path::PathBuf;

use planning::{DistanceField, Fmm, Mask, Order, SolveOptions};
use xtask::{grid, npy};

fn fixture(name: &str) -> PathBuf {
    xtask::workspace_root().join("data/peers/fmm").join(name)
}

const GOAL: (usize, usize) = (447, 437);

fn solve(case: &str, order: u32) -> (grid::Grid, DistanceField) {
    let g = grid::load(&fixture(&format!("{case}.pgm"))).expect("grid fixture");
    let mask = Mask::new(g.rows, g.cols, &g.free).expect("mask");
    let opts = SolveOptions {
        order: Order::from_number(order).expect("order"),
        ..Default::default()
    };
    let mut field = DistanceField::new();
    Fmm::new()
        .distance(&mask, &[GOAL], &opts, &mut field)
        .expect("solve");
    (g, field)
}

fn check_against_scikit(case: &str, order: u32) {
    let (g, field) = solve(case, order);
    let reference =
        npy::read(&fixture(&format!("fmm_{case}_order{order}.npy"))).expect("reference field");
    assert_eq!(reference.shape, vec![g.rows, g.cols]);
    let mut max_diff: f64 = 0.0;
    let mut reachable = 0;
    for (i, (&ours, &theirs)) in field.data().iter().zip(&reference.data).enumerate() {
        let (r, c) = (i / g.cols, i % g.cols);
        assert_eq!(ours.is_finite(), !theirs.is_nan(), "{case} order {order}: reachability differs at ({r}, {c}): ours {ours}, scikit-fmm {theirs}");
        if theirs.is_nan() {
            continue;
        }
        reachable += 1;
        max_diff = max_diff.max((ours - theirs).abs());
    }
    assert!(
        reachable > 100_000,
        "{case}: only {reachable} reachable cells"
    );
    eprintln!("{case} order {order}: {reachable} reachable cells, max abs difference to scikit-fmm {max_diff:.3e}");
    assert!(
        max_diff < 1e-3,
        "{case} order {order}: max abs difference {max_diff} cells"
    );
}

#[test]
fn house_order1_matches_scikit_fmm() {
    check_against_scikit("grid_house_512", 1);
}

#[test]
fn house_order2_matches_scikit_fmm() {
    check_against_scikit("grid_house_512", 2);
}

#[test]
fn empty_order1_matches_scikit_fmm() {
    check_against_scikit("grid_empty_512", 1);
}

#[test]
fn empty_order2_matches_scikit_fmm() {
    check_against_scikit("grid_empty_512", 2);
}

/// Mean and max error against the exact Euclidean distance from the goal.
fn euclidean_error(data: &[f64], cols: usize) -> (f64, f64) {
    let (mut sum, mut max, mut n) = (0.0, 0.0f64, 0usize);
    for (i, &v) in data.iter().enumerate() {
        let (r, c) = ((i / cols) as f64, (i % cols) as f64);
        let exact = ((r - GOAL.0 as f64).powi(2) + (c - GOAL.1 as f64).powi(2)).sqrt();
        let e = (v - exact).abs();
        sum += e;
        max = max.max(e);
        n += 1;
    }
    (sum / n as f64, max)
}

#[test]
fn obstacle_free_error_no_worse_than_scikit_fmm() {
    for order in [1, 2] {
        let (g, field) = solve("grid_empty_512", order);
        assert!(field.data().iter().all(|v| v.is_finite()));
        let reference = npy::read(&fixture(&format!("fmm_grid_empty_512_order{order}.npy")))
            .expect("reference");
        let (our_mean, our_max) = euclidean_error(field.data(), g.cols);
        let (ref_mean, ref_max) = euclidean_error(&reference.data, g.cols);
        assert!(
            our_mean <= ref_mean * (1.0 + 1e-9) + 1e-12,
            "order {order}: mean error {our_mean} vs scikit-fmm {ref_mean}"
        );
        assert!(
            our_max <= ref_max * (1.0 + 1e-9) + 1e-12,
            "order {order}: max error {our_max} vs scikit-fmm {ref_max}"
        );
        // And the error is what first/second order schemes give: a few cells at most.
        assert!(
            our_max < if order == 1 { 6.0 } else { 2.0 },
            "order {order}: max error {our_max}"
        );
    }
}
