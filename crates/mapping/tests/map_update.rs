//! Hand-computed cases for the map update, frontier extraction, coverage and
//! export, plus property tests of the frontier definition.

use glam::Vec3;
use mapping::synthetic::BoxRoom;
use mapping::{BitGrid, CameraPose, Intrinsics, Layer, MapConfig, MapError, MapState, Pool};
use proptest::prelude::*;

const HFOV: f32 = std::f32::consts::FRAC_PI_2;

/// A room whose only nearby wall is the one at `z = -2`, 2 m in front of a
/// camera at the origin looking along -Z.
fn wall_ahead() -> BoxRoom {
    BoxRoom {
        min: (-20.0, -2.0),
        max: (20.0, 20.0),
        height: 2.5,
        boxes: vec![],
    }
}

fn observe(room: &BoxRoom, pose: &CameraPose, size: usize) -> MapState {
    let k = Intrinsics::from_hfov(size, size, HFOV);
    let mut depth = vec![0.0; size * size];
    room.render_depth(&k, pose, 10.0, &mut depth);
    let mut map = MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
    let stats = map.integrate_depth(&depth, &k, pose, 0.0).expect("update");
    assert!(stats.valid_pixels > 0);
    map
}

#[test]
fn wall_at_two_metres_lands_in_its_row() {
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0);
    let map = observe(&wall_ahead(), &pose, 128);
    let g = map.geometry();
    // Map centred on the origin: cell 256 holds x, z in [-0.025, 0.025).
    // The wall z = -2 is 40 cells ahead: (-2 + 12.825) / 0.05 = 216.5 -> row 216.
    let (wall_row, _) = g.cell_of(0.0, -2.0);
    assert_eq!(wall_row, 216);
    let occ = map.layer(Layer::Occupancy);
    let cells: Vec<_> = occ.iter_ones().collect();
    assert!(!cells.is_empty());
    assert!(
        cells.iter().all(|&(r, _)| r == 216),
        "obstacles off the wall row: {cells:?}"
    );
    // 90 degree HFOV at 2 m sees x in [-2, 2]: columns 216..=296.
    let cmin = cells.iter().map(|c| c.1).min().expect("cells");
    let cmax = cells.iter().map(|c| c.1).max().expect("cells");
    assert!(
        (216..=218).contains(&cmin) && (294..=296).contains(&cmax),
        "wall spans {cmin}..={cmax}"
    );
    assert!(cells.len() >= 75, "{} wall cells", cells.len());
    // Between the camera and the wall is explored; behind the wall and outside
    // the field of view is not.
    let ex = map.layer(Layer::Explored);
    for r in 217..=255 {
        assert!(
            ex.get(r, 256),
            "row {r} in front of the camera not explored"
        );
    }
    assert!(ex.get(216, 256), "the wall itself is explored");
    assert!(!ex.get(210, 256), "behind the wall explored");
    assert!(!ex.get(250, 200), "outside the field of view explored");
    assert!(!ex.get(260, 256), "behind the camera explored");
}

#[test]
fn yaw_turns_the_view_left() {
    // A quarter turn left looks along -X: the wall at x = -2 is seen, in a column.
    let room = BoxRoom {
        min: (-2.0, -20.0),
        max: (20.0, 20.0),
        height: 2.5,
        boxes: vec![],
    };
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), std::f32::consts::FRAC_PI_2);
    let map = observe(&room, &pose, 64);
    let cells: Vec<_> = map.layer(Layer::Occupancy).iter_ones().collect();
    assert!(!cells.is_empty());
    assert!(cells.iter().all(|&(_, c)| c == 216), "{cells:?}");
}

