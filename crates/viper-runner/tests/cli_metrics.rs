//! `viper metrics ...` end to end: the real binary on `.npy` / JSON files written here.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use npyz::WriterBuilder;
use serde_json::Value;

struct Dir(tempfile::TempDir);

impl Dir {
    fn new() -> Self {
        Dir(tempfile::tempdir().expect("temp dir"))
    }

    fn path(&self, name: &str) -> PathBuf {
        self.0.path().join(name)
    }

    /// Writes an array of any npyz-serialisable element type, C or Fortran order.
    fn npy<T: npyz::AutoSerialize + Copy>(
        &self,
        name: &str,
        shape: &[u64],
        order: npyz::Order,
        data: &[T],
    ) -> PathBuf {
        let path = self.path(name);
        let mut out = Vec::new();
        let mut w = npyz::WriteOptions::<T>::new()
            .default_dtype()
            .order(order)
            .shape(shape)
            .writer(&mut out)
            .begin_nd()
            .expect("npy header");
        w.extend(data.iter().copied()).expect("npy data");
        w.finish().expect("npy finish");
        std::fs::write(&path, out).expect("write npy");
        path
    }

    fn square<T: npyz::AutoSerialize + Copy>(&self, name: &str, n: u64, data: &[T]) -> PathBuf {
        self.npy(name, &[n, n], npyz::Order::C, data)
    }

    fn text(&self, name: &str, text: &str) -> PathBuf {
        let path = self.path(name);
        std::fs::write(&path, text).expect("write text");
        path
    }
}

