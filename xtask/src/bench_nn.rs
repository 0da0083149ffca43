//! `cargo xtask bench nn`: ResNet18 and the map encoder, forward and
//! training step, and the option-critic network's PPO step with ResNet18
//! trained, beside PyTorch's CPU figures on this kind of machine.

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use agent::oc::{NetConfig, OptionCriticNet};
use anyhow::Result;
use nn::models::{Conv2d, Init, MapEncoder, MapEncoderConfig, ResNet18};
use nn::{Adam, AdamConfig, Grads, Graph, ParamStore, Rng, Tensor, Workspace};

use crate::bench_live::{Interleaved, PeerArgs, PeerSource};
use crate::bench_record::{Peer, Record, Summary};

/// PyTorch 2.15 CPU medians, ms (`data/peers/RESULTS.md`): (case, threads,
/// figure) -> ms.
fn torch_ms(case: &str, threads: usize, figure: &str) -> Option<f64> {
    Some(match (case, threads, figure) {
        ("resnet18_256_b1", 1, "fwd") => 50.6979,
        ("resnet18_256_b1", 1, "train") => 197.8082,
        ("resnet18_256_b8", 1, "fwd") => 348.0892,
        ("resnet18_256_b8", 1, "train") => 1080.2978,
        ("resnet18_128_b1", 1, "fwd") => 16.0288,
        ("resnet18_128_b1", 1, "train") => 101.9344,
        ("resnet18_128_b8", 1, "fwd") => 92.4401,
        ("resnet18_128_b8", 1, "train") => 316.3698,
        ("map_encoder_512_b1", 1, "fwd") => 21.8574,
        ("map_encoder_512_b1", 1, "fwd_bwd") => 100.5036,
        ("map_encoder_512_b8", 1, "fwd") => 186.4198,
        ("map_encoder_512_b8", 1, "fwd_bwd") => 898.4504,
        ("resnet18_256_b1", 2, "fwd") => 26.5108,
        ("resnet18_256_b1", 2, "train") => 109.2789,
        ("resnet18_256_b8", 2, "fwd") => 169.6387,
        ("resnet18_256_b8", 2, "train") => 554.7518,
        ("resnet18_128_b1", 2, "fwd") => 9.1504,
        ("resnet18_128_b1", 2, "train") => 60.6155,
        ("resnet18_128_b8", 2, "fwd") => 47.4304,
        ("resnet18_128_b8", 2, "train") => 181.1619,
        ("map_encoder_512_b1", 2, "fwd") => 12.6415,
        ("map_encoder_512_b1", 2, "fwd_bwd") => 54.7401,
        ("map_encoder_512_b8", 2, "fwd") => 83.7132,
        ("map_encoder_512_b8", 2, "fwd_bwd") => 591.7574,
        _ => return None,
    })
}

/// Peer medians, ms, by (case, threads, figure).
type PeerTable = HashMap<(String, usize, String), f64>;

/// One line of `xtask/peers/torch_nn.py`'s output.
#[derive(serde::Deserialize)]
struct PeerLine {
    case: String,
    threads: usize,
    figure: String,
    median: f64,
}

/// Reads the side-by-side peer figures: one JSON object per line with
/// `case`, `threads`, `figure` and `median` (ms).
///
/// # Errors
/// An unreadable file, or a line that is not such an object (the error
/// names the file and line).
pub fn read_peer_file(path: &Path) -> Result<PeerTable> {
    let lines =
        crate::bench_record::read_peer_lines(path, "a peer figure", "median", |p: &PeerLine| {
            p.median
        })?;
    Ok(lines
        .into_iter()
        .map(|p| ((p.case, p.threads, p.figure), p.median))
        .collect())
}

