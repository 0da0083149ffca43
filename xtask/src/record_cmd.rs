//! `cargo xtask record`: one episode of any method (the frontier agents or
//! a trained checkpoint) as an MCAP file with Foxglove's well-known
//! schemas in JSON encoding: RGB as JPEG and depth as 16-bit PNG in
//! millimetres (`foxglove.CompressedImage`; 0 = nothing within range), the
//! five map layers as one grid with five fields (`foxglove.Grid`), the
//! agent pose (`foxglove.PoseInFrame`) and path (`foxglove.PosesInFrame`),
//! the current goal (`foxglove.PoseInFrame`) and each decision
//! (`lexo.Decision`: the macro-action, the option and the option values it
//! was chosen on).
//!
//! Chunks are zstd-compressed, and every step's messages are closed into
//! their own chunk, so a run cut short (Ctrl-C finishes the file properly;
//! a kill leaves every completed step readable by streaming readers).

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use agent::oc::{PolicyAgent, PolicyState};
use agent::{
    Env, EnvConfig, Episode, ExploreEnv, FrontierAgent, FrontierConfig, MacroAction, MacroConfig,
    Recorder,
};
use anyhow::{bail, Context, Result};
use base64::Engine;
use image::ImageEncoder;
use mapping::Layer;
use serde_json::{json, Value};
use sim::dataset::{Dataset, SceneAsset};
use sim::{LoadOptions, UpAxis};

use crate::bundled_agent;
use crate::workspace_root;

/// Arguments of `cargo xtask record`.
#[derive(clap::Args, Debug, Clone)]
pub struct RecordArgs {
    /// Scripted method: frontier or frontier-nosweep (without
    /// `--checkpoint`).
    #[arg(long, default_value = "frontier")]
    pub method: String,
    /// A trained policy to record instead: a `train --out` folder or its
    /// `checkpoint.safetensors` (it runs in the environment it was trained
    /// in, with the policy seed `eval` gives this episode).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// A scene file, or DATASET:SCENE_ID of a built-in dataset (e.g.
    /// procgen-small:small-0048).
    #[arg(long)]
    pub scene: String,
    /// Up axis of a mesh file.
    #[arg(long)]
    pub up: Option<UpAxis>,
    /// Start pose: index of the seeded start poses of the scene.
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Seed of the start poses.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Atomic steps.
    #[arg(long, default_value_t = 1000)]
    pub steps: usize,
    /// Write the map grid every N steps (it is the largest message).
    #[arg(long, default_value_t = 5)]
    pub map_every: usize,
    /// Output .mcap file.
    #[arg(long)]
    pub out: PathBuf,
    /// No summary line at the end.
    #[arg(long)]
    pub quiet: bool,
}

fn schema(name: &str) -> Value {
    let num = json!({"type": "number"});
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let vec3 = json!({"type": "object", "properties": {"x": num, "y": num, "z": num}});
    let quat = json!({"type": "object", "properties": {"x": num, "y": num, "z": num, "w": num}});
    let pose = json!({"type": "object", "properties": {"position": vec3, "orientation": quat}});
    let props = match name {
        "foxglove.CompressedImage" => json!({
            "timestamp": time, "frame_id": {"type": "string"}, "format": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"}
        }),
        "foxglove.Grid" => json!({
            "timestamp": time, "frame_id": {"type": "string"}, "pose": pose, "column_count": {"type": "integer"},
            "cell_size": {"type": "object", "properties": {"x": num, "y": num}},
            "row_stride": {"type": "integer"}, "cell_stride": {"type": "integer"},
            "fields": {"type": "array", "items": {"type": "object", "properties": {"name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}}}},
            "data": {"type": "string", "contentEncoding": "base64"}
        }),
        "foxglove.PoseInFrame" => {
            json!({"timestamp": time, "frame_id": {"type": "string"}, "pose": pose})
        }
        "foxglove.PosesInFrame" => {
            json!({"timestamp": time, "frame_id": {"type": "string"}, "poses": {"type": "array", "items": pose}})
        }
        _ => {
            json!({"step": {"type": "integer"}, "option": {"type": ["integer", "null"]}, "macro_action": {"type": "string"}, "goal": {}, "angle_rad": {"type": ["number", "null"]}, "values": {"type": ["array", "null"], "items": num}})
        }
    };
    json!({"title": name, "type": "object", "properties": props})
}

/// Simulated time of a step: 10 steps per second.
fn stamp(step: usize) -> (Value, u64) {
    let ns = step as u64 * 100_000_000;
    (
        json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000}),
        ns,
    )
}

/// A floor pose as a Foxglove pose: position (x, floor, z); heading as a
/// rotation about +Y.
fn pose_json(x: f32, y: f32, z: f32, yaw: f32) -> Value {
    let (s, c) = (0.5 * yaw).sin_cos();
    json!({"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": s, "z": 0.0, "w": c}})
}

