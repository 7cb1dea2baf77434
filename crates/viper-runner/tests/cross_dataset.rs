//! `viper train` across datasets (M.D.M.S, Table II) on the quick synthetic worlds: the
//! evaluation matrix spans every environment of every dataset, the run starts exactly like the
//! single-dataset run of its first dataset, and a run stopped inside the second dataset and
//! resumed reproduces the uninterrupted run.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;
use common::{quick_worlds, viper};

struct Fixture {
    root: PathBuf,
    nordland: PathBuf,
    robotcar: PathBuf,
    method: PathBuf,
}

/// Quick worlds; two-environment Nordland and RobotCar specs; VIPeR with SI for RMAS (fast).
fn fixture(dir: &Path) -> Fixture {
    let root = quick_worlds(dir);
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
    train_as(f, dir, datasets, out, "gem", Path::new("quick"))
}

/// [`train`] with another aggregator and model profile (name or file).
fn train_as(
    f: &Fixture,
    dir: &Path,
    datasets: &[&Path],
    out: &Path,
    aggregator: &str,
    profile: &Path,
) -> Command {
    let mut cmd = viper();
    cmd.arg("train");
    for d in datasets {
        cmd.arg("--dataset").arg(d);
    }
    cmd.arg("--root")
        .arg(&f.root)
        .arg("--method")
        .arg(&f.method)
        .args(["--aggregator", aggregator, "--quiet", "--profile"])
        .arg(profile)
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

/// A two-block, 16-wide DINOv2 profile (same topology as `dinov2-vits14`, tiny sizes).
const TINY_DINO: &str = r#"
name = "tiny-dino"
backbone = "dinov2"
input_height = 28
input_width = 42
descriptor_dim = 32
mlp_hidden = 32
netvlad_clusters = 4
netvlad_normalize_input = true

[vit]
patch_size = 14
embed_dim = 16
depth = 2
num_heads = 2
ffn_hidden = 32
ffn = "mlp"
pos_grid = 37
layer = 1
facet = "value"
"#;

fn model_init(profile: &Path, aggregator: &str, seed: &str, out: &Path, fit: Option<&Path>) {
    let mut cmd = viper();
    cmd.args(["model", "init", "--aggregator", aggregator, "--seed", seed])
        .arg("--profile")
        .arg(profile)
        .arg("--out")
        .arg(out);
    if let Some(dir) = fit {
        cmd.arg("--fit-images").arg(dir);
    }
    ok(cmd.output().unwrap());
}

#[test]
fn dinov2_rows_an_initial_model_is_used_by_content_and_anyloc_is_evaluated_once() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let f = fixture(dir);
    let profile = dir.join("tiny-dino.toml");
    std::fs::write(&profile, TINY_DINO).unwrap();
    let images = f.root.join("nordland/train/spring_images_train/section1");

    // AnyLoc (frozen backbone, fitted vocabulary): nothing to train, so every row after an
    // environment is the before-training row and no step is taken.
    let anyloc = dir.join("anyloc.safetensors");
    model_init(&profile, "anyloc", "1", &anyloc, Some(&images));
    let run = dir.join("anyloc-run");
    ok(train_as(&f, dir, &[&f.nordland], &run, "anyloc", &profile)
        .arg("--init")
        .arg(&anyloc)
        .output()
        .unwrap());
    let r = result(&run);
    let baseline = &r["evaluation"]["baseline"];
    assert!(r["evaluation"]["matrix"]
        .as_array()
        .unwrap()
        .iter()
        .all(|row| row == baseline));
    assert!(r["timings"]
        .as_array()
        .unwrap()
        .iter()
        .all(|t| t["steps"] == 0));
    let sha = viper_runner::run::file_sha256(&anyloc).unwrap();
    assert_eq!(r["spec"]["init"]["sha256"], sha.as_str());
    // The given file is what is evaluated: another vocabulary (k-means seed 2, same backbone
    // seed would differ too) gives other descriptors and another before-training row.
    let other = dir.join("other.safetensors");
    model_init(&profile, "anyloc", "2", &other, Some(&images));
    let other_run = dir.join("other-run");
    ok(
        train_as(&f, dir, &[&f.nordland], &other_run, "anyloc", &profile)
            .arg("--init")
            .arg(&other)
            .output()
            .unwrap(),
    );
    assert_ne!(result(&other_run)["evaluation"]["baseline"], *baseline);

    // DINOv2 + NetVLAD trains from its initial model; the run is tied to the file's contents.
    let netvlad = dir.join("netvlad.safetensors");
    model_init(&profile, "netvlad", "1", &netvlad, None);
    let stopped = dir.join("netvlad-run");
    ok(
        train_as(&f, dir, &[&f.nordland], &stopped, "netvlad", &profile)
            .arg("--init")
            .arg(&netvlad)
            .args(["--stop-after-steps", "2"])
            .output()
            .unwrap(),
    );
    model_init(&profile, "netvlad", "2", &netvlad, None);
    let out = viper()
        .args(["train", "--quiet", "--resume"])
        .arg(&stopped)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("netvlad.safetensors changed since"), "{err}");
}
