//! `cargo xtask bench`: end-to-end figures of the project's hot paths, side by
//! side with the peers' figures measured on this kind of machine, printed as a
//! table and written to `target/bench/<group>.json`.
//!
//! Component micro-benchmarks with statistics live in each crate's criterion
//! benches (`cargo bench -p planning`, `cargo bench -p mapping`); this command
//! is the summary a user reads.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use glam::Vec3;
use mapping::{synthetic::BoxRoom, CameraPose, Intrinsics, MapConfig, MapState, Pool};
use planning::{DistanceField, Fmm, Mask, Order, Planner, PlannerConfig, SolveOptions};

use crate::bench_live::{Interleaved, PeerArgs, PeerSource};
use crate::bench_record::{Peer, Record, Summary};
use crate::{grid, workspace_root};

/// Arguments of `cargo xtask bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Groups to run (fmm, mapping, render, env, nn); all when none is given.
    pub groups: Vec<String>,
    /// Fewer repetitions (for a smoke run).
    #[arg(long)]
    pub quick: bool,
    /// PyTorch figures measured on this machine in the same session (JSON
    /// lines from `xtask/peers/torch_nn.py`), used by the nn group in place
    /// of the built-in medians of `data/peers/RESULTS.md`.
    #[arg(long, value_name = "FILE")]
    pub peer_nn: Option<std::path::PathBuf>,
    /// scikit-fmm figures measured on this machine in the same session
    /// (JSON lines from `xtask/peers/skfmm_fmm.py`), used by the fmm group
    /// in place of the built-in medians of `data/peers/RESULTS.md`.
    #[arg(long, value_name = "FILE")]
    pub peer_fmm: Option<std::path::PathBuf>,
    /// Times the nn and fmm groups' peers in the same run, case by case
    /// between ours: this Python (with torch and torchvision, or numpy and
    /// scikit-fmm) runs `xtask/peers/torch_nn.py` or
    /// `xtask/peers/skfmm_fmm.py` with `--serve`. In place of `--peer-nn`
    /// and `--peer-fmm`.
    #[arg(long, value_name = "PYTHON", conflicts_with_all = ["peer_nn", "peer_fmm"])]
    pub peer_python: Option<std::path::PathBuf>,
    /// With `--peer-python`: rounds a case, each timing ours and the peer's,
    /// who goes first alternating.
    #[arg(long, default_value_t = 2, requires = "peer_python")]
    pub rounds: usize,
    /// With `--peer-python`: each side takes exactly this many samples a
    /// round, after its warm-up, with no minimum time (in place of the
    /// group's protocol). Rounds of one or a few samples keep each pair of
    /// figures within one phase of a machine that drifts; give many rounds.
    #[arg(long, value_name = "N", requires = "peer_python", value_parser = clap::value_parser!(u64).range(1..))]
    pub round_samples: Option<u64>,
    /// A dense mesh folder (`office_dense.ply` and `poses.json`, the format
    /// of the peers' dense-mesh folder) for the render group's dense cases
    /// (throughput over its poses; BVH build time and memory at 0.1, 0.5
    /// and 1 M triangles) and the env group's (the environment step in its
    /// mesh, 8 environments at the training sensor settings).
    #[arg(long, value_name = "DIR")]
    pub dense: Option<std::path::PathBuf>,
    /// Embree's figures on the dense mesh measured in the same session (the
    /// JSON of `xtask/peers/embree_ray.py`), printed beside ours.
    #[arg(long, value_name = "FILE", requires = "dense")]
    pub peer_ray: Option<std::path::PathBuf>,
}

/// Peer medians from `data/peers/RESULTS.md` (scikit-fmm 2025.6.23, 1 thread).
fn skfmm_ms(case: &str, order: u32) -> Option<f64> {
    Some(match (case, order) {
        ("grid_empty_512", 2) => 53.2455,
        ("grid_empty_512", 1) => 45.3211,
        ("grid_house_512", 2) => 45.2551,
        ("grid_house_512", 1) => 38.8006,
        ("grid_house_1024", 2) => 204.6275,
        ("grid_house_1024", 1) => 179.5528,
        _ => return None,
    })
}

impl BenchArgs {
    /// A group's peer source: the live script, its file, or the built-in
    /// medians.
    fn peer_args<'a>(&'a self, file: Option<&'a std::path::Path>) -> PeerArgs<'a> {
        match (&self.peer_python, file) {
            (Some(python), _) => PeerArgs::Live {
                python,
                rounds: self.rounds,
                round_samples: self.round_samples.map(|n| n as usize),
            },
            (None, Some(f)) => PeerArgs::File(f),
            (None, None) => PeerArgs::Builtin,
        }
    }
}

