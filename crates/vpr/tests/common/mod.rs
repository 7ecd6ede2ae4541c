//! Helpers shared by the integration tests (a module, not a test binary of its own): the shared
//! data folder, running the `vpr` binary, and the serve tests' real index and server process.
#![allow(dead_code)]

pub mod server;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A file or folder of the shared test data (`../shared/data`, read in place).
pub fn shared(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(rel)
}

/// The `vpr` binary under test.
pub fn vpr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vpr"))
}

/// Runs `vpr args...` and returns its output.
pub fn run(args: &[&str]) -> Output {
    vpr().args(args).output().expect("run vpr")
}

/// Stdout and stderr together, for assertion messages.
pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// A path as &str (test paths are UTF-8).
pub fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}
