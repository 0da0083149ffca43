//! Criterion benches of the map update (depth image -> layers), frontier
//! extraction and export, on a 512 x 512 map in an analytic furnished room.
#![allow(missing_docs)] // criterion_group! generates undocumented functions

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use glam::Vec3;
use mapping::synthetic::BoxRoom;
use mapping::{CameraPose, Intrinsics, MapConfig, MapState, Pool};

fn bench_update(c: &mut Criterion) {
    let room = BoxRoom::furnished();
    let mut g = c.benchmark_group("integrate_depth");
    for size in [64usize, 128, 256] {
        let k = Intrinsics::from_hfov(size, size, 90f32.to_radians());
        let pose = CameraPose::from_yaw(Vec3::new(0.3, 1.25, 0.2), 0.4);
        let mut depth = vec![0.0; size * size];
        room.render_depth(&k, &pose, 10.0, &mut depth);
        let mut map = MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
        g.throughput(Throughput::Elements((size * size) as u64));
        g.bench_with_input(BenchmarkId::from_parameter(size), &size, |b, _| {
            b.iter(|| map.integrate_depth(&depth, &k, &pose, 0.0).expect("update"))
        });
    }
    g.finish();
}

fn bench_frontier_and_export(c: &mut Criterion) {
    let room = BoxRoom::furnished();
    let k = Intrinsics::from_hfov(128, 128, 90f32.to_radians());
    let mut map = MapState::new(MapConfig::default(), 0.0, 0.0).expect("config");
    let mut depth = vec![0.0; 128 * 128];
    for i in 0..12 {
        let pose = CameraPose::from_yaw(Vec3::new(0.0, 1.25, 0.0), i as f32 * 30f32.to_radians());
        room.render_depth(&k, &pose, 10.0, &mut depth);
        map.integrate_depth(&depth, &k, &pose, 0.0).expect("update");
    }
    c.bench_function("update_frontier 512", |b| b.iter(|| map.update_frontier()));
    let mut out = vec![0.0f32; 5 * 128 * 128];
    c.bench_function("export 512 -> 128 max", |b| {
        b.iter(|| map.export_channels(4, Pool::Max, &mut out).expect("export"))
    });
    let mut crop = vec![0.0f32; 5 * 128 * 128];
    c.bench_function("egocentric crop 128 rotated", |b| {
        b.iter(|| {
            map.egocentric_crop(0.0, 0.0, Some(0.3), 128, 2, &mut crop)
                .expect("crop")
        })
    });
}

criterion_group!(benches, bench_update, bench_frontier_and_export);
criterion_main!(benches);