struct Out {
    w: mcap::Writer<BufWriter<std::fs::File>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
}

impl Out {
    fn write(&mut self, topic: &str, step: usize, msg: &Value) -> Result<()> {
        let Some(&ch) = self.channels.get(topic) else {
            bail!("no channel {topic}")
        };
        let (_, t) = stamp(step);
        self.seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: self.seq,
            log_time: t,
            publish_time: t,
        };
        self.w
            .write_to_known_channel(&header, &serde_json::to_vec(msg)?)?;
        Ok(())
    }
}

fn load_scene(a: &RecordArgs) -> Result<Arc<SceneAsset>> {
    let spec = bundled_agent()?;
    let fp = crate::footprint(&spec, &EnvConfig::default());
    let data = workspace_root().join("data");
    let scene = match a.scene.split_once(':') {
        Some((ds, id)) if sim::dataset::BUILTIN.contains(&ds) => {
            let ds = Dataset::builtin(ds, &data)?;
            let Some(e) = ds.scenes.iter().find(|e| e.id == id) else {
                bail!("dataset {} has no scene {id:?}", ds.name);
            };
            ds.load(e)?
        }
        Some((ds, _))
            if !std::path::Path::new(&a.scene).exists() && !ds.contains(['/', '\\', '.']) =>
        {
            bail!(
                "--scene {}: unknown dataset {ds:?} (known: {})",
                a.scene,
                sim::dataset::BUILTIN.join(", ")
            )
        }
        _ => sim::load_scene(
            std::path::Path::new(&a.scene),
            &LoadOptions {
                up: a.up,
                ..Default::default()
            },
        )?,
    };
    Ok(Arc::new(SceneAsset::new(
        scene,
        &fp,
        EnvConfig::default().map.cell_m,
    )?))
}

/// Who acts in the recorded episode (one a run: the size difference costs
/// nothing).
#[allow(clippy::large_enum_variant)]
enum Actor {
    Frontier(Box<FrontierAgent>),
    Learned(Box<PolicyAgent>, PolicyState),
}

/// A JPEG of an RGB frame.
fn jpeg(f: &sim::Frame) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85).encode(
        &f.rgb,
        f.width as u32,
        f.height as u32,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(out)
}

/// A 16-bit greyscale PNG of planar depth in millimetres (0 = nothing
/// within range; 65.535 m at most).
fn depth_png(d: &sim::Frame) -> Result<Vec<u8>> {
    let mm: Vec<u8> = d
        .depth
        .iter()
        .flat_map(|&v| ((v * 1000.0).round().clamp(0.0, 65535.0) as u16).to_ne_bytes())
        .collect();
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out).write_image(
        &mm,
        d.width as u32,
        d.height as u32,
        image::ExtendedColorType::L16,
    )?;
    Ok(out)
}

