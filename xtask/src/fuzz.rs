//! `cargo xtask fuzz TARGET --iterations N`: every loader fed mutated
//! and generated inputs on the stable toolchain. Seeds are the bundled
//! files (and small ones written here for formats the repository bundles
//! none of). Half the inputs are a seed put through one to four
//! mutations, byte-level (bit flips, special bytes, insertions, deletions,
//! duplicated ranges, cuts, splices with another seed) or, for the text
//! formats, line- and token-level (a number replaced by an extreme one, a
//! line dropped or repeated); the other half are structure-aware, built
//! from arbitrary bytes by [`crate::fuzz_gen`] (trees of the formats with
//! nodes replaced and retyped, meshes and images generated whole, framed
//! correctly). Every
//! input is written to a file with the format's extension and loaded. A
//! panic, an input that takes more than the time limit (twice: an input
//! over it is timed again), or one that allocates more than the cap is a
//! finding; the input is kept.

use std::io::Write as _;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use sim::floorplan::FloorPlanOptions;
use sim::procgen::SplitMix64;
use sim::LoadOptions;

use crate::fuzz_gen::NUMBERS;
use crate::progress::Progress;
use crate::workspace_root;

/// The loaders, by name.
pub const TARGETS: &[&str] = &[
    "glb",
    "obj",
    "ply",
    "ros-yaml",
    "ros-image",
    "houseexpo",
    "pointnav",
    "checkpoint",
    "toml",
];

/// Arguments of `cargo xtask fuzz`.
#[derive(clap::Args, Debug)]
pub struct FuzzArgs {
    /// Loader: glb, obj, ply, ros-yaml, ros-image, houseexpo, pointnav,
    /// checkpoint, toml, or all.
    pub target: String,
    /// Inputs per loader.
    #[arg(long, default_value_t = 100_000)]
    pub iterations: u64,
    /// Seed of the mutations.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// An input slower than this is a finding, seconds.
    #[arg(long, default_value_t = 1.0)]
    pub time_limit: f64,
    /// Folder for the findings' inputs.
    #[arg(long, default_value = "target/fuzz")]
    pub out: PathBuf,
    /// Worker threads, each with its own input stream (worker 0's is the
    /// one-worker run's) and scratch folder; the inputs are split among them.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Bytes one input may ask the allocator for, in all, MiB (counted by
    /// `cargo xtask`'s allocator on the worker's thread).
    #[arg(long, default_value_t = 1024)]
    pub alloc_cap_mib: u64,
}

/// What one loader's run found.
#[derive(Debug, Default)]
pub struct FuzzReport {
    /// The loader.
    pub target: String,
    /// Inputs tried.
    pub inputs: u64,
    /// Inputs built by the structure-aware generator (the rest are
    /// mutated seeds).
    pub generated: u64,
    /// Inputs the loader accepted.
    pub accepted: u64,
    /// Inputs it refused with an error.
    pub refused: u64,
    /// Panics, with the message and the file holding the input.
    pub panics: Vec<(String, PathBuf)>,
    /// Inputs over the time limit, with their time and file.
    pub slow: Vec<(Duration, PathBuf)>,
    /// Inputs that asked the allocator for more than the cap, with the
    /// bytes and the file (empty when allocations are not counted).
    pub over_cap: Vec<(u64, PathBuf)>,
    /// The slowest input, seconds.
    pub slowest: f64,
}

/// A uniform index below `n` (0 for an empty range).
fn below(rng: &mut SplitMix64, n: usize) -> usize {
    (rng.next_u64() % n.max(1) as u64) as usize
}

