//! Logs that survive a cluster: with stderr sent to a file (not a terminal), `viper train`
//! prints plain progress lines (environment, step, loss, images/s, ETA); `train.log` gets a loss
//! summary per environment, and the error line when the run fails.

use std::path::Path;
use std::process::Command;

mod common;
use common::{quick_worlds, viper};

/// One Nordland environment of two epochs (a few steps), in `dir`; returns the spec path.
fn one_environment(dir: &Path) -> std::path::PathBuf {
    let spec = include_str!("../../../datasets-spec/nordland.toml")
        .replace(
            r#"environments = ["spring", "summer", "fall", "winter"]"#,
            r#"environments = ["spring"]"#,
        )
        .replace("epochs = [3, 3, 3, 3]", "epochs = [2]");
    assert!(spec.contains(r#"["spring"]"#) && spec.contains("epochs = [2]"));
    let path = dir.join("nordland-one.toml");
    std::fs::write(&path, spec).unwrap();
    path
}

fn train(dir: &Path, root: &Path, spec: &Path, method: &Path, out: &Path) -> Command {
    let mut cmd = viper();
    cmd.args(["train", "--profile", "quick", "--aggregator", "gem"])
        .args(["--progress-every", "0"])
        .arg("--dataset")
        .arg(spec)
        .arg("--root")
        .arg(root)
        .arg("--method")
        .arg(method)
        .arg("--cache-dir")
        .arg(dir.join("cache"))
        .arg("--out")
        .arg(out);
    cmd
}

#[test]
fn off_a_terminal_train_prints_progress_lines_and_train_log_has_losses_and_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let root = quick_worlds(dir);
    let spec = one_environment(dir);
    let method = dir.join("finetune.toml");
    std::fs::write(
        &method,
        include_str!("../../../configs/methods/finetune.toml"),
    )
    .unwrap();

    // stderr is a pipe here, as it is a file in a cluster job.
    let run = dir.join("run");
    let out = train(dir, &root, &spec, &method, &run).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("viper: progress env 1/1 spring, epoch "))
        .collect();
    assert!(!lines.is_empty(), "no progress line: {err}");
    let last = lines.last().unwrap();
    for part in [", step ", ", loss ", " images/s", "environment ETA "] {
        assert!(last.contains(part), "{part:?} missing in {last}");
    }
    assert!(lines.iter().any(|l| l.contains("epoch 2/2")), "{err}");
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    let summary = log
        .lines()
        .find(|l| l.starts_with("spring: ") && l.contains(" steps, loss first "))
        .unwrap_or_else(|| panic!("no loss summary in train.log:\n{log}"));
    assert!(
        summary.contains(" mean ") && summary.contains(" last "),
        "{summary}"
    );
    assert!(
        log.lines().last().unwrap().starts_with("finished: AP "),
        "{log}"
    );

    // A run that fails: train.log ends with the error line (lr 1e30 diverges at once).
    let diverging = dir.join("diverging.toml");
    std::fs::write(
        &diverging,
        include_str!("../../../configs/methods/finetune.toml").replace("lr = 0.002", "lr = 1.0e30"),
    )
    .unwrap();
    let bad = dir.join("bad");
    let out = train(dir, &root, &spec, &diverging, &bad)
        .arg("--quiet")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let log = std::fs::read_to_string(bad.join("train.log")).unwrap();
    let last = log.lines().last().unwrap();
    assert!(
        last.starts_with("error: ") && (last.contains("non-finite") || last.contains("not finite")),
        "{log}"
    );
    // --quiet: no progress lines either.
    assert!(!String::from_utf8_lossy(&out.stderr).contains("viper: progress"));
}