#[derive(Clone, Copy)]
struct Timer {
    min_samples: usize,
    min_time: Duration,
}

impl Timer {
    fn time_ms(&self, f: impl FnMut()) -> Summary {
        Summary::of(&self.samples(f))
    }

    fn samples(&self, mut f: impl FnMut()) -> Vec<f64> {
        f(); // warm-up: buffers grow, caches fill
        let mut samples = Vec::new();
        let start = Instant::now();
        while samples.len() < self.min_samples || start.elapsed() < self.min_time {
            let t = Instant::now();
            f();
            samples.push(t.elapsed().as_secs_f64() * 1e3);
            if samples.len() >= 10_000 {
                break;
            }
        }
        samples
    }
}

/// Runs the command.
pub fn run(args: &BenchArgs) -> Result<()> {
    let all = ["fmm", "mapping", "render", "env", "nn"];
    let groups: Vec<&str> = if args.groups.is_empty() {
        all.to_vec()
    } else {
        args.groups.iter().map(String::as_str).collect()
    };
    let timer = if args.quick {
        Timer {
            min_samples: 3,
            min_time: Duration::from_millis(100),
        }
    } else {
        Timer {
            min_samples: 20,
            min_time: Duration::from_secs(2),
        }
    };
    let out_dir = workspace_root().join("target/bench");
    std::fs::create_dir_all(&out_dir)?;
    for g in groups {
        let records = match g {
            "fmm" => {
                // A bad peer file fails before anything is timed.
                let mut peers = PeerSource::start(
                    args.peer_args(args.peer_fmm.as_deref()),
                    read_skfmm,
                    "skfmm_fmm.py",
                    &[],
                )?;
                bench_fmm(&timer, &mut peers)?
            }
            "mapping" => bench_mapping(&timer)?,
            "render" => {
                // A bad peer file fails before anything is timed.
                let embree = args.peer_ray.as_deref().map(read_embree_ray).transpose()?;
                let mut r = bench_render(&timer)?;
                if let Some(dir) = &args.dense {
                    r.extend(bench_render_dense(&timer, dir, embree.as_ref())?);
                }
                r
            }
            "env" => bench_env(args.quick, args.dense.as_deref())?,
            "nn" => crate::bench_nn::bench_nn(args.quick, args.peer_args(args.peer_nn.as_deref()))?,
            other => bail!("unknown bench group {other:?}; known: {}", all.join(", ")),
        };
        print_table(g, &records);
        let path = out_dir.join(format!("{g}.json"));
        crate::write_atomic(&path, serde_json::to_string_pretty(&records)?.as_bytes())?;
        println!("wrote {}\n", path.display());
    }
    Ok(())
}

fn print_table(group: &str, records: &[Record]) {
    println!("## {group}\n");
    println!("| case | thr | figure | median | min | max | peer | peer median | speed-up |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in records {
        let (tool, pm, sp) = match &r.peer {
            Some(p) => (
                p.tool.to_string(),
                format!("{:.3}", p.median),
                match p.rounds.as_slice() {
                    [] => format!("{:.2}x", p.speedup),
                    r => {
                        let [q1, q2, q3] = p.round_quartiles.unwrap_or([p.speedup; 3]);
                        // Long runs' rounds are in the JSON only.
                        let each = if r.len() <= 40 {
                            r.iter()
                                .map(|x| format!("{x:.2}"))
                                .collect::<Vec<_>>()
                                .join(" / ")
                        } else {
                            format!("{} of them, in the JSON", r.len())
                        };
                        format!(
                            "{:.2}x paired, {:.2}x pooled; rounds' median {q2:.2}x, quartiles {q1:.2}-{q3:.2} (rounds {each})",
                            p.paired.unwrap_or(p.speedup),
                            p.speedup,
                        )
                    }
                },
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        println!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {tool} | {pm} | {sp} |",
            r.case, r.threads, r.figure, r.summary.median, r.summary.min, r.summary.max
        );
    }
    println!();
}

/// A grid twice the size in each direction (each cell becomes 2 x 2).
fn upsample2(g: &grid::Grid) -> grid::Grid {
    let (rows, cols) = (2 * g.rows, 2 * g.cols);
    let mut free = vec![false; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            free[r * cols + c] = g.free[(r / 2) * g.cols + c / 2];
        }
    }
    grid::Grid { rows, cols, free }
}

