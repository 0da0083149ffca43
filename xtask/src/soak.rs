//! `cargo xtask soak --hours H`: the system run for hours the way users
//! run it, watched for growth. Each cycle goes through every built-in
//! dataset: one scene of it (the next one each cycle) is loaded from disk,
//! and the frontier agent, the frontier agent without sweeps and a learned
//! policy each run an episode there through the evaluation's own path
//! ([`agent::protocol::run_episode`]); every few episodes one is recorded
//! to MCAP (`record`'s path) and the file deleted. Every `--sample-s` the
//! process's resident memory and open file descriptors are appended to
//! `DIR/soak.jsonl` (flushed at once, so an interrupted soak keeps its
//! samples); at the end `DIR/soak.png` draws them and `DIR/summary.json`
//! gives the growth over the window after warm-up (the last 30 minutes,
//! or the last half of a shorter run). Growth above `--max-growth`, or
//! more descriptors at the window's end than at its start, fails the run.
//!
//! What is judged is the live heap (bytes allocated and not freed, kept by
//! the caller's global allocator) where the caller has a meter, as the
//! command and the tests do; resident memory is reported beside it. The
//! resident floor also moves with how the allocator's free pages lie
//! (fragmentation: +5 % over a one-minute window on one machine, +0.06 %
//! on another, with the same code), so it is judged only where nothing
//! counts the heap.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use agent::oc::{Method, TrainConfig, Trainer};
use agent::protocol::{run_episode, EpisodeJob, EvalAgent};
use agent::{EnvConfig, ExploreEnv};
use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use sim::dataset::{Dataset, SceneAsset, BUILTIN};
use sim::{AgentSpec, LoadOptions};

use crate::record_cmd::RecordArgs;
use crate::{bundled_agent, workspace_root, write_atomic};

/// Arguments of `cargo xtask soak`.
#[derive(clap::Args, Debug, Clone)]
pub struct SoakArgs {
    /// Length of the soak, hours.
    #[arg(long, conflicts_with = "minutes")]
    pub hours: Option<f64>,
    /// Length of the soak, minutes (the default is one hour, unless
    /// `--episodes` is given).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Stop after this many episodes (or at the time given, if that comes
    /// first). With `--sample-s` below an episode's length, every episode
    /// gives a sample, so the window's size does not depend on the
    /// machine's speed.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Seconds between samples of memory and file descriptors.
    #[arg(long, default_value_t = 60.0)]
    pub sample_s: f64,
    /// Atomic steps per episode.
    #[arg(long, default_value_t = 300)]
    pub steps: usize,
    /// Record one episode in this many (written to DIR, then deleted).
    #[arg(long, default_value_t = 10)]
    pub record_every: u64,
    /// The learned policy: a `train --out` folder or its checkpoint
    /// [default: an untrained `quick` policy of `full`].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Largest growth of the live heap over the window allowed, as a
    /// fraction (0.02 = 2 %).
    #[arg(long, default_value_t = 0.02)]
    pub max_growth: f64,
    /// Seed of the start poses.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long, default_value = "target/soak")]
    pub out: PathBuf,
    /// Kilobytes kept (leaked on purpose) per episode: a self-check that
    /// the growth test catches a leak.
    #[arg(long, default_value_t = 0, hide = true)]
    pub leak_kb_per_episode: usize,
}

/// One sample of the process: memory is read after every episode, and a
/// sample carries the lowest and highest reading since the one before
/// (a scene's own memory comes and goes with it; what stays is the floor).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct Sample {
    /// Seconds since the soak began.
    pub t_s: f64,
    /// Resident memory now, KiB (`VmRSS`).
    pub rss_kb: u64,
    /// Lowest resident memory read since the previous sample, KiB.
    pub rss_min_kb: u64,
    /// Highest resident memory read since the previous sample, KiB.
    pub rss_max_kb: u64,
    /// Lowest live heap read since the previous sample, KiB (where the
    /// caller has a meter).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live_min_kb: Option<u64>,
    /// Open file descriptors.
    pub fds: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Atomic steps run so far.
    pub steps: u64,
    /// Recordings written (and deleted) so far.
    pub recordings: u64,
}

