//! `viper model`, `viper describe` and `viper query` end to end, on files written here.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use viper_runner::npy::{read_f32, write_matrix, Matrix};

fn viper(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_viper"))
        .args(args)
        .output()
        .expect("run viper")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "viper failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn fails(out: &Output) -> String {
    assert_eq!(
        out.status.code(),
        Some(2),
        "expected exit 2, stdout {}",
        String::from_utf8_lossy(&out.stdout)
    );
    let err = String::from_utf8(out.stderr.clone()).unwrap();
    assert!(err.starts_with("viper: error: "), "{err}");
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A gradient image; `seed` changes the pattern.
fn write_image(path: &Path, w: u32, h: u32, seed: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 7 + seed * 31) as u8,
            (y * 5 + seed * 17) as u8,
            ((x + y) * 3) as u8,
        ])
    });
    img.save(path).unwrap();
}

#[test]
fn names_lists_every_tensor_with_its_shape() {
    let out = ok(&viper(&[
        "model",
        "names",
        "--profile",
        "quick",
        "--aggregator",
        "gem",
    ]));
    let lines: Vec<&str> = out.lines().collect();
    // 16 convs × 2 + MLP 2 × 2
    assert_eq!(lines.len(), 36);
    assert!(
        lines.contains(&"features.0.weight\t[4, 3, 3, 3]\ttrainable"),
        "{out}"
    );
    assert!(
        lines.contains(&"aggregator.mlp.2.weight\t[64, 64]\ttrainable"),
        "{out}"
    );
    let out = ok(&viper(&[
        "model",
        "names",
        "--profile",
        "quick",
        "--aggregator",
        "netvlad",
    ]));
    // quick: C = 32, K = 64, d = 64
    assert!(
        out.contains("aggregator.hidden1_weights\t[2048, 64]\ttrainable"),
        "{out}"
    );
    assert!(
        out.contains("aggregator.bn1.running_mean\t[64]\tfrozen"),
        "{out}"
    );
    let err = fails(&viper(&[
        "model",
        "names",
        "--profile",
        "quick",
        "--aggregator",
        "vlad",
    ]));
    assert!(err.contains("unknown aggregator 'vlad'"), "{err}");
    let err = fails(&viper(&[
        "model",
        "names",
        "--profile",
        "nope",
        "--aggregator",
        "gem",
    ]));
    assert!(err.contains("unknown model profile 'nope'"), "{err}");
}

#[test]
fn init_is_deterministic_and_describe_and_query_work_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (w1, w2, w3) = (
        d.join("a.safetensors"),
        d.join("b.safetensors"),
        d.join("c.safetensors"),
    );
    for (w, seed) in [(&w1, "3"), (&w2, "3"), (&w3, "4")] {
        ok(&viper(&[
            "model",
            "init",
            "--profile",
            "quick",
            "--aggregator",
            "netvlad",
            "--seed",
            seed,
            "--out",
            s(w),
        ]));
    }
    // compared as booleans: a failing assert_eq! would print megabytes
    let bytes = |p: &PathBuf| std::fs::read(p).unwrap();
    assert!(bytes(&w1) == bytes(&w2), "same seed, same file");
    assert!(bytes(&w1) != bytes(&w3), "other seed, other file");

    let images = d.join("images");
    std::fs::create_dir(&images).unwrap();
    write_image(&images.join("b.png"), 60, 40, 1); // resized to 48×32
    write_image(&images.join("a.jpg"), 48, 32, 2);
    write_image(&images.join("c.png"), 48, 32, 3);
    std::fs::copy(images.join("c.png"), images.join("d.png")).unwrap();
    std::fs::write(images.join("notes.txt"), "not an image").unwrap();
    let (npy, list) = (d.join("D.npy"), d.join("D.txt"));
    // --profile also takes a TOML path
    let profile = d.join("quick.toml");
    std::fs::write(&profile, "name = \"quick\"\nbackbone = \"vgg19\"\ninput_height = 32\ninput_width = 48\nchannels = [4, 8, 16, 32, 32]\ndescriptor_dim = 64\nmlp_hidden = 64\nnetvlad_clusters = 64\n").unwrap();
    ok(&viper(&[
        "describe",
        "--profile",
        s(&profile),
        "--aggregator",
        "netvlad",
        "--weights",
        s(&w1),
        "--images",
        s(&images),
        "--out",
        s(&npy),
        "--list",
        s(&list),
    ]));
    assert_eq!(
        std::fs::read_to_string(&list).unwrap(),
        "a.jpg\nb.png\nc.png\nd.png\n"
    );
    let m = read_f32(&npy).unwrap();
    assert_eq!((m.rows, m.cols), (4, 64));
    assert_eq!(
        m.row(2),
        m.row(3),
        "identical images, identical descriptors"
    );
    assert_ne!(m.row(0), m.row(1));

    // query the database with itself: a, b are their own nearest neighbour with cosine 1;
    // c and d tie at 1 and the tie goes to the lower index
    let out = ok(&viper(&[
        "query",
        "--database",
        s(&npy),
        "--queries",
        s(&npy),
        "--k",
        "2",
    ]));
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    for (i, line) in lines.iter().enumerate() {
        assert_eq!(line["query"], i);
        let idx = line["indices"].as_array().unwrap();
        let want = if i >= 2 { 2 } else { i };
        assert_eq!(idx[0], want, "{line}");
        assert!(
            (line["similarities"][0].as_f64().unwrap() - 1.0).abs() < 1e-5,
            "{line}"
        );
    }

    // a corrupt image is an error naming it, and nothing is written
    std::fs::write(images.join("e.png"), b"broken").unwrap();
    let out2 = d.join("E.npy");
    let err = fails(&viper(&[
        "describe",
        "--profile",
        "quick",
        "--aggregator",
        "netvlad",
        "--weights",
        s(&w1),
        "--images",
        s(&images),
        "--out",
        s(&out2),
    ]));
    assert!(err.contains("e.png"), "{err}");
    assert!(!out2.exists());
    // weights of another aggregator are refused
    let err = fails(&viper(&[
        "describe",
        "--profile",
        "quick",
        "--aggregator",
        "gem",
        "--weights",
        s(&w1),
        "--images",
        s(&images),
        "--out",
        s(&out2),
    ]));
    assert!(err.contains("netvlad"), "{err}");
}