#[test]
fn low_and_high_points_are_not_obstacles() {
    // A box 0.1 m high (below the obstacle band) and the ceiling never mark
    // occupancy; a 1 m box does.
    let mut room = BoxRoom {
        min: (-20.0, -20.0),
        max: (20.0, 20.0),
        height: 2.5,
        boxes: vec![],
    };
    room.boxes
        .push((Vec3::new(-0.5, 0.0, -1.5), Vec3::new(0.5, 0.1, -1.0)));
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0);
    let map = observe(&room, &pose, 128);
    assert_eq!(map.layer(Layer::Occupancy).count_ones(), 0);
    room.boxes[0].1.y = 1.0;
    let map = observe(&room, &pose, 128);
    let occ: Vec<_> = map.layer(Layer::Occupancy).iter_ones().collect();
    assert!(!occ.is_empty());
    // Its visible faces: z in [-1.5, -1.0] -> rows 226..=236, x in [-0.5, 0.5].
    assert!(
        occ.iter()
            .all(|&(r, c)| (226..=236).contains(&r) && (246..=266).contains(&c)),
        "{occ:?}"
    );
}

#[test]
fn range_limit_clips_rays_without_obstacles() {
    // The wall is 5 m away, beyond the 3.2 m range: nothing occupied, and the
    // explored fan stops at 3.2 m (64 cells).
    let room = BoxRoom {
        min: (-20.0, -5.0),
        max: (20.0, 20.0),
        height: 2.5,
        boxes: vec![],
    };
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0);
    let map = observe(&room, &pose, 128);
    assert_eq!(map.layer(Layer::Occupancy).count_ones(), 0);
    let ex = map.layer(Layer::Explored);
    assert!(ex.get(256 - 62, 256));
    assert!(!ex.get(256 - 66, 256));
}

/// The frontier definition, cell by cell.
fn naive_frontier(map: &MapState) -> BitGrid {
    let g = map.geometry();
    let ex = map.layer(Layer::Explored);
    let mut f = BitGrid::new(g.rows, g.cols);
    for r in 0..g.rows {
        for c in 0..g.cols {
            if !ex.get(r, c) || map.is_blocked(r, c) || map.blacklist().get(r, c) {
                continue;
            }
            let mut near_unknown = false;
            for dr in -1..=1 {
                for dc in -1..=1 {
                    if ex.get_checked(r as i64 + dr, c as i64 + dc) == Some(false) {
                        near_unknown = true;
                    }
                }
            }
            if near_unknown {
                f.set(r, c);
            }
        }
    }
    f
}

#[test]
fn frontier_lies_on_the_boundary_not_along_walls() {
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0);
    let map = observe(&wall_ahead(), &pose, 128);
    let f = map.layer(Layer::Frontier);
    assert_eq!(f, &naive_frontier(&map));
    assert!(f.count_ones() > 50);
    // Not along the wall: cells just in front of it (rows 216-217) in the middle
    // of the view have explored neighbours only.
    for c in 230..280 {
        assert!(
            !f.get(216, c) && !f.get(217, c),
            "frontier along the wall at col {c}"
        );
    }
    // On the boundary: the fan's side edges, e.g. the cells at 45 degrees.
    let ex = map.layer(Layer::Explored);
    for (r, c) in f.iter_ones() {
        assert!(ex.get(r, c));
    }
}

#[test]
fn blacklist_and_collisions_remove_frontiers() {
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0);
    let mut map = observe(&wall_ahead(), &pose, 128);
    let (r, c) = map
        .layer(Layer::Frontier)
        .iter_ones()
        .next()
        .expect("a frontier");
    map.blacklist_disk(r, c, 3);
    assert!(!map.layer(Layer::Frontier).get(r, c));
    let (r2, c2) = map
        .layer(Layer::Frontier)
        .iter_ones()
        .next()
        .expect("another frontier");
    map.mark_collision([(r2 as i64, c2 as i64)]);
    assert!(!map.layer(Layer::Frontier).get(r2, c2));
    assert_eq!(map.layer(Layer::Frontier), &naive_frontier(&map));
}

#[test]
fn coverage_of_a_known_mask() {
    let mut map = MapState::new(
        MapConfig {
            size: 64,
            ..Default::default()
        },
        0.0,
        0.0,
    )
    .expect("config");
    let mut mask = BitGrid::new(64, 64);
    for r in 10..20 {
        for c in 10..20 {
            mask.set(r, c);
        }
    }
    let before = map.coverage(&mask).expect("shape");
    assert_eq!(
        (before.covered_cells, before.explorable_cells, before.ratio),
        (0, 100, 0.0)
    );
    // Explore 4 rows of the square and some cells outside it.
    for r in 8..14 {
        map.layer_mut(Layer::Explored).set_span(r, 0, 63);
    }
    let after = map.coverage(&mask).expect("shape");
    assert_eq!(after.covered_cells, 40);
    assert!((after.ratio - 0.4).abs() < 1e-12);
    assert!((after.covered_m2 - 0.1).abs() < 1e-6 && (after.explorable_m2 - 0.25).abs() < 1e-6);
    assert!((after.reward_since(&before) - 0.4).abs() < 1e-12);
    assert!(matches!(
        map.coverage(&BitGrid::new(32, 64)),
        Err(MapError::MaskShape { .. })
    ));
}

