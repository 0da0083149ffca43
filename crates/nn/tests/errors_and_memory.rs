//! Typed errors for bad shapes and bad safetensors, checkpoints that
//! round-trip, and training steps that stop allocating once warm.

use nn::models::{MapEncoder, MapEncoderConfig, ResNet18};
use nn::{Adam, AdamConfig, Grads, Graph, NnError, ParamStore, Rng, Tensor, Workspace};

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

fn shape_err(e: NnError) -> (String, Vec<usize>, Vec<usize>) {
    match e {
        NnError::Shape { op, a, b, .. } => (op.to_string(), a, b),
        other => panic!("expected a shape error, got {other}"),
    }
}

#[test]
fn shape_mismatches_name_the_op_and_both_shapes() {
    let store = ParamStore::new();
    let mut g = Graph::new(&store, Workspace::new());
    let x = g.input(Tensor::zeros(&[1, 3, 8, 8]));
    let w = g.input(Tensor::zeros(&[4, 2, 3, 3]));
    let e = g.conv2d(x, w, None, 1, 1).expect_err("channels differ");
    let msg = e.to_string();
    assert_eq!(
        shape_err(e),
        ("conv2d".into(), vec![1, 3, 8, 8], vec![4, 2, 3, 3])
    );
    assert!(
        msg.contains("conv2d") && msg.contains("[1, 3, 8, 8]") && msg.contains("[4, 2, 3, 3]"),
        "{msg}"
    );
    let a = g.input(Tensor::zeros(&[2, 5]));
    let lw = g.input(Tensor::zeros(&[3, 4]));
    assert_eq!(
        shape_err(g.linear(a, lw, None).expect_err("features")),
        ("linear".into(), vec![2, 5], vec![3, 4])
    );
    let b = g.input(Tensor::zeros(&[5, 2]));
    assert_eq!(
        shape_err(g.add(a, b).expect_err("add")),
        ("add".into(), vec![2, 5], vec![5, 2])
    );
    assert_eq!(shape_err(g.mse(a, b).expect_err("mse")).0, "mse");
    assert_eq!(
        shape_err(g.concat(&[a, x]).expect_err("concat")).0,
        "concat"
    );
    assert_eq!(
        shape_err(g.gather(a, &[0, 7]).expect_err("index")).0,
        "gather"
    );
    assert_eq!(
        shape_err(g.max_pool2d(a, 3, 2, 1).expect_err("not 4-d")).0,
        "max_pool2d"
    );
    // Too small for the kernel.
    let tiny = g.input(Tensor::zeros(&[1, 3, 2, 2]));
    let big = g.input(Tensor::zeros(&[1, 3, 5, 5]));
    assert_eq!(
        shape_err(g.conv2d(tiny, big, None, 1, 0).expect_err("small")).0,
        "conv2d"
    );
    // A non-scalar root needs a seed.
    assert_eq!(
        shape_err(g.backward(a, &mut Grads::new()).expect_err("root")).0,
        "backward"
    );
    drop(g);
    // No backward without a tape.
    let mut g = Graph::no_grad(&store, Workspace::new());
    let s = g.input(Tensor::scalar(1.0));
    assert!(matches!(
        g.backward(s, &mut Grads::new()),
        Err(NnError::Graph(_))
    ));
}

#[test]
fn checkpoints_round_trip_and_bad_files_name_the_tensor() {
    let mut rng = Rng::new(3);
    let mut store = ParamStore::new();
    let cfg = MapEncoderConfig {
        input_size: 32,
        channels: [4, 4, 8, 8, 8, 8, 8],
        hidden: 16,
        ..MapEncoderConfig::default()
    };
    MapEncoder::new(&mut store, "enc", cfg.clone(), &mut rng).expect("encoder");
    let bytes = store.to_safetensors(None).expect("save");
    // Round trip into a freshly initialised copy with other values.
    let mut other = ParamStore::new();
    MapEncoder::new(&mut other, "enc", cfg.clone(), &mut Rng::new(99)).expect("encoder");
    let name = "enc.0.weight";
    assert_ne!(store.by_name(name), other.by_name(name));
    other.load_safetensors(&bytes, "", true).expect("load");
    for id in store.ids() {
        assert_eq!(store.get(id), other.get(id), "{}", store.name(id));
    }
    // Truncated: the error names a tensor whose data is cut.
    let cut = &bytes[..bytes.len() - 10];
    match other.load_safetensors(cut, "", true) {
        Err(NnError::SafeTensors {
            tensor: Some(t),
            what,
        }) => {
            assert!(store.id(&t).is_some(), "{t}: {what}");
            assert!(what.contains("truncated"), "{what}");
        }
        other => panic!("expected a tensor-naming error, got {other:?}"),
    }
    // Header cut.
    assert!(matches!(
        other.load_safetensors(&bytes[..20], "", true),
        Err(NnError::SafeTensors { .. })
    ));
    // A model with other sizes: the mismatching tensor is named.
    let mut wider = ParamStore::new();
    MapEncoder::new(
        &mut wider,
        "enc",
        MapEncoderConfig { hidden: 32, ..cfg },
        &mut Rng::new(1),
    )
    .expect("encoder");
    match wider.load_safetensors(&bytes, "", true) {
        Err(NnError::SafeTensors {
            tensor: Some(t),
            what,
        }) => assert!(
            t.starts_with("enc.2") && what.contains("shape"),
            "{t}: {what}"
        ),
        other => panic!("expected a shape error naming the tensor, got {other:?}"),
    }
    // Strict loading refuses files that miss a tensor.
    let mut extra = ParamStore::new();
    MapEncoder::new(
        &mut extra,
        "enc",
        MapEncoderConfig {
            input_size: 32,
            channels: [4, 4, 8, 8, 8, 8, 8],
            hidden: 16,
            ..MapEncoderConfig::default()
        },
        &mut Rng::new(1),
    )
    .expect("encoder");
    extra
        .add("head.weight", nn::Kind::Param, Tensor::zeros(&[2]))
        .expect("add");
    match extra.load_safetensors(&bytes, "", true) {
        Err(NnError::SafeTensors {
            tensor: Some(t), ..
        }) => assert_eq!(t, "head.weight"),
        other => panic!("expected a missing-tensor error, got {other:?}"),
    }
    assert!(extra.load_safetensors(&bytes, "", false).is_ok());
}

