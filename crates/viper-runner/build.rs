//! Embeds the source revision the `viper` binary is built from, for the provenance block of
//! `result.json`: `VIPER_BUILD_REVISION` (`git rev-parse HEAD`, or `unknown` outside a git
//! checkout, e.g. a crates.io tarball) and `VIPER_BUILD_DIRTY` (`true` when `git status
//! --porcelain` lists anything, `false`, or `unknown`).
//!
//! Reading the revision at run time instead would record the HEAD of whatever repository the
//! command happens to run in, not the code that computed the numbers.

use std::path::{Path, PathBuf};
use std::process::Command;

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(dir)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("set by cargo"));
    // Only this crate's own repository counts: a copy unpacked inside some other checkout
    // (vendored, or under a home directory kept in git) must not take that one's HEAD.
    let ours = git(&manifest, &["ls-files", "--error-unmatch", "Cargo.toml"]).is_some();
    let revision = ours
        .then(|| git(&manifest, &["rev-parse", "HEAD"]))
        .flatten()
        .filter(|r| !r.is_empty())
        .unwrap_or_else(|| "unknown".to_string());
    let dirty = match ours
        .then(|| git(&manifest, &["--no-optional-locks", "status", "--porcelain"]))
        .flatten()
    {
        Some(s) if revision != "unknown" => {
            if s.is_empty() {
                "false"
            } else {
                "true"
            }
        }
        _ => "unknown",
    };
    println!("cargo:rustc-env=VIPER_BUILD_REVISION={revision}");
    println!("cargo:rustc-env=VIPER_BUILD_DIRTY={dirty}");
    println!("cargo:rerun-if-changed=build.rs");
    if !ours {
        return;
    }
    // Rerun when HEAD moves (checkout, commit), the index changes (add, stash) or any source of
    // the workspace changes (the dirty flag); directories are scanned recursively by cargo.
    let mut watched: Vec<PathBuf> = Vec::new();
    let mut git_path = |p: &str| {
        if let Some(path) = git(
            &manifest,
            &["rev-parse", "--path-format=absolute", "--git-path", p],
        ) {
            watched.push(PathBuf::from(path));
        }
    };
    git_path("HEAD");
    git_path("index");
    git_path("packed-refs");
    if let Some(branch) = git(&manifest, &["symbolic-ref", "-q", "HEAD"]) {
        git_path(&branch);
    }
    if let Some(top) = git(&manifest, &["rev-parse", "--show-toplevel"]) {
        let top = PathBuf::from(top);
        for p in [
            "Cargo.toml",
            "Cargo.lock",
            "crates",
            "xtask",
            "tests",
            "configs",
            "datasets-spec",
        ] {
            watched.push(top.join(p));
        }
    }
    for path in watched.into_iter().filter(|p| p.exists()) {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}
