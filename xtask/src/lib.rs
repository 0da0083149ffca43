//! The project's runner, as a library so that integration tests can call the
//! commands in-process. Each subcommand is one module; `main.rs` only parses
//! the command line.

pub mod bench;
pub mod bench_live;
pub mod bench_nn;
pub mod bench_record;
pub mod distributed;
pub mod eval_cmd;
pub mod experiment_cmd;
pub mod fmm_cmd;
pub mod fuzz;
pub mod fuzz_gen;
pub mod grid;
pub mod merge_cmd;
pub mod nn_check;
pub mod npy;
pub mod probe_cmd;
pub mod progress;
pub mod record_cmd;
pub mod render_cmd;
pub mod report_cmd;
pub mod report_data;
pub mod report_html;
pub mod report_plot;
pub mod scenes_cmd;
pub mod soak;
pub mod train_cmd;

use std::io::Write;
use std::path::{Path, PathBuf};

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use agent::EnvConfig;
use anyhow::{Context, Result};
use sim::dataset::{Dataset, SceneAsset, Split};
use sim::{AgentSpec, Footprint};

/// The workspace root (the folder holding `Cargo.toml`, `data/`, `target/`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives in the workspace")
        .to_path_buf()
}

/// A flag that Ctrl-C sets, for a long command to stop at its next safe
/// point. Only one handler can be installed in a process (tests run
/// commands more than once): after the first, Ctrl-C just kills, and the
/// flag stays unset.
pub fn stop_on_ctrl_c() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst));
    stop
}

/// Writes `bytes` to `path` atomically: to a temporary file beside it, synced,
/// then renamed over the target, so an interrupted run never leaves a partial
/// file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path
        .file_name()
        .with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let mut f =
        std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    f.write_all(bytes)
        .with_context(|| format!("writing {}", tmp.display()))?;
    f.sync_all()?;
    drop(f);
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// The agent description bundled in `data/agents/`.
pub fn bundled_agent() -> Result<AgentSpec> {
    Ok(AgentSpec::from_file(
        &workspace_root().join("data/agents/agent.urdf"),
    )?)
}

/// The agent's footprint for the ground truth: the body of `spec`, the
/// step height of `env`.
pub fn footprint(spec: &AgentSpec, env: &EnvConfig) -> Footprint {
    Footprint {
        radius_m: spec.radius_m,
        height_m: spec.height_m,
        step_m: env.step_m,
    }
}

/// Loads the scenes of a split with their ground truth (at the map cell
/// and step height of `env`), in parallel.
pub fn load_assets(
    ds: &Dataset,
    split: Split,
    spec: &AgentSpec,
    env: &EnvConfig,
) -> Result<Vec<Arc<SceneAsset>>> {
    Ok(ds.load_assets(split, &footprint(spec, env), env.map.cell_m)?)
}
