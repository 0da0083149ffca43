//! `cargo xtask <command>`: see `cargo xtask --help`.

use clap::{Parser, Subcommand};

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
        Command::Fuzz(a) => xtask::fuzz::run(a),
        Command::Soak(a) => xtask::soak::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
