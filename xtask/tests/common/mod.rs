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
