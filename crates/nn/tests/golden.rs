//! ResNet18 and the map encoder, outputs and gradients, against float64
//! PyTorch at 25 (seed, input size, batch) cases, sizes 48-512, batches 1, 2
//! and 8, one and two threads. The weights, the input and the upstream
//! gradient come from the counter-based hash that `data/make_golden.py` uses
//! too; each fixture holds the biases that keep every ReLU input and every
//! max-pool window away from a branch point (so that float64 is a ground
//! truth for float32; see the script), the references at 1024 evenly spaced
//! elements per tensor, and PyTorch float32's own error. A tensor fails where
//! our error exceeds max(1e-3, 3 x PyTorch float32's).

use std::collections::HashMap;
use std::path::PathBuf;

use nn::models::{MapEncoder, MapEncoderConfig, ResNet18};
use nn::{read_all, read_metadata, Grads, Graph, Kind, ParamStore, Rng, Tensor, Var, Workspace};

/// The 24-bit hash values of `(seed, name)` at indices `0..n`.
fn hash24(seed: u64, name: &str, n: usize) -> impl Iterator<Item = u32> {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for b in name.bytes() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01B3);
    }
    let key = h ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    (0..n as u64).map(move |i| {
        let mut z = key.wrapping_add(i).wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as u32
    })
}

/// `offset + scale * u`, `u` uniform in [-1, 1) on a 2^-23 grid.
fn hashed(seed: u64, name: &str, shape: &[usize], scale: f32, offset: f32) -> Tensor {
    let n = shape.iter().product();
    let data = hash24(seed, name, n)
        .map(|k| offset + scale * (k as f32 * 2f32.powi(-23) - 1.0))
        .collect();
    Tensor::new(shape, data).expect("shape")
}

/// Every entry of the store drawn as the script draws it.
fn fill(store: &mut ParamStore, seed: u64) {
    let ids: Vec<_> = store.ids().collect();
    for id in ids {
        let name = store.name(id).to_string();
        let shape = store.get(id).shape().to_vec();
        let leaf = name.rsplit('.').next().unwrap_or("");
        let t = match (store.kind(id), leaf) {
            (Kind::Counter, _) => Tensor::zeros(&shape),
            (_, "running_mean") => hashed(seed, &name, &shape, 0.1, 0.0),
            (_, "running_var") => hashed(seed, &name, &shape, 0.5, 1.0),
            (_, "weight") if shape.len() == 1 => hashed(seed, &name, &shape, 0.25, 1.0),
            (_, "bias") => hashed(seed, &name, &shape, 0.1, 0.0),
            _ => {
                let fan_in: usize = shape[1..].iter().product();
                let scale = (6.0f64 / fan_in as f64).sqrt() as f32;
                hashed(seed, &name, &shape, scale, 0.0)
            }
        };
        *store.get_mut(id) = t;
    }
}

enum Model {
    Resnet(ResNet18),
    Map(MapEncoder),
}

impl Model {
    fn forward(&self, g: &mut Graph<'_>, x: Var) -> Var {
        match self {
            Model::Resnet(m) => m.forward(g, x),
            Model::Map(m) => m.forward(g, x),
        }
        .expect("forward")
    }
}

struct Row {
    tensor: String,
    ours: f64,
    torch: f64,
    beyond: usize,
    n: usize,
}