/// Runs the command.
pub fn run(a: &RecordArgs) -> Result<()> {
    let (mut actor, label, env_cfg) = match &a.checkpoint {
        Some(p) => {
            let file = if p.is_dir() {
                p.join("checkpoint.safetensors")
            } else {
                p.clone()
            };
            let bytes =
                std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
            let agent = PolicyAgent::from_checkpoint(&bytes)
                .with_context(|| format!("reading {}", file.display()))?;
            let env = agent.env;
            let label = agent.method.name().to_string();
            let st = agent.start(0);
            (Actor::Learned(Box::new(agent), st), label, env)
        }
        None => {
            let fcfg = match a.method.as_str() {
                "frontier" => FrontierConfig::default(),
                "frontier-nosweep" => FrontierConfig {
                    sweeps: false,
                    ..FrontierConfig::default()
                },
                m => bail!(
                    "unknown --method {m:?} (known: frontier, frontier-nosweep; \
                     a learned policy is recorded with --checkpoint)"
                ),
            };
            let agent = FrontierAgent::new(&MacroConfig::default(), &fcfg);
            (
                Actor::Frontier(Box::new(agent)),
                a.method.clone(),
                EnvConfig::default(),
            )
        }
    };
    let asset = load_scene(a)?;
    let spec = bundled_agent()?;
    let start = *asset
        .start_poses(a.seed, a.episode + 1)
        .last()
        .context("no start pose")?;
    if let Actor::Learned(p, st) = &mut actor {
        *st = p.start(agent::protocol::policy_seed(
            a.seed,
            a.episode,
            asset.scene.name(),
        ));
    }
    let cfg = EnvConfig {
        max_steps: a.steps,
        ..env_cfg
    };
    let mut env = ExploreEnv::new(cfg, spec)?;
    env.reset(&Episode {
        scene: asset.clone(),
        start,
    })?;
    let file =
        std::fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
        .create(BufWriter::new(file))?;
    let mut channels = BTreeMap::new();
    for (topic, ty) in [
        ("/camera/rgb", "foxglove.CompressedImage"),
        ("/camera/depth", "foxglove.CompressedImage"),
        ("/map", "foxglove.Grid"),
        ("/agent/pose", "foxglove.PoseInFrame"),
        ("/agent/path", "foxglove.PosesInFrame"),
        ("/agent/goal", "foxglove.PoseInFrame"),
        ("/agent/decision", "lexo.Decision"),
    ] {
        let sid = w.add_schema(ty, "jsonschema", &serde_json::to_vec(&schema(ty))?)?;
        let ch = w.add_channel(sid, topic, "json", &BTreeMap::new())?;
        channels.insert(topic, ch);
    }
    let mut out = Out {
        w,
        channels,
        seq: 0,
    };
    // Where Ctrl-C just kills, the per-step chunks keep the file readable.
    let stop = crate::stop_on_ctrl_c();
    let b64 = base64::engine::general_purpose::STANDARD;
    let mut path: Vec<Value> = Vec::new();
    let mut error: Option<anyhow::Error> = None;
    let map_every = a.map_every.max(1);
    // The images, pose, path and map of one step.
    let mut write_step = |e: &mut ExploreEnv, step: usize, out: &mut Out| -> Result<()> {
        let (ts, _) = stamp(step);
        let p = e.pose();
        let rgb = jpeg(e.rgb())?;
        out.write(
            "/camera/rgb",
            step,
            &json!({"timestamp": ts, "frame_id": "camera", "format": "jpeg", "data": b64.encode(&rgb)}),
        )?;
        let depth = depth_png(e.depth())?;
        out.write(
            "/camera/depth",
            step,
            &json!({"timestamp": ts, "frame_id": "camera", "format": "png", "data": b64.encode(&depth)}),
        )?;
        out.write(
            "/agent/pose",
            step,
            &json!({"timestamp": ts, "frame_id": "world", "pose": pose_json(p.x, 0.0, p.z, p.yaw)}),
        )?;
        path.push(pose_json(p.x, 0.0, p.z, p.yaw));
        if step.is_multiple_of(map_every) || e.done() {
            out.write(
                "/agent/path",
                step,
                &json!({"timestamp": ts, "frame_id": "world", "poses": path}),
            )?;
            out.write("/map", step, &map_grid(e, &ts))?;
        }
        out.w.flush()?;
        Ok(())
    };
    // A decision, stamped at its first step, and its goal.
    let write_decision = |e: &ExploreEnv,
                          step: usize,
                          option: Option<usize>,
                          m: &MacroAction,
                          values: Option<[f32; 2]>,
                          out: &mut Out|
     -> Result<()> {
        let (ts, _) = stamp(step);
        let (kind, goal, angle) = match m {
            MacroAction::Navigate { goal } => ("navigate", Some(*goal), None),
            MacroAction::Rotate { angle_rad } => ("look_around", None, Some(*angle_rad)),
        };
        out.write(
            "/agent/decision",
            step,
            &json!({"step": step, "option": option, "macro_action": kind, "goal": goal,
                    "angle_rad": angle, "values": values}),
        )?;
        if let Some((r, c)) = goal {
            let (gx, gz) = e.map().geometry().cell_centre(r, c);
            out.write(
                "/agent/goal",
                step,
                &json!({"timestamp": ts, "frame_id": "world", "pose": pose_json(gx, 0.0, gz, 0.0)}),
            )?;
        }
        Ok(())
    };
    let mut rec = Recorder::default();
    let mut last: Option<MacroAction> = None;
    while !env.done() && error.is_none() && !stop.load(Ordering::SeqCst) {
        let first = env.steps();
        match &mut actor {
            Actor::Frontier(agent) => {
                // Each macro-action of the decision is written as it starts.
                let acted = agent.act(&mut env, &mut rec, &mut |e, s, m| {
                    if error.is_some() || stop.load(Ordering::SeqCst) {
                        return;
                    }
                    let r = if last != Some(*m) {
                        last = Some(*m);
                        write_decision(e, s.obs.step, None, m, None, &mut out)
                    } else {
                        Ok(())
                    }
                    .and_then(|()| write_step(e, s.obs.step, &mut out));
                    if let Err(err) = r {
                        error = Some(err);
                    }
                });
                last = None;
                if acted.is_none() {
                    break;
                }
            }
            Actor::Learned(p, st) => {
                let acted = p.act(&mut env, st, &mut rec, &mut |e, s| {
                    if error.is_some() || stop.load(Ordering::SeqCst) {
                        return;
                    }
                    if let Err(err) = write_step(e, s.obs.step, &mut out) {
                        error = Some(err);
                    }
                })?;
                if let Some(m) = acted.action {
                    // Stamped as the decision's first step.
                    write_decision(
                        &env,
                        first + 1,
                        Some(acted.choice),
                        &m,
                        Some(acted.values),
                        &mut out,
                    )?;
                }
            }
        }
    }
    out.w.finish()?;
    if let Some(e) = error {
        return Err(e);
    }
    if a.quiet {
        return Ok(());
    }
    eprintln!(
        "recorded {} steps of {label} on {} ({} messages) to {}",
        env.steps(),
        asset.scene.name(),
        out.seq,
        a.out.display()
    );
    Ok(())
}