/// One mutation of `data` (`text`: the format is text, so structure-aware
/// mutations apply too).
fn mutate(rng: &mut SplitMix64, data: &mut Vec<u8>, seeds: &[Vec<u8>], text: bool) {
    let n = data.len();
    let kinds = if text { 10 } else { 7 };
    match below(rng, kinds) {
        0 if n > 0 => {
            let i = below(rng, n);
            data[i] ^= 1 << below(rng, 8);
        }
        1 if n > 0 => {
            let i = below(rng, n);
            data[i] = [0u8, 1, 0x7f, 0x80, 0xff, b'"', b'{', b'-'][below(rng, 8)];
        }
        2 => {
            let i = below(rng, n + 1);
            let k = 1 + below(rng, 16);
            let bytes: Vec<u8> = (0..k).map(|_| rng.next_u64() as u8).collect();
            data.splice(i..i, bytes);
        }
        3 if n > 0 => {
            let i = below(rng, n);
            let k = 1 + below(rng, (n - i).min(64));
            data.drain(i..i + k);
        }
        4 if n > 0 => {
            let i = below(rng, n);
            let k = 1 + below(rng, (n - i).min(256));
            let copy = data[i..i + k].to_vec();
            let at = below(rng, n + 1);
            data.splice(at..at, copy);
        }
        5 if n > 0 => data.truncate(below(rng, n)),
        6 if !seeds.is_empty() => {
            let other = &seeds[below(rng, seeds.len())];
            let i = below(rng, n + 1);
            let j = below(rng, other.len() + 1);
            data.truncate(i);
            data.extend_from_slice(&other[j..]);
        }
        7 | 8 => {
            // A number token replaced by an extreme one.
            let starts: Vec<usize> = (0..n)
                .filter(|&i| {
                    data[i].is_ascii_digit() && (i == 0 || !data[i - 1].is_ascii_alphanumeric())
                })
                .collect();
            if let Some(&s) = starts.get(below(rng, starts.len())) {
                let mut e = s;
                while e < n && (data[e].is_ascii_digit() || matches!(data[e], b'.' | b'e' | b'-')) {
                    e += 1;
                }
                let v = NUMBERS[below(rng, NUMBERS.len())].as_bytes().to_vec();
                data.splice(s..e, v);
            }
        }
        9 => {
            // A line dropped or repeated.
            let lines: Vec<usize> = std::iter::once(0)
                .chain((0..n).filter(|&i| data[i] == b'\n').map(|i| i + 1))
                .collect();
            let a = lines[below(rng, lines.len())];
            let b = data[a..]
                .iter()
                .position(|&c| c == b'\n')
                .map_or(n, |p| a + p + 1);
            if below(rng, 2) == 0 {
                data.drain(a..b);
            } else {
                let copy = data[a..b].to_vec();
                data.splice(b..b, copy);
            }
        }
        _ => {}
    }
}