/// Runs one fixture; returns its rows.
fn run_case(path: &PathBuf, threads: usize) -> Vec<Row> {
    let bytes = std::fs::read(path).expect("fixture");
    let refs = read_all(&bytes).expect("fixture tensors");
    let meta = read_metadata(&bytes).expect("fixture metadata");
    let num = |k: &str| -> f64 { meta[k].parse().expect("number in metadata") };
    let (seed, res, batch) = (
        num("seed") as u64,
        num("res") as usize,
        num("batch") as usize,
    );
    let train_grads = meta["grad_mode"] == "train";
    let mut store = ParamStore::new();
    let mut rng = Rng::new(0);
    let (model, x, outputs) = if meta["model"] == "resnet18" {
        let m = ResNet18::new(&mut store, "", 3, Some(1000), &mut rng).expect("resnet");
        let x = hashed(seed, "x", &[batch, 3, res, res], 1.0, 0.0);
        (Model::Resnet(m), x, 1000)
    } else {
        let cfg = MapEncoderConfig {
            input_size: res,
            ..MapEncoderConfig::default()
        };
        let m = MapEncoder::new(&mut store, "", cfg, &mut rng).expect("map encoder");
        let cells = hash24(seed, "x", batch * 5 * res * res)
            .map(|k| if k < 5_033_165 { 1.0 } else { 0.0 })
            .collect();
        let x = Tensor::new(&[batch, 5, res, res], cells).expect("shape");
        (Model::Map(m), x, 256)
    };
    fill(&mut store, seed);
    for (name, t) in &refs {
        if let Some(p) = name.strip_prefix("bias.") {
            let id = store
                .id(p)
                .unwrap_or_else(|| panic!("{p} is not in the model"));
            *store.get_mut(id) = t.clone();
        }
    }
    let seed_grad = hashed(seed, "g", &[batch, outputs], 1.0, 0.0);
    nn::set_threads(threads);
    let mut got: HashMap<String, Tensor> = HashMap::new();
    let mut ws = Workspace::new();
    for train in [false, true] {
        let mut g = Graph::new(&store, ws);
        g.set_train(train);
        let xv = g.leaf(x.clone());
        let y = model.forward(&mut g, xv);
        let label = if train { "y_train" } else { "y_eval" };
        got.insert(label.into(), g.value(y).clone());
        if train == train_grads {
            let mut grads = Grads::new();
            g.backward_with(y, &seed_grad, &mut grads)
                .expect("backward");
            got.insert("dx".into(), g.leaf_grad(xv).expect("dx").clone());
            for id in store.ids() {
                if let Some(t) = grads.get(id) {
                    got.insert(format!("d{}", store.name(id)), t.clone());
                }
            }
        }
        ws = g.into_workspace();
    }
    nn::set_threads(1);
    let mut rows = Vec::new();
    for (name, want) in &refs {
        if name.starts_with("bias.") {
            continue;
        }
        let ours = got
            .get(name)
            .unwrap_or_else(|| panic!("{}: nothing computed for {name}", path.display()));
        let scale = num(&format!("scale.{name}"));
        let torch = num(&format!("err32.{name}"));
        let bound = 1e-3f64.max(3.0 * torch);
        let n = ours.numel();
        let k = want.numel();
        let (mut worst, mut beyond) = (0.0f64, 0);
        for (i, &w) in want.data().iter().enumerate() {
            let o = ours.data()[(i * n) / k];
            let e = (f64::from(o) - f64::from(w)).abs() / scale;
            worst = worst.max(e);
            beyond += usize::from(e > bound);
        }
        rows.push(Row {
            tensor: name.clone(),
            ours: worst,
            torch,
            beyond,
            n: k,
        });
    }
    rows
}

#[test]
fn resnet18_and_map_encoder_match_float64_pytorch_at_every_size() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("tests/data/golden")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    files.sort();
    assert!(files.len() >= 20, "{} fixtures", files.len());
    let mut failures = Vec::new();
    for (i, f) in files.iter().enumerate() {
        let threads = 1 + i % 2;
        let rows = run_case(f, threads);
        let worst = rows.iter().map(|r| r.ours).fold(0.0, f64::max);
        let torch = rows.iter().map(|r| r.torch).fold(0.0, f64::max);
        let case = f.file_stem().and_then(|s| s.to_str()).unwrap_or("?");
        println!("{case} ({threads} threads): ours {worst:.2e}, PyTorch float32 {torch:.2e}");
        for r in rows.iter().filter(|r| r.beyond > 0) {
            failures.push(format!(
                "{case} {}: {:.2e} (PyTorch float32 {:.2e}), {} of {} sampled elements beyond",
                r.tensor, r.ours, r.torch, r.beyond, r.n
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