/// What a soak found.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    /// Seconds the soak ran.
    pub seconds: f64,
    /// Episodes run.
    pub episodes: u64,
    /// Atomic steps run.
    pub steps: u64,
    /// Recordings written (and deleted).
    pub recordings: u64,
    /// Scenes loaded from disk.
    pub scenes_loaded: u64,
    /// The window after warm-up, seconds from the start.
    pub window_s: [f64; 2],
    /// Floor of resident memory (lowest reading) over the window's first
    /// quarter, KiB.
    pub rss_start_kb: f64,
    /// Floor of resident memory over the window's last quarter, KiB.
    pub rss_end_kb: f64,
    /// `rss_end_kb / rss_start_kb - 1`: what stays resident grew by this
    /// much (judged only without a heap meter).
    pub growth: f64,
    /// Floor of the live heap over the window's first quarter, KiB.
    #[serde(default)]
    pub live_start_kb: Option<f64>,
    /// Floor of the live heap over the window's last quarter, KiB.
    #[serde(default)]
    pub live_end_kb: Option<f64>,
    /// `live_end_kb / live_start_kb - 1`: what the program holds grew by
    /// this much (judged where measured).
    #[serde(default)]
    pub live_growth: Option<f64>,
    /// Growth of the highest reading, last quarter against first (which
    /// scenes fall in each quarter moves it; reported, not judged).
    pub peak_growth: f64,
    /// Largest open-descriptor count in the window's first quarter.
    pub fds_start: u64,
    /// Largest open-descriptor count in the window's last quarter.
    pub fds_end: u64,
    /// Peak resident memory over the whole soak, KiB (the kernel's
    /// high-water mark where there is one: it includes what episodes held
    /// between two readings).
    pub peak_rss_kb: u64,
    /// The growth allowed.
    pub max_growth: f64,
    /// Growth within the allowance and no descriptor growth.
    pub flat: bool,
}

impl Summary {
    /// The growth judged: the live heap's where measured, else resident
    /// memory's.
    pub fn judged_growth(&self) -> f64 {
        self.live_growth.unwrap_or(self.growth)
    }
}

/// Resident memory (KiB) and open file descriptors of this process
/// (Linux's `/proc/self`).
///
/// # Errors
/// `/proc` is not there (another system).
pub fn process_usage() -> Result<(u64, u64)> {
    let status = std::fs::read_to_string("/proc/self/status")
        .context("reading /proc/self/status (the soak samples Linux's /proc)")?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .context("/proc/self/status has no VmRSS")?;
    let fds = std::fs::read_dir("/proc/self/fd")
        .context("reading /proc/self/fd")?
        .count() as u64;
    Ok((rss, fds))
}

/// Hands the allocator's free pages back to the system, so resident memory
/// reads what is live rather than what glibc's malloc keeps cached (its
/// trim threshold grows with the largest block freed: after a large
/// scene, tens of MiB can stay resident without being in use).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn release_free_memory() {
    // SAFETY: `malloc_trim` takes no pointers and only returns free pages
    // of glibc's own arenas to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Elsewhere the allocator is left as it is.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn release_free_memory() {}

/// The growth over the window after warm-up: the last 30 minutes, or the
/// last half of a shorter run. Memory (the live heap where the samples
/// have it, and resident memory) is compared as the floor (lowest reading)
/// of the window's first and last quarter of samples: a leak raises the
/// floor, while a large scene's memory, freed when the next is loaded,
/// only lifts the peaks. Descriptors are compared as the largest count of
/// each quarter.
///
/// # Errors
/// Fewer than 8 samples in the window.
pub fn summarise(samples: &[Sample], max_growth: f64) -> Result<Summary> {
    let Some(last) = samples.last() else {
        bail!("no samples");
    };
    let end = last.t_s;
    let from = (end - 1800.0).max(0.5 * end);
    let window: Vec<&Sample> = samples.iter().filter(|s| s.t_s >= from).collect();
    if window.len() < 8 {
        bail!(
            "{} samples after warm-up (from {from:.0} s of {end:.0} s); at least 8 are needed: \
             run longer or sample more often (--sample-s)",
            window.len()
        );
    }
    let q = window.len() / 4;
    let (head, tail) = (&window[..q], &window[window.len() - q..]);
    let floor = |s: &[&Sample]| s.iter().map(|s| s.rss_min_kb).min().unwrap_or(0) as f64;
    let peak = |s: &[&Sample]| s.iter().map(|s| s.rss_max_kb).max().unwrap_or(0) as f64;
    let most = |s: &[&Sample]| s.iter().map(|s| s.fds).max().unwrap_or(0);
    let live_floor = |s: &[&Sample]| {
        s.iter()
            .map(|s| s.live_min_kb)
            .collect::<Option<Vec<u64>>>()
            .and_then(|v| v.into_iter().min())
            .map(|kb| kb as f64)
    };
    let (rss_start_kb, rss_end_kb) = (floor(head), floor(tail));
    let growth = rss_end_kb / rss_start_kb - 1.0;
    let peak_growth = peak(tail) / peak(head) - 1.0;
    let (fds_start, fds_end) = (most(head), most(tail));
    let (live_start_kb, live_end_kb) = (live_floor(head), live_floor(tail));
    let live_growth = live_start_kb
        .zip(live_end_kb)
        .map(|(a, b)| b / a.max(1.0) - 1.0);
    let judged = live_growth.unwrap_or(growth);
    Ok(Summary {
        seconds: end,
        episodes: last.episodes,
        steps: last.steps,
        recordings: last.recordings,
        scenes_loaded: 0,
        window_s: [from, end],
        rss_start_kb,
        rss_end_kb,
        growth,
        live_start_kb,
        live_end_kb,
        live_growth,
        peak_growth,
        fds_start,
        fds_end,
        peak_rss_kb: samples.iter().map(|s| s.rss_max_kb).max().unwrap_or(0),
        max_growth,
        flat: judged <= max_growth && fds_end <= fds_start,
    })
}

