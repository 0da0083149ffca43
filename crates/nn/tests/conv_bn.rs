//! `Graph::conv2d_batch_norm` against `conv2d` followed by `batch_norm`
//! (or `batch_norm_relu`): the bits of the separate ops on every
//! convolution path, at one and two threads, where the affine is applied
//! as the convolution stores its output; and the separate ops' values and
//! gradients where a gradient flows back or batch norm runs in training
//! mode.

use nn::{
    BnInputs, ConvBn, Grads, Graph, Kind, NnError, ParamId, ParamStore, Rng, Tensor, Workspace,
};

fn rand(rng: &mut Rng, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    let n = shape.iter().product();
    Tensor::new(shape, (0..n).map(|_| rng.uniform_in(lo, hi)).collect()).expect("shape")
}

/// An output's bits, and each parameter's gradient's bits.
type Run = (Vec<u32>, Vec<(ParamId, Vec<u32>)>);

/// A convolution `c -> o` with kernel `k` (and a bias, with `bias`) and
/// a batch norm of `o` channels added to `store` under `prefix`, drawn:
/// weights within `w`, biases and running means within `shift`.
fn drawn_layer(
    store: &mut ParamStore,
    rng: &mut Rng,
    prefix: &str,
    (c, o, k, bias): (usize, usize, usize, bool),
    (w, shift): (f32, f32),
) -> (ParamId, Option<ParamId>, [ParamId; 5]) {
    let mut add =
        |name: &str, kind, t| store.add(&format!("{prefix}{name}"), kind, t).expect("add");
    let wt = add("w", Kind::Param, rand(rng, &[o, c, k, k], -w, w));
    let b = bias.then(|| add("b", Kind::Param, rand(rng, &[o], -shift, shift)));
    let bn = [
        add("bn.weight", Kind::Param, rand(rng, &[o], 0.5, 1.5)),
        add("bn.bias", Kind::Param, rand(rng, &[o], -shift, shift)),
        add(
            "bn.running_mean",
            Kind::Buffer,
            rand(rng, &[o], -shift, shift),
        ),
        add("bn.running_var", Kind::Buffer, rand(rng, &[o], 0.2, 3.0)),
        add("bn.num_batches_tracked", Kind::Counter, Tensor::zeros(&[])),
    ];
    (wt, b, bn)
}

/// A convolution `c -> o` with kernel `k` and a batch norm of `o`
/// channels, with drawn weights and running statistics.
struct Layer {
    store: ParamStore,
    w: ParamId,
    b: Option<ParamId>,
    bn: [ParamId; 5],
}

impl Layer {
    fn new(rng: &mut Rng, c: usize, o: usize, k: usize, bias: bool) -> Layer {
        let mut store = ParamStore::new();
        let (w, b, bn) = drawn_layer(&mut store, rng, "", (c, o, k, bias), (0.5, 1.0));
        Layer { store, w, b, bn }
    }

    /// The layer's output for `x`, fused or as separate ops, with the
    /// graph's recording, training mode and ReLU as given; and the
    /// gradients of the output's sum (empty without recording).
    fn run(
        &self,
        x: &Tensor,
        (stride, pad): (usize, usize),
        (record, train, relu, fused): (bool, bool, bool, bool),
    ) -> Result<Run, NnError> {
        let mut g = if record {
            Graph::new(&self.store, Workspace::new())
        } else {
            Graph::no_grad(&self.store, Workspace::new())
        };
        g.set_train(train);
        let xv = g.input(x.clone());
        let w = g.param(self.w);
        let b = self.b.map(|b| g.param(b));
        let bn = BnInputs {
            weight: g.param(self.bn[0]),
            bias: g.param(self.bn[1]),
            running_mean: self.bn[2],
            running_var: self.bn[3],
            counter: Some(self.bn[4]),
        };
        let (bw, bb, stats) = (bn.weight, bn.bias, [bn.running_mean, bn.running_var]);
        let y = if fused {
            let layer = ConvBn {
                weight: w,
                bias: b,
                stride,
                pad,
                bn,
                relu,
            };
            g.conv2d_batch_norm(xv, layer)?
        } else {
            let y = g.conv2d(xv, w, b, stride, pad)?;
            if relu {
                g.batch_norm_relu(y, bw, bb, stats[0], stats[1], bn.counter)?
            } else {
                g.batch_norm(y, bw, bb, stats[0], stats[1], bn.counter)?
            }
        };
        let ids = [Some(self.w), self.b, Some(self.bn[0]), Some(self.bn[1])];
        outcome(&mut g, y, record, ids.into_iter().flatten())
    }
}

