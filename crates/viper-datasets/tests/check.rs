//! `Dataset::check` at both depths on a TartanAir fixture in the real layout: the header check
//! finds missing, cut-short and mis-typed files without decoding a pixel; only the full check
//! finds damage inside a file whose header and end are intact.

mod common;

use common::*;
use std::path::Path;
use viper_datasets::check::{image_header, npy_header};
use viper_datasets::{CheckDepth, Dataset, DatasetSpec};

const SPEC: &str = r#"
name = "tartanair-check"
format = "tartanair"
environments = ["office2"]

[tartanair]
test_trajectories = ["office2/Hard/P001"]
"#;

fn write_trajectory(dir: &Path, frames: usize) {
    let mut poses = String::new();
    for k in 0..frames {
        write_rgb_png(
            &dir.join(format!("image_left/{k:06}_left.png")),
            64,
            48,
            |x, y| [(x * 3) as u8, (y * 5) as u8, (k * 40) as u8],
        );
        write_depth_npy(
            &dir.join(format!("depth_left/{k:06}_left_depth.npy")),
            48,
            64,
            |x, _| 5.0 + x as f32 / 64.0,
        );
        poses.push_str(&pose_line([0.1 * k as f64, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]));
        poses.push('\n');
    }
    write_text(&dir.join("pose_left.txt"), &poses);
}

fn fixture(root: &Path) -> Dataset {
    let t = root.join("tartanair");
    write_trajectory(&t.join("office2/Easy/P000"), 3);
    write_trajectory(&t.join("office2/Hard/P001"), 2);
    Dataset::open(root, DatasetSpec::from_toml_str(SPEC, "fixture").unwrap()).unwrap()
}

fn image(root: &Path, traj: &str, k: usize) -> std::path::PathBuf {
    root.join(format!(
        "tartanair/office2/{traj}/image_left/{k:06}_left.png"
    ))
}

fn depth(root: &Path, traj: &str, k: usize) -> std::path::PathBuf {
    root.join(format!(
        "tartanair/office2/{traj}/depth_left/{k:06}_left_depth.npy"
    ))
}

#[test]
fn a_clean_tree_passes_both_checks_and_each_frame_is_counted_once() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = fixture(tmp.path());
    for depth in [CheckDepth::Headers, CheckDepth::Full] {
        let count = std::sync::atomic::AtomicUsize::new(0);
        let bad = ds.check(depth, || {
            count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        });
        assert!(bad.is_empty(), "{depth:?}: {bad:?}");
        assert_eq!(count.into_inner(), 5);
    }
    assert_eq!(
        image_header(&image(tmp.path(), "Easy/P000", 0)).unwrap(),
        (64, 48)
    );
    assert_eq!(
        npy_header(&depth(tmp.path(), "Easy/P000", 0)).unwrap(),
        (48, 64)
    );
}

#[test]
fn the_header_check_finds_cut_short_missing_and_mistyped_files() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = fixture(tmp.path());
    let root = tmp.path();
    // A PNG cut short (an interrupted copy): its header still parses.
    let cut = image(root, "Easy/P000", 1);
    let bytes = std::fs::read(&cut).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() - 20]).unwrap();
    assert!(image_header(&cut).is_err());
    // A depth file missing its last row; another one removed; one of float64.
    let short = depth(root, "Easy/P000", 2);
    let bytes = std::fs::read(&short).unwrap();
    std::fs::write(&short, &bytes[..bytes.len() - 64 * 4]).unwrap();
    let gone = depth(root, "Hard/P001", 0);
    std::fs::remove_file(&gone).unwrap();
    let wide = depth(root, "Hard/P001", 1);
    std::fs::write(&wide, npy_bytes("<f8", "(48, 64)", &vec![0u8; 48 * 64 * 8])).unwrap();

    let bad = ds.check(CheckDepth::Headers, || {});
    let named: Vec<_> = bad.iter().map(|b| b.path.clone()).collect();
    let mut expected = vec![cut.clone(), short.clone(), gone.clone(), wide.clone()];
    expected.sort();
    assert_eq!(named, expected, "{bad:#?}");
    let message = |p: &Path| bad.iter().find(|b| b.path == p).unwrap().to_string();
    assert!(
        message(&cut).contains("truncated image"),
        "{}",
        message(&cut)
    );
    assert!(
        message(&short).contains(&format!("{} bytes", 128 + 48 * 64 * 4 - 64 * 4)),
        "{}",
        message(&short)
    );
    assert!(message(&wide).contains("'<f8'"), "{}", message(&wide));
    assert!(message(&gone).starts_with(&gone.display().to_string()));
}

#[test]
fn only_the_full_check_finds_damage_inside_an_intact_file() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = fixture(tmp.path());
    // Flip bytes in the middle of the PNG's image data: header and IEND stay intact.
    let png = image(tmp.path(), "Hard/P001", 1);
    let mut bytes = std::fs::read(&png).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 16] {
        *b ^= 0xA5;
    }
    std::fs::write(&png, &bytes).unwrap();
    // A NaN depth has the right length: only reading the values finds it.
    let nan = depth(tmp.path(), "Easy/P000", 0);
    write_depth_npy(
        &nan,
        48,
        64,
        |x, y| if (x, y) == (3, 7) { f32::NAN } else { 1.0 },
    );

    assert!(ds.check(CheckDepth::Headers, || {}).is_empty());
    let bad = ds.check(CheckDepth::Full, || {});
    let named: Vec<_> = bad.iter().map(|b| b.path.clone()).collect();
    let mut expected = vec![png, nan];
    expected.sort();
    assert_eq!(named, expected, "{bad:#?}");
}
