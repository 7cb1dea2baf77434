//! Helpers shared by the `viper train` integration tests.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// The `viper` binary under test.
pub fn viper() -> Command {
    Command::new(env!("CARGO_BIN_EXE_viper"))
}

/// Writes the quick synthetic worlds (all three formats) under `dir/worlds` and returns that root.
pub fn quick_worlds(dir: &Path) -> PathBuf {
    let root = dir.join("worlds");
    let status = viper()
        .args(["synth", "--profile", "quick", "--out"])
        .arg(&root)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    root
}
