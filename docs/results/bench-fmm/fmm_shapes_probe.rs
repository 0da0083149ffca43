//! Throwaway: time per solved cell on empty grids of several shapes.
use planning::{DistanceField, Fmm, Mask, Order, SolveOptions};
use std::time::Instant;
fn main() {
    for round in 0..3 {
        for (rows, cols, goal) in [
            (64usize, 64usize, (32usize, 32usize)),
            (4096, 64, (0, 32)),
            (64, 4096, (32, 0)),
            (512, 512, (256, 256)),
            (512, 512, (0, 256)),
            (512, 512, (256, 0)),
        ] {
            let free = vec![true; rows * cols];
            let mask = Mask::new(rows, cols, &free).unwrap();
            let opts = SolveOptions { order: Order::Second, ..Default::default() };
            let mut f = Fmm::new();
            let mut out = DistanceField::new();
            let reps = (8_000_000 / (rows * cols)).max(5);
            let mut best = f64::MAX;
            for _ in 0..reps {
                let t = Instant::now();
                f.distance(&mask, &[goal], &opts, &mut out).unwrap();
                best = best.min(t.elapsed().as_secs_f64());
            }
            println!("round {round} {rows}x{cols} goal {goal:?}: {:.1} ns/cell", best * 1e9 / (rows * cols) as f64);
        }
    }
}