#[test]
fn query_prints_top_k_cosines() {
    let dir = tempfile::tempdir().unwrap();
    let (db, q) = (dir.path().join("db.npy"), dir.path().join("q.npy"));
    write_matrix(
        &db,
        &Matrix::new(3, 2, vec![1f32, 0., 0., 1., 1., 1.]).unwrap(),
    )
    .unwrap();
    write_matrix(&q, &Matrix::new(1, 2, vec![1f32, 0.1]).unwrap()).unwrap();
    let out = ok(&viper(&[
        "query",
        "--database",
        s(&db),
        "--queries",
        s(&q),
        "--k",
        "2",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    // cos(q, e0) = 1/√1.01 = 0.995037; cos(q, (1,1)) = 1.1/(√2·√1.01) = 0.773957; cos(q, e1) = 0.099504
    assert_eq!(v["indices"], serde_json::json!([0, 2]));
    let sims: Vec<f64> = v["similarities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(
        (sims[0] - 0.995037).abs() < 1e-5 && (sims[1] - 0.773957).abs() < 1e-5,
        "{sims:?}"
    );
    // K larger than the database prints all N
    let out = ok(&viper(&[
        "query",
        "--database",
        s(&db),
        "--queries",
        s(&q),
        "--k",
        "10",
    ]));
    assert!(out.contains("[0,2,1]"), "{out}");
    let wrong = dir.path().join("w.npy");
    write_matrix(&wrong, &Matrix::new(1, 3, vec![1f32, 0., 0.]).unwrap()).unwrap();
    let err = fails(&viper(&[
        "query",
        "--database",
        s(&db),
        "--queries",
        s(&wrong),
        "--k",
        "1",
    ]));
    assert!(
        err.contains("dimensions differ") && err.contains("w.npy"),
        "{err}"
    );
}

#[test]
fn init_fits_classic_netvlad_and_requires_images_for_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let images = d.join("img");
    std::fs::create_dir(&images).unwrap();
    for i in 0..3 {
        write_image(&images.join(format!("{i}.png")), 48, 32, i);
    }
    let out: PathBuf = d.join("m.safetensors");
    let err = fails(&viper(&[
        "model",
        "init",
        "--profile",
        "quick",
        "--aggregator",
        "netvlad-classic",
        "--seed",
        "1",
        "--out",
        s(&out),
    ]));
    assert!(err.contains("--fit-images"), "{err}");
    assert!(!out.exists());
    // quick: 2×3 = 6 positions per image; 3 images × 30 samples = 90 ≥ K = 64
    ok(&viper(&[
        "model",
        "init",
        "--profile",
        "quick",
        "--aggregator",
        "netvlad-classic",
        "--seed",
        "1",
        "--out",
        s(&out),
        "--fit-images",
        s(&images),
        "--fit-per-image",
        "30",
    ]));
    assert!(out.exists());
}
