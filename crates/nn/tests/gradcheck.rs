//! Central finite differences against the analytic gradient of every op:
//! the loss is `sum(op(inputs) * g)` for a random `g`, evaluated in f64
//! from the f32 outputs.

use nn::{Grads, Graph, Kind, ParamStore, Rng, Tensor, Var, Workspace};

fn rand(rng: &mut Rng, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    let n = shape.iter().product();
    Tensor::new(shape, (0..n).map(|_| rng.uniform_in(lo, hi)).collect()).expect("shape")
}

/// `sum(f(inputs) * seed)` in f64.
fn loss(
    store: &ParamStore,
    train: bool,
    f: &dyn Fn(&mut Graph<'_>, &[Var]) -> Var,
    seed: &Tensor,
) -> f64 {
    let mut g = Graph::no_grad(store, Workspace::new());
    g.set_train(train);
    let vars: Vec<_> = store
        .ids()
        .filter(|&id| store.kind(id) == Kind::Param)
        .map(|id| g.param(id))
        .collect();
    let y = f(&mut g, &vars);
    g.value(y)
        .data()
        .iter()
        .zip(seed.data())
        .map(|(&a, &b)| f64::from(a) * f64::from(b))
        .sum()
}

/// Checks the gradients of `f` with respect to every input (up to 30
/// elements of each, spread over the tensor).
fn check(
    name: &str,
    inputs: Vec<Tensor>,
    train: bool,
    h: f32,
    f: impl Fn(&mut Graph<'_>, &[Var]) -> Var,
) {
    check_with(name, inputs, Vec::new(), train, h, f);
}

/// [`check`] with buffers (not differentiated) in the store under names.
fn check_with(
    name: &str,
    inputs: Vec<Tensor>,
    buffers: Vec<(&str, Tensor)>,
    train: bool,
    h: f32,
    f: impl Fn(&mut Graph<'_>, &[Var]) -> Var,
) {
    let mut rng = Rng::new(7);
    let mut store = ParamStore::new();
    for (i, t) in inputs.into_iter().enumerate() {
        store.add(&format!("in{i}"), Kind::Param, t).expect("add");
    }
    for (n, t) in buffers {
        store.add(n, Kind::Buffer, t).expect("add");
    }
    // Analytic.
    let mut grads = Grads::new();
    let seed = {
        let mut g = Graph::new(&store, Workspace::new());
        g.set_train(train);
        let vars: Vec<_> = store
            .ids()
            .filter(|&id| store.kind(id) == Kind::Param)
            .map(|id| g.param(id))
            .collect();
        let y = f(&mut g, &vars);
        let seed = rand(&mut rng, g.shape(y), -1.0, 1.0);
        g.backward_with(y, &seed, &mut grads).expect("backward");
        seed
    };
    let ids: Vec<_> = store
        .ids()
        .filter(|&id| store.kind(id) == Kind::Param)
        .collect();
    for id in ids {
        let n = store.get(id).numel();
        let step = (n / 30).max(1);
        for k in (0..n).step_by(step) {
            let orig = store.get(id).data()[k];
            store.get_mut(id).data_mut()[k] = orig + h;
            let up = loss(&store, train, &f, &seed);
            store.get_mut(id).data_mut()[k] = orig - h;
            let down = loss(&store, train, &f, &seed);
            store.get_mut(id).data_mut()[k] = orig;
            let numeric = (up - down) / (2.0 * f64::from(h));
            let analytic = grads.get(id).map_or(0.0, |t| f64::from(t.data()[k]));
            let tol = 5e-3 + 1e-2 * numeric.abs().max(analytic.abs());
            assert!(
                (numeric - analytic).abs() <= tol,
                "{name}: input {} element {k}: analytic {analytic}, numeric {numeric}",
                id.index()
            );
        }
    }
}

#[test]
fn convolution_gradients() {
    let mut r = Rng::new(1);
    for (stride, pad, bias) in [(1, 1, true), (2, 1, false), (2, 0, true), (1, 0, false)] {
        let x = rand(&mut r, &[2, 3, 7, 6], -1.0, 1.0);
        let w = rand(&mut r, &[4, 3, 3, 3], -0.5, 0.5);
        let mut inputs = vec![x, w];
        if bias {
            inputs.push(rand(&mut r, &[4], -0.5, 0.5));
        }
        check(
            &format!("conv2d s{stride} p{pad}"),
            inputs,
            false,
            1e-2,
            move |g, v| {
                g.conv2d(v[0], v[1], v.get(2).copied(), stride, pad)
                    .expect("conv")
            },
        );
    }
    // 1x1 stride 2 (ResNet's downsample) and a single image.
    let x = rand(&mut r, &[1, 4, 6, 6], -1.0, 1.0);
    let w = rand(&mut r, &[3, 4, 1, 1], -0.5, 0.5);
    check("conv2d 1x1 s2", vec![x, w], false, 1e-2, |g, v| {
        g.conv2d(v[0], v[1], None, 2, 0).expect("conv")
    });
}

/// `x` `[N, C, H, W]` moved so that no value's batch-normalised
/// pre-activation lies within `margin` of ReLU's kink, where a central
/// difference of step `h` would straddle it (batch statistics in training
/// mode, `rm` and `rv` otherwise).
fn off_the_kink(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stats: (&Tensor, &Tensor),
    train: bool,
) -> Tensor {
    let margin = 0.1;
    let s = x.shape().to_vec();
    let (n, c, hw) = (s[0], s[1], s[2] * s[3]);
    let mut v: Vec<f64> = x.data().iter().map(|&a| f64::from(a)).collect();
    for _ in 0..20 {
        let mut moved = false;
        for ch in 0..c {
            let at = |i: usize| (i / hw) * c * hw + ch * hw + i % hw;
            let (mean, var) = if train {
                let m = (0..n * hw).map(|i| v[at(i)]).sum::<f64>() / (n * hw) as f64;
                let q = (0..n * hw).map(|i| (v[at(i)] - m).powi(2)).sum::<f64>() / (n * hw) as f64;
                (m, q)
            } else {
                (f64::from(stats.0.data()[ch]), f64::from(stats.1.data()[ch]))
            };
            let k = f64::from(w.data()[ch]) / (var + 1e-5).sqrt();
            for i in 0..n * hw {
                let pre = (v[at(i)] - mean) * k + f64::from(b.data()[ch]);
                if pre.abs() < margin {
                    v[at(i)] += 3.0 * margin / k * if pre < 0.0 { -1.0 } else { 1.0 };
                    moved = true;
                }
            }
        }
        if !moved {
            return Tensor::new(&s, v.iter().map(|&a| a as f32).collect()).expect("shape");
        }
    }
    panic!("no input off the kink");
}

/// Batch norm alone and followed by a ReLU (fused where a graph records
/// nothing, as the finite differences' evaluations do).
#[test]
fn batch_norm_gradients_train_and_eval() {
    for (train, relu) in [(true, false), (false, false), (true, true), (false, true)] {
        let mut r = Rng::new(if relu { 4 } else { 2 });
        let x = rand(&mut r, &[3, 2, 4, 5], -2.0, 2.0);
        let w = rand(&mut r, &[2], 0.5, 1.5);
        let b = rand(&mut r, &[2], -0.5, 0.5);
        let rm = rand(&mut r, &[2], -0.2, 0.2);
        let rv = rand(&mut r, &[2], 0.5, 1.5);
        let x = if relu {
            off_the_kink(&x, &w, &b, (&rm, &rv), train)
        } else {
            x
        };
        check_with(
            &format!("batch_norm train={train} relu={relu}"),
            vec![x, w, b],
            vec![("rm", rm), ("rv", rv)],
            train,
            1e-2,
            |g, v| {
                let s = g.params();
                let (rm, rv) = (s.id("rm").expect("rm"), s.id("rv").expect("rv"));
                if relu {
                    g.batch_norm_relu(v[0], v[1], v[2], rm, rv, None)
                } else {
                    g.batch_norm(v[0], v[1], v[2], rm, rv, None)
                }
                .expect("bn")
            },
        );
    }
}

/// The fused batch norm and ReLU of a graph that records nothing has the
/// bits of the two ops, in both modes, and so has the recorded pair.
#[test]
fn fused_batch_norm_relu_has_the_bits_of_the_two_ops() {
    let mut r = Rng::new(5);
    let mut store = ParamStore::new();
    let x = rand(&mut r, &[2, 3, 7, 9], -2.0, 2.0);
    let params = [
        ("w", rand(&mut r, &[3], 0.5, 1.5)),
        ("b", rand(&mut r, &[3], -0.5, 0.5)),
    ];
    for (name, t) in params {
        store.add(name, Kind::Param, t).expect("param");
    }
    let rm = store
        .add("rm", Kind::Buffer, rand(&mut r, &[3], -0.2, 0.2))
        .expect("rm");
    let rv = store
        .add("rv", Kind::Buffer, rand(&mut r, &[3], 0.5, 1.5))
        .expect("rv");
    let ids = [store.id("w").expect("w"), store.id("b").expect("b"), rm, rv];
    for train in [false, true] {
        for record in [false, true] {
            let run = |fused: bool| -> Vec<u32> {
                let mut g = if record {
                    Graph::new(&store, Workspace::new())
                } else {
                    Graph::no_grad(&store, Workspace::new())
                };
                g.set_train(train);
                let xv = g.input(x.clone());
                let (w, b) = (g.param(ids[0]), g.param(ids[1]));
                let y = if fused {
                    g.batch_norm_relu(xv, w, b, ids[2], ids[3], None)
                        .expect("fused")
                } else {
                    let y = g.batch_norm(xv, w, b, ids[2], ids[3], None).expect("bn");
                    g.relu(y)
                };
                g.value(y).data().iter().map(|v| v.to_bits()).collect()
            };
            let (fused, pair) = (run(true), run(false));
            assert!(fused.contains(&0), "some values clipped");
            assert_eq!(fused, pair, "train {train}, record {record}");
        }
    }
}

#[test]
fn elementwise_gradients() {
    let mut r = Rng::new(3);
    let x = || rand(&mut Rng::new(30), &[3, 5], -2.0, 2.0);
    check("relu", vec![x()], false, 1e-3, |g, v| g.relu(v[0]));
    check("sigmoid", vec![x()], false, 1e-2, |g, v| g.sigmoid(v[0]));
    check("tanh", vec![x()], false, 1e-2, |g, v| g.tanh(v[0]));
    check("exp", vec![x()], false, 1e-3, |g, v| g.exp(v[0]));
    check("scale", vec![x()], false, 1e-2, |g, v| g.scale(v[0], -1.7));
    check("offset", vec![x()], false, 1e-2, |g, v| g.offset(v[0], 0.3));
    check("clamp", vec![x()], false, 1e-3, |g, v| {
        g.clamp(v[0], -0.8, 0.9)
    });
    let a = rand(&mut r, &[4, 3], -1.0, 1.0);
    let b = rand(&mut r, &[4, 3], -1.0, 1.0);
    check("add", vec![a.clone(), b.clone()], false, 1e-2, |g, v| {
        g.add(v[0], v[1]).expect("add")
    });
    check("sub", vec![a.clone(), b.clone()], false, 1e-2, |g, v| {
        g.sub(v[0], v[1]).expect("sub")
    });
    check("mul", vec![a.clone(), b.clone()], false, 1e-2, |g, v| {
        g.mul(v[0], v[1]).expect("mul")
    });
    check(
        "minimum",
        vec![a.clone(), b.clone()],
        false,
        1e-3,
        |g, v| g.minimum(v[0], v[1]).expect("min"),
    );
    check("mse", vec![a.clone(), b.clone()], false, 1e-2, |g, v| {
        g.mse(v[0], v[1]).expect("mse")
    });
    check("huber", vec![a.clone(), b.clone()], false, 1e-3, |g, v| {
        g.huber(v[0], v[1], 0.5).expect("huber")
    });
    check("sum", vec![a.clone()], false, 1e-2, |g, v| g.sum(v[0]));
    check("mean", vec![a], false, 1e-2, |g, v| g.mean(v[0]));
}

#[test]
fn pooling_and_shape_gradients() {
    let mut r = Rng::new(4);
    let x = rand(&mut r, &[2, 3, 7, 7], -2.0, 2.0);
    check(
        "max_pool2d k3 s2 p1",
        vec![x.clone()],
        false,
        1e-3,
        |g, v| g.max_pool2d(v[0], 3, 2, 1).expect("pool"),
    );
    check("max_pool2d k2 s2", vec![x.clone()], false, 1e-3, |g, v| {
        g.max_pool2d(v[0], 2, 2, 0).expect("pool")
    });
    let y = rand(&mut r, &[2, 2, 5, 7], -2.0, 2.0);
    check(
        "adaptive_avg_pool2d 2x3",
        vec![y.clone()],
        false,
        1e-2,
        |g, v| g.adaptive_avg_pool2d(v[0], 2, 3).expect("pool"),
    );
    check("adaptive_avg_pool2d 1x1", vec![y], false, 1e-2, |g, v| {
        g.adaptive_avg_pool2d(v[0], 1, 1).expect("pool")
    });
    check("flatten", vec![x.clone()], false, 1e-2, |g, v| {
        g.flatten(v[0]).expect("flatten")
    });
    check("reshape", vec![x], false, 1e-2, |g, v| {
        g.reshape(v[0], &[6, 49]).expect("reshape")
    });
    let a = rand(&mut r, &[2, 3], -1.0, 1.0);
    let b = rand(&mut r, &[2, 4], -1.0, 1.0);
    check("concat", vec![a, b], false, 1e-2, |g, v| {
        g.concat(&[v[0], v[1]]).expect("concat")
    });
    let d = rand(&mut r, &[5], -1.0, 1.0);
    check("broadcast_rows", vec![d], false, 1e-2, |g, v| {
        g.broadcast_rows(v[0], 3).expect("broadcast")
    });
    let m = rand(&mut r, &[3, 4], -1.0, 1.0);
    check("sum_last", vec![m.clone()], false, 1e-2, |g, v| {
        g.sum_last(v[0]).expect("sum_last")
    });
    check("gather", vec![m], false, 1e-2, |g, v| {
        g.gather(v[0], &[1, 3, 0]).expect("gather")
    });
}

#[test]
fn linear_softmax_and_distribution_gradients() {
    let mut r = Rng::new(5);
    let x = rand(&mut r, &[4, 6], -1.0, 1.0);
    let w = rand(&mut r, &[3, 6], -0.5, 0.5);
    let b = rand(&mut r, &[3], -0.5, 0.5);
    check(
        "linear",
        vec![x.clone(), w.clone(), b],
        false,
        1e-2,
        |g, v| g.linear(v[0], v[1], Some(v[2])).expect("linear"),
    );
    check("linear no bias", vec![x, w], false, 1e-2, |g, v| {
        g.linear(v[0], v[1], None).expect("linear")
    });
    let l = rand(&mut r, &[3, 5], -2.0, 2.0);
    check("softmax", vec![l.clone()], false, 1e-2, |g, v| {
        g.softmax(v[0]).expect("softmax")
    });
    check("log_softmax", vec![l.clone()], false, 1e-2, |g, v| {
        g.log_softmax(v[0]).expect("log_softmax")
    });
    check(
        "categorical_log_prob",
        vec![l.clone()],
        false,
        1e-2,
        |g, v| g.categorical_log_prob(v[0], &[4, 0, 2]).expect("lp"),
    );
    check("categorical_entropy", vec![l], false, 1e-2, |g, v| {
        g.categorical_entropy(v[0]).expect("entropy")
    });
    let m = rand(&mut r, &[2, 3], -1.0, 1.0);
    let s = rand(&mut r, &[2, 3], -1.0, 0.5);
    let a = rand(&mut r, &[2, 3], -1.0, 1.0);
    check(
        "gaussian_log_prob",
        vec![m, s.clone(), a],
        false,
        1e-2,
        |g, v| g.gaussian_log_prob(v[0], v[1], v[2]).expect("lp"),
    );
    check("gaussian_entropy", vec![s], false, 1e-2, |g, v| {
        g.gaussian_entropy(v[0])
    });
}

#[test]
fn closed_form_values() {
    // Distributions against their formulas.
    let store = ParamStore::new();
    let mut g = Graph::no_grad(&store, Workspace::new());
    let m = g.input(Tensor::new(&[2], vec![0.0, 1.0]).expect("t"));
    let s = g.input(Tensor::new(&[2], vec![0.0, (2.0f32).ln()]).expect("t"));
    let x = g.input(Tensor::new(&[2], vec![0.0, 3.0]).expect("t"));
    let lp = g.gaussian_log_prob(m, s, x).expect("lp");
    let c = -0.5 * std::f32::consts::TAU.ln();
    let want = [c, c - 0.5 - (2.0f32).ln()];
    for (a, b) in g.value(lp).data().iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }
    let l = g.input(Tensor::new(&[1, 4], vec![0.0; 4]).expect("t"));
    let h = g.categorical_entropy(l).expect("entropy");
    assert!((g.value(h).data()[0] - (4.0f32).ln()).abs() < 1e-6);
}
