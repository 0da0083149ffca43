//! Whole-model training steps (train-mode batch norm, backward of the
//! mean output) with the switch `nn::STRIDE2_ON` on ("fused" column) or
//! off ("separate"), alternated in one process, round by round, at 1 and
//! 2 threads. Copy to crates/nn/tests/fuse_ab.rs and apply
//! col2im_stride2_timing.patch (the switch), then
//!   cargo test --release -p nn --test fuse_ab -- --ignored --nocapture   (env: R=rounds, CASES=a,b)
use nn::models::{MapEncoder, MapEncoderConfig, ResNet18};
use nn::*;
use std::sync::atomic::Ordering;
use std::time::Instant;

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
fn fused_against_separate() {
    let rounds: usize = std::env::var("R").ok().and_then(|t| t.parse().ok()).unwrap_or(6);
    let want = std::env::var("CASES").unwrap_or_else(|_| {
        "map_128_8,map_256_8,map_512_1,resnet_128_8,resnet_64_1,resnet_256_1".into()
    });
    let pools: Vec<_> = (1..=2)
        .map(|t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap())
        .collect();
    for case in want.split(',') {
        let parts: Vec<&str> = case.split('_').collect();
        let (side, batch): (usize, usize) = (parts[1].parse().unwrap(), parts[2].parse().unwrap());
        let mut rng = Rng::new(0);
        let mut store = ParamStore::new();
        let (mr, mm, cin) = if parts[0] == "resnet" {
            (Some(ResNet18::new(&mut store, "", 3, Some(1000), &mut rng).unwrap()), None, 3)
        } else {
            let cfg = MapEncoderConfig { input_size: side, ..MapEncoderConfig::default() };
            (None, Some(MapEncoder::new(&mut store, "", cfg, &mut rng).unwrap()), 5)
        };
        let n = batch * cin * side * side;
        let x = Tensor::new(&[batch, cin, side, side], (0..n).map(|_| rng.uniform()).collect()).unwrap();
        let mut ws = Some(Workspace::new());
        let mut held = Some(x.clone());
        let mut grads = Grads::new();
        let mut step = || {
            grads.zero();
            let mut g = Graph::new(&store, ws.take().unwrap());
            g.set_train(true);
            let xv = g.input(held.take().unwrap());
            let y = match (&mr, &mm) {
                (Some(r), _) => r.forward(&mut g, xv).unwrap(),
                (_, Some(m)) => m.forward(&mut g, xv).unwrap(),
                _ => unreachable!(),
            };
            let l = g.mean(y);
            g.backward(l, &mut grads).unwrap();
            let _ = g.take_buffer_updates();
            let (back, w) = g.into_workspace_keeping(Some(xv));
            held = back;
            ws = Some(w);
        };
        let only_t: Option<usize> = std::env::var("T").ok().and_then(|t| t.parse().ok());
        for t in [1usize, 2] {
            if only_t.is_some_and(|o| o != t) {
                continue;
            }
            nn::set_threads(t);
            let mut ratios = Vec::new();
            let mut line = String::new();
            for r in 0..rounds {
                let mut ms = [0.0; 2];
                let order = if r % 2 == 0 { [true, false] } else { [false, true] };
                let keep = std::env::var("ONLY").ok();
                for fused in order {
                    if keep.as_deref().is_some_and(|k| (k == "fused") != fused) {
                        ms[usize::from(fused)] = 1.0;
                        continue;
                    }
                    STRIDE2_ON.store(fused, Ordering::Relaxed);
                    ms[usize::from(fused)] = pools[t - 1].install(|| time_fwd(&mut step, 0.5));
                }
                ratios.push(ms[0] / ms[1]);
                line += &format!(" {:.3}/{:.3}", ms[0], ms[1]);
            }
            STRIDE2_ON.store(true, Ordering::Relaxed);
            let gm = (ratios.iter().map(|r| r.ln()).sum::<f64>() / ratios.len() as f64).exp();
            let rs: Vec<String> = ratios.iter().map(|r| format!("{r:.3}")).collect();
            println!("{case} {t} thr: separate/fused ms{line}; speed-up {gm:.3} (rounds {})", rs.join(" "));
        }
    }
}
