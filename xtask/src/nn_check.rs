//! `cargo xtask nn-check`: runs ResNet18 or the map encoder on a reference
//! input, in evaluation and training mode and backward, and compares every
//! reference tensor present. The reference should be a float64 run: near a
//! ReLU input at 0 or a max-pool near-tie a float32 run (PyTorch's or ours)
//! may take the other branch, so a float32 reference is no ground truth
//! there. With `--peer` (PyTorch's float32 run of the same case) a tensor
//! passes within max(tolerance, 3 x the peer's error).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use nn::models::{MapEncoder, MapEncoderConfig, ResNet18};
use nn::{read_all, Grads, Graph, ParamStore, Rng, Tensor, Var, Workspace};

/// Arguments of `nn-check`.
#[derive(clap::Args, Debug, Clone)]
pub struct NnCheckArgs {
    /// Model weights (safetensors, PyTorch names).
    #[arg(long)]
    pub weights: PathBuf,
    /// Reference input and outputs (safetensors: x, y_eval, y_train, g, dx,
    /// d<param name>...). May be the weights file itself.
    #[arg(long)]
    pub io: PathBuf,
    /// Model; guessed from the weights' names when left out.
    #[arg(long, value_parser = ["resnet18", "map-encoder"])]
    pub model: Option<String>,
    /// Whether the weights' batch-norm statistics were saved before or after
    /// the reference's training-mode pass (`auto`: after when every
    /// `num_batches_tracked` is 1).
    #[arg(long, default_value = "auto", value_parser = ["auto", "before", "after"])]
    pub bn_stats: String,
    /// PyTorch's float32 outputs for the same case (e.g. `resnet18_io.safetensors`
    /// beside the float64 `resnet18_io64.safetensors`): its error against the
    /// reference is shown, and a tensor passes within 3 x that error when
    /// it is above the tolerance.
    #[arg(long)]
    pub peer: Option<PathBuf>,
    /// Threads for the kernels (0 = all).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

/// One compared tensor.
#[derive(Clone, Debug)]
pub struct Compared {
    /// Reference tensor name.
    pub name: String,
    /// Max abs error.
    pub max_abs: f32,
    /// Max abs error over the reference's max magnitude.
    pub rel: f32,
    /// Tolerance on `rel`: the command's, or 3 x the peer's error when that
    /// is larger.
    pub tol: f32,
    /// Share of elements whose error exceeds `tol` x the reference's max
    /// magnitude.
    pub beyond: f64,
    /// The peer's `rel`, when a peer was given and holds the tensor.
    pub peer_rel: Option<f32>,
    /// The reference's stored precision (`F64`, `F32`, ...).
    pub dtype: String,
}

/// The tensors of a reference file, with their stored precision.
struct Reference {
    tensors: HashMap<String, Tensor>,
    dtypes: HashMap<String, String>,
}

enum Model {
    Resnet(ResNet18),
    Map(MapEncoder),
}

impl Model {
    fn forward(&self, g: &mut Graph<'_>, x: Var) -> Result<Var> {
        Ok(match self {
            Model::Resnet(m) => m.forward(g, x)?,
            Model::Map(m) => m.forward(g, x)?,
        })
    }
}

fn read(path: &Path) -> Result<Reference> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let what = || format!("reading {}", path.display());
    Ok(Reference {
        tensors: read_all(&bytes).with_context(what)?,
        dtypes: nn::read_dtypes(&bytes).with_context(what)?,
    })
}

