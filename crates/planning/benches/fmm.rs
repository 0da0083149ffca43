//! Criterion benches of fast marching on synthetic house-like grids (512 and
//! 1024 cells a side): rooms of about 4 m on a 5 cm grid, walls with doors.
#![allow(missing_docs)] // criterion_group! generates undocumented functions

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use planning::{dilate_disk, DilateScratch, DistanceField, Fmm, Mask, Order, SolveOptions};

/// Rooms of `room` cells with one-cell walls and a door in each wall.
fn rooms(n: usize, room: usize) -> Vec<bool> {
    let mut free = vec![true; n * n];
    for r in 0..n {
        for c in 0..n {
            let (wr, wc) = (r % room == 0, c % room == 0);
            let door_r = (r % room) > room / 2 - 4 && (r % room) < room / 2 + 4;
            let door_c = (c % room) > room / 2 - 4 && (c % room) < room / 2 + 4;
            if (wr && !door_c) || (wc && !door_r) {
                free[r * n + c] = false;
            }
        }
    }
    free
}

fn bench_fmm(c: &mut Criterion) {
    let mut g = c.benchmark_group("fmm_distance");
    g.sample_size(20);
    for n in [512usize, 1024] {
        let free = rooms(n, 80);
        let mask = Mask::new(n, n, &free).expect("shape");
        let goal = (n * 7 / 8 + 3, n * 6 / 7 + 2);
        g.throughput(Throughput::Elements((n * n) as u64));
        for order in [Order::First, Order::Second] {
            let mut fmm = Fmm::new();
            let mut field = DistanceField::new();
            let opts = SolveOptions {
                order,
                ..Default::default()
            };
            g.bench_with_input(BenchmarkId::new(format!("{order:?}"), n), &n, |b, _| {
                b.iter(|| {
                    fmm.distance(&mask, &[goal], &opts, &mut field)
                        .expect("solve")
                })
            });
        }
    }
    g.finish();
}

fn bench_dilate(c: &mut Criterion) {
    let n = 512;
    let free = rooms(n, 80);
    let blocked: Vec<bool> = free.iter().map(|f| !f).collect();
    let mut out = vec![false; n * n];
    let mut scratch = DilateScratch::default();
    let mut g = c.benchmark_group("dilate_disk");
    g.throughput(Throughput::Elements((n * n) as u64));
    g.bench_function("512 r=3.6", |b| {
        b.iter(|| dilate_disk(&blocked, n, n, 3.6, &mut scratch, &mut out))
    });
    g.finish();
}

criterion_group!(benches, bench_fmm, bench_dilate);
criterion_main!(benches);