/// The bits of `y`'s value, and with `record` those of the gradients of
/// its sum for the parameters `ids`.
fn outcome(
    g: &mut Graph<'_>,
    y: nn::Var,
    record: bool,
    ids: impl Iterator<Item = ParamId>,
) -> Result<Run, NnError> {
    let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
    let out = bits(g.value(y));
    let mut grads = Vec::new();
    if record {
        let s = g.sum(y);
        let mut gs = Grads::new();
        g.backward(s, &mut gs)?;
        grads.extend(ids.map(|id| (id, gs.get(id).map(bits).unwrap_or_default())));
    }
    Ok((out, grads))
}

/// On threads `t`: the kernels' setting and a pool of that size. The
/// setting is global, so the tests take turns.
fn on_threads<R: Send>(t: usize, f: impl FnOnce() -> R + Send) -> R {
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = TURN
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    nn::set_threads(t);
    let r = rayon::ThreadPoolBuilder::new()
        .num_threads(t)
        .build()
        .expect("pool")
        .install(f);
    nn::set_threads(1);
    r
}

/// Inputs that take each of the convolution's paths: the form without a
/// column matrix (rows split between threads, or the channels), one image
/// on two threads, one product per image (whole and in row tiles), and one
/// product over the batch.
const SHAPES: [(usize, usize, usize, usize, usize, usize, usize); 8] = [
    // n, c, h, o, k, stride, pad
    (2, 5, 64, 32, 3, 2, 1),
    (1, 32, 64, 64, 3, 2, 1),
    (1, 8, 12, 20, 3, 1, 1),
    (1, 64, 20, 24, 3, 1, 1),
    (2, 64, 16, 16, 3, 1, 1),
    (2, 80, 34, 16, 3, 1, 1),
    (3, 40, 10, 24, 3, 2, 1),
    (2, 16, 13, 8, 1, 1, 0),
];

#[test]
fn the_fused_form_has_the_separate_ops_bits_on_every_path() {
    let mut rng = Rng::new(41);
    for &(n, c, h, o, k, stride, pad) in &SHAPES {
        for bias in [true, false] {
            let layer = Layer::new(&mut rng, c, o, k, bias);
            let x = rand(&mut rng, &[n, c, h, h], -1.0, 1.0);
            for relu in [true, false] {
                for t in [1, 2] {
                    let run = |fused| {
                        on_threads(t, || {
                            layer.run(&x, (stride, pad), (false, false, relu, fused))
                        })
                        .expect("run")
                    };
                    let (want, got) = (run(false).0, run(true).0);
                    assert!(want.iter().any(|&v| v != 0), "all zero");
                    assert_eq!(
                        got, want,
                        "{n}x{c}x{h} -> {o}, k {k} s {stride}, bias {bias}, relu {relu}, {t} threads"
                    );
                }
            }
        }
    }
}

#[test]
fn where_gradients_flow_or_statistics_are_the_batch_s_it_is_the_separate_ops() {
    let mut rng = Rng::new(42);
    for &(n, c, h, o, k, stride, pad) in &SHAPES[..3] {
        let layer = Layer::new(&mut rng, c, o, k, true);
        let x = rand(&mut rng, &[n, c, h, h], -1.0, 1.0);
        // Recording in evaluation mode, and training mode with and
        // without a tape.
        for (record, train) in [(true, false), (true, true), (false, true)] {
            for relu in [true, false] {
                let mode = (record, train, relu);
                let run = |fused| {
                    on_threads(2, || {
                        layer.run(&x, (stride, pad), (mode.0, mode.1, mode.2, fused))
                    })
                    .expect("run")
                };
                let (want, got) = (run(false), run(true));
                assert_eq!(got.0, want.0, "{n}x{c}x{h}: values, {mode:?}");
                assert_eq!(got.1, want.1, "{n}x{c}x{h}: gradients, {mode:?}");
                assert_eq!(got.1.len(), if record { 4 } else { 0 });
            }
        }
    }
}

#[test]
fn a_batch_norm_of_the_wrong_width_is_an_error_naming_it() {
    let mut rng = Rng::new(43);
    let layer = Layer::new(&mut rng, 4, 8, 3, true);
    let mut store = ParamStore::new();
    let narrow = store
        .add("narrow", Kind::Param, Tensor::zeros(&[5]))
        .expect("add");
    let x = rand(&mut rng, &[1, 4, 9, 9], -1.0, 1.0);
    let mut g = Graph::no_grad(&layer.store, Workspace::new());
    let xv = g.input(x);
    let w = g.param(layer.w);
    let nv = g.input(store.get(narrow).clone());
    let bn = BnInputs {
        weight: nv,
        bias: g.param(layer.bn[1]),
        running_mean: layer.bn[2],
        running_var: layer.bn[3],
        counter: None,
    };
    let e = g
        .conv2d_batch_norm(
            xv,
            ConvBn {
                weight: w,
                bias: None,
                stride: 1,
                pad: 1,
                bn,
                relu: true,
            },
        )
        .expect_err("a 5-wide weight for 8 channels");
    assert!(e.to_string().contains("batch_norm"), "{e}");
}