/// The five layers as one grid with a UINT8 field each, cropped to the
/// explored region. The grid lies in the floor plane: rows along +Z,
/// columns along +X (a +90 degree rotation about X takes the grid's XY
/// plane to our XZ plane).
fn map_grid(e: &ExploreEnv, ts: &Value) -> Value {
    let map = e.map();
    let g = *map.geometry();
    let explored = map.layer(Layer::Explored);
    let (mut r0, mut r1, mut c0, mut c1) = (g.rows, 0, g.cols, 0);
    for (r, c) in explored.iter_ones() {
        r0 = r0.min(r);
        r1 = r1.max(r);
        c0 = c0.min(c);
        c1 = c1.max(c);
    }
    if r0 > r1 {
        (r0, r1, c0, c1) = (0, 0, 0, 0);
    }
    let (r0, c0) = (r0.saturating_sub(4), c0.saturating_sub(4));
    let (r1, c1) = ((r1 + 4).min(g.rows - 1), (c1 + 4).min(g.cols - 1));
    let (rows, cols) = (r1 + 1 - r0, c1 + 1 - c0);
    let layers = [
        Layer::Occupancy,
        Layer::Explored,
        Layer::Trajectory,
        Layer::Location,
        Layer::Frontier,
    ];
    let mut data = Vec::with_capacity(rows * cols * 5);
    for r in r0..=r1 {
        for c in c0..=c1 {
            for l in layers {
                data.push(if map.layer(l).get(r, c) { 255u8 } else { 0 });
            }
        }
    }
    let s = std::f32::consts::FRAC_1_SQRT_2;
    json!({
        "timestamp": ts,
        "frame_id": "world",
        "pose": {
            "position": {"x": g.origin_x + c0 as f32 * g.cell_m, "y": 0.01, "z": g.origin_z + r0 as f32 * g.cell_m},
            "orientation": {"x": s, "y": 0.0, "z": 0.0, "w": s}
        },
        "column_count": cols,
        "cell_size": {"x": g.cell_m, "y": g.cell_m},
        "row_stride": cols * 5,
        "cell_stride": 5,
        "fields": layers.iter().enumerate().map(|(i, l)| json!({"name": l.name(), "offset": i, "type": 1})).collect::<Vec<_>>(),
        "data": base64::engine::general_purpose::STANDARD.encode(&data),
    })
}
