//! After warm-up, a fast-marching solve, a planner step and a map update
//! allocate nothing:
//! counted with a global allocator that tallies every allocation of this test
//! binary (one test function, so no other test allocates meanwhile).

use glam::Vec3;
use mapping::synthetic::BoxRoom;
use mapping::{CameraPose, Intrinsics, MapConfig, MapState, Pool};
use planning::{
    DistanceField, Fmm, Mask, Order, Planner, PlannerConfig, SolveOptions, Stop, Window,
};

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

fn allocations_during(f: impl FnOnce()) -> usize {
    let before = testkit::total_allocations();
    f();
    (testkit::total_allocations() - before) as usize
}

#[test]
fn hot_paths_allocate_nothing_after_warm_up() {
    // The counter sees allocations at all.
    assert!(allocations_during(|| drop(std::hint::black_box(vec![1u8; 10]))) > 0);

    let (rows, cols) = (200, 200);
    let mut free = vec![true; rows * cols];
    for c in 0..150 {
        free[100 * cols + c] = false;
    }
    let blocked: Vec<bool> = free.iter().map(|f| !f).collect();
    let mask = Mask::new(rows, cols, &free).expect("shape");
    let mut fmm = Fmm::new();
    let mut field = DistanceField::new();
    let speed = vec![1.5; rows * cols];
    let cases = [
        SolveOptions::default(),
        SolveOptions {
            order: Order::First,
            ..Default::default()
        },
        SolveOptions {
            window: Some(Window {
                row0: 20,
                col0: 20,
                rows: 150,
                cols: 170,
            }),
            ..Default::default()
        },
        SolveOptions {
            stop: Stop::Reached {
                cell: (10, 10),
                margin: 5.0,
            },
            ..Default::default()
        },
    ];
    // Warm-up: the largest solve of each kind grows the buffers.
    for opts in &cases {
        fmm.distance(&mask, &[(150, 30)], opts, &mut field)
            .expect("solve");
        fmm.travel_time(&mask, &speed, &[(150, 30)], opts, &mut field)
            .expect("solve");
    }
    for opts in &cases {
        let n = allocations_during(|| {
            fmm.distance(&mask, &[(150, 30)], opts, &mut field)
                .expect("solve");
            fmm.travel_time(&mask, &speed, &[(150, 30)], opts, &mut field)
                .expect("solve");
        });
        assert_eq!(n, 0, "{opts:?} allocated {n} times");
    }
    let mut planner = Planner::new(PlannerConfig {
        window_margin: Some(30),
        ..Default::default()
    });
    planner
        .plan(&blocked, rows, cols, (20, 20), (180, 40))
        .expect("plan");
    let n = allocations_during(|| {
        for step in 0..10 {
            planner
                .plan(&blocked, rows, cols, (20 + step, 20), (180, 40))
                .expect("plan");
        }
    });
    assert_eq!(n, 0, "planner steps allocated {n} times");

    // Map updates, frontier refresh and export.
    let room = BoxRoom::furnished();
    let k = Intrinsics::from_hfov(64, 64, 90f32.to_radians());
    let mut map = MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
    let poses: Vec<CameraPose> = (0..8)
        .map(|i| CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), i as f32 * 0.8))
        .collect();
    let depths: Vec<Vec<f32>> = poses
        .iter()
        .map(|p| {
            let mut d = vec![0.0; 64 * 64];
            room.render_depth(&k, p, 10.0, &mut d);
            d
        })
        .collect();
    let mut channels = vec![0.0f32; 5 * 128 * 128];
    map.integrate_depth(&depths[0], &k, &poses[0], 0.0)
        .expect("update");
    map.export_channels(4, Pool::Max, &mut channels)
        .expect("export");
    let n = allocations_during(|| {
        for (d, p) in depths.iter().zip(&poses) {
            map.integrate_depth(d, &k, p, 0.0).expect("update");
            map.set_agent(0.1, 0.2);
            map.export_channels(4, Pool::Max, &mut channels)
                .expect("export");
        }
    });
    assert_eq!(n, 0, "map updates allocated {n} times");
}