/// The seeds of a loader, and whether its format is text.
fn seeds(target: &str) -> Result<(Vec<Vec<u8>>, bool)> {
    let data = workspace_root().join("data/scenes");
    let read = |p: PathBuf| std::fs::read(&p).with_context(|| format!("seed {}", p.display()));
    Ok(match target {
        "glb" => (vec![read(data.join("meshes/simple_room.glb"))?], false),
        "obj" => (
            vec![b"# a box\nmtllib box.mtl\nv 0 0 0\nv 2 0 0\nv 2 0 2\nv 0 0 2\nv 0 2 0\nv 2 2 0\nvn 0 1 0\nvt 0 0\nusemtl wall\nf 1 2 3\nf 1 3 4\nf 1/1/1 2/1/1 6/1/1\nf 1 6 5\n".to_vec()],
            true,
        ),
        "ply" => (
            vec![
                b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0 255 0 0\n2 0 0 0 255 0\n2 0 2 0 0 255\n0 2 2 9 9 9\n3 0 1 2\n3 0 2 3\n".to_vec(),
                ply_binary(),
            ],
            true,
        ),
        "ros-yaml" => (
            vec![
                read(data.join("ros/building_31.yaml"))?,
                read(data.join("ros/3_1_16_localization.yaml"))?,
            ],
            true,
        ),
        "ros-image" => (vec![read(data.join("ros/building_31.png"))?], false),
        "houseexpo" => {
            let mut v = Vec::new();
            for e in std::fs::read_dir(data.join("houseexpo"))?.flatten().take(4) {
                if e.path().extension().is_some_and(|x| x == "json") {
                    v.push(read(e.path())?);
                }
            }
            (v, true)
        }
        "pointnav" => (
            vec![br#"{"episodes": [{"episode_id": "0", "scene_id": "gibson/Adrian.glb", "start_position": [1.5, 0.1, -2.0], "start_rotation": [0, 0.7071, 0, 0.7071]}, {"episode_id": "1", "scene_id": "mp3d/x.glb", "start_position": [0, 0, 0], "start_rotation": [0, 0, 0, 1]}]}"#.to_vec()],
            true,
        ),
        "checkpoint" => (checkpoint_seeds()?, false),
        "toml" => (vec![read(workspace_root().join("configs/train.toml"))?], true),
        other => bail!("unknown fuzz target {other:?} (known: {}, all)", TARGETS.join(", ")),
    })
}

/// A binary little-endian PLY: two triangles.
fn ply_binary() -> Vec<u8> {
    let mut v = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 2\nproperty list uchar uint vertex_indices\nend_header\n".to_vec();
    for p in [[0f32, 0., 0.], [1., 0., 0.], [1., 0., 1.], [0., 1., 1.]] {
        for x in p {
            v.extend_from_slice(&x.to_le_bytes());
        }
    }
    for f in [[0u32, 1, 2], [0, 2, 3]] {
        v.push(3);
        for i in f {
            v.extend_from_slice(&i.to_le_bytes());
        }
    }
    v
}

/// Checkpoints of a tiny option-critic on the fake environment, with and
/// without their checksum (without, a mutation reaches the parser rather
/// than the checksum).
fn checkpoint_seeds() -> Result<Vec<Vec<u8>>> {
    use agent::fake::{FakeEnv, FakeWorld};
    use agent::oc::{Method, NetConfig, TrainConfig, Trainer};
    let cfg = TrainConfig {
        envs: 1,
        minibatches: 1,
        net: NetConfig {
            map_input: 128,
            map_channels: [2, 2, 2, 2, 2, 2, 2],
            map_hidden: 4,
            rgb: false,
            trunk: 4,
            ..NetConfig::default()
        },
        ..TrainConfig::default()
    };
    let world = FakeWorld::room(128, 60, 90, true, 20);
    let env = FakeEnv::new(
        agent::EnvConfig {
            max_steps: 50,
            ..Default::default()
        },
        world,
    )?;
    let t = Trainer::new(cfg, Method::Full, vec![env])?;
    let bytes = t.checkpoint()?;
    let n = u64::from_le_bytes(bytes[..8].try_into()?) as usize;
    let header = String::from_utf8(bytes[8..8 + n].to_vec())?;
    // The header without the checksum, padded to its length.
    let plain = match header.find(",\\\"checksum\\\":\\\"") {
        Some(i) => {
            let end = i + header[i..].find("\\\"}").context("checksum end")? + 2;
            let mut h = format!("{}{}", &header[..i], &header[end..]);
            while h.len() < n {
                h.push(' ');
            }
            let mut v = bytes[..8].to_vec();
            v.extend_from_slice(h.as_bytes());
            v.extend_from_slice(&bytes[8 + n..]);
            v
        }
        None => bytes.clone(),
    };
    Ok(vec![bytes, plain])
}

/// The files beside a target's input that stay the same for every input,
/// written once: an OBJ's material library, a ROS map's image (for the
/// yaml target) or its yaml (for the image target).
fn companions(target: &str) -> Result<Vec<(&'static str, Vec<u8>)>> {
    let ros = workspace_root().join("data/scenes/ros");
    Ok(match target {
        "obj" => vec![("box.mtl", b"newmtl wall\nKd 0.8 0.7 0.6\n".to_vec())],
        "ros-yaml" => {
            // Both bundled yamls name their image; give them one.
            let png = std::fs::read(ros.join("building_31.png"))?;
            vec![
                ("building_31.png", png.clone()),
                ("3_1_16_localization.png", png),
            ]
        }
        "ros-image" => vec![("in.yaml", std::fs::read(ros.join("building_31.yaml"))?)],
        _ => Vec::new(),
    })
}

/// Loads one input of `target`, written into `dir` beside its
/// [`companions`].
fn load(target: &str, dir: &Path, input: &[u8]) -> Result<()> {
    let write = |name: &str, b: &[u8]| -> Result<PathBuf> {
        let p = dir.join(name);
        std::fs::write(&p, b)?;
        Ok(p)
    };
    let opts = LoadOptions::default();
    match target {
        "glb" => drop(sim::load_scene(&write("in.glb", input)?, &opts)?),
        "obj" => drop(sim::load_scene(&write("in.obj", input)?, &opts)?),
        "ply" => drop(sim::load_scene(&write("in.ply", input)?, &opts)?),
        "ros-yaml" => {
            let p = write("in.yaml", input)?;
            drop(sim::floorplan::load_ros_map(
                &p,
                &FloorPlanOptions::default(),
            )?);
        }
        "ros-image" => {
            write("building_31.png", input)?;
            let p = dir.join("in.yaml");
            drop(sim::floorplan::load_ros_map(
                &p,
                &FloorPlanOptions::default(),
            )?);
        }
        "houseexpo" => drop(sim::load_scene(&write("in.json", input)?, &opts)?),
        "pointnav" => {
            let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
            gz.write_all(input)?;
            let p = write("in.json.gz", &gz.finish()?)?;
            drop(sim::pointnav::load_pointnav(&p)?);
        }
        // Verifies and parses the header, then the tensors.
        "checkpoint" => drop(agent::oc::PolicyAgent::from_checkpoint(input)?),
        "toml" => {
            let p = write("in.toml", input)?;
            crate::train_cmd::resolve_config("paper", agent::oc::Method::Full, Some(&p))?;
        }
        other => bail!("unknown fuzz target {other:?}"),
    }
    Ok(())
}

/// Where the inputs are written: memory-backed `/dev/shm` where there is
/// one (the loaders take paths, and a disk's metadata writes cost more than
/// most loads), else the system's temporary folder. `TMPDIR` chooses.
fn scratch_dir() -> PathBuf {
    let shm = Path::new("/dev/shm");
    if std::env::var_os("TMPDIR").is_none() && shm.is_dir() {
        let probe = shm.join(format!("lexo-fuzz-probe-{}", std::process::id()));
        if std::fs::write(&probe, b"").is_ok() {
            let _ = std::fs::remove_file(&probe);
            return shm.to_path_buf();
        }
    }
    std::env::temp_dir()
}

/// Reads the bytes the calling thread has asked the allocator for so far.
pub type AllocMeter = fn() -> u64;

/// How one loader is fuzzed.
pub struct FuzzRun<'a> {
    /// Inputs in all.
    pub iterations: u64,
    /// Seed of the mutations.
    pub seed: u64,
    /// Workers sharing the inputs (at least one).
    pub jobs: usize,
    /// An input slower than this (twice) is a finding.
    pub time_limit: Duration,
    /// Folder for the findings' inputs.
    pub out: &'a Path,
    /// A meter of the calling thread's allocations and a cap in bytes:
    /// an input that asks for more than the cap is a finding (where the
    /// caller can count allocations).
    pub allocated: Option<(AllocMeter, u64)>,
    /// Set, the workers stop after the input under way (the report has
    /// what ran).
    pub stop: &'a AtomicBool,
    /// Inputs done so far, over all workers (for a progress display).
    pub done: &'a AtomicU64,
}