#[test]
fn export_pools_and_crops() {
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0);
    let mut map = observe(&wall_ahead(), &pose, 128);
    map.set_agent(0.0, 0.0);
    let mut full = vec![0.0; 5 * 512 * 512];
    map.export_channels(1, Pool::Max, &mut full)
        .expect("export");
    for (i, layer) in Layer::ALL.into_iter().enumerate() {
        let ones = full[i * 512 * 512..(i + 1) * 512 * 512]
            .iter()
            .filter(|&&v| v == 1.0)
            .count();
        assert_eq!(ones, map.layer(layer).count_ones(), "{layer:?}");
    }
    let mut pooled = vec![0.0; 5 * 128 * 128];
    map.export_channels(4, Pool::Max, &mut pooled)
        .expect("export");
    // Wall row 216 -> pooled row 54.
    assert_eq!(pooled[54 * 128 + 64], 1.0);
    assert_eq!(pooled[50 * 128 + 64], 0.0);
    let mut mean = vec![0.0; 5 * 128 * 128];
    map.export_channels(4, Pool::Mean, &mut mean)
        .expect("export");
    let explored_sum: f32 = mean[128 * 128..2 * 128 * 128].iter().sum();
    assert!((explored_sum * 16.0 - map.explored_cells() as f32).abs() < 0.5);
    assert!(map.export_channels(3, Pool::Max, &mut pooled).is_err());
    // Egocentric crop: the wall 40 cells ahead is 40 pixels above the centre,
    // whichever way the agent faces once the crop is rotated.
    let mut crop = vec![0.0; 5 * 101 * 101];
    map.egocentric_crop(0.0, 0.0, Some(0.0), 101, 1, &mut crop)
        .expect("crop");
    assert_eq!(crop[10 * 101 + 50], 1.0);
    let room = BoxRoom {
        min: (-2.0, -20.0),
        max: (20.0, 20.0),
        height: 2.5,
        boxes: vec![],
    };
    let left = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), std::f32::consts::FRAC_PI_2);
    let map2 = observe(&room, &left, 256);
    map2.egocentric_crop(
        0.0,
        0.0,
        Some(std::f32::consts::FRAC_PI_2),
        101,
        1,
        &mut crop,
    )
    .expect("crop");
    assert_eq!(
        crop[10 * 101 + 50],
        1.0,
        "wall to the -X should be straight ahead in the crop"
    );
    map2.egocentric_crop(0.0, 0.0, None, 101, 1, &mut crop)
        .expect("crop");
    assert_eq!(
        crop[50 * 101 + 10],
        1.0,
        "unrotated crop keeps the wall on the left"
    );
}

#[test]
fn bad_inputs_are_errors() {
    let e = MapState::new(
        MapConfig {
            cell_m: 0.0,
            ..Default::default()
        },
        0.0,
        0.0,
    )
    .expect_err("bad cell");
    assert!(e.to_string().contains("cell_m"), "{e}");
    let e = MapState::new(
        MapConfig {
            obstacle_min_height_m: 2.0,
            ..Default::default()
        },
        0.0,
        0.0,
    )
    .expect_err("band");
    assert!(e.to_string().contains("obstacle"), "{e}");
    let mut map = MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
    let k = Intrinsics::from_hfov(8, 8, HFOV);
    let pose = CameraPose::from_yaw(Vec3::ZERO, 0.0);
    assert!(matches!(
        map.integrate_depth(&[1.0; 10], &k, &pose, 0.0),
        Err(MapError::DepthSize { got: 10, .. })
    ));
    // NaN and negative depths are skipped, not integrated.
    let stats = map
        .integrate_depth(
            &[f32::NAN, -1.0, 0.0, f32::INFINITY].repeat(16),
            &k,
            &pose,
            0.0,
        )
        .expect("update");
    assert_eq!(stats.valid_pixels, 0);
    assert_eq!(map.explored_cells(), 0);
}

