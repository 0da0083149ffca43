//! Bad input gives a typed error that names the file and what is wrong.

use std::path::{Path, PathBuf};

use sim::dataset::Dataset;
use sim::{load_scene, AgentSpec, LoadOptions, SceneError, UpAxis};

fn tmp(name: &str) -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| testkit::tmp("bad-input")).join(name)
}

fn write(name: &str, bytes: &[u8]) -> PathBuf {
    let p = tmp(name);
    std::fs::write(&p, bytes).expect("write");
    p
}

fn load(p: &Path) -> SceneError {
    load_scene(p, &LoadOptions::default()).expect_err("must fail")
}

fn names_file(e: &SceneError, p: &Path) -> String {
    let msg = e.to_string();
    let name = p
        .file_name()
        .expect("file name")
        .to_string_lossy()
        .into_owned();
    assert!(msg.contains(&name), "error does not name {name}: {msg}");
    msg
}

#[test]
fn empty_mesh() {
    let p = write("empty.obj", b"# nothing\nv 0 0 0\nv 1 0 0\n");
    let e = load(&p);
    assert!(matches!(e, SceneError::Empty { .. }), "{e}");
    names_file(&e, &p);
    let p = write("empty.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n");
    assert!(matches!(load(&p), SceneError::Empty { .. }));
}

#[test]
fn nan_vertices() {
    let p = write("nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n");
    let e = load(&p);
    let msg = names_file(&e, &p);
    assert!(matches!(e, SceneError::NonFinite { index: 1, .. }), "{msg}");
    let p = write("nan.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 inf 0\n3 0 1 2\n");
    let e = load(&p);
    // The PLY parser may reject `inf` itself; either way the file is named.
    names_file(&e, &p);
}

