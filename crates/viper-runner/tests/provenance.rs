//! `result.json` says where its numbers come from: the revision the `viper` binary was built
//! from (not the HEAD of the folder the command ran in), its version and features, the SIMD path
//! and threads of the machine, and the SHA-256 of every input file the run read.

use std::path::Path;
use std::process::Command;

mod common;
use common::{quick_worlds, viper};

fn sha256(path: &Path) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(std::fs::read(path).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// `git rev-parse HEAD` of the repository this crate is built from, if there is one.
fn source_revision() -> Option<String> {
    let out = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

#[test]
fn result_json_records_the_build_the_machine_and_every_input_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let root = quick_worlds(dir);
    // One environment, one epoch: the shortest complete run.
    let spec = include_str!("../../../datasets-spec/nordland.toml")
        .replace(
            r#"environments = ["spring", "summer", "fall", "winter"]"#,
            r#"environments = ["spring"]"#,
        )
        .replace("epochs = [3, 3, 3, 3]", "epochs = [1]");
    assert!(spec.contains(r#"["spring"]"#) && spec.contains("epochs = [1]"));
    let spec_path = dir.join("nordland-one.toml");
    std::fs::write(&spec_path, spec).unwrap();
    let method_path = dir.join("method.toml");
    std::fs::write(
        &method_path,
        include_str!("../../../configs/methods/finetune.toml"),
    )
    .unwrap();
    let init = dir.join("init.safetensors");
    let out = viper()
        .args(["model", "init", "--profile", "quick", "--aggregator", "gem"])
        .args(["--seed", "5", "--out"])
        .arg(&init)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // Run in a folder that is no git repository: the revision must still be the build's.
    let run = dir.join("run");
    let out = viper()
        .current_dir(dir)
        .args([
            "train",
            "--quiet",
            "--profile",
            "quick",
            "--aggregator",
            "gem",
        ])
        .arg("--dataset")
        .arg(&spec_path)
        .arg("--root")
        .arg(&root)
        .arg("--method")
        .arg(&method_path)
        .arg("--init")
        .arg(&init)
        .arg("--cache-dir")
        .arg(dir.join("cache"))
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("result.json")).unwrap()).unwrap();
    let p = &result["provenance"];
    match source_revision() {
        Some(rev) => {
            assert_eq!(
                result["git_revision"].as_str(),
                Some(rev.as_str()),
                "{result}"
            );
            assert_eq!(p["build_revision"].as_str(), Some(rev.as_str()), "{p}");
            assert!(p["build_dirty"].is_boolean(), "{p}");
        }
        None => assert_eq!(p["build_revision"].as_str(), Some("unknown"), "{p}"),
    }
    assert_eq!(p["version"].as_str(), Some(env!("CARGO_PKG_VERSION")));
    let features: Vec<&str> = p["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    assert_eq!(features.contains(&"cuda"), cfg!(feature = "cuda"), "{p}");
    assert!(!p["simd"].as_str().unwrap().is_empty(), "{p}");
    assert!(p["threads"].as_u64().unwrap() >= 1, "{p}");
    assert_eq!(p["device"].as_str(), Some("cpu"));
    let inputs = p["inputs"].as_array().unwrap();
    for (role, path) in [
        ("dataset spec", &spec_path),
        ("method", &method_path),
        ("init", &init),
    ] {
        let canonical = path.canonicalize().unwrap();
        let entry = inputs
            .iter()
            .find(|i| i["role"] == role)
            .unwrap_or_else(|| panic!("no {role} in {p}"));
        assert_eq!(entry["path"].as_str(), canonical.to_str(), "{entry}");
        assert_eq!(
            entry["sha256"].as_str(),
            Some(sha256(path).as_str()),
            "{entry}"
        );
    }
    assert_eq!(inputs.len(), 3, "a built-in profile is no input file: {p}");
}