fn viper(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_viper"))
        .args(args)
        .output()
        .expect("run viper")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// Runs a command that must succeed and print exactly one JSON line.
fn json(args: &[&str]) -> Value {
    let out = viper(args);
    let stdout = String::from_utf8(out.stdout).expect("utf-8 stdout");
    assert!(
        out.status.success(),
        "viper {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(stdout.lines().count(), 1, "one line of JSON: {stdout}");
    serde_json::from_str(&stdout).expect("stdout is JSON")
}

/// Runs a command that must fail with exit code 2 and one `viper: error:` line containing
/// every `needle`.
fn fails(args: &[&str], needles: &[&str]) {
    let out = viper(args);
    let stderr = String::from_utf8(out.stderr).expect("utf-8 stderr");
    assert_eq!(
        out.status.code(),
        Some(2),
        "exit code for {args:?}: {stderr}"
    );
    assert!(out.stdout.is_empty(), "no partial output on stdout");
    assert_eq!(stderr.lines().count(), 1, "one error line: {stderr}");
    assert!(stderr.starts_with("viper: error: "), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    for needle in needles {
        assert!(stderr.contains(needle), "expected {needle:?} in: {stderr}");
    }
}

fn close(v: &Value, expected: f64) -> bool {
    v.as_f64().is_some_and(|x| (x - expected).abs() < 1e-12)
}

/// 4 frames. Similarity (diagonal is ignored):
///   q0: 1 → 0.9, 2 → 0.2, 3 → 0.1     q1: 0 → 0.9, 2 → 0.2, 3 → 0.1
///   q2: 0 → 0.2, 1 → 0.7, 3 → 0.6     q3: 0 → 0.1, 1 → 0.1, 2 → 0.6
/// Graded relevance G; with threshold 0.5 the relevant pairs are (0,1), (1,0), (2,3), (3,2).
/// (2,1) has G = 0.5 exactly: not > 0.5, so irrelevant.
#[rustfmt::skip]
const SIM: [f32; 16] = [
    1.0, 0.9, 0.2, 0.1,
    0.9, 1.0, 0.2, 0.1,
    0.2, 0.7, 1.0, 0.6,
    0.1, 0.1, 0.6, 1.0,
];
#[rustfmt::skip]
const REL: [f64; 16] = [
    1.0, 0.8, 0.0, 0.0,
    0.8, 1.0, 0.1, 0.0,
    0.0, 0.5, 1.0, 0.9,
    0.0, 0.0, 0.6, 1.0,
];

#[test]
fn r100p_per_query_and_global() {
    let dir = Dir::new();
    let sim = dir.square("S.npy", 4, &SIM);
    let rel = dir.square("G.npy", 4, &REL);
    let base = [
        "metrics",
        "r100p",
        "--similarity",
        s(&sim),
        "--relevance",
        s(&rel),
    ];
    // Per query: q0 relevant 0.9 > t = 0.2 → 1; q1 → 1; q2: relevant 3 at 0.6 < t = 0.7 → 0;
    // q3: relevant 2 at 0.6 > t = 0.1 → 1. Mean 3/4.
    let args = [&base[..], &["--threshold", "0.5"]].concat();
    let v = json(&args);
    assert!(close(&v["r100p"], 0.75), "{v}");
    // The documented key order, for tools that read the line without a JSON parser.
    let line = String::from_utf8(viper(&args).stdout).unwrap();
    assert!(
        line.starts_with(r#"{"r100p":0.75,"mode":"per-query","n":4}"#),
        "{line}"
    );
    assert_eq!(v["mode"], "per-query");
    assert_eq!(v["n"], 4);
    // Global: θ* = 0.7 (pair (2,1)); relevant pairs above it: (0,1), (1,0) → 2/4.
    let v = json(&[&base[..], &["--threshold", "0.5", "--mode", "global"]].concat());
    assert!(close(&v["r100p"], 0.5), "{v}");
    assert_eq!(v["mode"], "global");
    // Threshold 0.45 makes (2,1) relevant too: q2 then has relevant {1: 0.7, 3: 0.6} above
    // t = 0.2 → 1, so per query = 1. Globally θ* = 0.2 and all 5 relevant pairs lie above.
    let v = json(&[&base[..], &["--threshold", "0.45"]].concat());
    assert!(close(&v["r100p"], 1.0), "{v}");
    let v = json(&[&base[..], &["--threshold", "0.45", "--mode", "global"]].concat());
    assert!(close(&v["r100p"], 1.0), "{v}");
}

#[test]
fn dtypes_and_fortran_order_give_the_same_answer() {
    let dir = Dir::new();
    let sim64: Vec<f64> = SIM.iter().map(|&v| f64::from(v)).collect();
    let rel32: Vec<f32> = REL.iter().map(|&v| v as f32).collect();
    // Fortran order stores column by column: the transpose's row-major data.
    let transpose = |m: &[f32]| -> Vec<f32> { (0..16).map(|k| m[(k % 4) * 4 + k / 4]).collect() };
    let cases = [
        (
            dir.square("s64.npy", 4, &sim64),
            dir.square("g32.npy", 4, &rel32),
        ),
        (
            dir.npy("sF.npy", &[4, 4], npyz::Order::Fortran, &transpose(&SIM)),
            dir.square("g64.npy", 4, &REL),
        ),
    ];
    for (sim, rel) in &cases {
        let args = [
            "metrics",
            "r100p",
            "--similarity",
            s(sim),
            "--relevance",
            s(rel),
            "--threshold",
            "0.5",
        ];
        let v = json(&args);
        assert!(close(&v["r100p"], 0.75), "{v}");
    }
}

#[test]
fn recall_at_k() {
    let dir = Dir::new();
    let sim = dir.square("S.npy", 4, &SIM);
    let rel = dir.square("G.npy", 4, &REL);
    // Best relevant rank (self left out): q0 1, q1 1, q2 2 (0.7 irrelevant first), q3 1.
    let v = json(&[
        "metrics",
        "recall",
        "--similarity",
        s(&sim),
        "--relevance",
        s(&rel),
        "--threshold",
        "0.5",
        "--k",
        "2,1,2",
    ]);
    // Cut-offs in the order given, duplicates dropped.
    let keys: Vec<&String> = v["recall"].as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 2, "{v}");
    assert!(close(&v["recall"]["1"], 0.75), "{v}");
    assert!(close(&v["recall"]["2"], 1.0), "{v}");
    assert_eq!(v["evaluated_queries"], 4);
    assert_eq!(v["n"], 4);
}

#[test]
fn continual_with_and_without_baseline() {
    let dir = Dir::new();
    // Same 3×3 example as viper-metrics' unit test:
    // AP = 4.2/6 = 0.7; BWT = (−.2 −.3 −.2)/3; FWT = (.3+.2+.4)/3 = 0.3;
    // GEM ACC = 1.9/3; GEM BWT = (−.3 −.2)/2 = −0.25; GEM FWT = ((.3−.1) + (.4−.5))/2 = 0.05.
    let matrix = r#""matrix": [[0.8, 0.3, 0.2], [0.6, 0.9, 0.4], [0.5, 0.7, 0.7]]"#;
    let with = dir.text(
        "with.json",
        &format!(r#"{{{matrix}, "baseline": [0.1, 0.1, 0.5]}}"#),
    );
    let v = json(&["metrics", "continual", "--matrix", s(&with)]);
    assert!(close(&v["ap"], 0.7), "{v}");
    assert!(close(&v["bwt"], -0.7 / 3.0), "{v}");
    assert!(close(&v["fwt"], 0.3), "{v}");
    assert!(close(&v["gem_acc"], 1.9 / 3.0), "{v}");
    assert!(close(&v["gem_bwt"], -0.25), "{v}");
    assert!(close(&v["gem_fwt"], 0.05), "{v}");
    let without = dir.text("without.json", &format!("{{{matrix}}}"));
    let v = json(&["metrics", "continual", "--matrix", s(&without)]);
    assert!(close(&v["ap"], 0.7), "{v}");
    assert!(v.get("gem_fwt").is_none(), "{v}");
    assert_eq!(v.as_object().map(|o| o.len()), Some(5), "{v}");
}

#[test]
fn bad_npy_inputs_fail_with_one_clear_line() {
    let dir = Dir::new();
    let good = dir.square("good.npy", 4, &SIM);
    let run = |sim: &Path, rel: &Path, needles: &[&str]| {
        fails(
            &[
                "metrics",
                "r100p",
                "--similarity",
                s(sim),
                "--relevance",
                s(rel),
                "--threshold",
                "0.5",
            ],
            needles,
        )
    };
    run(
        &dir.path("missing.npy"),
        &good,
        &["missing.npy", "cannot open"],
    );
    run(&good, &dir.path("gone.npy"), &["gone.npy", "cannot open"]);
    let text = dir.text("notes.npy", "this is not an npy file\n");
    run(&text, &good, &["notes.npy", "not a valid .npy file"]);
    let ints = dir.square("ints.npy", 4, &[1i32; 16]);
    run(
        &ints,
        &good,
        &["ints.npy", "unsupported dtype '<i4'", "float32"],
    );
    let wide = dir.npy("wide.npy", &[2, 3], npyz::Order::C, &[0.0f32; 6]);
    run(&wide, &good, &["wide.npy", "square", "2×3"]);
    let cube = dir.npy("cube.npy", &[2, 2, 2], npyz::Order::C, &[0.0f32; 8]);
    run(&cube, &good, &["cube.npy", "2-D", "[2, 2, 2]"]);
    let small = dir.square("small.npy", 3, &[0.0f64; 9]);
    run(
        &good,
        &small,
        &["small.npy", "3×3", "does not match", "good.npy", "4×4"],
    );
    let mut with_nan = SIM;
    with_nan[6] = f32::NAN;
    let nan = dir.square("nan.npy", 4, &with_nan);
    run(&nan, &good, &["nan.npy", "row 1, column 2", "not finite"]);
    run(&good, &nan, &["nan.npy", "not finite"]);
    let empty = dir.square("empty.npy", 0, &[] as &[f32]);
    run(&empty, &good, &["empty.npy", "empty"]);
    fails(
        &[
            "metrics",
            "r100p",
            "--similarity",
            s(&good),
            "--relevance",
            s(&good),
            "--threshold",
            "NaN",
        ],
        &["--threshold", "finite"],
    );
}

#[test]
fn bad_json_inputs_fail_with_one_clear_line() {
    let dir = Dir::new();
    let run = |name: &str, text: &str, needles: &[&str]| {
        let path = dir.text(name, text);
        let mut all = vec![name];
        all.extend_from_slice(needles);
        fails(&["metrics", "continual", "--matrix", s(&path)], &all);
    };
    run(
        "ragged.json",
        r#"{"matrix": [[1, 0.5], [0.2]]}"#,
        &["row 1 has 1 values, expected 2"],
    );
    run(
        "wide.json",
        r#"{"matrix": [[1, 0.5, 0.1], [0.2, 0.3, 0.4]]}"#,
        &["row 0 has 3"],
    );
    run(
        "base.json",
        r#"{"matrix": [[1]], "baseline": [0, 1]}"#,
        &["baseline has 2 values"],
    );
    run("empty.json", r#"{"matrix": []}"#, &["no rows"]);
    run("syntax.json", "{\"matrix\": [[1, 2],\n", &["line 2"]);
    run(
        "typo.json",
        r#"{"matrix": [[1]], "basline": [0]}"#,
        &["unknown field `basline`"],
    );
    run(
        "nomatrix.json",
        r#"{"baseline": [0]}"#,
        &["missing field `matrix`"],
    );
    fails(
        &[
            "metrics",
            "continual",
            "--matrix",
            s(&dir.path("absent.json")),
        ],
        &["absent.json", "cannot read"],
    );
}
