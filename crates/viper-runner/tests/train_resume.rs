//! `viper train` end to end on the quick synthetic Nordland: a run killed with SIGKILL and
//! resumed gives the same evaluation matrix as an uninterrupted run; result.json is complete.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{quick_worlds, viper};

/// Quick worlds and a Nordland spec with short epochs, shared by the tests of this file.
fn fixture(dir: &Path) -> (PathBuf, PathBuf) {
    let root = quick_worlds(dir);
    let spec = include_str!("../../../datasets-spec/nordland.toml")
        .replace("epochs = [3, 3, 3, 3]", "epochs = [2, 1, 1, 1]");
    assert!(
        spec.contains("epochs = [2, 1, 1, 1]"),
        "the fixture spec edit did not apply"
    );
    let spec_path = dir.join("nordland-short.toml");
    std::fs::write(&spec_path, spec).unwrap();
    // VIPeR's memory, miner and PKD plus SI (after-backward and after-step hooks); RMAS is left
    // out only to keep the test fast.
    let method = include_str!("../../../configs/methods/viper.toml").replace(
        "kind = \"rmas\"\nweight = 100.0",
        "kind = \"si\"\nweight = 0.1",
    );
    let method_path = dir.join("method.toml");
    std::fs::write(&method_path, method).unwrap();
    (root, spec_path)
}

fn train(dir: &Path, root: &Path, spec: &Path, out: &Path) -> Command {
    let mut cmd = viper();
    cmd.arg("train")
        .arg("--dataset")
        .arg(spec)
        .arg("--root")
        .arg(root)
        .arg("--method")
        .arg(dir.join("method.toml"))
        .args([
            "--aggregator",
            "gem",
            "--profile",
            "quick",
            "--checkpoint-every",
            "1",
            "--quiet",
        ])
        .arg("--cache-dir")
        .arg(dir.join("cache"))
        .arg("--out")
        .arg(out);
    cmd
}

fn result(run: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(run.join("result.json")).unwrap()).unwrap()
}

/// Runs the fixture's training to the end in `out` and returns its result.json.
fn run_to_end(dir: &Path, root: &Path, spec: &Path, out: &Path) -> serde_json::Value {
    let run = train(dir, root, spec, out).output().unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    result(out)
}

