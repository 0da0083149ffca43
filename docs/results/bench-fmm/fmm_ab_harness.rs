//! Throwaway A/B: the kept solver (`fmm_base`) against the working one,
//! alternating solve by solve in one process.
use planning::{fmm_base, DistanceField, Fmm, Mask, Order, SolveOptions};
use std::time::Instant;

fn read_pgm(path: &str) -> (usize, usize, Vec<bool>) {
    let b = std::fs::read(path).unwrap();
    let mut fields = Vec::new();
    let mut i = 0;
    while fields.len() < 4 {
        while b[i].is_ascii_whitespace() {
            i += 1;
        }
        let s = i;
        while !b[i].is_ascii_whitespace() {
            i += 1;
        }
        fields.push(String::from_utf8_lossy(&b[s..i]).to_string());
    }
    i += 1;
    let (w, h): (usize, usize) = (fields[1].parse().unwrap(), fields[2].parse().unwrap());
    (h, w, b[i..i + w * h].iter().map(|&v| v != 0).collect())
}

/// The options of one order, the base and working solvers, and their fields.
fn pair(
    order: Order,
) -> (
    SolveOptions,
    fmm_base::Fmm,
    Fmm,
    DistanceField,
    DistanceField,
) {
    let opts = SolveOptions {
        order,
        ..Default::default()
    };
    (
        opts,
        fmm_base::Fmm::new(),
        Fmm::new(),
        DistanceField::new(),
        DistanceField::new(),
    )
}

/// Whether every value of the two fields has the same bits.
fn same_bits(a: &DistanceField, b: &DistanceField) -> bool {
    a.data()
        .iter()
        .zip(b.data())
        .all(|(x, y)| x.to_bits() == y.to_bits())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let pairs: usize = args.get(1).map_or(200, |s| s.parse().unwrap());
    let (mut rows, mut cols, mut free) = read_pgm("data/peers/fmm/grid_house_512.pgm");
    let mut goal = (447, 437);
    let up = args.get(2).is_some_and(|s| s == "1024");
    if up {
        let mut f = vec![false; 4 * rows * cols];
        for r in 0..2 * rows {
            for c in 0..2 * cols {
                f[r * 2 * cols + c] = free[(r / 2) * cols + c / 2];
            }
        }
        (rows, cols, free, goal) = (2 * rows, 2 * cols, f, (2 * goal.0, 2 * goal.1));
    }
    if args.get(3).is_some_and(|s| s == "boxed") {
        // Goal walled in: the solve is its set-up and copy-out only.
        for (dr, dc) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
            free[((goal.0 as i64 + dr) as usize) * cols + (goal.1 as i64 + dc) as usize] = false;
        }
    }
    let mask = Mask::new(rows, cols, &free).unwrap();
    if let Ok(k) = std::env::var("ONLY_NEW") {
        // One order, the working solver alone (for instruction counts).
        let order = if k == "1" {
            Order::First
        } else {
            Order::Second
        };
        let opts = SolveOptions {
            order,
            ..Default::default()
        };
        let (mut b, mut fb) = (Fmm::new(), DistanceField::new());
        for _ in 0..pairs {
            b.distance(&mask, &[goal], &opts, &mut fb).unwrap();
        }
        return;
    }
    if std::env::var("TT_CHECK").is_ok() {
        // Travel time with a varying speed: the two solvers' bits compared.
        let speed: Vec<f64> = (0..rows * cols)
            .map(|i| {
                0.3 + 0.7
                    * ((i % cols) as f64 * 0.05).sin().abs()
                    * ((i / cols) as f64 * 0.031).cos().abs()
            })
            .collect();
        for order in [Order::Second, Order::First] {
            let (opts, mut a, mut b, mut fa, mut fb) = pair(order);
            a.travel_time(&mask, &speed, &[goal], &opts, &mut fa)
                .unwrap();
            b.travel_time(&mask, &speed, &[goal], &opts, &mut fb)
                .unwrap();
            let same = same_bits(&fa, &fb);
            let finite = fb.data().iter().filter(|x| x.is_finite()).count();
            println!("{rows} {order:?} travel time: bit-identical {same}, {finite} finite");
        }
        return;
    }
    for order in [Order::Second, Order::First] {
        let (opts, mut a, mut b, mut fa, mut fb) = pair(order);
        let (mut ta, mut tb, mut ratio) = (vec![], vec![], vec![]);
        for k in 0..pairs + 2 {
            let mut run_a = || {
                let t = Instant::now();
                a.distance(&mask, &[goal], &opts, &mut fa).unwrap();
                t.elapsed().as_secs_f64() * 1e3
            };
            let mut run_b = || {
                let t = Instant::now();
                b.distance(&mask, &[goal], &opts, &mut fb).unwrap();
                t.elapsed().as_secs_f64() * 1e3
            };
            // Who goes first alternates.
            let (da, db) = if k % 2 == 0 {
                let da = run_a();
                (da, run_b())
            } else {
                let db = run_b();
                (run_a(), db)
            };
            if k >= 2 {
                ta.push(da);
                tb.push(db);
                ratio.push(db / da);
            }
        }
        let same = same_bits(&fa, &fb);
        let med = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        println!(
            "{rows} {order:?}: base {:.3} ms, new {:.3} ms, new/base per pair median {:.3} (q25 {:.3} q75 {:.3}), bit-identical {same}",
            med(&mut ta),
            med(&mut tb),
            med(&mut ratio),
            ratio[ratio.len() / 4],
            ratio[3 * ratio.len() / 4]
        );
    }
}
