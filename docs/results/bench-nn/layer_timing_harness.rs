//! Per-layer forward times of the map encoder (conv + batch norm + ReLU, eval, no tape), and whole-model forward scaling
//! from 1 to 2 threads, alternated in one process. Copy to crates/nn/tests/layer_timing.rs, then e.g.
//!   cargo test --release -p nn --test layer_timing -- --ignored --nocapture map_encoder_layers   (env: L=layer, NOBN=1, B=batch, S=side, T=threads)
//!   M=resnet S=64 B=32 cargo test --release -p nn --test layer_timing -- --ignored --nocapture scaling
use nn::models::{BatchNorm2d, Conv2d, Init, MapEncoder, MapEncoderConfig, ResNet18};
use nn::*;
use std::time::Instant;

#[test]
#[ignore]
fn map_encoder_layers() {
    let threads: usize = std::env::var("T")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(1);
    let batch: usize = std::env::var("B")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(8);
    let side0: usize = std::env::var("S")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(128);
    nn::set_threads(threads);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let mut rng = Rng::new(0);
    let chans = [32, 64, 128, 128, 256, 256, 256];
    let (mut cin, mut side) = (5usize, side0);
    let mut total = 0.0;
    let only_layer: Option<usize> = std::env::var("L").ok().and_then(|t| t.parse().ok());
    for (k, &cout) in chans.iter().enumerate() {
        if only_layer.is_some_and(|l| l != k) {
            let out = side.div_ceil(2);
            cin = cout;
            side = out;
            continue;
        }
        let mut store = ParamStore::new();
        let conv = Conv2d::new(
            &mut store,
            "c",
            cin,
            cout,
            3,
            2,
            1,
            true,
            Init::Default,
            &mut rng,
        )
        .unwrap();
        let bn = BatchNorm2d::new(&mut store, "b", cout).unwrap();
        let n = batch * cin * side * side;
        let x = Tensor::new(
            &[batch, cin, side, side],
            (0..n).map(|_| rng.uniform()).collect(),
        )
        .unwrap();
        let mut ws = Some(Workspace::new());
        let mut held = Some(x.clone());
        let mut step = || {
            let mut g = Graph::no_grad(&store, ws.take().unwrap());
            let xv = g.input(held.take().unwrap());
            let y = conv.forward(&mut g, xv).unwrap();
            if std::env::var("NOBN").is_err() {
                bn.forward_relu(&mut g, y).unwrap();
            }
            let (back, w) = g.into_workspace_keeping(Some(xv));
            held = back;
            ws = Some(w);
        };
        let pools: Vec<_> = (1..=2)
            .map(|t| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .unwrap()
            })
            .collect();
        let _ = &pool;
        let mut meds = [Vec::new(), Vec::new()];
        for _round in 0..4 {
            for t in [1usize, 2] {
                nn::set_threads(t);
                meds[t - 1].push(pools[t - 1].install(|| time_fwd(&mut step, 0.3)));
            }
        }
        let med = meds[threads - 1].iter().cloned().fold(f64::MAX, f64::min);
        let m1 = meds[0].iter().cloned().fold(f64::MAX, f64::min);
        let m2 = meds[1].iter().cloned().fold(f64::MAX, f64::min);
        println!(
            "   best of 4 rounds: 1 thr {m1:.3} ms, 2 thr {m2:.3} ms, scaling {:.2}x",
            m1 / m2
        );
        total += med;
        let out = side.div_ceil(2);
        let macs = (batch * cout * out * out * cin * 9) as f64;
        println!(
            "layer {k} {cin}x{cout} in {side}: {med:.3} ms  {:.1} GFLOP/s",
            2.0 * macs / med / 1e6
        );
        cin = cout;
        side = out;
    }
    println!("total {total:.3} ms");
}

fn time_fwd(f: &mut dyn FnMut(), secs: f64) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut times = Vec::new();
    let t0 = Instant::now();
    while times.len() < 10 || t0.elapsed().as_secs_f64() < secs {
        let t = Instant::now();
        f();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    times[times.len() / 2]
}

#[test]
#[ignore]
fn scaling() {
    let batch: usize = std::env::var("B")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(32);
    let side: usize = std::env::var("S")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(64);
    let model = std::env::var("M").unwrap_or("resnet".into());
    let only: Option<usize> = std::env::var("T").ok().and_then(|t| t.parse().ok());
    let mut rng = Rng::new(0);
    let mut store = ParamStore::new();
    let (net_r, net_m);
    let cin;
    if model == "resnet" {
        net_r = Some(ResNet18::new(&mut store, "", 3, Some(1000), &mut rng).unwrap());
        net_m = None;
        cin = 3;
    } else {
        net_r = None;
        net_m = Some(
            MapEncoder::new(
                &mut store,
                "",
                MapEncoderConfig {
                    input_size: side,
                    ..MapEncoderConfig::default()
                },
                &mut rng,
            )
            .unwrap(),
        );
        cin = 5;
    }
    let n = batch * cin * side * side;
    let x = Tensor::new(
        &[batch, cin, side, side],
        (0..n).map(|_| rng.uniform()).collect(),
    )
    .unwrap();
    let pools: Vec<_> = (1..=2)
        .map(|t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
        })
        .collect();
    let mut ws = Some(Workspace::new());
    let mut held = Some(x.clone());
    let mut step = || {
        let mut g = Graph::no_grad(&store, ws.take().unwrap());
        let xv = g.input(held.take().unwrap());
        match (&net_r, &net_m) {
            (Some(r), _) => {
                r.features(&mut g, xv).unwrap();
            }
            (_, Some(m)) => {
                m.forward(&mut g, xv).unwrap();
            }
            _ => unreachable!(),
        }
        let (back, w) = g.into_workspace_keeping(Some(xv));
        held = back;
        ws = Some(w);
    };
    for round in 0..3 {
        for t in 1..=2 {
            if only.is_some_and(|o| o != t) {
                continue;
            }
            nn::set_threads(t);
            let ms = pools[t - 1].install(|| time_fwd(&mut step, 1.0));
            println!("round {round} {model} {side} b{batch} threads {t}: {ms:.3} ms");
        }
    }
}