#[test]
fn out_of_range_indices() {
    let p = write("bad_index.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 99\n");
    let e = load(&p);
    let msg = names_file(&e, &p);
    assert!(
        matches!(
            e,
            SceneError::BadIndex {
                index: 99,
                vertices: 3,
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("vertex 99"), "{msg}");
    let p = write("neg_index.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 -4\n");
    assert!(matches!(load(&p), SceneError::BadIndex { .. }));
}

#[test]
fn truncated_glb() {
    let full = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/scenes/meshes/simple_room.glb"),
    )
    .expect("bundled glb");
    for cut in [4usize, 20, full.len() / 2, full.len() - 1] {
        let p = write(&format!("cut_{cut}.glb"), &full[..cut]);
        let e = load(&p);
        let msg = names_file(&e, &p);
        assert!(matches!(e, SceneError::Parse { .. }), "{msg}");
    }
    // And the intact file loads.
    let p = write("whole.glb", &full);
    assert!(load_scene(&p, &LoadOptions::default()).is_ok());
}

#[test]
fn broken_urdf() {
    let p = write(
        "broken.urdf",
        b"<robot name='r'><link name='base'><collision><geometry><cylinder radius='0.2'",
    );
    let e = AgentSpec::from_file(&p).expect_err("must fail");
    assert!(e.to_string().contains("broken.urdf"), "{e}");
    let p = write(
        "no_body.urdf",
        b"<robot name='r'><link name='camera_link'/></robot>",
    );
    let e = AgentSpec::from_file(&p).expect_err("must fail");
    assert!(
        e.to_string().contains("no_body.urdf") && e.to_string().contains("cylinder"),
        "{e}"
    );
}

#[test]
fn ros_yaml_pointing_to_a_missing_image() {
    let p = write("lost.yaml", b"image: nowhere.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n");
    let e = load(&p);
    let msg = names_file(&e, &p);
    assert!(
        msg.contains("nowhere.pgm") && msg.contains("`image`"),
        "{msg}"
    );
    let p = write("no_res.yaml", b"image: map.png\norigin: [0.0, 0.0, 0.0]\n");
    let msg = names_file(&load(&p), &p);
    assert!(msg.contains("`resolution`"), "{msg}");
    let p = write(
        "bad_origin.yaml",
        b"image: map.png\nresolution: 0.05\norigin: [0.0, zero, 0.0]\n",
    );
    let msg = names_file(&load(&p), &p);
    assert!(msg.contains("origin[1]"), "{msg}");
}

#[test]
fn houseexpo_fields_are_checked() {
    let p = write("house.json", br#"{"verts": [[0, 0], [1, "x"], [1, 1]]}"#);
    let msg = names_file(&load(&p), &p);
    assert!(msg.contains("verts[1]"), "{msg}");
    let p = write("nohouse.json", br#"{"id": "x"}"#);
    let msg = names_file(&load(&p), &p);
    assert!(msg.contains("`verts`"), "{msg}");
}

#[test]
fn a_houseexpo_hole_of_no_points_encloses_nothing() {
    // An empty `holes` entry used to underflow the point-in-polygon loop.
    let p = write(
        "empty_hole.json",
        br#"{"verts": [[0, 0], [4, 0], [4, 3], [0, 3]], "holes": [[]], "extra_components": [[]]}"#,
    );
    let r = std::panic::catch_unwind(|| load_scene(&p, &LoadOptions::default()));
    let scene = r.expect("no panic").expect("an empty hole is no hole");
    let plain = write(
        "no_hole.json",
        br#"{"verts": [[0, 0], [4, 0], [4, 3], [0, 3]]}"#,
    );
    let plain = load_scene(&plain, &LoadOptions::default()).expect("plan");
    assert_eq!(scene.triangles().len(), plain.triangles().len());
}

/// From `cargo xtask fuzz houseexpo` (structure-aware): a plan whose one
/// far vertex made it 1.4 km wide took 0.8 s, each cell testing every
/// vertex. Rasterised by rows, a plan of 8 000 vertices over 200 x 20 m
/// (1.6 M cells; about 13 G vertex tests the old way) loads well inside
/// the fuzzer's hang limit.
#[test]
fn a_plan_of_many_vertices_rasterises_by_rows_not_by_cells() {
    let n = 8000;
    let verts: Vec<String> = (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            format!(
                "[{:.4}, {:.4}]",
                100.0 + 99.0 * a.cos(),
                10.0 + 9.0 * a.sin()
            )
        })
        .collect();
    let p = write(
        "many_vertices.json",
        format!("{{\"verts\": [{}]}}", verts.join(", ")).as_bytes(),
    );
    let t = std::time::Instant::now();
    let scene = load_scene(&p, &LoadOptions::default()).expect("plan");
    assert!(!scene.triangles().is_empty());
    assert!(
        t.elapsed() < std::time::Duration::from_secs(10),
        "{:?}: the fuzzer's hang limit",
        t.elapsed()
    );
}

#[test]
fn unknown_up_axis() {
    assert!("w".parse::<UpAxis>().expect_err("unknown").contains("`w`"));
    // In a manifest, the scene's `up` field is named.
    let glb =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/scenes/meshes/simple_room.glb");
    let manifest = format!(
        r#"{{"name": "m", "scenes": [{{"id": "a", "kind": "file", "path": {:?}, "up": "w"}}], "splits": {{"train": [], "val": [], "test": ["a"]}}}}"#,
        glb.display().to_string()
    );
    let p = write("manifest_up.json", manifest.as_bytes());
    let ds = Dataset::from_manifest(&p).expect("manifest parses");
    let e = ds.load(&ds.scenes[0]).expect_err("bad up axis");
    assert!(
        e.to_string().contains("`up`") && e.to_string().contains("`w`"),
        "{e}"
    );
}

#[test]
fn manifest_errors_name_the_key() {
    let p = write("manifest_key.json", br#"{"name": "m", "scenes": [], "splits": {"train": [], "val": [], "test": []}, "extra": 1}"#);
    let e = Dataset::from_manifest(&p).expect_err("unknown key");
    assert!(
        e.to_string().contains("extra") && e.to_string().contains("manifest_key.json"),
        "{e}"
    );
    let p = write(
        "manifest_split.json",
        br#"{"name": "m", "scenes": [], "splits": {"train": ["ghost"], "val": [], "test": []}}"#,
    );
    let e = Dataset::from_manifest(&p).expect_err("dangling split id");
    assert!(
        e.to_string().contains("splits.train") && e.to_string().contains("ghost"),
        "{e}"
    );
}

#[test]
fn unsupported_and_missing_files() {
    let p = write("scene.xyz", b"1 2 3");
    assert!(matches!(load(&p), SceneError::Unsupported { .. }));
    let p = tmp("does_not_exist.glb");
    let e = load(&p);
    assert!(matches!(e, SceneError::Io { .. }), "{e}");
    names_file(&e, &p);
    // The cause is said once: in the message, not again as a source that
    // an error chain would print after it.
    assert!(std::error::Error::source(&e).is_none());
    assert!(e.to_string().contains("No such file"), "{e}");
    let p = write("plain.png", b"not really a png");
    let msg = names_file(&load(&p), &p);
    assert!(msg.contains("resolution"), "{msg}");
}

#[test]
fn unknown_scene_keys_are_named() {
    let p = write("manifest_scene_key.json", br#"{"name": "m", "scenes": [{"id": "a", "kind": "procgen", "family": "small", "seed": 1, "colour": 3}], "splits": {"train": [], "val": [], "test": []}}"#);
    let e = Dataset::from_manifest(&p).expect_err("unknown key");
    assert!(e.to_string().contains("colour"), "{e}");
    let p = write("manifest_ok.json", br#"{"name": "m", "scenes": [{"id": "a", "kind": "procgen", "family": "small", "seed": 1}], "splits": {"train": ["a"], "val": [], "test": []}}"#);
    let ds = Dataset::from_manifest(&p).expect("valid manifest");
    assert_eq!(ds.load(&ds.scenes[0]).expect("generates").name(), "a");
}

/// What `cargo xtask fuzz` found (`tests/data/fuzz/README.md`): each file
/// now gives a parse error naming it, with no panic escaping.
#[test]
fn fuzz_findings_are_typed_errors() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fuzz");
    for (file, needle) in [
        ("gltf_json_index_out_of_bounds.glb", "glTF"),
        ("tobj_multiply_overflow.obj", "OBJ"),
        ("ply_header_count_overflow.ply", "PLY"),
        (
            "ply_huge_count_reserves_memory.ply",
            "claims 4000000000 entries",
        ),
        (
            "houseexpo_far_vertex_overflow.json",
            "too large to rasterise",
        ),
    ] {
        let p = dir.join(file);
        let r = std::panic::catch_unwind(|| load_scene(&p, &LoadOptions::default()));
        let e = r
            .unwrap_or_else(|_| panic!("{file}: a panic escaped the loader"))
            .expect_err(file);
        let msg = names_file(&e, &p);
        assert!(msg.contains(needle), "{file}: {msg}");
    }
}
