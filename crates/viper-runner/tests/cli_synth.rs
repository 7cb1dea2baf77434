//! `viper synth --profile quick`, then `viper dataset info` on each tree it wrote with the
//! synthetic specs: the loaders see every environment, sequence and frame the writer reported.

use std::path::{Path, PathBuf};
use std::process::Command;

fn viper(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_viper"))
        .args(args)
        .output()
        .expect("running viper")
}

fn spec(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../datasets-spec")
        .join(format!("{name}.toml"))
        .to_string_lossy()
        .into_owned()
}

/// Frames per (environment, split) from `viper synth`'s summary lines
/// `  <env> <split> <k> sequences <n> frames`.
fn synth_counts(stdout: &str) -> Vec<(String, String, u64)> {
    stdout
        .lines()
        .filter(|l| l.ends_with(" frames") && l.contains(" sequences "))
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (f[0].to_string(), f[1].to_string(), f[4].parse().unwrap())
        })
        .collect()
}

fn info(root: &Path, name: &str) -> serde_json::Value {
    let root = root.to_string_lossy();
    let out = viper(&[
        "dataset",
        "info",
        "--dataset",
        &spec(name),
        "--root",
        &root,
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{name}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn synth_quick_then_dataset_info_on_every_tree() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("worlds");
    let out = viper(&[
        "synth",
        "--out",
        &root.to_string_lossy(),
        "--profile",
        "quick",
        "--seed",
        "3",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let counts = synth_counts(&stdout);
    // RobotCar 3 envs × 2 splits, Nordland 4 × 2, TartanAir 5 (split by the spec's list).
    assert_eq!(counts.len(), 6 + 8 + 5, "{stdout}");
    for (name, envs) in [
        ("synth-robotcar", 3),
        ("synth-nordland", 4),
        ("synth-tartanair", 5),
    ] {
        let v = info(&root, name);
        let list = v["environments"].as_array().unwrap();
        assert_eq!(list.len(), envs, "{name}");
        for env in list {
            let e = env["name"].as_str().unwrap();
            let train = env["train"]["frames"].as_u64().unwrap();
            let test = env["test"]["frames"].as_u64().unwrap();
            let written: Vec<&(String, String, u64)> = counts.iter().filter(|c| c.0 == e).collect();
            if name == "synth-tartanair" {
                // Written as one pool per world; the spec's test list takes 2 of 5 trajectories.
                assert_eq!(train + test, written[0].2, "{name}/{e}");
                assert_eq!(
                    env["test"]["sequences"].as_array().unwrap().len(),
                    2,
                    "{name}/{e}"
                );
            } else {
                let of = |s: &str| written.iter().find(|c| c.1 == s).unwrap().2;
                assert_eq!((train, test), (of("train"), of("test")), "{name}/{e}");
            }
        }
    }
}

#[test]
fn synth_reports_an_unwritable_target_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, b"x").unwrap();
    let out = viper(&[
        "synth",
        "--out",
        &file.join("sub").to_string_lossy(),
        "--profile",
        "quick",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("viper: error: ") && err.trim_end().lines().count() == 1,
        "{err}"
    );
    assert!(err.contains("not-a-dir"), "names the path: {err}");
    let bad = viper(&[
        "synth",
        "--out",
        &dir.path().to_string_lossy(),
        "--profile",
        "huge",
    ]);
    assert_eq!(bad.status.code(), Some(2));
}