/// A fresh `full` policy at the `quick` preset, as checkpoint bytes.
fn untrained_policy(spec: &AgentSpec) -> Result<Vec<u8>> {
    let cfg = TrainConfig {
        envs: 1,
        minibatches: 1,
        ..TrainConfig::preset("quick", Method::Full)
    };
    let env = ExploreEnv::new(cfg.env, spec.clone())?;
    let t = Trainer::new(cfg, Method::Full, vec![env])?;
    Ok(t.checkpoint()?)
}

/// The soak's running totals.
#[derive(Default)]
struct Totals {
    episodes: u64,
    steps: u64,
    recordings: u64,
    scenes: u64,
}

/// Runs the soak; `stop` ends it early (the samples so far are kept and
/// summarised). `live` reads the process's live heap in bytes (from the
/// caller's global allocator); without it resident memory is judged.
///
/// # Errors
/// A dataset, scene or checkpoint that cannot be read, an episode that
/// fails, or (after the summary is written) growth beyond the allowance.
pub fn soak(a: &SoakArgs, stop: &AtomicBool, live: Option<fn() -> u64>) -> Result<Summary> {
    let seconds = match (a.hours, a.minutes, a.episodes) {
        (Some(h), _, _) => Some(h * 3600.0),
        (None, Some(m), _) => Some(m * 60.0),
        (None, None, Some(_)) => None,
        (None, None, None) => Some(3600.0),
    };
    if seconds.is_some_and(|s| !(s > 0.0 && s.is_finite())) {
        bail!("--hours / --minutes must be positive");
    }
    if a.episodes == Some(0) {
        bail!("--episodes must be at least 1");
    }
    if !(a.sample_s > 0.0 && a.sample_s.is_finite()) {
        bail!("--sample-s must be positive");
    }
    if a.steps == 0 || a.record_every == 0 {
        bail!("--steps and --record-every must be at least 1");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let spec = bundled_agent()?;
    let data = workspace_root().join("data");
    let datasets = BUILTIN
        .iter()
        .map(|n| Dataset::open(n, &data, &LoadOptions::default()))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let ckpt = match &a.checkpoint {
        Some(p) if p.is_dir() => p.join("checkpoint.safetensors"),
        Some(p) => p.clone(),
        None => {
            let p = a.out.join("untrained-full.safetensors");
            write_atomic(&p, &untrained_policy(&spec)?)?;
            p
        }
    };
    let bytes = std::fs::read(&ckpt).with_context(|| format!("reading {}", ckpt.display()))?;
    let learned =
        EvalAgent::learned(&bytes, 0.0).with_context(|| format!("reading {}", ckpt.display()))?;
    drop(bytes);
    let agents = [
        EvalAgent::scripted("frontier")?,
        EvalAgent::scripted("frontier-nosweep")?,
        learned,
    ];
    let log_path = a.out.join("soak.jsonl");
    let mut log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let t0 = Instant::now();
    let deadline = seconds.map(|s| t0 + Duration::from_secs_f64(s));
    let every = Duration::from_secs_f64(a.sample_s);
    let mut next_sample = t0;
    let mut samples = Vec::new();
    let mut tot = Totals::default();
    let mut leak: Vec<Vec<u8>> = Vec::new();
    // Lowest and highest resident memory and lowest live heap (KiB) since
    // the last sample.
    let fresh = || (u64::MAX, 0u64, u64::MAX);
    let mut since = fresh();
    let live_kb = || live.map(|f| f() / 1024);
    let mut sample = |tot: &Totals,
                      samples: &mut Vec<Sample>,
                      (lo, hi, live_lo): &mut (u64, u64, u64)|
     -> Result<()> {
        let (rss_kb, fds) = process_usage()?;
        let s = Sample {
            t_s: t0.elapsed().as_secs_f64(),
            rss_kb,
            rss_min_kb: (*lo).min(rss_kb),
            rss_max_kb: (*hi).max(rss_kb),
            live_min_kb: live_kb().map(|kb| kb.min(*live_lo)),
            fds,
            episodes: tot.episodes,
            steps: tot.steps,
            recordings: tot.recordings,
        };
        writeln!(log, "{}", serde_json::to_string(&s)?)?;
        log.flush()?;
        samples.push(s);
        (*lo, *hi, *live_lo) = fresh();
        Ok(())
    };
    let mut cycle = 0u64;
    'soak: loop {
        for ds in &datasets {
            if ds.scenes.is_empty() {
                continue;
            }
            let entry = &ds.scenes[(cycle % ds.scenes.len() as u64) as usize];
            for agent in &agents {
                if deadline.is_some_and(|d| Instant::now() >= d)
                    || a.episodes.is_some_and(|n| tot.episodes >= n)
                    || stop.load(Ordering::SeqCst)
                {
                    break 'soak;
                }
                if Instant::now() >= next_sample {
                    sample(&tot, &mut samples, &mut since)?;
                    // A sample missed while an episode ran is not made up.
                    next_sample += every;
                    if next_sample <= Instant::now() {
                        next_sample = Instant::now() + every;
                    }
                }
                let env_cfg = EnvConfig {
                    max_steps: a.steps,
                    ..agent.env()
                };
                let fp = crate::footprint(&spec, &env_cfg);
                let scene = ds
                    .load(entry)
                    .with_context(|| format!("{}: scene {}", ds.name, entry.id))?;
                let asset = Arc::new(SceneAsset::new(scene, &fp, env_cfg.map.cell_m)?);
                tot.scenes += 1;
                let index = (cycle % 5) as usize;
                let Some(&start) = asset.start_poses(a.seed, index + 1).last() else {
                    bail!("{}: scene {} has no start pose", ds.name, entry.id);
                };
                let job = EpisodeJob {
                    asset,
                    index,
                    seed: a.seed,
                    start,
                };
                let rec = run_episode(agent, &ds.name, &job, env_cfg, &spec)
                    .with_context(|| format!("{} on {} {}", agent.name(), ds.name, entry.id))?;
                // The scene goes before memory is read: what is read is what stays.
                drop(job);
                tot.episodes += 1;
                tot.steps += rec.coverage.len() as u64;
                // The record goes where an evaluation writes it, and is read back.
                let f = a.out.join("episode.json");
                write_atomic(&f, &serde_json::to_vec(&rec)?)?;
                let back: agent::EpisodeRecord = serde_json::from_slice(&std::fs::read(&f)?)?;
                if back.coverage.len() != rec.coverage.len() {
                    bail!(
                        "{}: the episode record did not read back whole",
                        f.display()
                    );
                }
                if a.leak_kb_per_episode > 0 {
                    leak.push(vec![1u8; a.leak_kb_per_episode * 1024]);
                }
                release_free_memory();
                let (rss, _) = process_usage()?;
                let (lo, hi, live_lo) = &mut since;
                (*lo, *hi) = ((*lo).min(rss), (*hi).max(rss));
                if let Some(kb) = live_kb() {
                    *live_lo = (*live_lo).min(kb);
                }
                if tot.episodes.is_multiple_of(a.record_every) {
                    record_one(a, ds, &entry.id, agent, &ckpt, index)?;
                    tot.recordings += 1;
                }
            }
        }
        cycle += 1;
    }
    sample(&tot, &mut samples, &mut since)?;
    std::hint::black_box(&leak);
    let mut s = summarise(&samples, a.max_growth)?;
    s.scenes_loaded = tot.scenes;
    // The samples are read between episodes; the kernel's high-water mark
    // also has what an episode held at its height (a large mesh's BVH).
    if let Some(hwm) = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        })
    {
        s.peak_rss_kb = s.peak_rss_kb.max(hwm);
    }
    write_atomic(&a.out.join("summary.json"), &serde_json::to_vec_pretty(&s)?)?;
    plot(&a.out.join("soak.png"), &samples, &s)?;
    Ok(s)
}

