//! `viper train` across datasets (M.D.M.S, Table II) on the quick synthetic worlds: the
//! evaluation matrix spans every environment of every dataset, the run starts exactly like the
//! single-dataset run of its first dataset, and a run stopped inside the second dataset and
//! resumed reproduces the uninterrupted run.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn viper() -> Command {
    Command::new(env!("CARGO_BIN_EXE_viper"))
}

struct Fixture {
    root: PathBuf,
    nordland: PathBuf,
    robotcar: PathBuf,
    method: PathBuf,
}

/// Quick worlds; two-environment Nordland and RobotCar specs; VIPeR with SI for RMAS (fast).
fn fixture(dir: &Path) -> Fixture {
    let root = dir.join("worlds");
    let status = viper()
        .args(["synth", "--profile", "quick", "--out"])
        .arg(&root)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let edit = |text: &str, from: &[&str], to: &[&str], file: &str| {
        let mut out = text.to_string();
        for (f, t) in from.iter().zip(to) {
            assert!(
                out.contains(f),
                "{file}: the fixture edit {f:?} did not apply"
            );
            out = out.replace(f, t);
        }
        let path = dir.join(file);
        std::fs::write(&path, out).unwrap();
        path
    };
    let nordland = edit(
        include_str!("../../../datasets-spec/synth-nordland.toml"),
        &[
            "environments = [\"spring\", \"summer\", \"fall\", \"winter\"]",
            "epochs = [3, 3, 3, 3]",
        ],
        &["environments = [\"spring\", \"summer\"]", "epochs = [2, 1]"],
        "nordland.toml",
    );
    let robotcar = edit(
        include_str!("../../../datasets-spec/synth-robotcar.toml"),
        &[
            "environments = [\"sun\", \"night\", \"overcast\"]",
            "epochs = [3, 3, 3]",
        ],
        &["environments = [\"sun\", \"night\"]", "epochs = [1, 1]"],
        "robotcar.toml",
    );
    let method = edit(
        include_str!("../../../configs/methods/viper.toml"),
        &["kind = \"rmas\"\nweight = 100.0"],
        &["kind = \"si\"\nweight = 0.1"],
        "method.toml",
    );
    Fixture {
        root,
        nordland,
        robotcar,
        method,
    }
}

fn train(f: &Fixture, dir: &Path, datasets: &[&Path], out: &Path) -> Command {
    let mut cmd = viper();
    cmd.arg("train");
    for d in datasets {
        cmd.arg("--dataset").arg(d);
    }
    cmd.arg("--root")
        .arg(&f.root)
        .arg("--method")
        .arg(&f.method)
        .args(["--aggregator", "gem", "--profile", "quick", "--quiet"])
        .args(["--checkpoint-every", "1"])
        .arg("--cache-dir")
        .arg(dir.join("cache"))
        .arg("--out")
        .arg(out);
    cmd
}

fn ok(out: Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn result(run: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(run.join("result.json")).unwrap()).unwrap()
}

fn matrix(r: &serde_json::Value) -> Vec<Vec<f64>> {
    serde_json::from_value(r["evaluation"]["matrix"].clone()).unwrap()
}

#[test]
fn a_cross_dataset_run_spans_every_environment_and_resumes_identically() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let f = fixture(dir);
    let both = [f.nordland.as_path(), f.robotcar.as_path()];

    let single = dir.join("single");
    ok(train(&f, dir, &[&f.nordland], &single).output().unwrap());
    let s = result(&single);
    let full = dir.join("full");
    ok(train(&f, dir, &both, &full).output().unwrap());
    let m = result(&full);

    // T = 2 + 2 environments: 4 rows after training plus a 4-entry before-training row.
    let p = matrix(&m);
    assert_eq!(p.len(), 4);
    assert!(p
        .iter()
        .all(|row| row.len() == 4 && row.iter().all(|v| v.is_finite())));
    assert_eq!(m["evaluation"]["baseline"].as_array().unwrap().len(), 4);
    let names: Vec<&str> = m["environments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "synth-nordland/spring",
            "synth-nordland/summer",
            "synth-robotcar/sun",
            "synth-robotcar/night"
        ]
    );
    assert_eq!(
        m["blocks"],
        serde_json::json!([
            {"dataset": "synth-nordland", "start": 0, "len": 2},
            {"dataset": "synth-robotcar", "start": 2, "len": 2}
        ])
    );
    assert!(
        s.get("blocks").is_none(),
        "single-dataset results carry no blocks"
    );
    assert_ne!(m["spec_hash"], s["spec_hash"]);

    // Until the second dataset starts, the run is the single-dataset run: same model, memory
    // and random draws, so the Nordland block of the matrix is bit-identical to it.
    let q = matrix(&s);
    for i in 0..2 {
        assert_eq!(p[i][..2], q[i][..], "row {i} of the Nordland block");
    }
    assert_eq!(
        m["evaluation"]["baseline"].as_array().unwrap()[..2],
        s["evaluation"]["baseline"].as_array().unwrap()[..]
    );
    let steps = |r: &serde_json::Value, e: usize| r["timings"][e]["steps"].as_u64().unwrap();
    let nordland_steps = steps(&m, 0) + steps(&m, 1);
    assert!(steps(&m, 2) >= 3, "the first RobotCar environment trains");

    // Stopped three steps into RobotCar (as if killed after that checkpoint), then resumed.
    let stopped = dir.join("stopped");
    ok(train(&f, dir, &both, &stopped)
        .args(["--stop-after-steps", &(nordland_steps + 3).to_string()])
        .output()
        .unwrap());
    assert!(!stopped.join("result.json").exists());
    ok(viper()
        .args(["train", "--quiet", "--resume"])
        .arg(&stopped)
        .output()
        .unwrap());
    let r = result(&stopped);
    assert_eq!(r["evaluation"], m["evaluation"], "resumed run differs");
    assert_eq!(r["spec_hash"], m["spec_hash"]);
}

#[test]
fn mismatched_roots_and_a_repeated_dataset_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let out = viper()
        .args(["train", "--dataset", "nordland", "--dataset", "robotcar"])
        .args(["--dataset", "tartanair", "--root", "/a", "--root", "/b"])
        .args(["--method", "viper", "--profile", "quick", "--out"])
        .arg(dir.join("run"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("2 --root for 3 --dataset"), "{err}");

    let f = fixture(dir);
    let run = dir.join("twice");
    let out = train(&f, dir, &[&f.nordland, &f.nordland], &run)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("appears twice"), "{err}");
}