fn time_samples(
    min_samples: usize,
    min_time: Duration,
    mut f: impl FnMut() -> Result<()>,
) -> Result<Vec<f64>> {
    f()?; // warm-up: the workspace fills
    let mut samples = Vec::new();
    let start = Instant::now();
    while samples.len() < min_samples || start.elapsed() < min_time {
        let t = Instant::now();
        f()?;
        samples.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(samples)
}

/// A tensor of `shape` whose values `f` draws, in order.
fn drawn(shape: &[usize], f: impl FnMut() -> f32) -> Result<Tensor> {
    let n = shape.iter().product();
    Ok(Tensor::new(
        shape,
        std::iter::repeat_with(f).take(n).collect(),
    )?)
}

enum Net {
    Resnet(ResNet18),
    Map(MapEncoder),
    Conv(Conv2d),
    /// The option-critic network with a trainable ResNet18, as PPO trains
    /// it (`net.rgb_trainable = true`): the input is the states' maps.
    Oc(Box<OcCase>),
}

/// The option-critic case's other inputs: the states' RGB images and
/// agent states.
struct OcCase {
    net: OptionCriticNet,
    rgb: Tensor,
    state: Tensor,
}

impl Net {
    fn forward(&self, g: &mut Graph<'_>, x: nn::Var) -> Result<nn::Var> {
        Ok(match self {
            Net::Resnet(m) => m.forward(g, x)?,
            Net::Map(m) => m.forward(g, x)?,
            Net::Conv(m) => m.forward(g, x)?,
            Net::Oc(c) => {
                let rgb = g.input_from(&c.rgb);
                let features = c.net.rgb_features(g, rgb)?;
                let state = g.input_from(&c.state);
                let o = c.net.forward(g, x, Some(features), Some(state))?;
                g.concat(&[o.values, o.betas, o.nav_mean, o.look_mean])?
            }
        })
    }

    /// Whether the training step runs batch norm in train mode. PPO's
    /// updates run the option-critic in eval mode (statistics of the
    /// rollout's states, `norm_stats = "rollout"`), so its case does too.
    fn train_mode(&self) -> bool {
        !matches!(self, Net::Oc(_))
    }
}

/// A batch of `batch` rollout-like states for the option-critic case:
/// maps of 0 / 1 cells, RGB in [0, 1], and (cos, sin, time left).
fn oc_case(config: NetConfig, batch: usize, rng: &mut Rng) -> Result<(OcCase, Tensor, ParamStore)> {
    let mut store = ParamStore::new();
    let net = OptionCriticNet::new(&mut store, config, rng)?;
    let side = config.map_input;
    let maps = Tensor::new(
        &[batch, 5, side, side],
        (0..batch * 5 * side * side)
            .map(|_| f32::from(u8::from(rng.uniform() < 0.3)))
            .collect(),
    )?;
    let s = config.rgb_input;
    let rgb = Tensor::new(
        &[batch, 3, s, s],
        (0..batch * 3 * s * s).map(|_| rng.uniform()).collect(),
    )?;
    let state = Tensor::new(
        &[batch, 3],
        (0..batch)
            .flat_map(|_| {
                let yaw = rng.uniform() * std::f32::consts::TAU;
                [yaw.cos(), yaw.sin(), rng.uniform()]
            })
            .collect(),
    )?;
    Ok((OcCase { net, rgb, state }, maps, store))
}

/// One case: forward without a tape (eval), and a training step (train
/// mode forward, except the option-critic's, backward of the mean output,
/// and for ResNet and the option-critic an Adam step; the map encoder's
/// peer figure is forward + backward only).
#[allow(clippy::too_many_arguments)]
fn bench_case(
    name: &str,
    net: &Net,
    store: &mut ParamStore,
    x: &Tensor,
    threads: usize,
    adam: bool,
    quick: bool,
    peers: &mut PeerSource<PeerTable>,
    out: &mut Vec<Record>,
) -> Result<()> {
    let (samples, min_time) = match peers.round_samples() {
        Some(n) => (n, Duration::ZERO),
        None if quick => (2, Duration::from_millis(50)),
        None => (5, Duration::from_secs(2)),
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    nn::set_threads(threads);
    let mut ws = Some(Workspace::new());
    // The input is moved into each graph and taken back after, as a caller
    // holding its batch would: no copy in the timed step (PyTorch reads its
    // input in place).
    let mut held = Some(x.clone());
    let mut opt = Adam::new(AdamConfig::default());
    let mut grads = Grads::new();
    // Forward without a tape, or (`train`) the training step.
    let mut step = |train: bool| -> Result<()> {
        if !train {
            let mut g = Graph::no_grad(store, ws.take().unwrap_or_default());
            let xv = g.input(held.take().unwrap_or_else(|| x.clone()));
            net.forward(&mut g, xv)?;
            let (back, w) = g.into_workspace_keeping(Some(xv));
            (held, ws) = (back, Some(w));
            return Ok(());
        }
        grads.zero();
        let updates = {
            let mut g = Graph::new(store, ws.take().unwrap_or_default());
            g.set_train(net.train_mode());
            let xv = g.input(held.take().unwrap_or_else(|| x.clone()));
            let y = net.forward(&mut g, xv)?;
            let l = g.mean(y);
            g.backward(l, &mut grads)?;
            let u = g.take_buffer_updates();
            let (back, w) = g.into_workspace_keeping(Some(xv));
            (held, ws) = (back, Some(w));
            u
        };
        store.apply_updates(updates);
        if adam {
            opt.step(store, &grads);
        }
        Ok(())
    };
    let mut ours = |train: bool| pool.install(|| time_samples(samples, min_time, || step(train)));
    let train_fig = if adam { "train" } else { "fwd_bwd" };
    for (train, figure) in [(false, "fwd"), (true, train_fig)] {
        let (s, peer) = match peers {
            PeerSource::Live { peer, rounds, .. } => {
                let request = serde_json::json!({
                    "case": name,
                    "threads": threads,
                    "figure": figure,
                    "min_samples": samples,
                    "min_time_s": min_time.as_secs_f64(),
                });
                let r = Interleaved::run(*rounds, || ours(train), || peer.samples(&request))?;
                let (s, p) = r.summaries("PyTorch, interleaved");
                (s, Some(p))
            }
            PeerSource::File(t) => {
                let s = Summary::of(&ours(train)?);
                let m = t.get(&(name.to_string(), threads, figure.to_string()));
                (
                    s,
                    m.map(|&m| Peer::of_time("PyTorch, side by side", m, s.median)),
                )
            }
            PeerSource::Builtin => {
                let s = Summary::of(&ours(train)?);
                let m = torch_ms(name, threads, figure);
                (s, m.map(|m| Peer::of_time("PyTorch 2.15 CPU", m, s.median)))
            }
        };
        let beside = peer
            .as_ref()
            .map(|p| match p.paired {
                Some(r) => format!(
                    ", {} {:.1} ms ({r:.2}x paired, {:.2}x pooled)",
                    p.tool, p.median, p.speedup
                ),
                None => format!(", {} {:.1} ms ({:.2}x)", p.tool, p.median, p.speedup),
            })
            .unwrap_or_default();
        println!("{name} {figure} {threads} thr: {:.1} ms{beside}", s.median);
        out.push(Record {
            bench: "nn".into(),
            case: format!("{name} {figure}"),
            threads,
            figure: "ms".into(),
            summary: s,
            peer,
        });
    }
    Ok(())
}

/// Whether the case `name` runs under `LEXO_BENCH_NN_ONLY=only`: every case
/// when it is unset or names nothing, else those whose name holds any of
/// its comma-separated parts.
fn selected(only: Option<&str>, name: &str) -> bool {
    let mut parts = only
        .into_iter()
        .flat_map(|o| o.split(','))
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .peekable();
    parts.peek().is_none() || parts.any(|p| name.contains(p))
}

/// Runs the group.
///
/// # Errors
/// An unreadable peer file, a peer script that fails, or a model that
/// fails to build or run.
pub fn bench_nn(quick: bool, peers: PeerArgs<'_>) -> Result<Vec<Record>> {
    // glibc's dynamic mmap threshold otherwise returns PyTorch's large
    // buffers to the kernel after each step.
    let mut peers = PeerSource::start(
        peers,
        read_peer_file,
        "torch_nn.py",
        &[("MALLOC_MMAP_THRESHOLD_", "33554432")],
    )?;
    let mut out = Vec::new();
    let mut rng = Rng::new(0);
    let only = std::env::var("LEXO_BENCH_NN_ONLY").ok();
    let wanted = |name: &str| selected(only.as_deref(), name);
    let thread_counts: Vec<usize> = match std::env::var("LEXO_BENCH_NN_THREADS") {
        Ok(t) => vec![t
            .parse()
            .map_err(|_| anyhow::anyhow!("LEXO_BENCH_NN_THREADS: `{t}` is not a thread count"))?],
        Err(_) => vec![1, 2],
    };
    for threads in thread_counts {
        let mut store = ParamStore::new();
        let net = Net::Resnet(ResNet18::new(&mut store, "", 3, Some(1000), &mut rng)?);
        for size in [64usize, 128, 256] {
            for batch in [1usize, 8] {
                let name = format!("resnet18_{size}_b{batch}");
                if !wanted(&name) {
                    continue;
                }
                let x = drawn(&[batch, 3, size, size], || rng.normal())?;
                bench_case(
                    &name, &net, &mut store, &x, threads, true, quick, &mut peers, &mut out,
                )?;
            }
        }
        for side in [128usize, 256, 512] {
            let mut store = ParamStore::new();
            let net = Net::Map(MapEncoder::new(
                &mut store,
                "",
                MapEncoderConfig {
                    input_size: side,
                    ..MapEncoderConfig::default()
                },
                &mut rng,
            )?);
            // At 128 the last layer's output is one cell: batch norm in
            // train mode needs two images (PyTorch's too).
            let small = if side == 128 { 2 } else { 1 };
            for batch in [small, 8] {
                let name = format!("map_encoder_{side}_b{batch}");
                if !wanted(&name) {
                    continue;
                }
                let x = drawn(&[batch, 5, side, side], || rng.uniform())?;
                bench_case(
                    &name, &net, &mut store, &x, threads, false, quick, &mut peers, &mut out,
                )?;
            }
        }
        // The map encoder's convolutions one by one (batch 1), to see
        // which layers the gap to the peer comes from.
        let cfg = MapEncoderConfig::default();
        let (mut cin, mut side) = (cfg.in_channels, cfg.input_size);
        for (k, &cout) in cfg.channels.iter().enumerate() {
            let name = format!("map_conv{k}_{cin}x{cout}_{side}");
            if wanted(&name) {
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
                )?;
                let x = drawn(&[1, cin, side, side], || rng.uniform())?;
                let net = Net::Conv(conv);
                bench_case(
                    &name, &net, &mut store, &x, threads, false, quick, &mut peers, &mut out,
                )?;
            }
            cin = cout;
            side = side.div_ceil(2);
        }
        // A PPO update's step with ResNet18 trained (`net.rgb_trainable`):
        // the whole option-critic network on a minibatch of 32 states,
        // backward of the mean of its heads' outputs, an Adam step.
        for rgb_side in [64usize, 128] {
            let name = format!("oc_rgb_trainable_{rgb_side}_b32");
            if !wanted(&name) {
                continue;
            }
            let config = NetConfig {
                rgb_trainable: true,
                rgb_input: rgb_side,
                ..NetConfig::default()
            };
            let (case, maps, mut store) = oc_case(config, 32, &mut rng)?;
            let net = Net::Oc(Box::new(case));
            bench_case(
                &name, &net, &mut store, &maps, threads, true, quick, &mut peers, &mut out,
            )?;
        }
    }
    nn::set_threads(1);
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::selected;

    #[test]
    fn case_filter_takes_a_comma_separated_list() {
        assert!(selected(None, "map_encoder_512_b1"));
        assert!(selected(Some(""), "map_encoder_512_b1"));
        assert!(selected(Some(" , "), "map_encoder_512_b1"));
        assert!(selected(Some("map_encoder_512"), "map_encoder_512_b1"));
        assert!(!selected(Some("resnet18"), "map_encoder_512_b1"));
        let list = Some("resnet18_256_b8, map_encoder_512_b1");
        assert!(selected(list, "resnet18_256_b8"));
        assert!(selected(list, "map_encoder_512_b1"));
        assert!(!selected(list, "map_encoder_512_b8"));
        assert!(!selected(Some("resnet18_256_b8,"), "map_encoder_512_b1"));
    }

    use super::*;

    fn write(name: &str, text: &str) -> std::path::PathBuf {
        testkit::tmp_file(&format!("peer-{name}"), "peer.jsonl", text)
    }

    #[test]
    fn peer_file_lines_are_read_by_case_threads_and_figure() {
        let p = write(
            "ok",
            "{\"case\":\"map_encoder_512_b1\",\"threads\":2,\"figure\":\"fwd\",\"median\":12.5,\"min\":12.0,\"max\":13.0}\n\n\
             {\"case\":\"resnet18_128_b8\",\"threads\":1,\"figure\":\"train\",\"median\":300.0}\n",
        );
        let t = read_peer_file(&p).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(
            t[&("map_encoder_512_b1".to_string(), 2, "fwd".to_string())],
            12.5
        );
        assert!(!t.contains_key(&("map_encoder_512_b1".to_string(), 1, "fwd".to_string())));
    }

    #[test]
    fn bad_peer_lines_name_the_file_and_line() {
        let p = write(
            "bad",
            "{\"case\":\"a\",\"threads\":1,\"figure\":\"fwd\",\"median\":1}\n{\"case\":\"a\"}\n",
        );
        let e = format!("{:#}", read_peer_file(&p).unwrap_err());
        assert!(e.contains("peer.jsonl line 2"), "{e}");
        let p = write(
            "neg",
            "{\"case\":\"a\",\"threads\":1,\"figure\":\"fwd\",\"median\":-3}\n",
        );
        let e = format!("{:#}", read_peer_file(&p).unwrap_err());
        assert!(e.contains("line 1") && e.contains("median"), "{e}");
    }
}