/// scikit-fmm medians, ms, by (case, order).
type SkfmmTable = std::collections::HashMap<(String, u32), f64>;

/// One line of `xtask/peers/skfmm_fmm.py`'s output.
#[derive(serde::Deserialize)]
struct SkfmmLine {
    case: String,
    order: u32,
    median_ms: f64,
}

/// Reads scikit-fmm's figures: one JSON object per line with `case`,
/// `order` and `median_ms`.
///
/// # Errors
/// An unreadable file, or a line that is not such an object or whose
/// median is not a positive number (the error names the file and line).
fn read_skfmm(path: &std::path::Path) -> Result<SkfmmTable> {
    let lines = crate::bench_record::read_peer_lines(
        path,
        "a scikit-fmm figure",
        "median_ms",
        |p: &SkfmmLine| p.median_ms,
    )?;
    Ok(lines
        .into_iter()
        .map(|p| ((p.case, p.order), p.median_ms))
        .collect())
}

fn bench_fmm(timer: &Timer, peers: &mut PeerSource<SkfmmTable>) -> Result<Vec<Record>> {
    let dir = workspace_root().join("data/peers/fmm");
    let house = grid::load(&dir.join("grid_house_512.pgm"))?;
    let empty = grid::load(&dir.join("grid_empty_512.pgm"))?;
    let house1024 = upsample2(&house);
    let goal = (447, 437);
    let mut records = Vec::new();
    let mut fmm = Fmm::new();
    let mut field = DistanceField::new();
    // Each case's protocol: the group's, or `--round-samples` a round.
    let case_timer = peers.round_samples().map_or(*timer, |n| Timer {
        min_samples: n,
        min_time: Duration::ZERO,
    });
    for (case, g, goal) in [
        ("grid_house_512", &house, goal),
        ("grid_empty_512", &empty, goal),
        ("grid_house_1024", &house1024, (2 * goal.0, 2 * goal.1)),
    ] {
        let mask = Mask::new(g.rows, g.cols, &g.free)?;
        for order in [2u32, 1] {
            let opts = SolveOptions {
                order: Order::from_number(order).expect("1 or 2"),
                ..Default::default()
            };
            let mut ours = || -> Result<Vec<f64>> {
                Ok(case_timer.samples(|| {
                    fmm.distance(&mask, &[goal], &opts, &mut field)
                        .expect("solve");
                }))
            };
            let (s, peer) = match peers {
                PeerSource::Live { peer, rounds, .. } => {
                    let request = serde_json::json!({
                        "case": case,
                        "order": order,
                        "min_samples": case_timer.min_samples,
                        "min_time_s": case_timer.min_time.as_secs_f64(),
                    });
                    let r = Interleaved::run(*rounds, &mut ours, || peer.samples(&request))?;
                    let (s, p) = r.summaries("scikit-fmm, interleaved");
                    (s, Some(p))
                }
                PeerSource::File(t) => {
                    let s = Summary::of(&ours()?);
                    let m = t.get(&(case.to_string(), order));
                    (
                        s,
                        m.map(|&m| Peer::of_time("scikit-fmm (same session)", m, s.median)),
                    )
                }
                PeerSource::Builtin => {
                    let s = Summary::of(&ours()?);
                    let m = skfmm_ms(case, order);
                    (s, m.map(|m| Peer::of_time("scikit-fmm", m, s.median)))
                }
            };
            records.push(Record::new(
                "fmm",
                format!("{case} order {order}"),
                1,
                "ms",
                s,
                peer,
            ));
        }
    }
    // One planning step as the agent runs it: dilation, windowed early-stopping
    // solve, descent, on the house grid with the agent ~6 m from the goal.
    let blocked: Vec<bool> = house.free.iter().map(|f| !f).collect();
    let mut planner = Planner::new(PlannerConfig {
        window_margin: Some(40),
        ..Default::default()
    });
    let agent = (330, 300);
    let s = timer.time_ms(|| {
        planner
            .plan(&blocked, house.rows, house.cols, agent, goal)
            .expect("plan");
    });
    records.push(Record {
        bench: "fmm".into(),
        case: "planner step (dilate + windowed solve + descent), house 512".into(),
        threads: 1,
        figure: "ms".into(),
        summary: s,
        peer: None,
    });
    Ok(records)
}

