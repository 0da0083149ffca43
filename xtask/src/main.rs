//! `cargo xtask <command>`: see `cargo xtask --help`.

use std::alloc::{GlobalAlloc, Layout};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};

use clap::{Parser, Subcommand};

/// The allocator under [`Metered`]: mimalloc. With glibc's malloc, the
/// network's layers ran 5-10 % slower once the large cases had run before
/// them (`docs/benchmarks.md`, "mimalloc under the binaries").
static INNER: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The allocator ([`INNER`]), metered on demand: once [`METERING`] is on (only
/// `fuzz` turns it on), each thread adds up the bytes it asks for, so the
/// fuzzer can hold every input to an allocation cap; once [`LIVE`] is on
/// (only `soak`), the process's live bytes are kept. Off, each costs one
/// relaxed load a call.
struct Metered;

static METERING: AtomicBool = AtomicBool::new(false);
static LIVE: AtomicBool = AtomicBool::new(false);
static LIVE_BYTES: AtomicI64 = AtomicI64::new(0);

thread_local! {
    // Const-initialised and without destructor: reading it never allocates.
    static ASKED: Cell<u64> = const { Cell::new(0) };
}

fn meter(bytes: usize) {
    if METERING.load(Ordering::Relaxed) {
        let _ = ASKED.try_with(|c| c.set(c.get() + bytes as u64));
    }
}

/// Bytes the calling thread has asked for while metering was on.
fn asked() -> u64 {
    ASKED.try_with(Cell::get).unwrap_or(0)
}

fn live(delta: i64) {
    if LIVE.load(Ordering::Relaxed) {
        LIVE_BYTES.fetch_add(delta, Ordering::Relaxed);
    }
}

/// Bytes allocated and not freed since [`LIVE`] was turned on (frees of
/// older blocks count against it; it is read as a difference).
fn live_bytes() -> u64 {
    LIVE_BYTES.load(Ordering::Relaxed).max(0) as u64
}

// SAFETY: every call forwards to the inner allocator with the caller's
// arguments; the meter only adds to a thread-local counter.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Metered {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        meter(layout.size());
        // SAFETY: same contract as the caller's.
        let p = unsafe { INNER.alloc(layout) };
        if !p.is_null() {
            live(layout.size() as i64);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        meter(layout.size());
        // SAFETY: same contract as the caller's.
        let p = unsafe { INNER.alloc_zeroed(layout) };
        if !p.is_null() {
            live(layout.size() as i64);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        live(-(layout.size() as i64));
        // SAFETY: same contract as the caller's.
        unsafe { INNER.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        meter(new_size.saturating_sub(layout.size()));
        // SAFETY: same contract as the caller's.
        let p = unsafe { INNER.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            live(new_size as i64 - layout.size() as i64);
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Metered = Metered;

#[derive(Parser)]
#[command(
    name = "cargo xtask",
    about = "Runs, checks and measures the exploration stack."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fast marching on an occupancy grid (scikit-fmm semantics); writes the
    /// distance field as .npy and, with --repeat, prints the solve time.
    Fmm(xtask::fmm_cmd::FmmArgs),
    /// Measures the hot paths, prints a table beside the peers' figures and
    /// writes target/bench/<group>.json.
    Bench(xtask::bench::BenchArgs),
    /// Runs a method's episodes on a dataset split and writes
    /// DIR/results.json (coverage and trajectory length per step, macro-actions,
    /// final maps).
    Eval(xtask::eval_cmd::EvalArgs),
    /// Joins the shards of one evaluation (eval --shard I/N) into the
    /// results.json the unsharded run gives.
    Merge(xtask::merge_cmd::MergeArgs),
    /// Trains an option-critic method with PPO on a dataset's train split:
    /// metrics.jsonl, atomic checkpoints, --resume, Ctrl-C saves and stops.
    Train(xtask::train_cmd::TrainArgs),
    /// The paper's comparison: trains the learned methods, evaluates them
    /// and the frontier baseline on the test split, writes the table and
    /// figures.
    Experiment(xtask::experiment_cmd::ExperimentArgs),
    /// Records one episode as MCAP (Foxglove schemas, JSON): RGB, depth,
    /// map layers, pose, path, goal and decisions.
    Record(xtask::record_cmd::RecordArgs),
    /// The paper's table and figures (PNG and SVG) from eval results.
    Report(xtask::report_cmd::ReportArgs),
    /// Renders one RGB-D frame of a scene: depth.npy (float32, planar
    /// metres) and rgb.png; with --repeat, prints the throughput.
    Render(xtask::render_cmd::RenderArgs),
    /// Checks ResNet18 or the map encoder against reference tensors
    /// (PyTorch): eval and train outputs, gradients; fails above tolerance.
    NnCheck(xtask::nn_check::NnCheckArgs),
    /// Probes a trained option policy: how much its map and RGB features
    /// and option values vary across states, and how its values move when
    /// the frontier layer is blanked.
    Probe(xtask::probe_cmd::ProbeArgs),
    /// Lists a dataset's scenes (triangles, size, explorable area); can draw
    /// each from above.
    Scenes(xtask::scenes_cmd::ScenesArgs),
    /// Feeds every loader mutated inputs (seeded from the bundled files);
    /// a panic, a slow input or an oversized allocation is a finding.
    Fuzz(xtask::fuzz::FuzzArgs),
    /// Runs environments over every dataset with the frontier and learned
    /// agents and recordings for hours, sampling memory and open files;
    /// fails on growth after warm-up.
    Soak(xtask::soak::SoakArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Fmm(a) => xtask::fmm_cmd::run(a),
        Command::Bench(a) => xtask::bench::run(a),
        Command::Eval(a) => xtask::eval_cmd::run(a).map(|_| ()),
        Command::Merge(a) => xtask::merge_cmd::run(a).map(|_| ()),
        Command::Train(a) => xtask::train_cmd::run(a),
        Command::Experiment(a) => xtask::experiment_cmd::run(a),
        Command::Record(a) => xtask::record_cmd::run(a),
        Command::Report(a) => xtask::report_cmd::run(a),
        Command::Render(a) => xtask::render_cmd::run(a),
        Command::NnCheck(a) => xtask::nn_check::run(a),
        Command::Probe(a) => xtask::probe_cmd::run(a),
        Command::Scenes(a) => xtask::scenes_cmd::run(a),
        Command::Fuzz(a) => {
            METERING.store(true, Ordering::Relaxed);
            xtask::fuzz::run(a, asked)
        }
        Command::Soak(a) => {
            LIVE.store(true, Ordering::Relaxed);
            xtask::soak::run(a, Some(live_bytes))
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