/// Builds the model and loads the weights; returns it with its store.
fn build(weights: &Path, model: Option<&str>, x_shape: &[usize]) -> Result<(Model, ParamStore)> {
    let bytes = std::fs::read(weights).with_context(|| format!("reading {}", weights.display()))?;
    let w = read_all(&bytes).with_context(|| format!("reading {}", weights.display()))?;
    let kind = match model {
        Some(m) => m.to_string(),
        None if w.contains_key("conv1.weight") => "resnet18".into(),
        None if w.contains_key("w.0.weight") => "map-encoder".into(),
        None => bail!(
            "{}: cannot tell the model from its tensor names; pass --model",
            weights.display()
        ),
    };
    let mut store = ParamStore::new();
    let mut rng = Rng::new(0);
    let (m, prefix) = if kind == "resnet18" {
        let classes = w.get("fc.weight").map(|t| t.shape()[0]);
        let cin = w.get("conv1.weight").map_or(3, |t| t.shape()[1]);
        (
            Model::Resnet(ResNet18::new(&mut store, "", cin, classes, &mut rng)?),
            "",
        )
    } else {
        let shape = |k: &str| -> Result<Vec<usize>> {
            Ok(w.get(k)
                .with_context(|| format!("{}: tensor {k:?} missing", weights.display()))?
                .shape()
                .to_vec())
        };
        let mut channels = [0usize; 7];
        for (i, c) in channels.iter_mut().enumerate() {
            *c = shape(&format!("w.{}.weight", 3 * i))?[0];
        }
        let cfg = MapEncoderConfig {
            in_channels: shape("w.0.weight")?[1],
            channels,
            input_size: x_shape.get(2).copied().unwrap_or(512),
            hidden: shape("w.22.weight")?[0],
        };
        (
            Model::Map(MapEncoder::new(&mut store, "", cfg, &mut rng)?),
            "w.",
        )
    };
    store
        .load_safetensors(&bytes, prefix, true)
        .with_context(|| format!("loading {}", weights.display()))?;
    Ok((m, store))
}

/// What one comparison is made against.
struct Against<'a> {
    io: &'a Reference,
    peer: Option<&'a Reference>,
}

impl Against<'_> {
    fn compare(&self, name: &str, got: &Tensor, tol: f32, out: &mut Vec<Compared>) -> Result<()> {
        let want = &self.io.tensors[name];
        let shape_ok = |t: &Tensor, what: &str| -> Result<()> {
            if t.shape() != want.shape() {
                bail!(
                    "{name}: {what} has shape {:?}, the reference {:?}",
                    t.shape(),
                    want.shape()
                );
            }
            Ok(())
        };
        shape_ok(got, "ours")?;
        let scale = want.max_abs().max(f32::MIN_POSITIVE);
        let peer_rel = match self.peer.and_then(|p| p.tensors.get(name)) {
            Some(p) => {
                shape_ok(p, "the peer's")?;
                Some(p.max_abs_diff(want)? / scale)
            }
            None => None,
        };
        let tol = tol.max(3.0 * peer_rel.unwrap_or(0.0));
        let max_abs = got.max_abs_diff(want)?;
        let over = got
            .data()
            .iter()
            .zip(want.data())
            .filter(|(g, w)| (*g - *w).abs() > tol * scale)
            .count();
        out.push(Compared {
            name: name.into(),
            max_abs,
            rel: max_abs / scale,
            tol,
            beyond: over as f64 / want.numel().max(1) as f64,
            peer_rel,
            dtype: self.io.dtypes.get(name).cloned().unwrap_or_default(),
        });
        Ok(())
    }
}