fn bench_mapping(timer: &Timer) -> Result<Vec<Record>> {
    let room = BoxRoom::furnished();
    let mut records = Vec::new();
    let cfg = MapConfig::default();
    let mut map = MapState::new(cfg, 0.0, 0.0)?;
    for size in [256usize, 128, 64] {
        let k = Intrinsics::from_hfov(size, size, 90f32.to_radians());
        let poses: Vec<CameraPose> = (0..36)
            .map(|i| CameraPose::from_yaw(Vec3::new(0.3, 1.25, 0.2), i as f32 * 10f32.to_radians()))
            .collect();
        let frames: Vec<Vec<f32>> = poses
            .iter()
            .map(|p| {
                let mut d = vec![0.0; size * size];
                room.render_depth(&k, p, 10.0, &mut d);
                d
            })
            .collect();
        let mut i = 0;
        let s = timer.time_ms(|| {
            map.integrate_depth(&frames[i % 36], &k, &poses[i % 36], 0.0)
                .expect("update");
            i += 1;
        });
        records.push(Record {
            bench: "mapping".into(),
            case: format!("depth update {size}x{size} (+ frontier), 512 map"),
            threads: 1,
            figure: "ms".into(),
            summary: s,
            peer: None,
        });
    }
    let s = timer.time_ms(|| map.update_frontier());
    records.push(Record {
        bench: "mapping".into(),
        case: "frontier extraction, 512 map".into(),
        threads: 1,
        figure: "ms".into(),
        summary: s,
        peer: None,
    });
    let mut out = vec![0.0f32; 5 * 128 * 128];
    let s = timer.time_ms(|| map.export_channels(4, Pool::Max, &mut out).expect("export"));
    records.push(Record {
        bench: "mapping".into(),
        case: "export 5 layers 512 -> 128 (max pool)".into(),
        threads: 1,
        figure: "ms".into(),
        summary: s,
        peer: None,
    });
    Ok(records)
}

/// The 100 camera poses of `data/peers/ray/poses.json` in our frame. The file
/// is Z up and looks along `(cos a, sin a, 0)`; after `(x, y, z) -> (x, z, -y)`
/// that is `(cos a, 0, -sin a)`, our yaw `a - pi/2` (yaw 0 looks along -Z).
pub fn ray_poses() -> Result<Vec<CameraPose>> {
    let path = workspace_root().join("data/peers/ray/poses.json");
    let text = std::fs::read_to_string(&path)?;
    let json: serde_json::Value = serde_json::from_str(&text)?;
    let Some(poses) = json["poses"].as_array() else {
        bail!("{}: no `poses` array", path.display());
    };
    poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let f = |k: &str| {
                p[k].as_f64().map(|x| x as f32).ok_or_else(|| {
                    anyhow::anyhow!("{}: poses[{i}].{k} is not a number", path.display())
                })
            };
            let position = sim::UpAxis::Z.to_world(Vec3::new(f("x")?, f("y")?, f("z")?));
            Ok(CameraPose::from_yaw(
                position,
                f("yaw")? - std::f32::consts::FRAC_PI_2,
            ))
        })
        .collect()
}

/// Embree 4 (embreex) medians from `data/peers/RESULTS.md`, Mrays/s.
fn embree_mrays(size: usize, threads: usize) -> Option<f64> {
    Some(match (size, threads) {
        (256, 1) => 8.331,
        (256, 2) => 15.194,
        (128, 1) => 8.361,
        (128, 2) => 15.142,
        _ => return None,
    })
}

/// Mrays/s of `rays` per call from a summary of milliseconds per call (the
/// slowest call gives the minimum rate).
fn rate(s: Summary, rays: usize) -> Summary {
    let m = |ms: f64| rays as f64 / (ms * 1e3);
    Summary {
        median: m(s.median),
        min: m(s.max),
        max: m(s.min),
    }
}

