//! Run folders a user can trust: a typo leaves nothing behind, the same command again continues
//! a killed run (a requeued cluster job), another spec is refused with both hashes, a second
//! process on a locked folder fails at once, stale temp files of a killed writer are removed, and
//! spec.json records absolute paths.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

mod common;
use common::{quick_worlds, viper};

/// Quick worlds, a Nordland spec with short epochs and the finetune method (the fastest), all in
/// `dir`; returns the paths relative to `dir` (the tests run viper with `dir` as its cwd).
fn fixture(dir: &Path) {
    quick_worlds(dir);
    let spec = include_str!("../../../datasets-spec/nordland.toml")
        .replace("epochs = [3, 3, 3, 3]", "epochs = [2, 1, 1, 1]");
    assert!(spec.contains("epochs = [2, 1, 1, 1]"));
    std::fs::write(dir.join("nordland-short.toml"), spec).unwrap();
    std::fs::write(
        dir.join("method.toml"),
        include_str!("../../../configs/methods/finetune.toml"),
    )
    .unwrap();
}

/// `viper train` in `dir` with relative paths; `extra` replaces or adds options.
fn train(dir: &Path, out: &str, extra: &[&str]) -> Command {
    let mut args: Vec<(String, String)> = [
        ("--dataset", "nordland-short.toml"),
        ("--root", "worlds"),
        ("--method", "method.toml"),
        ("--aggregator", "gem"),
        ("--profile", "quick"),
        ("--checkpoint-every", "1"),
        ("--cache-dir", "cache"),
        ("--out", out),
    ]
    .iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    for pair in extra.chunks(2) {
        match args.iter_mut().find(|(k, _)| k == pair[0]) {
            Some(slot) => slot.1 = pair[1].to_string(),
            None => args.push((pair[0].to_string(), pair[1].to_string())),
        }
    }
    let mut cmd = viper();
    cmd.current_dir(dir).arg("train").arg("--quiet");
    for (k, v) in args {
        cmd.arg(k).arg(v);
    }
    cmd
}

fn run(cmd: &mut Command) -> (Output, String) {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    (out, err)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_typo_leaves_nothing_in_out_and_the_corrected_command_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    fixture(dir);
    for typo in [
        ["--profile", "quik"],
        ["--root", "wrolds"],
        ["--root", "method.toml"],
        ["--init", "none.safetensors"],
        ["--dataset", "nordlnd"],
        ["--method", "finetuen"],
        ["--aggregator", "gme"],
    ] {
        let (out, err) = run(&mut train(dir, "run", &typo));
        assert_eq!(out.status.code(), Some(2), "{typo:?}: {err}");
        assert!(err.starts_with("viper: error: "), "{typo:?}: {err}");
        assert!(
            !dir.join("run").exists(),
            "{typo:?} left {} behind: {err}",
            dir.join("run").display()
        );
    }
    let (out, err) = run(&mut train(dir, "run", &["--stop-after-steps", "1"]));
    assert!(out.status.success(), "{err}");
    assert!(err.contains("stopped as requested"), "{err}");
}

#[test]
fn the_same_command_again_resumes_a_killed_run_and_another_spec_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    fixture(dir);
    // Killed after 2 steps (as a pre-empted job).
    let (out, err) = run(&mut train(dir, "run", &["--stop-after-steps", "2"]));
    assert!(out.status.success(), "{err}");
    // Every path in spec.json is absolute although the command gave relative ones.
    let spec = json(&dir.join("run/spec.json"));
    let worlds = dir.join("worlds").canonicalize().unwrap();
    assert_eq!(
        spec["root"].as_str(),
        Some(worlds.to_str().unwrap()),
        "{spec}"
    );
    let dataset = PathBuf::from(spec["dataset"].as_str().unwrap());
    assert!(dataset.is_absolute() && dataset.is_file(), "{spec}");

    // The same command again (what a requeued job runs) continues and says so.
    let (out, err) = run(&mut train(dir, "run", &[]));
    assert!(out.status.success(), "{err}");
    assert!(err.contains("resuming it"), "{err}");
    let result = json(&dir.join("run/result.json"));
    let hash = result["spec_hash"].as_str().unwrap().to_string();
    assert!(err.contains(&hash), "the message names the hash: {err}");
    let log = std::fs::read_to_string(dir.join("run/train.log")).unwrap();
    assert!(log.contains("resume at"), "{log}");
    let steps: u64 = result["timings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["steps"].as_u64().unwrap())
        .sum();
    assert!(steps > 2, "the resumed run trained to the end: {result}");

    // Another spec on the same folder: refused, naming both hashes, the run untouched.
    let (out, err) = run(&mut train(dir, "run", &["--seed", "1"]));
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("holds another run") && err.contains(&hash),
        "{err}"
    );
    let hashes: std::collections::BTreeSet<&str> = err
        .split(|c: char| !c.is_ascii_hexdigit())
        .filter(|w| w.len() == 64)
        .collect();
    assert_eq!(hashes.len(), 2, "both hashes: {err}");
    assert_eq!(json(&dir.join("run/result.json")), result);

    // --resume from another working directory finds everything (absolute paths).
    let out = viper()
        .current_dir("/")
        .args(["train", "--quiet", "--resume"])
        .arg(dir.join("run"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_locked_run_folder_is_refused_at_once_and_stale_temp_files_are_removed() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    fixture(dir);
    let (out, err) = run(&mut train(dir, "run", &["--stop-after-steps", "1"]));
    assert!(out.status.success(), "{err}");
    let run_dir = dir.join("run");
    // What a writer killed mid-checkpoint and mid-write leaves.
    let orphan = run_dir.join(".checkpoint-Ab12Cd");
    std::fs::create_dir_all(&orphan).unwrap();
    std::fs::write(orphan.join("model.safetensors"), vec![0u8; 1 << 16]).unwrap();
    let orphan_file = run_dir.join(".tmpX1y2Z3");
    std::fs::write(&orphan_file, b"{ half").unwrap();

    // Another process holds the folder (as a live `viper train` does).
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(run_dir.join(".viper.lock"))
        .unwrap();
    fs4::FileExt::try_lock(&lock).unwrap();
    for mut cmd in [train(dir, "run", &[]), {
        let mut c = viper();
        c.args(["train", "--quiet", "--resume"]).arg(&run_dir);
        c
    }] {
        let t0 = Instant::now();
        let (out, err) = run(&mut cmd);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(
            err.contains("in use by another viper process")
                && err.contains(&run_dir.canonicalize().unwrap().display().to_string()),
            "{err}"
        );
        assert!(t0.elapsed() < Duration::from_secs(30), "not at once");
        // The other process's files are not touched.
        assert!(orphan.exists() && orphan_file.exists());
    }
    drop(lock);

    // Once free, the next start removes the leftovers (and logs it) and continues.
    let (out, err) = run(&mut train(dir, "run", &["--stop-after-steps", "2"]));
    assert!(out.status.success(), "{err}");
    assert!(err.contains("resuming it"), "{err}");
    assert!(!orphan.exists() && !orphan_file.exists());
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(log.contains(".checkpoint-Ab12Cd"), "{log}");
    let stale: Vec<String> = std::fs::read_dir(&run_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".checkpoint-") || n.starts_with(".tmp") || n == "checkpoint.old")
        .collect();
    assert!(stale.is_empty(), "{stale:?}");
}