/// Runs the check; returns every comparison (the caller decides on failure).
pub fn check(a: &NnCheckArgs) -> Result<Vec<Compared>> {
    nn::set_threads(a.threads);
    let reference = read(&a.io)?;
    let peer = a.peer.as_deref().map(read).transpose()?;
    let against = Against {
        io: &reference,
        peer: peer.as_ref(),
    };
    let io = &reference.tensors;
    let x = io
        .get("x")
        .with_context(|| format!("{}: tensor \"x\" (the input) missing", a.io.display()))?;
    let (model, store) = build(&a.weights, a.model.as_deref(), x.shape())?;
    let mut out = Vec::new();
    let mut ws = Workspace::new();
    let after = match a.bn_stats.as_str() {
        "before" => false,
        "after" => true,
        _ => {
            let counters: Vec<f32> = store
                .ids()
                .filter(|&id| store.kind(id) == nn::Kind::Counter)
                .map(|id| store.get(id).data()[0])
                .collect();
            !counters.is_empty() && counters.iter().all(|&c| c == 1.0) && io.contains_key("y_train")
        }
    };
    let eval_store = if after {
        stats_before_training(&model, &store, x)?
    } else {
        store.clone()
    };
    if after {
        println!("batch-norm statistics in the weights include the reference's training pass (num_batches_tracked = 1); evaluating with the statistics before it");
    }
    if io.contains_key("y_eval") {
        let mut g = Graph::no_grad(&eval_store, ws);
        let xv = g.input_from(x);
        let y = model.forward(&mut g, xv)?;
        against.compare("y_eval", g.value(y), 1e-4, &mut out)?;
        ws = g.into_workspace();
    }
    if io.contains_key("y_train") {
        let mut grads = Grads::new();
        let mut g = Graph::new(&store, ws);
        g.set_train(true);
        let xv = g.leaf(x.clone());
        let y = model.forward(&mut g, xv)?;
        against.compare("y_train", g.value(y), 1e-3, &mut out)?;
        if let Some(seed) = io.get("g") {
            g.backward_with(y, seed, &mut grads)?;
            for name in io.keys() {
                if name == "dx" {
                    let got = g.leaf_grad(xv).context("no gradient for the input")?;
                    against.compare(name, got, 1e-3, &mut out)?;
                    continue;
                }
                let Some(pname) = name.strip_prefix('d') else {
                    continue;
                };
                let id = store.id(pname).with_context(|| {
                    format!(
                        "{}: {name:?} is not the gradient of a model parameter",
                        a.io.display()
                    )
                })?;
                let got = grads
                    .get(id)
                    .with_context(|| format!("no gradient computed for {pname}"))?;
                against.compare(name, got, 1e-3, &mut out)?;
            }
        }
    }
    if out.is_empty() {
        bail!(
            "{}: no reference output (y_eval, y_train) to compare",
            a.io.display()
        );
    }
    out.sort_by(|p, q| p.name.cmp(&q.name));
    Ok(out)
}

/// PyTorch's batch-norm momentum.
const BN_MOMENTUM: f32 = 0.1;

/// Undoes one training-mode pass on `x` of the running statistics in
/// `store`: with `batch` the statistics of that pass, the saved value is
/// `(1 - m) before + m batch`, so `before = (saved - m batch) / (1 - m)`.
fn stats_before_training(model: &Model, store: &ParamStore, x: &Tensor) -> Result<ParamStore> {
    let mut g = Graph::no_grad(store, Workspace::new());
    g.set_train(true);
    let xv = g.input_from(x);
    model.forward(&mut g, xv)?;
    let updates = g.take_buffer_updates();
    drop(g);
    let mut before = store.clone();
    let m = BN_MOMENTUM;
    let undone = updates
        .into_iter()
        .map(|(id, next)| {
            let saved = store.get(id).data();
            let d: Vec<f32> = if store.kind(id) == nn::Kind::Counter {
                saved.iter().map(|c| c - 1.0).collect()
            } else {
                // next = (1 - m) saved + m batch.
                saved
                    .iter()
                    .zip(next.data())
                    .map(|(&s, &n)| {
                        let batch = (n - (1.0 - m) * s) / m;
                        (s - m * batch) / (1.0 - m)
                    })
                    .collect()
            };
            Ok((id, Tensor::new(next.shape(), d)?))
        })
        .collect::<Result<Vec<_>>>()?;
    before.apply_updates(undone);
    Ok(before)
}

/// Runs the command: prints one line per tensor, fails above tolerance.
pub fn run(a: &NnCheckArgs) -> Result<()> {
    let rows = check(a)?;
    if rows.iter().any(|r| r.dtype != "F64") {
        println!(
            "note: some references are not float64; near a ReLU input at 0 or a max-pool \
             near-tie a float32 reference is no ground truth (make them with \
             make_nn_golden.py --float64, and pass PyTorch's float32 run as --peer)"
        );
    }
    println!("| tensor | reference | max abs error | relative | PyTorch float32 | tolerance | beyond tolerance | |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut bad = Vec::new();
    for r in &rows {
        let ok = r.rel <= r.tol;
        let peer = r.peer_rel.map_or("-".to_string(), |p| format!("{p:.3e}"));
        println!(
            "| {} | {} | {:.3e} | {:.3e} | {peer} | {:.1e} | {:.4} % | {} |",
            r.name,
            r.dtype,
            r.max_abs,
            r.rel,
            r.tol,
            100.0 * r.beyond,
            if ok { "ok" } else { "FAIL" }
        );
        if !ok {
            bad.push(r.name.clone());
        }
    }
    if !bad.is_empty() {
        bail!("above tolerance: {}", bad.join(", "));
    }
    Ok(())
}