fn bench_render(timer: &Timer) -> Result<Vec<Record>> {
    let path = workspace_root().join("data/peers/ray/house.ply");
    let scene = sim::mesh::load_ply(&path, sim::UpAxis::Z)?;
    let poses = ray_poses()?;
    let caster = sim::Raycaster::new(&scene);
    let parry = sim::ParryCaster::new(&scene)?;
    let mut records = Vec::new();
    // Mrays/s over all poses from a per-frame time summary.
    for size in [256usize, 128] {
        let camera = sim::Camera {
            width: size,
            height: size,
            max_depth_m: 1000.0,
            ..Default::default()
        };
        let mut frame = sim::Frame::new(size, size);
        for threads in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?;
            for rgb in [false, true] {
                let opts = sim::RenderOptions {
                    rgb,
                    parallel: threads > 1,
                };
                let mut i = 0;
                let s = pool.install(|| {
                    timer.time_ms(|| {
                        caster.render(&scene, &camera, &poses[i % poses.len()], opts, &mut frame);
                        i += 1;
                    })
                });
                let r = rate(s, size * size);
                let peer = (!rgb)
                    .then(|| embree_mrays(size, threads))
                    .flatten()
                    .map(|m| Peer::single("Embree 4 (embreex)", m, r.median / m));
                records.push(Record {
                    bench: "render".into(),
                    case: format!(
                        "house {size}x{size} {}",
                        if rgb { "depth + RGB" } else { "depth" }
                    ),
                    threads,
                    figure: "Mrays/s".into(),
                    summary: r,
                    peer,
                });
            }
        }
        let mut depth = Vec::new();
        let mut i = 0;
        let s = timer.time_ms(|| {
            parry.render_depth(&camera, &poses[i % poses.len()], &mut depth);
            i += 1;
        });
        records.push(Record {
            bench: "render".into(),
            case: format!("house {size}x{size} depth, parry TriMesh per ray"),
            threads: 1,
            figure: "Mrays/s".into(),
            summary: rate(s, size * size),
            peer: None,
        });
    }
    Ok(records)
}

/// Embree's figures of `xtask/peers/embree_ray.py`: Mrays/s by thread count
/// and BVH build milliseconds by triangle count.
struct EmbreeRay {
    mrays: std::collections::BTreeMap<String, f64>,
    build_ms: std::collections::BTreeMap<String, f64>,
}

fn read_embree_ray(path: &std::path::Path) -> Result<EmbreeRay> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let table = |key: &str| -> Result<std::collections::BTreeMap<String, f64>> {
        let Some(obj) = json[key].as_object() else {
            bail!("{}: `{key}` is not an object", path.display());
        };
        obj.iter()
            .map(|(k, v)| match v.as_f64() {
                Some(x) if x.is_finite() && x > 0.0 => Ok((k.clone(), x)),
                _ => bail!("{}: `{key}.{k}` is not a positive number", path.display()),
            })
            .collect()
    };
    Ok(EmbreeRay {
        mrays: table("mrays_per_s")?,
        build_ms: table("build_ms")?,
    })
}

