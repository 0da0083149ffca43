//! Twelve training steps of the map encoder (S=128, B=8 by default) at 1 thread, each with its time, minor page faults and
//! allocations: copy to crates/nn/tests/probe_alloc.rs, then
//!   cargo test --release -p nn --test probe_alloc -- --ignored --nocapture
//! The profile in col2im_stride2_alternated.txt is `perf record -e cpu-clock` of this binary (the system allocator), then
//! `perf report --no-children --sort symbol`.
use nn::models::{MapEncoder, MapEncoderConfig};
use nn::*;
#[global_allocator]
static A: std::alloc::System = std::alloc::System;
fn minflt() -> u64 {
    let s = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
    let rest = &s[s.rfind(')').unwrap() + 2..];
    rest.split(' ').nth(7).unwrap().parse().unwrap()
}
#[test]
#[ignore]
fn probe() {
    let side: usize = std::env::var("S").ok().and_then(|s| s.parse().ok()).unwrap_or(128);
    let batch: usize = std::env::var("B").ok().and_then(|s| s.parse().ok()).unwrap_or(8);
    let mut rng = Rng::new(0);
    let mut store = ParamStore::new();
    let cfg = MapEncoderConfig { input_size: side, ..MapEncoderConfig::default() };
    let enc = MapEncoder::new(&mut store, "", cfg, &mut rng).unwrap();
    let x = Tensor::new(&[batch, 5, side, side], (0..batch * 5 * side * side).map(|_| rng.uniform()).collect()).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    nn::set_threads(1);
    pool.install(|| {
        let mut ws = Some(Workspace::new());
        let mut grads = Grads::new();
        let mut held = Some(x.clone());
        for k in 0..12 {
            let f0 = minflt();
            let t0 = std::time::Instant::now();
            grads.zero();
            let mut g = Graph::new(&store, ws.take().unwrap());
            g.set_train(true);
            let xv = g.input(held.take().unwrap());
            let y = enc.forward(&mut g, xv).unwrap();
            let l = g.mean(y);
            g.backward(l, &mut grads).unwrap();
            let _u = g.take_buffer_updates();
            let (back, w) = g.into_workspace_keeping(Some(xv));
            held = back;
            ws = Some(w);
            println!("step {k}: {:.1} ms, {} minor faults; pooled {}", t0.elapsed().as_secs_f64() * 1e3, minflt() - f0, ws.as_ref().unwrap().pooled_bytes());
        }
    });
}