/// Worker `w`'s share of a run: its own input stream (worker 0's is a
/// one-worker run's) and scratch folder. Panics are caught; the caller
/// silences the panic hook.
fn worker(target: &str, run: &FuzzRun, iterations: u64, w: usize) -> Result<FuzzReport> {
    let FuzzRun {
        seed,
        time_limit,
        out,
        allocated,
        ..
    } = *run;
    let (seeds, text) = seeds(target)?;
    let dir = scratch_dir().join(format!("lexo-fuzz-{target}-{}-{w}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    for (name, bytes) in companions(target)? {
        std::fs::write(dir.join(name), bytes)?;
    }
    let stream = seed ^ 0xF022_u64.wrapping_mul(target.len() as u64 + 1);
    let mut rng = SplitMix64::new(stream ^ (w as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut r = FuzzReport {
        target: target.into(),
        ..Default::default()
    };
    let keep = |r: &FuzzReport, input: &[u8], kind: &str| -> Result<PathBuf> {
        std::fs::create_dir_all(out)?;
        let name = if w == 0 {
            format!("{target}-{kind}-{}", r.inputs)
        } else {
            format!("{target}-{kind}-w{w}-{}", r.inputs)
        };
        let p = out.join(name);
        std::fs::write(&p, input)?;
        Ok(p)
    };
    let mut raw = vec![0u8; 8192];
    for _ in 0..iterations {
        if run.stop.load(Ordering::Relaxed) {
            break;
        }
        let built = if below(&mut rng, 2) == 0 {
            for b in raw.chunks_mut(8) {
                b.copy_from_slice(&rng.next_u64().to_le_bytes());
            }
            let n = 64 + below(&mut rng, raw.len() - 64);
            crate::fuzz_gen::generate(target, &mut arbitrary::Unstructured::new(&raw[..n]), &seeds)
                .ok()
        } else {
            None
        };
        r.generated += u64::from(built.is_some());
        let input = match built {
            Some(b) => b,
            None => {
                let mut input = seeds[below(&mut rng, seeds.len())].clone();
                for _ in 0..1 + below(&mut rng, 4) {
                    mutate(&mut rng, &mut input, &seeds, text);
                }
                input
            }
        };
        let before = allocated.map(|(f, _)| f());
        let t = Instant::now();
        let res = catch_unwind(AssertUnwindSafe(|| load(target, &dir, &input)));
        let mut dt = t.elapsed();
        let used = before
            .zip(allocated)
            .map(|(b, (f, _))| f().saturating_sub(b));
        if dt > time_limit {
            // Timed again before it counts: on a loaded machine one
            // descheduling can outlast the limit; a slow input is slow twice.
            let t = Instant::now();
            let _ = catch_unwind(AssertUnwindSafe(|| load(target, &dir, &input)));
            dt = dt.min(t.elapsed());
        }
        r.inputs += 1;
        run.done.fetch_add(1, Ordering::Relaxed);
        r.slowest = r.slowest.max(dt.as_secs_f64());
        match res {
            Ok(Ok(())) => r.accepted += 1,
            Ok(Err(_)) => r.refused += 1,
            Err(p) => {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_string()))
                    .unwrap_or_default();
                let f = keep(&r, &input, "panic")?;
                r.panics.push((msg, f));
            }
        }
        if dt > time_limit {
            let f = keep(&r, &input, "slow")?;
            r.slow.push((dt, f));
        }
        if let (Some(used), Some((_, cap))) = (used, allocated) {
            if used > cap {
                let f = keep(&r, &input, "alloc")?;
                r.over_cap.push((used, f));
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(r)
}

/// Runs `run.iterations` inputs through `target`'s loader, shared by
/// `run.jobs` workers (the first ones take one more each where they do not
/// divide), and sums their reports.
///
/// # Errors
/// An unknown target or unreadable seeds.
pub fn fuzz(target: &str, run: &FuzzRun) -> Result<FuzzReport> {
    let (iterations, jobs) = (run.iterations, run.jobs.max(1));
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let reports: Vec<Result<FuzzReport>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..jobs)
            .map(|w| {
                let share =
                    iterations / jobs as u64 + u64::from((w as u64) < iterations % jobs as u64);
                s.spawn(move || worker(target, run, share, w))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a fuzz worker panicked")))
            })
            .collect()
    });
    std::panic::set_hook(hook);
    let mut total = FuzzReport {
        target: target.into(),
        ..Default::default()
    };
    for r in reports {
        let r = r?;
        total.inputs += r.inputs;
        total.generated += r.generated;
        total.accepted += r.accepted;
        total.refused += r.refused;
        total.panics.extend(r.panics);
        total.slow.extend(r.slow);
        total.over_cap.extend(r.over_cap);
        total.slowest = total.slowest.max(r.slowest);
    }
    Ok(total)
}

/// Runs the command; `meter` reads the calling thread's allocations
/// (`cargo xtask`'s allocator).
///
/// # Errors
/// Findings, an unknown target, unreadable seeds.
pub fn run(a: &FuzzArgs, meter: AllocMeter) -> Result<()> {
    let targets: Vec<&str> = if a.target == "all" {
        TARGETS.to_vec()
    } else {
        vec![a.target.as_str()]
    };
    let out = if a.out.is_absolute() {
        a.out.clone()
    } else {
        workspace_root().join(&a.out)
    };
    let stop = crate::stop_on_ctrl_c();
    let mut bad = 0;
    println!(
        "| loader | inputs | generated | accepted | refused | panics | over {} s | over {} MiB | slowest s | inputs/s |",
        a.time_limit, a.alloc_cap_mib
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for t in targets {
        let t0 = Instant::now();
        let done = AtomicU64::new(0);
        let run = FuzzRun {
            iterations: a.iterations,
            seed: a.seed,
            jobs: a.jobs,
            time_limit: Duration::from_secs_f64(a.time_limit),
            out: &out,
            allocated: Some((meter, a.alloc_cap_mib << 20)),
            stop: &stop,
            done: &done,
        };
        let bar = Progress::counting(a.iterations, format!("fuzz {t}"), "inputs", false);
        let r = std::thread::scope(|s| {
            let h = s.spawn(|| fuzz(t, &run));
            while !h.is_finished() {
                std::thread::sleep(Duration::from_millis(200));
                bar.set_position(done.load(Ordering::Relaxed));
            }
            h.join()
                .unwrap_or_else(|_| Err(anyhow::anyhow!("the fuzz run panicked")))
        });
        bar.finish_and_clear();
        let r = r?;
        let secs = t0.elapsed().as_secs_f64();
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.3} | {:.0} |",
            r.target,
            r.inputs,
            r.generated,
            r.accepted,
            r.refused,
            r.panics.len(),
            r.slow.len(),
            r.over_cap.len(),
            r.slowest,
            r.inputs as f64 / secs.max(1e-9)
        );
        for (m, f) in r.panics.iter().take(5) {
            eprintln!("  panic: {m} ({})", f.display());
        }
        for (b, f) in r.over_cap.iter().take(5) {
            eprintln!("  allocated {b} bytes ({})", f.display());
        }
        bad += r.panics.len() + r.slow.len() + r.over_cap.len();
        if stop.load(Ordering::SeqCst) {
            bail!(
                "interrupted: {} of {} inputs of {t} ran (the row above), {bad} findings, inputs kept in {}",
                r.inputs,
                a.iterations,
                out.display()
            );
        }
    }
    if bad > 0 {
        bail!("{bad} findings, inputs kept in {}", out.display());
    }
    Ok(())
}