/// The poses of a dense-mesh folder's `poses.json` (Y up; yaw 0 looks along
/// -Z) and its image size and field of view.
fn dense_poses(path: &std::path::Path) -> Result<(Vec<CameraPose>, sim::Camera)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let num = |v: &serde_json::Value, what: &str| {
        v.as_f64()
            .ok_or_else(|| anyhow::anyhow!("{}: {what} is not a number", path.display()))
    };
    let Some(poses) = json["poses"].as_array() else {
        bail!("{}: no `poses` array", path.display());
    };
    let poses = poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let f = |k: &str| num(&p[k], &format!("poses[{i}].{k}")).map(|x| x as f32);
            Ok(CameraPose::from_yaw(
                Vec3::new(f("x")?, f("y")?, f("z")?),
                f("yaw")?,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let size = |i: usize| num(&json["size"][i], &format!("size[{i}]")).map(|x| x as usize);
    let camera = sim::Camera {
        width: size(0)?,
        height: size(1)?,
        hfov_rad: (num(&json["hfov_deg"], "hfov_deg")? as f32).to_radians(),
        max_depth_m: 1000.0,
    };
    if poses.is_empty() || camera.width == 0 || camera.height == 0 {
        bail!("{}: no poses or an empty image", path.display());
    }
    Ok((poses, camera))
}

/// The first `n` triangles of `scene` repeated, copy `k` shifted by `30 k` m
/// along x (as `xtask/peers/embree_ray.py` builds them for Embree).
fn repeated(scene: &sim::Scene, n: usize) -> Result<sim::Scene> {
    let (v, t) = (scene.vertices(), scene.triangles());
    let copies = n.div_ceil(t.len());
    let vertices = (0..copies)
        .flat_map(|k| {
            v.iter()
                .map(move |p| *p + Vec3::new(30.0 * k as f32, 0.0, 0.0))
        })
        .collect();
    let triangles: Vec<[u32; 3]> = (0..copies)
        .flat_map(|k| {
            t.iter()
                .map(move |tri| tri.map(|i| i + (k * v.len()) as u32))
        })
        .take(n)
        .collect();
    let colors = sim::Colors::PerTriangle(vec![[200; 3]; triangles.len()]);
    Ok(sim::Scene::new(
        std::path::Path::new(&format!("repeated_{n}")),
        vertices,
        triangles,
        colors,
    )?)
}

/// The render group's dense cases: depth throughput over a dense mesh's
/// poses at 1 and 2 threads, and BVH build time and memory at 0.1, 0.5 and
/// 1 M triangles; Embree beside them when its file is given.
fn bench_render_dense(
    timer: &Timer,
    dir: &std::path::Path,
    embree: Option<&EmbreeRay>,
) -> Result<Vec<Record>> {
    let scene = sim::mesh::load_ply(&dir.join("office_dense.ply"), sim::UpAxis::Y)?;
    let (poses, camera) = dense_poses(&dir.join("poses.json"))?;
    // Embree's figure under `key` of one of its tables, with our speed-up.
    type Table = std::collections::BTreeMap<String, f64>;
    let embree_peer =
        |table: fn(&EmbreeRay) -> &Table, key: usize, speedup: &dyn Fn(f64) -> f64| {
            let e = embree?;
            let &median = table(e).get(&key.to_string())?;
            Some(Peer::single(
                "Embree 4 (embreex), same session",
                median,
                speedup(median),
            ))
        };
    let caster = sim::Raycaster::new(&scene);
    let mut frame = sim::Frame::new(camera.width, camera.height);
    let tris = scene.triangles().len();
    let rays = camera.width * camera.height * poses.len();
    let mut records = Vec::new();
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let opts = sim::RenderOptions {
            rgb: false,
            parallel: threads > 1,
        };
        let s = pool.install(|| {
            timer.time_ms(|| {
                for p in &poses {
                    caster.render(&scene, &camera, p, opts, &mut frame);
                }
            })
        });
        let summary = rate(s, rays);
        let peer = embree_peer(|e| &e.mrays, threads, &|m| summary.median / m);
        let case = format!(
            "{} ({tris} triangles) {}x{} depth, {} poses",
            scene.name(),
            camera.width,
            camera.height,
            poses.len()
        );
        records.push(Record::new(
            "render", case, threads, "Mrays/s", summary, peer,
        ));
    }
    // Embree's two-core figure is two workers, each tracing every pose on
    // its own core, their rays counted together over the wall time of
    // both; here, two threads, each rendering every pose into its own
    // frame (as environments do, one frame per thread).
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build()?;
    let opts = sim::RenderOptions {
        rgb: false,
        parallel: false,
    };
    let mut frames = [frame.clone(), frame];
    let s = pool.install(|| {
        timer.time_ms(|| {
            let [a, b] = &mut frames;
            let all = |f: &mut sim::Frame| {
                for p in &poses {
                    caster.render(&scene, &camera, p, opts, f);
                }
            };
            rayon::join(|| all(a), || all(b));
        })
    });
    let summary = rate(s, 2 * rays);
    let peer = embree_peer(|e| &e.mrays, 2, &|m| summary.median / m);
    let case = format!(
        "{} ({tris} triangles) {}x{} depth, {} poses, a frame per thread (Embree's two-core method)",
        scene.name(),
        camera.width,
        camera.height,
        poses.len()
    );
    records.push(Record::new("render", case, 2, "Mrays/s", summary, peer));
    for n in [100_000usize, 500_000, 1_000_000] {
        let big = repeated(&scene, n)?;
        let mut bytes = 0;
        let s = Timer {
            min_samples: 3,
            min_time: Duration::ZERO,
        }
        .time_ms(|| bytes = sim::Raycaster::new(&big).memory_bytes());
        let peer = embree_peer(|e| &e.build_ms, n, &|m| m / s.median);
        let case = format!("BVH build, {n} triangles");
        records.push(Record::new("render", case, 1, "ms", s, peer));
        let case = format!("BVH + triangles memory, {n} triangles");
        let mb = Summary::single(bytes as f64 / 1e6);
        records.push(Record::new("render", case, 1, "MB", mb, None));
    }
    Ok(records)
}