/// Records one short episode of `agent` and deletes the file.
fn record_one(
    a: &SoakArgs,
    ds: &Dataset,
    id: &str,
    agent: &EvalAgent,
    ckpt: &Path,
    index: usize,
) -> Result<()> {
    let out = a.out.join("recording.mcap");
    let (method, checkpoint) = match agent {
        EvalAgent::Frontier(_) => ("frontier", None),
        EvalAgent::FrontierNoSweep(_) => ("frontier-nosweep", None),
        EvalAgent::Learned(_) => ("frontier", Some(ckpt.to_path_buf())),
    };
    crate::record_cmd::run(&RecordArgs {
        method: method.into(),
        checkpoint,
        scene: format!("{}:{id}", ds.name),
        up: None,
        episode: index,
        seed: a.seed,
        steps: a.steps.min(100),
        map_every: 5,
        out: out.clone(),
        quiet: true,
    })?;
    std::fs::remove_file(&out).with_context(|| format!("removing {}", out.display()))?;
    Ok(())
}

/// Resident memory and descriptors against minutes, the window shaded.
fn plot(path: &Path, samples: &[Sample], s: &Summary) -> Result<()> {
    crate::report_plot::register_font();
    let (w, h) = (900u32, 600u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let (top, bottom) = root.split_vertically(400);
        let minutes = |t: f64| t / 60.0;
        let xmax = minutes(s.seconds).max(1e-3);
        let rss_max = samples
            .iter()
            .map(|s| s.rss_max_kb.max(s.live_min_kb.unwrap_or(0)))
            .max()
            .unwrap_or(1) as f64
            / 1024.0;
        let mut c = ChartBuilder::on(&top)
            .caption(
                format!(
                    "Soak: memory floors (lines), resident range ({:+.2} % over the window, allowed {:.1} %)",
                    100.0 * s.judged_growth(),
                    100.0 * s.max_growth
                ),
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..xmax, 0.0..rss_max * 1.1)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        c.configure_mesh()
            .y_desc("MiB")
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let [w0, w1] = s.window_s;
        c.draw_series(std::iter::once(Rectangle::new(
            [(minutes(w0), 0.0), (minutes(w1), rss_max * 1.1)],
            RGBColor(230, 240, 250).filled(),
        )))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let mib = |kb: u64| kb as f64 / 1024.0;
        let band: Vec<(f64, f64)> = samples
            .iter()
            .map(|p| (minutes(p.t_s), mib(p.rss_max_kb)))
            .chain(
                samples
                    .iter()
                    .rev()
                    .map(|p| (minutes(p.t_s), mib(p.rss_min_kb))),
            )
            .collect();
        c.draw_series(std::iter::once(Polygon::new(band, BLUE.mix(0.2))))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        c.draw_series(LineSeries::new(
            samples.iter().map(|p| (minutes(p.t_s), mib(p.rss_min_kb))),
            BLUE.stroke_width(2),
        ))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?
        .label("resident")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE.stroke_width(2)));
        let heap = GREEN.mix(0.9).stroke_width(2);
        c.draw_series(LineSeries::new(
            samples
                .iter()
                .filter_map(|p| Some((minutes(p.t_s), mib(p.live_min_kb?)))),
            heap,
        ))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?
        .label("live heap")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], heap));
        c.configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let fd_max = samples.iter().map(|s| s.fds).max().unwrap_or(1) as f64;
        let mut c = ChartBuilder::on(&bottom)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..xmax, 0.0..fd_max * 1.5 + 1.0)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        c.configure_mesh()
            .x_desc("minutes")
            .y_desc("open descriptors")
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        c.draw_series(LineSeries::new(
            samples.iter().map(|p| (minutes(p.t_s), p.fds as f64)),
            RED.stroke_width(2),
        ))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    crate::report_plot::save_png(path, w, h, buf)
}

