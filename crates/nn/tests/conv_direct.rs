//! Convolution on inputs large enough for every code path (one product per
//! image, the forward in row tiles, one product over the batch; one
//! thread and groups of images on two threads) against a
//! direct seven-loop convolution in f64, values and gradients.

use nn::{Grads, Graph, Rng, Tensor, Workspace};

fn rand(rng: &mut Rng, shape: &[usize]) -> Tensor {
    let n = shape.iter().product();
    Tensor::new(shape, (0..n).map(|_| rng.uniform_in(-1.0, 1.0)).collect()).expect("shape")
}

struct Case {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

impl Case {
    /// `n` square `h x h` images of `c` channels into `o`, kernel `k`.
    const fn square(
        n: usize,
        c: usize,
        h: usize,
        o: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Case {
        Case {
            n,
            c,
            h,
            w: h,
            o,
            k,
            stride,
            pad,
        }
    }
}

/// Direct convolution: y, and for the seed gy, dx and dw.
fn direct(cs: &Case, x: &[f32], wt: &[f32], gy: &[f32]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let oh = (cs.h + 2 * cs.pad - cs.k) / cs.stride + 1;
    let ow = (cs.w + 2 * cs.pad - cs.k) / cs.stride + 1;
    let mut y = vec![0.0f64; cs.n * cs.o * oh * ow];
    let mut dx = vec![0.0f64; x.len()];
    let mut dw = vec![0.0f64; wt.len()];
    for n in 0..cs.n {
        for o in 0..cs.o {
            for i in 0..oh {
                for j in 0..ow {
                    let yi = ((n * cs.o + o) * oh + i) * ow + j;
                    for c in 0..cs.c {
                        for a in 0..cs.k {
                            for b in 0..cs.k {
                                let r = (i * cs.stride + a) as isize - cs.pad as isize;
                                let q = (j * cs.stride + b) as isize - cs.pad as isize;
                                if r < 0 || q < 0 || r >= cs.h as isize || q >= cs.w as isize {
                                    continue;
                                }
                                let xi = ((n * cs.c + c) * cs.h + r as usize) * cs.w + q as usize;
                                let wi = ((o * cs.c + c) * cs.k + a) * cs.k + b;
                                y[yi] += f64::from(x[xi]) * f64::from(wt[wi]);
                                dx[xi] += f64::from(gy[yi]) * f64::from(wt[wi]);
                                dw[wi] += f64::from(gy[yi]) * f64::from(x[xi]);
                            }
                        }
                    }
                }
            }
        }
    }
    (y, dx, dw)
}

fn close(name: &str, got: &[f32], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (&g, &w)| m.max((f64::from(g) - w).abs()));
    assert!(
        err <= 1e-5 * scale,
        "{name}: max error {err:e} (scale {scale})"
    );
}

#[test]
fn convolution_matches_the_direct_loops_on_every_path() {
    let mut rng = Rng::new(3);
    let cases = [
        // Tiled forward: 8 * 9 * 60 * 70 column values per image > one
        // tile (2^18).
        Case {
            n: 2,
            c: 8,
            h: 60,
            w: 70,
            o: 5,
            k: 3,
            stride: 1,
            pad: 1,
        },
        Case {
            n: 2,
            c: 4,
            h: 81,
            w: 75,
            o: 3,
            k: 3,
            stride: 2,
            pad: 1,
        },
        // One image, tiled: 8 * 9 * 65 * 65 > 2^18.
        Case {
            n: 1,
            c: 8,
            h: 130,
            w: 129,
            o: 4,
            k: 3,
            stride: 2,
            pad: 1,
        },
        // Short reduction (5 x 9) with full and partial blocks of 8
        // output channels, as the map encoder's first layer.
        Case {
            n: 2,
            c: 5,
            h: 64,
            w: 62,
            o: 20,
            k: 3,
            stride: 2,
            pad: 1,
        },
        // Small outputs, batched product.
        Case {
            n: 3,
            c: 6,
            h: 9,
            w: 8,
            o: 7,
            k: 3,
            stride: 2,
            pad: 1,
        },
        Case {
            n: 2,
            c: 3,
            h: 30,
            w: 30,
            o: 4,
            k: 7,
            stride: 2,
            pad: 3,
        },
        // One image, rows spread over threads (uneven tiles at 3 threads).
        Case {
            n: 1,
            c: 8,
            h: 7,
            w: 9,
            o: 6,
            k: 3,
            stride: 1,
            pad: 1,
        },
        Case {
            n: 1,
            c: 3,
            h: 5,
            w: 4,
            o: 2,
            k: 3,
            stride: 2,
            pad: 0,
        },
        // Without a column matrix, a reduction of two parts (40 x 9):
        // a batch, and one image whose rows split between threads.
        Case {
            n: 2,
            c: 40,
            h: 66,
            w: 64,
            o: 9,
            k: 3,
            stride: 2,
            pad: 1,
        },
        Case {
            n: 1,
            c: 40,
            h: 34,
            w: 40,
            o: 11,
            k: 3,
            stride: 1,
            pad: 1,
        },
        // Without a column matrix (short reductions): strides 3 and 4,
        // an even kernel, padding wider than the stride, channel counts
        // that leave partial row blocks when split over threads.
        Case {
            n: 2,
            c: 2,
            h: 11,
            w: 13,
            o: 9,
            k: 5,
            stride: 3,
            pad: 2,
        },
        Case {
            n: 1,
            c: 3,
            h: 17,
            w: 10,
            o: 17,
            k: 2,
            stride: 1,
            pad: 0,
        },
        Case {
            n: 1,
            c: 4,
            h: 40,
            w: 33,
            o: 24,
            k: 4,
            stride: 4,
            pad: 3,
        },
        // ResNet18 at 96 x 96 and 160 x 160, batch 2: the stem, and the
        // third and fourth stages' strided 3 x 3, 1 x 1 downsample and
        // stride-1 3 x 3 (and 80 x 80's downsamples).
        Case::square(2, 3, 96, 64, 7, 2, 3),
        Case::square(2, 3, 160, 64, 7, 2, 3),
        Case::square(2, 128, 12, 256, 3, 2, 1),
        Case::square(2, 128, 12, 256, 1, 2, 0),
        Case::square(2, 256, 6, 256, 3, 1, 1),
        Case::square(2, 256, 6, 512, 3, 2, 1),
        Case::square(2, 256, 6, 512, 1, 2, 0),
        Case::square(2, 128, 10, 256, 1, 2, 0),
        Case::square(2, 256, 10, 512, 1, 2, 0),
        // Batch 1: on threads, one image's output rows split between them
        // (the weight gradient in per-thread partials).
        Case::square(1, 5, 64, 32, 3, 2, 1),
        Case::square(1, 3, 96, 64, 7, 2, 3),
        Case::square(1, 4, 50, 16, 3, 1, 1),
    ];
    // One thread, and two and three (groups of images, or one image's
    // output rows, on parallel threads).
    for threads in [1, 2, 3] {
        nn::set_threads(threads);
        for (ci, cs) in cases.iter().enumerate() {
            let x = rand(&mut rng, &[cs.n, cs.c, cs.h, cs.w]);
            let wt = rand(&mut rng, &[cs.o, cs.c, cs.k, cs.k]);
            let store = nn::ParamStore::new();
            let mut g = Graph::new(&store, Workspace::new());
            let xv = g.leaf(x.clone());
            let wv = g.leaf(wt.clone());
            let y = g.conv2d(xv, wv, None, cs.stride, cs.pad).expect("conv");
            let gy = rand(&mut rng, g.shape(y));
            let (yd, dxd, dwd) = direct(cs, x.data(), wt.data(), gy.data());
            close(&format!("case {ci} y"), g.value(y).data(), &yd);
            let mut grads = Grads::new();
            g.backward_with(y, &gy, &mut grads).expect("backward");
            close(
                &format!("case {ci} dx"),
                g.leaf_grad(xv).expect("dx").data(),
                &dxd,
            );
            close(
                &format!("case {ci} dw ({threads} threads)"),
                g.leaf_grad(wv).expect("dw").data(),
                &dwd,
            );
        }
    }
    nn::set_threads(1);
}

/// A convolution with a bias, at the map encoder's first layer (5 -> 32
/// channels, 512 x 512, stride 2: in row tiles, the bias added as each
/// tile is copied to the output) on one thread, and as one image's rows on
/// two threads and as groups of images: the direct loops plus the bias,
/// the same values bit for bit on every path, and the bias's gradient the
/// sums of the seed's planes.
#[test]
fn a_biased_tiled_convolution_is_the_same_on_every_path() {
    let mut rng = Rng::new(8);
    let cs = Case::square(2, 5, 512, 32, 3, 2, 1);
    let x = rand(&mut rng, &[cs.n, cs.c, cs.h, cs.w]);
    let wt = rand(&mut rng, &[cs.o, cs.c, cs.k, cs.k]);
    let bias = rand(&mut rng, &[cs.o]);
    let oh = 256;
    let gy = rand(&mut rng, &[cs.n, cs.o, oh, oh]);
    let (yd, _, _) = direct(&cs, x.data(), wt.data(), gy.data());
    let l = oh * oh;
    let want: Vec<f64> = yd
        .iter()
        .enumerate()
        .map(|(i, v)| v + f64::from(bias.data()[(i / l) % cs.o]))
        .collect();
    let mut db_want = vec![0.0f64; cs.o];
    for (p, plane) in gy.data().chunks(l).enumerate() {
        db_want[p % cs.o] += plane.iter().map(|&v| f64::from(v)).sum::<f64>();
    }
    let mut outputs = Vec::new();
    for (threads, batch) in [(1, 2), (2, 1), (2, 2), (1, 1)] {
        nn::set_threads(threads);
        let n = batch * cs.c * cs.h * cs.w;
        let xb = Tensor::new(&[batch, cs.c, cs.h, cs.w], x.data()[..n].to_vec()).expect("x");
        let store = nn::ParamStore::new();
        let mut g = Graph::new(&store, Workspace::new());
        let (xv, wv, bv) = (g.leaf(xb), g.leaf(wt.clone()), g.leaf(bias.clone()));
        let y = g.conv2d(xv, wv, Some(bv), cs.stride, cs.pad).expect("conv");
        let got = g.value(y).data().to_vec();
        close(
            &format!("y, {threads} threads, batch {batch}"),
            &got,
            &want[..got.len()],
        );
        if batch == 2 {
            let mut grads = Grads::new();
            g.backward_with(y, &gy, &mut grads).expect("backward");
            close(
                &format!("db, {threads} threads"),
                g.leaf_grad(bv).expect("db").data(),
                &db_want,
            );
        }
        outputs.push(got);
    }
    nn::set_threads(1);
    let first_image = |v: &Vec<f32>| {
        v[..cs.o * l]
            .iter()
            .map(|x| x.to_bits())
            .collect::<Vec<_>>()
    };
    for (i, out) in outputs.iter().enumerate().skip(1) {
        assert_eq!(
            first_image(out),
            first_image(&outputs[0]),
            "path {i} differs"
        );
    }
}