fn grid_strategy(n: usize, p: f64) -> impl Strategy<Value = Vec<bool>> {
    proptest::collection::vec(proptest::bool::weighted(p), n * n)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// The word-wise counts are the cell-by-cell ones (70 columns: a row
    /// of two words, the second partly padding).
    #[test]
    fn bit_counts_are_cell_counts(a in grid_strategy(70, 0.3), b in grid_strategy(70, 0.6), r0 in 0usize..80, len in 0usize..80) {
        let (ga, gb) = (BitGrid::from_bools(70, 70, &a), BitGrid::from_bools(70, 70, &b));
        let count = |f: &dyn Fn(usize) -> bool| (0..70 * 70).filter(|&i| f(i)).count();
        prop_assert_eq!(ga.count_ones(), count(&|i| a[i]));
        prop_assert_eq!(ga.count_and(&gb), count(&|i| a[i] && b[i]));
        prop_assert_eq!(ga.count_or(&gb), count(&|i| a[i] || b[i]));
        let r1 = r0 + len;
        prop_assert_eq!(ga.count_ones_in_rows(r0, r1), count(&|i| a[i] && i / 70 >= r0 && i / 70 <= r1));
    }

    /// A row's obstacles read 64 cells at a time are the cell-by-cell ones,
    /// for runs starting anywhere (a 150-cell row spans three words).
    #[test]
    fn blocked_row_is_is_blocked_cell_by_cell(
        occupied in grid_strategy(150, 0.2), collided in grid_strategy(150, 0.1),
        r in 0usize..150, c0 in 0usize..150, len in 0usize..150,
    ) {
        let mut map = MapState::new(MapConfig { size: 150, ..Default::default() }, 0.0, 0.0).expect("config");
        *map.layer_mut(Layer::Occupancy) = BitGrid::from_bools(150, 150, &occupied);
        map.mark_collision(
            (0..150 * 150).filter(|&i| collided[i]).map(|i| ((i / 150) as i64, (i % 150) as i64)),
        );
        let len = len.min(150 - c0);
        let mut out = vec![false; len];
        map.blocked_row(r, c0, &mut out);
        let want: Vec<bool> = (c0..c0 + len).map(|c| map.is_blocked(r, c)).collect();
        prop_assert_eq!(out, want);
    }

    /// Frontier cells are always explored, free and next to unknown, and
    /// every such cell is a frontier (70 x 70 crosses a word boundary).
    #[test]
    fn frontier_matches_definition(explored in grid_strategy(70, 0.7), occupied in grid_strategy(70, 0.15), black in grid_strategy(70, 0.05)) {
        let mut map = MapState::new(MapConfig { size: 70, ..Default::default() }, 0.0, 0.0).expect("config");
        *map.layer_mut(Layer::Explored) = BitGrid::from_bools(70, 70, &explored);
        *map.layer_mut(Layer::Occupancy) = BitGrid::from_bools(70, 70, &occupied);
        for (i, &b) in black.iter().enumerate() {
            if b {
                map.blacklist_cell(i / 70, i % 70);
            }
        }
        map.update_frontier();
        let f = map.layer(Layer::Frontier).clone();
        let ex = map.layer(Layer::Explored);
        for (r, c) in f.iter_ones() {
            prop_assert!(ex.get(r, c));
            prop_assert!(!map.is_blocked(r, c));
            let mut near_unknown = false;
            for dr in -1..=1i64 {
                for dc in -1..=1i64 {
                    near_unknown |= ex.get_checked(r as i64 + dr, c as i64 + dc) == Some(false);
                }
            }
            prop_assert!(near_unknown);
        }
        prop_assert_eq!(f, naive_frontier(&map));
    }

    /// Random poses in a furnished room: obstacles only ever mark cells in the
    /// explored layer, and a second identical update explores nothing new.
    #[test]
    fn updates_are_consistent(x in -3.0f32..3.0, z in -2.0f32..2.0, yaw in -std::f32::consts::PI..std::f32::consts::PI) {
        let room = BoxRoom {
            min: (-6.0, -4.5), max: (6.0, 4.5), height: 2.6,
            boxes: vec![(Vec3::new(-4.5, 0.0, 3.0), Vec3::new(-3.5, 1.0, 4.0))],
        };
        let k = Intrinsics::from_hfov(48, 48, HFOV);
        let pose = CameraPose::from_yaw(Vec3::new(x, 1.25, z), yaw);
        let mut depth = vec![0.0; 48 * 48];
        room.render_depth(&k, &pose, 10.0, &mut depth);
        let mut map = MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
        map.integrate_depth(&depth, &k, &pose, 0.0).expect("update");
        let occ = map.layer(Layer::Occupancy);
        let ex = map.layer(Layer::Explored);
        prop_assert_eq!(occ.count_and(ex), occ.count_ones());
        let again = map.integrate_depth(&depth, &k, &pose, 0.0).expect("update");
        prop_assert_eq!(again.newly_explored, 0);
    }
}