/// Whole environment steps driven by the frontier agent (render + physics +
/// map update + planning) on procedural small houses, 512 map.
fn bench_env(quick: bool, dense: Option<&std::path::Path>) -> Result<Vec<Record>> {
    use agent::{EnvConfig, SensorConfig};
    let spec = crate::bundled_agent()?;
    let env = EnvConfig::default();
    let ds = sim::Dataset::builtin("procgen-small", &workspace_root().join("data"))?;
    let assets = crate::load_assets(&ds, sim::Split::Test, &spec, &env)?;
    let steps = if quick { 200 } else { 1000 };
    let training = "training sensors: 128x128 depth every step, 128x128 RGB per decision";
    let mut records = Vec::new();
    for (label, sensor) in [
        (training, SensorConfig::default()),
        ("full 256x256 RGB-D every step", SensorConfig::full_256()),
    ] {
        for n_envs in [1usize, 2, 4, 8] {
            if quick && n_envs > 2 {
                continue;
            }
            let jobs = (0..n_envs)
                .map(|i| {
                    let a = assets[i % assets.len()].clone();
                    let start = a.start_poses(7, 1)[0];
                    (a, start)
                })
                .collect();
            records.extend(env_case(&spec, label, sensor, steps, jobs)?);
        }
    }
    // The same step on a dense scan: every environment in the one scene,
    // each from its own start.
    if let Some(dir) = dense {
        let path = dir.join("office_dense.ply");
        let scene = sim::mesh::load_ply(&path, sim::UpAxis::Y)?;
        let triangles = scene.triangles().len();
        let fp = crate::footprint(&spec, &env);
        let asset = std::sync::Arc::new(
            sim::SceneAsset::new(scene, &fp, env.map.cell_m)
                .with_context(|| format!("{}: no environment", path.display()))?,
        );
        let n_envs = if quick { 2 } else { 8 };
        let jobs = asset
            .start_poses(7, n_envs)
            .into_iter()
            .map(|start| (asset.clone(), start))
            .collect();
        let label = format!("dense office ({triangles} triangles), {training}");
        records.extend(env_case(
            &spec,
            &label,
            SensorConfig::default(),
            steps,
            jobs,
        )?);
    }
    Ok(records)
}

