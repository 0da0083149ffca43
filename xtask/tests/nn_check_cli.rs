//! `cargo xtask nn-check` end to end: the PyTorch references pass when they
//! are present beside the project (they are too large to bundle), and on a
//! small map encoder written here the command fails, naming the tensor,
//! once a reference output is off (unless a peer run is as far off), and
//! fails cleanly on a broken file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nn::models::{MapEncoder, MapEncoderConfig};
use nn::{Graph, Kind, ParamStore, Rng, Tensor, Workspace};

mod common;
use common::{run, s, tmp};

/// The peer references, when the shared data sits beside the project.
fn references() -> Option<PathBuf> {
    let d = xtask::workspace_root().join("../shared/data/peers/nn");
    d.join("resnet18_tv.safetensors").is_file().then_some(d)
}

#[test]
fn passes_on_the_pytorch_references_when_present() {
    let Some(d) = references() else {
        eprintln!("skipped: ../shared/data/peers/nn is not present");
        return;
    };
    let w = d.join("resnet18_tv.safetensors");
    let io = d.join("resnet18_io.safetensors");
    let (ok, out, err) = run(&["nn-check", "--weights", s(&w), "--io", s(&io)]);
    assert!(ok, "resnet18 nn-check failed:\n{out}\n{err}");
    for t in ["y_eval", "y_train", "dx", "dconv1.weight"] {
        assert!(
            out.contains(&format!("| {t} |")),
            "{t} not compared:\n{out}"
        );
    }
    let m = d.join("map_encoder.safetensors");
    let (ok, out, err) = run(&[
        "nn-check",
        "--weights",
        s(&m),
        "--io",
        s(&m),
        "--model",
        "map-encoder",
    ]);
    assert!(ok, "map encoder nn-check failed:\n{out}\n{err}");
    assert!(
        out.contains("| y_eval |") && out.contains("| y_train |"),
        "{out}"
    );
}

/// A small map encoder with its own outputs as the reference; `y_eval`
/// scaled by `off` when given.
fn write_small_case(path: &Path, off: Option<f32>) {
    let cfg = MapEncoderConfig {
        in_channels: 5,
        channels: [4, 4, 8, 8, 8, 8, 8],
        input_size: 128,
        hidden: 6,
    };
    let mut rng = Rng::new(7);
    let mut store = ParamStore::new();
    let net = MapEncoder::new(&mut store, "w", cfg, &mut rng).expect("map encoder");
    let x = Tensor::new(
        &[2, 5, 128, 128],
        (0..2 * 5 * 128 * 128).map(|_| rng.uniform()).collect(),
    )
    .expect("x");
    let mut g = Graph::no_grad(&store, Workspace::new());
    let xv = g.input_from(&x);
    let y = net.forward(&mut g, xv).expect("forward");
    let mut y_eval = g.value(y).clone();
    drop(g);
    if let Some(k) = off {
        y_eval.data_mut().iter_mut().for_each(|v| *v *= k);
    }
    store.add("x", Kind::Buffer, x).expect("x");
    store.add("y_eval", Kind::Buffer, y_eval).expect("y_eval");
    let bytes = store
        .to_safetensors(Some(HashMap::new()))
        .expect("serialise");
    std::fs::write(path, bytes).expect("write");
}

#[test]
fn fails_above_tolerance_and_on_broken_files() {
    let d = tmp("nn-check-small");
    let good = d.join("good.safetensors");
    write_small_case(&good, None);
    let (ok, out, err) = run(&["nn-check", "--weights", s(&good), "--io", s(&good)]);
    assert!(ok, "self-consistent case failed:\n{out}\n{err}");
    assert!(out.contains("| y_eval |"), "{out}");

    let bad = d.join("bad.safetensors");
    write_small_case(&bad, Some(1.01));
    let (ok, out, err) = run(&["nn-check", "--weights", s(&bad), "--io", s(&bad)]);
    assert!(!ok, "a 1 % error passed:\n{out}");
    assert!(
        err.contains("above tolerance") && err.contains("y_eval"),
        "{err}"
    );

    // The same 1 % error passes beside a peer that is 0.5 % off (within 3 x
    // the peer's error), and the table says why.
    let peer = d.join("peer.safetensors");
    write_small_case(&peer, Some(1.005));
    let (ok, out, err) = run(&[
        "nn-check",
        "--weights",
        s(&good),
        "--io",
        s(&bad),
        "--peer",
        s(&peer),
    ]);
    assert!(ok, "a 1 % error beside a 0.5 % peer failed:\n{out}\n{err}");
    let row = out
        .lines()
        .find(|l| l.starts_with("| y_eval |"))
        .unwrap_or("");
    assert!(
        row.contains("| F32 |") && row.contains("| 1.5e-2 |"),
        "{out}"
    );
    assert!(
        out.contains("note: some references are not float64"),
        "{out}"
    );
    let (ok, out, _) = run(&["nn-check", "--weights", s(&good), "--io", s(&bad)]);
    assert!(!ok);
    let row = out
        .lines()
        .find(|l| l.starts_with("| y_eval |"))
        .unwrap_or("");
    assert!(
        row.contains("FAIL") && !row.contains("| 0.0000 % |"),
        "{out}"
    );

    // Truncated: the error names the file, and no panic.
    let bytes = std::fs::read(&good).expect("read");
    let cut = d.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let (ok, _, err) = run(&["nn-check", "--weights", s(&cut), "--io", s(&good)]);
    assert!(!ok);
    assert!(
        err.contains("cut.safetensors") && !err.contains("panicked"),
        "{err}"
    );

    let (ok, _, err) = run(&[
        "nn-check",
        "--weights",
        s(&d.join("missing.safetensors")),
        "--io",
        s(&good),
    ]);
    assert!(!ok);
    assert!(err.contains("missing.safetensors"), "{err}");
    std::fs::remove_dir_all(&d).ok();
}
