//! SGD and gradient clipping against hand-computed steps (Adam is checked
//! against PyTorch in `ops_vs_pytorch`).

use nn::{clip_grad_norm, Grads, Graph, Kind, ParamStore, Sgd, SgdConfig, Tensor, Workspace};

fn grads_of(store: &ParamStore, seed: &[f32]) -> Grads {
    let mut grads = Grads::new();
    let mut g = Graph::new(store, Workspace::new());
    let id = store.id("p").expect("p");
    let v = g.param(id);
    g.backward_with(
        v,
        &Tensor::new(&[seed.len()], seed.to_vec()).expect("seed"),
        &mut grads,
    )
    .expect("backward");
    grads
}

#[test]
fn sgd_with_momentum_and_weight_decay_follows_pytorch() {
    let mut store = ParamStore::new();
    store
        .add(
            "p",
            Kind::Param,
            Tensor::new(&[2], vec![1.0, -2.0]).expect("t"),
        )
        .expect("add");
    let mut sgd = Sgd::new(SgdConfig {
        lr: 0.1,
        momentum: 0.9,
        weight_decay: 0.5,
    });
    // Step 1: d = g + wd p = [1 + 0.5, 1 - 1] = [1.5, 0]; v = d; p -= 0.1 v.
    let g = grads_of(&store, &[1.0, 1.0]);
    sgd.step(&mut store, &g);
    let p1 = store.by_name("p").expect("p").data().to_vec();
    assert!(
        (p1[0] - 0.85).abs() < 1e-6 && (p1[1] + 2.0).abs() < 1e-6,
        "{p1:?}"
    );
    // Step 2: d = [2 + 0.425, 0 - 1] ; v = 0.9 v + d = [1.35 + 2.425, -1].
    let g = grads_of(&store, &[2.0, 0.0]);
    sgd.step(&mut store, &g);
    let p2 = store.by_name("p").expect("p").data().to_vec();
    assert!((p2[0] - (0.85 - 0.1 * 3.775)).abs() < 1e-6, "{p2:?}");
    assert!((p2[1] - (-2.0 + 0.1)).abs() < 1e-6, "{p2:?}");
}

#[test]
fn clipping_scales_to_the_max_norm_only_when_above() {
    let mut store = ParamStore::new();
    store
        .add("p", Kind::Param, Tensor::zeros(&[2]))
        .expect("add");
    let mut g = grads_of(&store, &[3.0, 4.0]);
    let norm = clip_grad_norm(&mut g, 1.0);
    assert!((norm - 5.0).abs() < 1e-6);
    let d = g
        .get(store.id("p").expect("p"))
        .expect("grad")
        .data()
        .to_vec();
    assert!(
        (d[0] - 0.6).abs() < 1e-5 && (d[1] - 0.8).abs() < 1e-5,
        "{d:?}"
    );
    let mut g = grads_of(&store, &[0.3, 0.4]);
    assert!((clip_grad_norm(&mut g, 1.0) - 0.5).abs() < 1e-6);
    assert_eq!(
        g.get(store.id("p").expect("p")).expect("grad").data(),
        &[0.3, 0.4]
    );
}

/// Adam's step runs on vector lanes and, with threads, in parallel runs of
/// a long parameter: every value must still be the one the scalar formula
/// (PyTorch's order of operations) gives, on one thread and on two.
#[test]
fn adam_on_vectors_and_threads_is_the_scalar_formula_bit_for_bit() {
    use nn::{Adam, AdamConfig};
    let n = 300_001; // several parallel runs and a ragged tail
    let mut rng = nn::Rng::new(9);
    let p0: Vec<f32> = (0..n).map(|_| rng.normal()).collect();
    let seeds: Vec<Vec<f32>> = (0..3)
        .map(|_| (0..n).map(|_| rng.normal() * 0.1).collect())
        .collect();
    let config = AdamConfig {
        lr: 0.01,
        weight_decay: 0.05,
        ..AdamConfig::default()
    };
    let run = |threads: usize| {
        let mut store = ParamStore::new();
        store
            .add("p", Kind::Param, Tensor::new(&[n], p0.clone()).expect("p"))
            .expect("add");
        let mut adam = Adam::new(config);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        nn::set_threads(threads);
        for seed in &seeds {
            let grads = grads_of(&store, seed);
            pool.install(|| adam.step(&mut store, &grads));
        }
        nn::set_threads(1);
        store.by_name("p").expect("p").data().to_vec()
    };
    // The scalar formula, step by step.
    let (mut p, mut m, mut v) = (p0.clone(), vec![0.0f32; n], vec![0.0f32; n]);
    for (t, seed) in seeds.iter().enumerate() {
        let t = t as i32 + 1;
        let bc1 = 1.0 - f64::from(config.beta1).powi(t);
        let bc2 = 1.0 - f64::from(config.beta2).powi(t);
        let step_size = (f64::from(config.lr) / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        for i in 0..n {
            let g = seed[i] + config.weight_decay * p[i];
            m[i] = config.beta1 * m[i] + (1.0 - config.beta1) * g;
            v[i] = config.beta2 * v[i] + (1.0 - config.beta2) * g * g;
            let denom = v[i].sqrt() / bc2_sqrt + config.eps;
            p[i] -= step_size * m[i] / denom;
        }
    }
    for threads in [1, 2] {
        let got = run(threads);
        let same = got.iter().zip(&p).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{threads} thread(s) differ from the scalar formula");
    }
}

/// `zero` writes nothing: the next backward pass stores the gradients it
/// reaches, adds a second pass's, and leaves zeros where it did not reach;
/// before it, the cleared gradients read as none.
#[test]
fn zeroed_gradients_are_replaced_summed_or_zero_filled() {
    let mut store = ParamStore::new();
    for (name, v) in [("a", [1.0, 2.0]), ("b", [3.0, 4.0])] {
        store
            .add(name, Kind::Param, Tensor::new(&[2], v.to_vec()).expect("t"))
            .expect("add");
    }
    let (a, b) = (store.id("a").expect("a"), store.id("b").expect("b"));
    let seed = |v: [f32; 2]| Tensor::new(&[2], v.to_vec()).expect("seed");
    let pass = |grads: &mut Grads, id, v: [f32; 2]| {
        let mut g = Graph::new(&store, Workspace::new());
        let p = g.param(id);
        g.backward_with(p, &seed(v), grads).expect("backward");
    };
    let mut grads = Grads::new();
    pass(&mut grads, a, [5.0, 6.0]);
    pass(&mut grads, b, [7.0, 8.0]);
    pass(&mut grads, a, [1.0, 1.0]);
    assert_eq!(grads.get(a).expect("a").data(), [6.0, 7.0]);
    assert_eq!(grads.get(b).expect("b").data(), [7.0, 8.0]);
    grads.zero();
    assert!(grads.get(a).is_none() && grads.get(b).is_none());
    assert_eq!(grads.iter_mut().count(), 0);
    // Reaches `a` only: `a` is the new gradient, `b` zeros.
    pass(&mut grads, a, [-0.5, 2.5]);
    assert_eq!(grads.get(a).expect("a").data(), [-0.5, 2.5]);
    assert_eq!(grads.get(b).expect("b").data(), [0.0, 0.0]);
    pass(&mut grads, a, [1.5, 1.5]);
    assert_eq!(grads.get(a).expect("a").data(), [1.0, 4.0]);
    assert_eq!(grads.iter_mut().count(), 2);
}