#[test]
fn resnet18_has_torchvision_names_and_sizes() {
    let mut store = ParamStore::new();
    ResNet18::new(&mut store, "", 3, Some(1000), &mut Rng::new(0)).expect("resnet");
    // torchvision resnet18: 11,689,512 parameters; 62 parameter tensors,
    // 60 buffers (3 per batch norm, 20 batch norms).
    assert_eq!(store.num_trainable(), 11_689_512);
    assert_eq!(store.len(), 62 + 60);
    for name in [
        "conv1.weight",
        "bn1.running_var",
        "layer1.1.conv2.weight",
        "layer4.0.downsample.1.num_batches_tracked",
        "fc.bias",
    ] {
        assert!(store.id(name).is_some(), "{name}");
    }
    assert!(store.id("layer1.0.downsample.0.weight").is_none());
}

#[test]
fn training_steps_stop_allocating_once_warm() {
    let mut rng = Rng::new(5);
    let mut store = ParamStore::new();
    let cfg = MapEncoderConfig {
        input_size: 64,
        channels: [8, 8, 16, 16, 16, 16, 16],
        hidden: 32,
        ..MapEncoderConfig::default()
    };
    let enc = MapEncoder::new(&mut store, "", cfg, &mut rng).expect("encoder");
    let x = Tensor::new(
        &[4, 5, 64, 64],
        (0..4 * 5 * 64 * 64).map(|_| rng.uniform()).collect(),
    )
    .expect("x");
    let target = Tensor::zeros(&[4, 32]);
    let mut adam = Adam::new(AdamConfig::default());
    let mut grads = Grads::new();
    let mut ws = Workspace::new();
    let mut per_step = Vec::new();
    for _ in 0..6 {
        let before = testkit::thread_allocations().1;
        grads.zero();
        let updates = {
            let mut g = Graph::new(&store, ws);
            g.set_train(true);
            let xv = g.input_from(&x);
            let t = g.input_from(&target);
            let y = enc.forward(&mut g, xv).expect("forward");
            let l = g.mse(y, t).expect("loss");
            g.backward(l, &mut grads).expect("backward");
            let u = g.take_buffer_updates();
            ws = g.into_workspace();
            u
        };
        store.apply_updates(updates);
        adam.step(&mut store, &grads);
        per_step.push(testkit::thread_allocations().1 - before);
    }
    // The first step allocates the activations; later ones reuse them.
    // What remains is bookkeeping (node list entries, shapes, the batch
    // statistics), a small fraction of the first step.
    let first = per_step[0];
    for (k, &b) in per_step.iter().enumerate().skip(2) {
        assert!(
            b * 20 < first,
            "step {k} allocated {b} bytes, the first {first}: {per_step:?}"
        );
    }
    assert!(ws.pooled_bytes() > 0);
}

fn moments(t: &Tensor) -> (f64, f64, f32) {
    let n = t.numel() as f64;
    let mean = t.data().iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = t
        .data()
        .iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / n;
    (mean, var.sqrt(), t.max_abs())
}