/// Runs the command: Ctrl-C ends the soak early with its summary.
pub fn run(a: &SoakArgs, live: Option<fn() -> u64>) -> Result<()> {
    let stop = crate::stop_on_ctrl_c();
    let s = soak(a, &stop, live)?;
    let heap = match (s.live_start_kb, s.live_end_kb, s.live_growth) {
        (Some(a), Some(b), Some(g)) => format!(
            "live heap floor {:.1} -> {:.1} MiB ({:+.2} %); ",
            a / 1024.0,
            b / 1024.0,
            100.0 * g
        ),
        _ => String::new(),
    };
    println!(
        "soak: {:.1} min, {} episodes, {} steps, {} recordings, {} scene loads; {heap}\
         RSS floor {:.0} -> {:.0} MiB over the window ({:+.2} %; peaks {:+.2} %), \
         peak {:.0} MiB; descriptors {} -> {}; {}",
        s.seconds / 60.0,
        s.episodes,
        s.steps,
        s.recordings,
        s.scenes_loaded,
        s.rss_start_kb / 1024.0,
        s.rss_end_kb / 1024.0,
        100.0 * s.growth,
        100.0 * s.peak_growth,
        s.peak_rss_kb as f64 / 1024.0,
        s.fds_start,
        s.fds_end,
        a.out.join("soak.png").display()
    );
    if !s.flat {
        bail!(
            "memory or descriptors grew: {} {:+.2} % (allowed {:.1} %), descriptors {} -> {}",
            if s.live_growth.is_some() {
                "live heap"
            } else {
                "RSS"
            },
            100.0 * s.judged_growth(),
            100.0 * s.max_growth,
            s.fds_start,
            s.fds_end
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minute of samples a second: a sawtooth of scenes' memory over a
    /// floor that rises by `leak_kb` a sample, and `fds(i)` descriptors.
    fn series(leak_kb: u64, fds: impl Fn(usize) -> u64) -> Vec<Sample> {
        (0..60)
            .map(|i| {
                let floor = 30_000 + leak_kb * i as u64;
                let peak = floor + [0, 35_000, 12_000, 20_000][i % 4];
                Sample {
                    t_s: i as f64,
                    rss_kb: peak,
                    rss_min_kb: floor,
                    rss_max_kb: peak,
                    live_min_kb: None,
                    fds: fds(i),
                    episodes: i as u64,
                    steps: 100 * i as u64,
                    recordings: 0,
                }
            })
            .collect()
    }

    #[test]
    fn scenes_coming_and_going_are_flat_and_a_rising_floor_is_not() {
        let s = summarise(&series(0, |_| 7), 0.02).expect("summary");
        assert!(s.flat && s.growth == 0.0, "{s:?}");
        assert_eq!(s.window_s, [29.5, 59.0]);
        // 100 KiB a second over a 30 MiB floor: +8 % across the window.
        let s = summarise(&series(100, |_| 7), 0.02).expect("summary");
        assert!(!s.flat && s.growth > 0.05, "{s:?}");
        let s = summarise(&series(0, |i| 7 + (i / 50) as u64), 0.02).expect("summary");
        assert!(!s.flat && s.fds_end == 8 && s.fds_start == 7, "{s:?}");
    }

    #[test]
    fn with_a_heap_meter_the_live_heap_is_judged_not_resident_memory() {
        // Resident memory rises (+8 %, as above) over a flat live heap: the
        // allocator's pages, not the program's.
        let with_heap = |rss_leak: u64, heap_leak: u64| {
            let mut v = series(rss_leak, |_| 7);
            for (i, p) in v.iter_mut().enumerate() {
                p.live_min_kb = Some(10_000 + heap_leak * i as u64);
            }
            summarise(&v, 0.02).expect("summary")
        };
        let s = with_heap(100, 0);
        assert!(s.flat && s.growth > 0.05, "{s:?}");
        assert_eq!(s.live_growth, Some(0.0));
        // 20 KiB a second over a 10 MiB heap: +5 % across the window, with
        // resident memory flat.
        let s = with_heap(0, 20);
        assert!(!s.flat && s.growth == 0.0, "{s:?}");
        let g = s.live_growth.expect("measured");
        // The window is samples 30-59, its quarters 7 samples: floors at
        // samples 30 and 53, 10 600 and 11 060 KiB.
        assert!((g - (11_060.0 / 10_600.0 - 1.0)).abs() < 1e-12, "{g}");
        // One sample without the meter: the heap is not judged.
        let mut v = series(100, |_| 7);
        v[40].live_min_kb = Some(1);
        let s = summarise(&v, 0.02).expect("summary");
        assert!(s.live_growth.is_none() && !s.flat, "{s:?}");
    }

    #[test]
    fn a_window_too_short_to_judge_is_an_error() {
        let e = summarise(&series(0, |_| 7)[..12], 0.02).expect_err("6 samples");
        assert!(e.to_string().contains("at least 8"), "{e}");
        assert!(summarise(&[], 0.02).is_err());
    }
}
