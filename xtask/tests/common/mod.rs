//! Helpers shared by the command-line tests: running the built `xtask`
//! binary and scratch folders.

#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

/// The `xtask` binary under test.
pub fn xtask() -> Command {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
}

/// Runs `xtask ARGS`: success, stdout, stderr.
pub fn run(args: &[&str]) -> (bool, String, String) {
    let out = xtask().args(args).output().expect("run xtask");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[allow(unused_imports)]
pub use testkit::tmp;

/// A path as `&str` for an argument list.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// A training configuration small enough for a debug build: 6 episodes of
/// 60 steps on 2 environments, a narrow network without RGB, a checkpoint
/// after every update.
pub const TINY: &str = r#"
episodes = 6
episode_steps = 60
envs = 2
macro_steps_per_update = 3
epochs = 1
minibatches = 1
checkpoint_every = 1

[net]
map_input = 128
map_channels = [4, 4, 8, 8, 8, 8, 8]
map_hidden = 16
trunk = 16
rgb = false
"#;
