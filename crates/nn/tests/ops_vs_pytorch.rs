//! Every op of `nn_ops.safetensors` (PyTorch 2.15 reference values) must
//! match, values and gradients, within 1e-4 x max(1, max |reference|).

use std::collections::HashMap;

use nn::{read_all, Adam, AdamConfig, Grads, Graph, Kind, ParamStore, Tensor, Workspace};

fn cases() -> HashMap<String, Tensor> {
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/nn_ops.safetensors"
    ))
    .expect("fixture");
    read_all(&bytes).expect("readable fixture")
}

struct Check {
    worst: Vec<String>,
    compared: usize,
}

impl Check {
    fn cmp(&mut self, name: &str, got: &Tensor, want: &Tensor) {
        assert_eq!(got.shape(), want.shape(), "{name}: shape");
        self.compared += 1;
        let err = got.max_abs_diff(want).expect("same shape");
        let tol = 1e-4 * want.max_abs().max(1.0);
        if err > tol {
            self.worst
                .push(format!("{name}: max abs error {err:e} > {tol:e}"));
        }
    }
}

fn t<'a>(c: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    c.get(k).unwrap_or_else(|| panic!("fixture lacks {k}"))
}

/// Runs one case: inputs become trainable store entries so that their
/// gradients come out of `backward`.
fn run_case(
    c: &HashMap<String, Tensor>,
    case: &str,
    inputs: &[&str],
    buffers: &[(&str, &str)],
    train: bool,
    f: impl Fn(&mut Graph<'_>, &ParamStore, &[nn::Var]) -> nn::Var,
    check: &mut Check,
) -> ParamStore {
    let mut store = ParamStore::new();
    for name in inputs {
        store
            .add(name, Kind::Param, t(c, &format!("{case}.{name}")).clone())
            .expect("add");
    }
    for (ours, theirs) in buffers {
        store
            .add(
                ours,
                Kind::Buffer,
                t(c, &format!("{case}.{theirs}")).clone(),
            )
            .expect("add");
    }
    let mut grads = Grads::new();
    let updates = {
        let mut g = Graph::new(&store, Workspace::new());
        g.set_train(train);
        let vars: Vec<_> = inputs
            .iter()
            .map(|n| g.param(store.id(n).expect("id")))
            .collect();
        let y = f(&mut g, &store, &vars);
        check.cmp(&format!("{case}.y"), g.value(y), t(c, &format!("{case}.y")));
        g.backward_with(y, t(c, &format!("{case}.g")), &mut grads)
            .expect("backward");
        for name in inputs {
            let key = if *name == "x" {
                format!("{case}.dx")
            } else {
                format!("{case}.d{name}")
            };
            if let Some(want) = c.get(&key) {
                let got = grads
                    .get(store.id(name).expect("id"))
                    .expect("gradient computed");
                check.cmp(&key, got, want);
            }
        }
        g.take_buffer_updates()
    };
    store.apply_updates(updates);
    store
}

fn meta(c: &HashMap<String, Tensor>, case: &str) -> (usize, usize) {
    let m = t(c, &format!("{case}.meta")).data();
    (m[1] as usize, m[2] as usize)
}

#[test]
fn every_op_matches_pytorch() {
    let c = cases();
    let mut check = Check {
        worst: Vec::new(),
        compared: 0,
    };
    let mut seen = 0;
    for case in [
        "conv_1x1s2",
        "conv_s1p1",
        "conv_s2p0",
        "conv_s2p1",
        "conv_stem",
    ] {
        let (stride, pad) = meta(&c, case);
        let bias = c.contains_key(&format!("{case}.bias"));
        let inputs: &[&str] = if bias {
            &["x", "weight", "bias"]
        } else {
            &["x", "weight"]
        };
        run_case(
            &c,
            case,
            inputs,
            &[],
            false,
            |g, _, v| {
                g.conv2d(v[0], v[1], v.get(2).copied(), stride, pad)
                    .expect("conv")
            },
            &mut check,
        );
        seen += 1;
    }
    // Batch norm, evaluation mode: running statistics.
    run_case(
        &c,
        "bn_eval",
        &["x", "weight", "bias"],
        &[("rm", "running_mean"), ("rv", "running_var")],
        false,
        |g, s, v| {
            g.batch_norm(
                v[0],
                v[1],
                v[2],
                s.id("rm").expect("rm"),
                s.id("rv").expect("rv"),
                None,
            )
            .expect("bn")
        },
        &mut check,
    );
    // Training mode: batch statistics and the running update.
    let store = run_case(
        &c,
        "bn_train",
        &["x", "weight", "bias"],
        &[("rm", "running_mean_before"), ("rv", "running_var_before")],
        true,
        |g, s, v| {
            g.batch_norm(
                v[0],
                v[1],
                v[2],
                s.id("rm").expect("rm"),
                s.id("rv").expect("rv"),
                None,
            )
            .expect("bn")
        },
        &mut check,
    );
    check.cmp(
        "bn_train.running_mean_after",
        store.by_name("rm").expect("rm"),
        t(&c, "bn_train.running_mean_after"),
    );
    check.cmp(
        "bn_train.running_var_after",
        store.by_name("rv").expect("rv"),
        t(&c, "bn_train.running_var_after"),
    );
    seen += 2;
    run_case(
        &c,
        "maxpool_k3s2p1",
        &["x"],
        &[],
        false,
        |g, _, v| g.max_pool2d(v[0], 3, 2, 1).expect("pool"),
        &mut check,
    );
    run_case(
        &c,
        "avgpool_global",
        &["x"],
        &[],
        false,
        |g, _, v| g.adaptive_avg_pool2d(v[0], 1, 1).expect("pool"),
        &mut check,
    );
    run_case(
        &c,
        "linear",
        &["x", "weight", "bias"],
        &[],
        false,
        |g, _, v| g.linear(v[0], v[1], Some(v[2])).expect("linear"),
        &mut check,
    );
    run_case(
        &c,
        "relu",
        &["x"],
        &[],
        false,
        |g, _, v| g.relu(v[0]),
        &mut check,
    );
    run_case(
        &c,
        "sigmoid",
        &["x"],
        &[],
        false,
        |g, _, v| g.sigmoid(v[0]),
        &mut check,
    );
    run_case(
        &c,
        "tanh",
        &["x"],
        &[],
        false,
        |g, _, v| g.tanh(v[0]),
        &mut check,
    );
    run_case(
        &c,
        "softmax",
        &["x"],
        &[],
        false,
        |g, _, v| g.softmax(v[0]).expect("softmax"),
        &mut check,
    );
    run_case(
        &c,
        "log_softmax",
        &["x"],
        &[],
        false,
        |g, _, v| g.log_softmax(v[0]).expect("log_softmax"),
        &mut check,
    );
    seen += 8;
    // Adam: three steps from p0 with the stored gradients, lr 0.01.
    let mut store = ParamStore::new();
    let p = store
        .add("p", Kind::Param, t(&c, "adam.p0").clone())
        .expect("add");
    let mut adam = Adam::new(AdamConfig {
        lr: 0.01,
        ..AdamConfig::default()
    });
    for k in 0..3 {
        let mut grads = Grads::new();
        let mut g = Graph::new(&store, Workspace::new());
        let v = g.param(p);
        g.backward_with(v, t(&c, &format!("adam.grad{k}")), &mut grads)
            .expect("backward");
        drop(g);
        adam.step(&mut store, &grads);
        check.cmp(
            &format!("adam.p{}", k + 1),
            store.get(p),
            t(&c, &format!("adam.p{}", k + 1)),
        );
    }
    seen += 1;
    // Every case of the fixture was run.
    let groups: std::collections::BTreeSet<&str> =
        c.keys().filter_map(|k| k.split('.').next()).collect();
    assert_eq!(groups.len(), seen, "cases in the fixture: {groups:?}");
    // Every output and gradient of the fixture was compared: all tensors
    // but the inputs, parameters, upstream gradients and metadata.
    let inputs = c
        .keys()
        .filter(|k| {
            let leaf = k.rsplit('.').next().unwrap_or("");
            matches!(
                leaf,
                "x" | "g"
                    | "weight"
                    | "bias"
                    | "meta"
                    | "running_mean"
                    | "running_var"
                    | "running_mean_before"
                    | "running_var_before"
                    | "p0"
            ) || leaf.starts_with("grad")
        })
        .count();
    assert_eq!(check.compared, c.len() - inputs, "compared tensors");
    assert!(
        check.worst.is_empty(),
        "mismatches:\n{}",
        check.worst.join("\n")
    );
}