/// One case of [`bench_env`]: the frontier agent through one episode of
/// `steps` steps in each of the jobs' scenes, from their starts, all at
/// once on up to two threads; the steps per second of the wall time and
/// each part's time per step.
fn env_case(
    spec: &sim::AgentSpec,
    label: &str,
    sensor: agent::SensorConfig,
    steps: usize,
    jobs: Vec<(std::sync::Arc<sim::SceneAsset>, sim::AgentPose)>,
) -> Result<Vec<Record>> {
    use agent::{run_frontier, Env, EnvConfig, Episode, ExploreEnv, MacroConfig, Recorder};
    use rayon::prelude::*;
    let n_envs = jobs.len();
    let threads = n_envs.min(2);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let cfg = EnvConfig {
        max_steps: steps,
        sensor,
        ..Default::default()
    };
    let mut records = Vec::new();
    let t0 = Instant::now();
    let per_env: Vec<Result<(usize, f64, agent::EnvTimings)>> = pool.install(|| {
        jobs.par_iter()
            .map(|(asset, start)| {
                let mut env = ExploreEnv::new(cfg, spec.clone())?;
                env.reset(&Episode {
                    scene: asset.clone(),
                    start: *start,
                })?;
                let t = Instant::now();
                let mut rec = Recorder::default();
                let mut last: Option<agent::MacroAction> = None;
                run_frontier(&mut env, &MacroConfig::default(), &mut rec, |e, _, m| {
                    // A policy reads RGB once per decision.
                    if last != Some(*m) && !e.config().sensor.rgb_every_step {
                        let _ = e.rgb();
                    }
                    last = Some(*m);
                });
                Ok((env.steps(), t.elapsed().as_secs_f64(), env.timings()))
            })
            .collect()
    });
    let wall = t0.elapsed().as_secs_f64();
    let per_env = per_env.into_iter().collect::<Result<Vec<_>>>()?;
    let total_steps: usize = per_env.iter().map(|p| p.0).sum();
    let cpu: f64 = per_env.iter().map(|p| p.1).sum();
    let sum = |f: fn(&agent::EnvTimings) -> f64| per_env.iter().map(|p| f(&p.2)).sum::<f64>();
    let (physics, depth, rgb, map) = (
        sum(|t| t.physics_s),
        sum(|t| t.depth_s),
        sum(|t| t.rgb_s),
        sum(|t| t.map_s),
    );
    let planning = cpu - physics - depth - rgb - map;
    let sps = total_steps as f64 / wall;
    let one = |v: f64| Summary {
        median: v,
        min: v,
        max: v,
    };
    records.push(Record {
        bench: "env".into(),
        case: format!("{label}; {n_envs} env(s)"),
        threads,
        figure: "steps/s".into(),
        summary: one(sps),
        peer: None,
    });
    let ms = |v: f64| 1e3 * v / total_steps as f64;
    for (part, v) in [
        ("depth render", depth),
        ("RGB render", rgb),
        ("map update", map),
        ("physics", physics),
        ("planning + decisions", planning),
    ] {
        records.push(Record {
            bench: "env".into(),
            case: format!("  {part} ({n_envs} env(s), {label})"),
            threads,
            figure: "ms/step (per env)".into(),
            summary: one(ms(v)),
            peer: None,
        });
    }
    Ok(records)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn embree_peer_file_is_read_and_bad_fields_are_named() {
        let p = write(
            "ok",
            r#"{"mrays_per_s": {"1": 6.1, "2": 11.9}, "build_ms": {"100000": 124.0}}"#,
        );
        let e = read_embree_ray(&p).unwrap();
        assert_eq!(e.mrays["2"], 11.9);
        assert_eq!(e.build_ms["100000"], 124.0);
        for (name, text, field) in [
            ("missing", r#"{"mrays_per_s": {"1": 6.1}}"#, "`build_ms`"),
            (
                "zero",
                r#"{"mrays_per_s": {"1": 0}, "build_ms": {}}"#,
                "`mrays_per_s.1`",
            ),
            (
                "text",
                r#"{"mrays_per_s": {}, "build_ms": {"1": "x"}}"#,
                "`build_ms.1`",
            ),
            ("notjson", "mrays", "not JSON"),
        ] {
            let p = write(name, text);
            let e = format!("{:#}", read_embree_ray(&p).err().unwrap());
            assert!(e.contains("peer.json") && e.contains(field), "{name}: {e}");
        }
    }

    #[test]
    fn skfmm_peer_lines_are_read_by_case_and_order_and_bad_lines_named() {
        let p = write(
            "skfmm",
            "{\"case\": \"grid_house_512\", \"order\": 2, \"median_ms\": 64.8, \"min_ms\": 60.1}\n\n\
             {\"case\": \"grid_house_512\", \"order\": 1, \"median_ms\": 52.8, \"min_ms\": 50.0}\n",
        );
        let t = read_skfmm(&p).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t[&("grid_house_512".to_string(), 2)], 64.8);
        assert!(!t.contains_key(&("grid_empty_512".to_string(), 2)));
        for (name, text, want) in [
            (
                "skfmm-missing",
                "{\"case\": \"a\", \"order\": 2, \"median_ms\": 1}\n{\"case\": \"a\"}\n",
                "line 2",
            ),
            (
                "skfmm-zero",
                "{\"case\": \"a\", \"order\": 2, \"median_ms\": 0}\n",
                "median_ms",
            ),
        ] {
            let p = write(name, text);
            let e = format!("{:#}", read_skfmm(&p).err().unwrap());
            assert!(e.contains("peer.json") && e.contains(want), "{name}: {e}");
        }
    }

    /// `text` as `peer.json` in a scratch folder of its own.
    fn write(name: &str, text: &str) -> std::path::PathBuf {
        testkit::tmp_file(&format!("bench-{name}"), "peer.json", text)
    }

    #[test]
    fn dense_poses_read_the_camera_and_name_bad_fields() {
        let p = write(
            "poses",
            r#"{"size": [64, 48], "hfov_deg": 90, "poses": [{"x": 1, "y": 2, "z": 3, "yaw": 0.5}]}"#,
        );
        let (poses, cam) = dense_poses(&p).unwrap();
        assert_eq!((cam.width, cam.height), (64, 48));
        assert!((cam.hfov_rad - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert_eq!(poses[0].position, Vec3::new(1.0, 2.0, 3.0));
        let p = write(
            "badpose",
            r#"{"size": [64, 48], "hfov_deg": 90, "poses": [{"x": 1, "y": 2, "yaw": 0.5}]}"#,
        );
        let e = format!("{:#}", dense_poses(&p).err().unwrap());
        assert!(e.contains("poses[0].z"), "{e}");
    }

    #[test]
    fn repeated_meshes_have_the_asked_size_and_shifted_copies() {
        let v = vec![Vec3::ZERO, Vec3::X, Vec3::Y];
        let one = sim::Scene::new(
            std::path::Path::new("tri"),
            v,
            vec![[0, 1, 2]],
            sim::Colors::PerTriangle(vec![[1; 3]]),
        )
        .unwrap();
        let big = repeated(&one, 3).unwrap();
        assert_eq!(big.triangles().len(), 3);
        assert_eq!(big.corners(2)[0], Vec3::new(60.0, 0.0, 0.0));
    }
}