/// A tracer's 0 ("nothing within the traced depth"): traced to the range or
/// beyond, the ray explores out to the range exactly as a far depth does;
/// traced short of it, and in `integrate_depth`, it is no return.
#[test]
fn an_empty_ray_traced_past_the_range_is_free_out_to_it() {
    let k = Intrinsics::from_hfov(32, 32, HFOV);
    let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), 0.0);
    let empty = vec![0.0f32; 32 * 32];
    let range = MapConfig::default().max_range_m;
    let far = vec![50.0f32; 32 * 32];
    let fresh = || MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
    let mut want = fresh();
    want.integrate_depth(&far, &k, &pose, 0.0).expect("update");
    let mut traced = fresh();
    traced
        .integrate_depth_traced(&empty, &k, &pose, 0.0, range)
        .expect("update");
    assert!(want.layer(Layer::Explored).count_ones() > 100);
    assert_eq!(
        traced.layer(Layer::Explored),
        want.layer(Layer::Explored),
        "traced to the range"
    );
    for short in [0.0, 0.5 * range] {
        let mut m = fresh();
        let s = m
            .integrate_depth_traced(&empty, &k, &pose, 0.0, short)
            .expect("update");
        assert_eq!(s.valid_pixels, 0, "traced to {short} m");
        assert_eq!(s.newly_explored, 0, "traced to {short} m");
    }
}

/// One depth value of a test image: a mix of returns in and beyond the
/// range, no-returns, and values no sensor gives.
fn depth_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => 0.05f32..6.0,
        1 => Just(0.0f32),
        1 => prop::sample::select(vec![
            f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 1e30, 3.0e38, 1e-30,
        ]),
    ]
}

proptest! {
    /// The row-vector update marks exactly the cells, and counts exactly the
    /// pixels, that the pixel-by-pixel formula does (`Intrinsics::unproject`,
    /// the pose, `GridGeometry::cell_of`), for any camera orientation and any
    /// depth values.
    #[test]
    fn obstacles_are_those_of_the_pixel_by_pixel_formula(
        w in 1usize..37, h in 1usize..29, seed_depth in prop::collection::vec(depth_value(), 37 * 29),
        axis in (-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0), angle in -3.2f32..3.2,
        pos in (-4.0f32..4.0, 0.2f32..2.0, -4.0f32..4.0), hfov in 0.3f32..2.8, traced in prop::bool::ANY,
    ) {
        let depth = &seed_depth[..w * h];
        let k = Intrinsics::from_hfov(w, h, hfov);
        let axis = Vec3::new(axis.0, axis.1, axis.2).try_normalize().unwrap_or(Vec3::Y);
        let pose = CameraPose {
            rotation: glam::Mat3::from_axis_angle(axis, angle),
            position: Vec3::new(pos.0, pos.1, pos.2),
        };
        let config = MapConfig::default();
        let mut map = MapState::new(config, 0.3, -0.2).expect("config");
        let traced_m = if traced { config.max_range_m } else { 0.0 };
        let stats = map.integrate_depth_traced(depth, &k, &pose, 0.0, traced_m).expect("update");
        let g = *map.geometry();
        let mut want = BitGrid::new(g.rows, g.cols);
        let (mut valid, mut obstacles) = (0, 0);
        for v in 0..h {
            for u in 0..w {
                let mut d = depth[v * w + u];
                if d == 0.0 && traced {
                    d = 2.0 * config.max_range_m;
                }
                let p = pose.rotation * k.unproject(u, v, d) + pose.position;
                let r = (glam::Vec2::new(p.x, p.z) - glam::Vec2::new(pose.position.x, pose.position.z)).length();
                if !(d.is_finite() && d > 0.0 && r.is_finite()) {
                    continue;
                }
                valid += 1;
                let height = p.y;
                if r <= config.max_range_m
                    && height >= config.obstacle_min_height_m
                    && height <= config.obstacle_max_height_m
                {
                    let (cr, cc) = g.cell_of(p.x, p.z);
                    if want.set_checked(cr, cc) {
                        obstacles += 1;
                    }
                }
            }
        }
        prop_assert_eq!(stats.valid_pixels, valid);
        prop_assert_eq!(stats.obstacle_points, obstacles);
        prop_assert_eq!(map.layer(Layer::Occupancy), &want);
    }
}