fn global_step(run: &Path) -> u64 {
    std::fs::read_to_string(run.join("progress.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["global_step"].as_u64())
        .unwrap_or(0)
}

#[test]
fn sigkill_and_resume_reproduce_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (root, spec) = fixture(dir);

    let a = run_to_end(dir, &root, &spec, &dir.join("full"));

    // Same run, killed (SIGKILL) once a few steps are checkpointed, then resumed.
    let killed = dir.join("killed");
    let mut child = train(dir, &root, &spec, &killed)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while global_step(&killed) < 3 {
        assert!(t0.elapsed() < Duration::from_secs(300), "no progress");
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before it could be killed"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    assert!(!killed.join("result.json").exists());
    let out = viper()
        .arg("train")
        .arg("--resume")
        .arg(&killed)
        .arg("--quiet")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let b = result(&killed);

    assert_eq!(a["evaluation"], b["evaluation"], "resumed run differs");
    assert_eq!(a["spec_hash"], b["spec_hash"]);
    // (T+1)×T: 4 rows after the environments plus the before-training baseline of 4.
    let matrix = a["evaluation"]["matrix"].as_array().unwrap();
    assert_eq!(matrix.len(), 4);
    assert!(matrix.iter().all(|r| r.as_array().unwrap().len() == 4));
    assert_eq!(a["evaluation"]["baseline"].as_array().unwrap().len(), 4);
    for key in ["ap", "bwt", "fwt", "gem_acc", "gem_bwt", "gem_fwt"] {
        assert!(a["metrics"][key].as_f64().unwrap().is_finite(), "{key}");
    }
    // recall@1/5/10/20 matrices of the same layout, identical after the resume, and monotone
    // in N on every cell (a larger cut-off can only add hits)
    assert_eq!(a["recall"], b["recall"], "resumed recall@N differs");
    let recall = a["recall"].as_array().unwrap();
    let ks: Vec<u64> = recall.iter().map(|r| r["k"].as_u64().unwrap()).collect();
    assert_eq!(ks, [1, 5, 10, 20]);
    let cells = |r: &serde_json::Value| -> Vec<f64> {
        let e = &r["evaluation"];
        let mut v: Vec<f64> = e["baseline"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        for row in e["matrix"].as_array().unwrap() {
            assert_eq!(row.as_array().unwrap().len(), 4);
            v.extend(row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()));
        }
        v
    };
    let per_k: Vec<Vec<f64>> = recall.iter().map(cells).collect();
    assert!(per_k
        .iter()
        .all(|c| c.len() == 20 && c.iter().all(|x| (0.0..=1.0).contains(x))));
    for w in per_k.windows(2) {
        assert!(
            w[0].iter().zip(&w[1]).all(|(lo, hi)| lo <= hi),
            "recall@N not monotone in N"
        );
    }
    assert!(recall[0]["metrics"]["ap"].as_f64().unwrap().is_finite());
    let timings = a["timings"].as_array().unwrap();
    assert_eq!(timings.len(), 4);
    // Quick Nordland has 32 training frames per environment: the first environment (2 epochs)
    // must train; the kill above happened after 3 steps, so the resume had steps left to do.
    assert!(timings[0]["steps"].as_u64().unwrap() >= 3);
}

#[test]
fn resume_of_a_finished_run_returns_its_result_and_bad_input_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let out = viper()
        .args(["train", "--resume"])
        .arg(tmp.path().join("nothing"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("viper: error:") && err.contains("spec.json"),
        "{err}"
    );

    let out = viper()
        .args([
            "train",
            "--dataset",
            "nordland",
            "--method",
            "vipr",
            "--profile",
            "quick",
            "--root",
        ])
        .arg(tmp.path())
        .arg("--out")
        .arg(tmp.path().join("run"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown method \"vipr\""), "{err}");
}

#[test]
fn a_diverging_run_stops_with_a_clear_error_and_keeps_a_finite_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (root, spec) = fixture(dir);
    // lr = 1e30 blows the weights up on the first step; the next forward pass is not finite.
    let method =
        include_str!("../../../configs/methods/finetune.toml").replace("lr = 0.002", "lr = 1.0e30");
    std::fs::write(dir.join("method.toml"), method).unwrap();
    let run = dir.join("run");
    let out = train(dir, &root, &spec, &run).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("viper: error:") && (err.contains("not finite") || err.contains("non-finite")),
        "{err}"
    );
    assert!(!run.join("result.json").exists());
    // The error names the step that diverged; with a checkpoint after every step, the kept
    // checkpoint is the one of the step before, untouched by the failing step, and finite.
    let failed_step: u64 = err
        .split(" step ")
        .nth(1)
        .and_then(|rest| rest.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no step number in {err}"));
    assert!(
        failed_step >= 2,
        "diverged at step {failed_step}: no step before it to keep"
    );
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("checkpoint").join("state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        state["progress"]["global_step"].as_u64(),
        Some(failed_step - 1),
        "{state}"
    );
    let model = run.join("checkpoint").join("model.safetensors");
    let tensors = candle_core::safetensors::load(&model, &candle_core::Device::Cpu).unwrap();
    assert!(!tensors.is_empty());
    for (name, t) in tensors {
        let sum: f32 = t
            .to_dtype(candle_core::DType::F32)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(
            sum.is_finite(),
            "{name} is not finite in the kept checkpoint"
        );
    }
    // Resuming from the kept checkpoint replays the same failing step: the state is complete.
    let again = viper()
        .arg("train")
        .arg("--resume")
        .arg(&run)
        .arg("--quiet")
        .output()
        .unwrap();
    assert_eq!(again.status.code(), Some(2));
    let err_again = String::from_utf8_lossy(&again.stderr);
    assert!(
        err_again.contains(&format!(" step {failed_step} ")),
        "first: {err}\nresumed: {err_again}"
    );
}

#[test]
#[cfg(not(feature = "cuda"))]
fn a_cuda_device_in_a_cpu_build_is_a_clear_error_and_leaves_no_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, spec) = fixture(tmp.path());
    let run = tmp.path().join("run");
    let out = train(tmp.path(), &root, &spec, &run)
        .args(["--device", "cuda"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("viper: error:") && err.contains("--features cuda"),
        "{err}"
    );
    assert!(!run.exists(), "a failed start left {}", run.display());
}

/// Fault injection: the same command is started and SIGKILLed at pseudo-random moments (every
/// step writes a checkpoint, so most kills land in or near a checkpoint write), then run to the
/// end. Every restart must continue where the last good checkpoint left off, the result must
/// equal an uninterrupted run's, and no temp folder or file of a killed writer may remain.
#[test]
fn random_kills_during_checkpoint_writes_resume_to_the_identical_result() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (root, spec) = fixture(dir);
    let a = run_to_end(dir, &root, &spec, &dir.join("full"));

    let run = dir.join("killed");
    // each attempt is killed once it has taken a new step (so the run always progresses), plus
    // a pseudo-random 0-40 ms (a 64-bit LCG, replayable), which lands in or next to the
    // checkpoint write that follows every step
    let mut state: u64 = 0x5eed_0f4b_1d00;
    let mut kills = 0;
    for _ in 0..6 {
        let before = global_step(&run);
        let mut child = train(dir, &root, &spec, &run)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        while global_step(&run) <= before && child.try_wait().unwrap().is_none() {
            assert!(t0.elapsed() < Duration::from_secs(300), "no progress");
            std::thread::sleep(Duration::from_millis(2));
        }
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        std::thread::sleep(Duration::from_millis((state >> 33) % 40));
        if child.try_wait().unwrap().is_some() {
            break; // finished before this kill
        }
        child.kill().unwrap();
        child.wait().unwrap();
        kills += 1;
    }
    assert!(
        kills >= 3,
        "only {kills} kills landed before the run finished"
    );
    let out = train(dir, &root, &spec, &run).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let b = result(&run);
    assert_eq!(
        a["evaluation"], b["evaluation"],
        "resumed run differs after {kills} kills"
    );
    assert_eq!(a["recall"], b["recall"]);
    let leftovers: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".checkpoint") || n.starts_with(".tmp") || n == "checkpoint.old")
        .collect();
    assert!(
        leftovers.is_empty(),
        "temp files left after {kills} kills: {leftovers:?}"
    );
}
