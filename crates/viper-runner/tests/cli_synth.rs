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

/// Every file under `dir`, relative, with its bytes: to check nothing was touched.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn synth_refuses_a_non_empty_target_and_force_never_replaces_a_tree() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("W");
    std::fs::create_dir_all(w.join("nordland/spring")).unwrap();
    std::fs::write(w.join("nordland/spring/mine.png"), b"user data").unwrap();
    std::fs::write(w.join("notes.txt"), b"keep me").unwrap();
    let before = tree(&w);
    let w_arg = w.to_string_lossy().into_owned();

    // Without --force: refused at once, naming the folder; nothing written or removed.
    let out = viper(&["synth", "--out", &w_arg, "--profile", "quick"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&w_arg) && err.contains("not empty") && err.contains("--force"),
        "{err}"
    );
    assert!(
        err.contains("nordland") && err.contains("notes.txt"),
        "{err}"
    );
    assert!(!w.join("robotcar").exists() && !w.join("tartanair").exists());
    assert_eq!(
        tree(&w)
            .into_iter()
            .filter(|(p, _)| p != Path::new(".viper.lock"))
            .collect::<Vec<_>>(),
        before
    );

    // A staging folder of a killed writer is cleaned at the next start.
    let stale = w.join(".robotcar.partial-Xy12Ab");
    std::fs::create_dir_all(stale.join("night")).unwrap();
    std::fs::write(stale.join("night/0.png"), vec![0u8; 4096]).unwrap();

    // --force: the missing datasets are written, the one holding data is kept byte for byte.
    let out = viper(&["synth", "--out", &w_arg, "--profile", "quick", "--force"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&w.join("nordland").display().to_string()) && err.contains("kept"),
        "{err}"
    );
    assert!(!stale.exists(), "the stale staging folder is still there");
    assert!(w.join("robotcar").is_dir() && w.join("tartanair").is_dir());
    assert_eq!(std::fs::read(w.join("notes.txt")).unwrap(), b"keep me");
    assert_eq!(
        tree(&w.join("nordland")),
        vec![(PathBuf::from("spring/mine.png"), b"user data".to_vec())]
    );
    // Nothing else is left beside the datasets: no staging or aside folders.
    let mut names: Vec<String> = std::fs::read_dir(&w)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            ".viper.lock",
            "nordland",
            "notes.txt",
            "robotcar",
            "tartanair"
        ]
    );
}

#[test]
fn a_second_synth_on_the_same_folder_fails_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("W");
    std::fs::create_dir_all(&w).unwrap();
    // Hold the folder's lock as a running `viper synth` does.
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(w.join(".viper.lock"))
        .unwrap();
    fs4::FileExt::try_lock(&lock).unwrap();
    let t0 = std::time::Instant::now();
    let out = viper(&["synth", "--out", &w.to_string_lossy(), "--profile", "quick"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("in use by another viper process"), "{err}");
    assert!(t0.elapsed() < std::time::Duration::from_secs(20));
    assert!(!w.join("robotcar").exists());
}