/// Found by the test above: a depth near `f32::MAX` whose world point
/// overflows once rotated made the ray's end infinite, and tracing the cells
/// to it overflowed `i64` (a panic in a debug build). Such a pixel is no
/// return.
#[test]
fn a_depth_whose_point_overflows_f32_is_no_return() {
    let k = Intrinsics::from_hfov(4, 3, HFOV);
    let pose = CameraPose {
        rotation: glam::Mat3::from_axis_angle(Vec3::new(1.0, 1.0, 0.0).normalize(), 0.7),
        position: Vec3::new(0.5, 1.0, -0.5),
    };
    let mut depth = vec![1.5f32; 12];
    depth[5] = 3.0e38;
    let mut map = MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
    let stats = map.integrate_depth(&depth, &k, &pose, 0.0).expect("update");
    assert_eq!(stats.valid_pixels, 11);
    assert!(stats.newly_explored > 0);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// A depth update recomputes only the frontier rows it can change, and
    /// counts the new cells in those rows only: after a run of updates from
    /// anywhere (the camera off the map included), the frontier is the one a
    /// full recomputation gives, and the counts add up to the explored cells.
    #[test]
    fn the_frontier_after_updates_is_the_full_recomputation(
        steps in prop::collection::vec(
            (-9.0f32..9.0, -9.0f32..9.0, -3.2f32..3.2, -0.4f32..0.4, 0.5f32..8.0, 0u32..4),
            1..6,
        ),
        (w, h) in (1usize..40, 1usize..30),
    ) {
        let k = Intrinsics::from_hfov(w, h, HFOV);
        let config = MapConfig { size: 256, max_size: 256, ..MapConfig::default() };
        let mut map = MapState::new(config, 0.3, -0.2).expect("config");
        let mut counted = 0;
        for (x, z, yaw, pitch, d, kind) in steps {
            let pose = CameraPose {
                rotation: glam::Mat3::from_euler(glam::EulerRot::YXZ, yaw, pitch, 0.0),
                position: Vec3::new(x, 1.0, z),
            };
            // A wall at `d`, empty rays (free to the range when traced), or
            // a mix with rays that return nothing.
            let depth: Vec<f32> = (0..w * h)
                .map(|i| match kind {
                    0 => d,
                    1 => 0.0,
                    _ => if i % 3 == 0 { f32::NAN } else { d * (1.0 + (i % 7) as f32 * 0.1) },
                })
                .collect();
            let traced = if kind == 1 { config.max_range_m } else { 0.0 };
            let s = map.integrate_depth_traced(&depth, &k, &pose, 0.0, traced).expect("update");
            counted += s.newly_explored;
            let mut full = map.clone();
            full.update_frontier();
            prop_assert_eq!(map.layer(Layer::Frontier), full.layer(Layer::Frontier));
        }
        prop_assert_eq!(counted, map.layer(Layer::Explored).count_ones());
    }
}