#[test]
fn initialisation_follows_pytorch_schemes() {
    let mut store = ParamStore::new();
    ResNet18::new(&mut store, "", 3, Some(1000), &mut Rng::new(11)).expect("resnet");
    // Convolutions: kaiming normal, fan_out, std sqrt(2 / (out k k)).
    let w = store.by_name("layer3.0.conv1.weight").expect("conv");
    let (mean, std, _) = moments(w);
    let want = (2.0f64 / (256.0 * 9.0)).sqrt();
    assert!(mean.abs() < 0.02 * want * 10.0, "mean {mean}");
    assert!((std / want - 1.0).abs() < 0.02, "std {std} vs {want}");
    // fc: uniform in +-1/sqrt(fan_in): std bound/sqrt(3), max near bound.
    let (_, std, max) = moments(store.by_name("fc.weight").expect("fc"));
    let bound = 1.0 / 512f64.sqrt();
    assert!(
        (std / (bound / 3f64.sqrt()) - 1.0).abs() < 0.02,
        "fc std {std}"
    );
    assert!(
        f64::from(max) <= bound && f64::from(max) > 0.99 * bound,
        "fc max {max}"
    );
    // Batch norm: weight 1, bias 0, running variance 1.
    assert!(store
        .by_name("bn1.weight")
        .expect("bn")
        .data()
        .iter()
        .all(|&v| v == 1.0));
    assert!(store
        .by_name("bn1.bias")
        .expect("bn")
        .data()
        .iter()
        .all(|&v| v == 0.0));
    assert!(store
        .by_name("bn1.running_var")
        .expect("bn")
        .data()
        .iter()
        .all(|&v| v == 1.0));
    // Same seed, same weights; another seed, others.
    let mut again = ParamStore::new();
    ResNet18::new(&mut again, "", 3, Some(1000), &mut Rng::new(11)).expect("resnet");
    assert_eq!(
        again.by_name("layer3.0.conv1.weight"),
        store.by_name("layer3.0.conv1.weight")
    );
    let mut other = ParamStore::new();
    ResNet18::new(&mut other, "", 3, Some(1000), &mut Rng::new(12)).expect("resnet");
    assert_ne!(
        other.by_name("layer3.0.conv1.weight"),
        store.by_name("layer3.0.conv1.weight")
    );
}

#[test]
fn the_pool_does_not_grow_with_inputs_made_outside_it() {
    let store = ParamStore::new();
    let mut ws = Workspace::new();
    let mut sizes = Vec::new();
    for step in 0..8 {
        let mut g = Graph::new(&store, ws);
        // A fresh input each step (as a rollout's batch), and on odd steps
        // a graph of another shape.
        let n = if step % 2 == 0 { 4096 } else { 1000 };
        let a = g.input(Tensor::new(&[n], vec![1.0; n]).expect("a"));
        let b = g.relu(a);
        let _ = g.sum(b);
        ws = g.into_workspace();
        sizes.push(ws.pooled_bytes());
    }
    assert!(
        sizes.iter().skip(2).all(|&s| s <= sizes[0].max(sizes[1])),
        "{sizes:?}"
    );
}

#[test]
fn an_input_handed_back_is_unchanged_and_gives_the_same_step() {
    let mut rng = Rng::new(8);
    let mut store = ParamStore::new();
    let cfg = MapEncoderConfig {
        input_size: 32,
        channels: [8, 8, 8, 8, 8, 8, 8],
        hidden: 16,
        ..MapEncoderConfig::default()
    };
    let enc = MapEncoder::new(&mut store, "", cfg, &mut rng).expect("encoder");
    let w0 = store.id("0.weight").expect("first layer");
    let x = Tensor::new(
        &[2, 5, 32, 32],
        (0..2 * 5 * 32 * 32).map(|_| rng.uniform()).collect(),
    )
    .expect("x");
    // A training step's loss and first-layer gradient bits, the input
    // copied in (`None`) or moved in, and what the graph hands back.
    let step = |held: Option<Tensor>, ws: Workspace| {
        let mut grads = Grads::new();
        let mut g = Graph::new(&store, ws);
        g.set_train(true);
        let xv = match held {
            Some(t) => g.input(t),
            None => g.input_from(&x),
        };
        let y = enc.forward(&mut g, xv).expect("forward");
        let l = g.mean(y);
        g.backward(l, &mut grads).expect("backward");
        let loss = g.value(l).data()[0].to_bits();
        let (back, ws) = g.into_workspace_keeping(Some(xv));
        let bits: Vec<u32> = grads
            .get(w0)
            .expect("gradient")
            .data()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        (loss, bits, back, ws)
    };
    let (loss0, grad0, back, ws) = step(None, Workspace::new());
    assert_eq!(back.as_ref(), Some(&x));
    let (loss1, grad1, back, _) = step(back, ws);
    assert_eq!((loss1, &grad1), (loss0, &grad0));
    assert_eq!(back.as_ref(), Some(&x));
    // A parameter's value stays in the store.
    let mut g = Graph::new(&store, Workspace::new());
    let w = g.param(w0);
    assert!(g.into_workspace_keeping(Some(w)).0.is_none());
}