/// One layer of a [`Stack`]: weight, bias, the batch norm's five
/// entries, stride, pad.
type StackLayer = (ParamId, Option<ParamId>, [ParamId; 5], usize, usize);

/// Layers of one store, for `Graph::conv_bn_chain`.
struct Stack {
    store: ParamStore,
    layers: Vec<StackLayer>,
}

impl Stack {
    /// `(c, o, k, stride, pad)` per layer, every other one without a bias.
    fn new(rng: &mut Rng, shapes: &[(usize, usize, usize, usize, usize)]) -> Stack {
        let mut store = ParamStore::new();
        let mut layers = Vec::new();
        for (i, &(c, o, k, stride, pad)) in shapes.iter().enumerate() {
            let prefix = format!("{i}.");
            let shape = (c, o, k, i % 2 == 0);
            let (w, b, bn) = drawn_layer(&mut store, rng, &prefix, shape, (0.3, 0.5));
            layers.push((w, b, bn, stride, pad));
        }
        Stack { store, layers }
    }

    /// The stack's output for `x` (ReLU after every layer but the last):
    /// `how` 0 through the chain, 1 layer by layer fused, 2 as separate
    /// ops; and with `record`, the gradients of the output's sum.
    fn run(&self, x: &Tensor, record: bool, how: usize) -> Run {
        let mut g = if record {
            Graph::new(&self.store, Workspace::new())
        } else {
            Graph::no_grad(&self.store, Workspace::new())
        };
        let xv = g.input(x.clone());
        let last = self.layers.len() - 1;
        let layers: Vec<ConvBn> = self
            .layers
            .iter()
            .enumerate()
            .map(|(i, &(w, b, bn, stride, pad))| ConvBn {
                weight: g.param(w),
                bias: b.map(|b| g.param(b)),
                stride,
                pad,
                bn: BnInputs {
                    weight: g.param(bn[0]),
                    bias: g.param(bn[1]),
                    running_mean: bn[2],
                    running_var: bn[3],
                    counter: Some(bn[4]),
                },
                relu: i < last,
            })
            .collect();
        let y = match how {
            0 => g.conv_bn_chain(xv, &layers).expect("chain"),
            _ => layers.iter().fold(xv, |y, l| {
                if how == 1 {
                    g.conv2d_batch_norm(y, *l).expect("fused")
                } else {
                    let y = g
                        .conv2d(y, l.weight, l.bias, l.stride, l.pad)
                        .expect("conv");
                    let (b, s) = (l.bn, [l.bn.running_mean, l.bn.running_var]);
                    if l.relu {
                        g.batch_norm_relu(y, b.weight, b.bias, s[0], s[1], b.counter)
                    } else {
                        g.batch_norm(y, b.weight, b.bias, s[0], s[1], b.counter)
                    }
                    .expect("bn")
                }
            }),
        };
        let ids = self.layers.iter().flat_map(|&(w, b, bn, _, _)| {
            [Some(w), b, Some(bn[0]), Some(bn[1])].into_iter().flatten()
        });
        outcome(&mut g, y, record, ids).expect("backward")
    }
}

/// Stacks of three or four stride-2 layers (a map encoder's first ones)
/// whose leading layers take the form without a column matrix and whose
/// last ones do not (at batch 1 one more layer does than at batch 2+).
#[test]
fn the_chain_has_each_layer_s_bits_image_by_image() {
    let mut rng = Rng::new(44);
    let stacks = [
        vec![
            (5, 16, 3, 2, 1),
            (16, 32, 3, 2, 1),
            (32, 64, 3, 2, 1),
            (64, 64, 3, 2, 1),
        ],
        vec![(3, 8, 5, 2, 2), (8, 24, 3, 1, 1), (24, 16, 3, 2, 1)],
    ];
    for shapes in &stacks {
        let stack = Stack::new(&mut rng, shapes);
        for (n, side) in [(1, 64), (2, 64), (3, 48), (8, 64)] {
            let x = rand(&mut rng, &[n, shapes[0].0, side, side], 0.0, 1.0);
            for t in [1, 2] {
                let [chain, fused, separate] =
                    [0, 1, 2].map(|how| on_threads(t, || stack.run(&x, false, how)).0);
                let what = format!("{} layers, {n} x {side}, {t} threads", shapes.len());
                assert!(chain.iter().any(|&v| v != 0), "{what}: all zero");
                assert_eq!(chain, fused, "{what}: chain against layer by layer");
                assert_eq!(chain, separate, "{what}: chain against the separate ops");
            }
            // Recording, with gradients to flow back: the separate ops.
            let [chain, separate] = [0, 2].map(|how| on_threads(2, || stack.run(&x, true, how)));
            assert_eq!(chain.0, separate.0, "recorded values, {n} x {side}");
            assert_eq!(chain.1, separate.1, "gradients, {n} x {side}");
            assert_eq!(chain.1.len(), 4 * shapes.len() - shapes.len() / 2);
        }
    }
}
