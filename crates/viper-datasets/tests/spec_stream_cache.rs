//! Spec parsing, the batch stream and the on-disk relevance cache.

mod common;

use common::*;
use std::path::Path;
use viper_datasets::dataset::served_len;
use viper_datasets::spec::{HeadingPolicy, TrainCuts};
use viper_datasets::{
    read_matrix_npy, Dataset, DatasetSpec, Format, FrameGeometry, RelevanceCache, Split,
};

#[test]
fn embedded_specs_hold_the_papers_values() {
    let r = DatasetSpec::builtin("robotcar").unwrap();
    assert_eq!(r.format, Format::Robotcar);
    assert_eq!(r.environments, ["sun", "night", "overcast"]);
    assert_eq!(r.image_size, [240, 320]);
    let rc = r.robotcar();
    assert_eq!((rc.min_frames, rc.test_cap), (1000, 12000));
    assert_eq!(rc.heading, HeadingPolicy::Interpolated);
    let n = DatasetSpec::builtin("nordland").unwrap();
    assert_eq!(n.environments, ["spring", "summer", "fall", "winter"]);
    assert_eq!(n.nordland().test_window, 2);
    let t = DatasetSpec::builtin("tartanair").unwrap();
    assert_eq!(t.epochs(), [4, 1, 2, 2, 3]);
    let ta = t.tartanair();
    assert_eq!(ta.test_trajectories.len(), 23);
    assert_eq!(ta.train_cuts, TrainCuts::Fixed);
    assert!(DatasetSpec::builtin("kitti").is_none());
}

#[test]
fn resolve_takes_a_name_or_a_path() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("mine.toml");
    write_text(
        &path,
        "name = \"mine\"\nformat = \"nordland\"\nenvironments = [\"a\"]\nsubdir = \"nl\"\n",
    );
    let spec = DatasetSpec::resolve(path.to_str().unwrap()).unwrap();
    assert_eq!((spec.name.as_str(), spec.subdir()), ("mine", "nl"));
    assert_eq!(spec.epochs(), [3], "default: 3 epochs each");
    assert_eq!(spec.batch_size, 8);
    let err = DatasetSpec::resolve("no-such-dataset")
        .unwrap_err()
        .to_string();
    assert!(err.contains("robotcar, nordland, tartanair"), "{err}");
}

#[test]
fn json_specs_are_accepted() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("s.json");
    write_text(
        &path,
        r#"{"name": "j", "format": "tartanair", "environments": ["w"],
            "tartanair": {"train_cuts": "adaptive"}}"#,
    );
    let spec = DatasetSpec::from_file(&path).unwrap();
    assert_eq!(spec.tartanair().train_cuts, TrainCuts::Adaptive);
    assert_eq!(spec.tartanair().test_siou, 0.5);
}

#[test]
fn invalid_specs_are_rejected_with_their_origin() {
    let cases = [
        ("name = \"x\"\nformat = \"nordland\"\nenvironments = [\"a\"]\ncolour = 1\n", "colour"),
        ("name = \"x\"\nformat = \"kitti\"\nenvironments = [\"a\"]\n", "kitti"),
        ("name = \"x\"\nformat = \"nordland\"\nenvironments = [\"a\"]\nepochs = [1, 2]\n", "epochs"),
        ("name = \"x\"\nformat = \"nordland\"\nenvironments = [\"a\"]\n[robotcar]\n", "[robotcar]"),
        (
            "name = \"x\"\nformat = \"nordland\"\nenvironments = [\"a\"]\n[nordland]\ntrain_pos_window = 6\n",
            "train_pos_window",
        ),
        ("name = \"x\"\nformat = \"robotcar\"\nenvironments = []\n", "empty"),
    ];
    for (text, needle) in cases {
        let err = DatasetSpec::from_toml_str(text, "specs/bad.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("specs/bad.toml: invalid dataset spec"),
            "{err}"
        );
        assert!(err.contains(needle), "{needle}: {err}");
    }
}

#[test]
fn airloop_sampler_drops_the_last_one_to_eight_frames() {
    // Batch starts 0, 8, … strictly below len − 8.
    assert_eq!(served_len(16, 8, true), 8);
    assert_eq!(served_len(17, 8, true), 16);
    assert_eq!(served_len(8, 8, true), 0);
    assert_eq!(served_len(24, 8, true), 16);
    assert_eq!(served_len(17, 8, false), 17);
}

/// A Nordland tree with one season: train section1 = 0–10 (11 frames), section2 = 11–16 (6).
fn small_nordland(root: &Path) {
    for (section, range) in [(1, 0..11), (2, 11..17)] {
        for n in range {
            let dir = root.join(format!(
                "nordland/train/spring_images_train/section{section}"
            ));
            write_rgb_png(&dir.join(format!("{n}.png")), 16, 12, move |_, _| {
                [n as u8 * 10, 0, 0]
            });
        }
    }
    write_rgb_png(
        &root.join("nordland/test/spring_images_test/section1/0.png"),
        16,
        12,
        |_, _| [0, 0, 0],
    );
}

fn nordland_spec(drop_last: bool) -> DatasetSpec {
    let text = format!(
        "name = \"n\"\nformat = \"nordland\"\nenvironments = [\"spring\"]\n\
         drop_last_batch = {drop_last}\n[nordland]\ntrain_sections = [1, 2]\ntest_sections = [1]\n"
    );
    DatasetSpec::from_toml_str(&text, "t").unwrap()
}

#[test]
fn stream_serves_consecutive_frames_per_sequence_in_batches() {
    let tmp = tempfile::tempdir().unwrap();
    small_nordland(tmp.path());
    let ds = Dataset::open(tmp.path(), nordland_spec(false)).unwrap();
    let stream = ds.stream(Split::Train, "spring", [6, 8]).unwrap();
    assert_eq!(stream.batch_count(), 3);
    let batches: Vec<_> = stream.map(|b| b.unwrap()).collect();
    // Section1: 8 + 3 frames; section2: 6 frames. Batches never cross sequences.
    let layout: Vec<_> = batches
        .iter()
        .map(|b| (b.sequence, b.first, b.len()))
        .collect();
    assert_eq!(layout, [(0, 0, 8), (0, 8, 3), (1, 11, 6)]);
    let b = &batches[1];
    assert_eq!(b.images.len(), 3 * 3 * 6 * 8);
    // Frame 9's red channel is the constant 90/255 after resizing.
    assert_eq!(
        b.images[3 * 6 * 8],
        90.0 / 255.0,
        "image 1 starts after 3 planes of 6×8"
    );
    assert_eq!(b.images[0], 80.0 / 255.0);
}

#[test]
fn stream_with_drop_last_batch_matches_airloop() {
    let tmp = tempfile::tempdir().unwrap();
    small_nordland(tmp.path());
    let ds = Dataset::open(tmp.path(), nordland_spec(true)).unwrap();
    // 11 frames → starts {0} (8 < 3 is false for 8): 8 frames; 6 frames → nothing.
    let lens: Vec<_> = ds
        .stream(Split::Train, "spring", [6, 8])
        .unwrap()
        .map(|b| b.unwrap().len())
        .collect();
    assert_eq!(lens, [8]);
    assert_eq!(ds.frames(Split::Train, "spring").unwrap().len(), 8);
}

#[test]
fn stream_reports_a_broken_frame_and_stops() {
    let tmp = tempfile::tempdir().unwrap();
    small_nordland(tmp.path());
    let bad = tmp
        .path()
        .join("nordland/train/spring_images_train/section1/9.png");
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\nbroken").unwrap();
    let ds = Dataset::open(tmp.path(), nordland_spec(false)).unwrap();
    let results: Vec<_> = ds.stream(Split::Train, "spring", [6, 8]).unwrap().collect();
    assert_eq!(
        results.len(),
        2,
        "first batch, then the error, then nothing"
    );
    assert!(results[0].is_ok());
    let err = results[1].as_ref().unwrap_err().to_string();
    assert!(err.contains("9.png"), "{err}");
}

#[test]
fn dropping_a_stream_early_stops_the_decoder() {
    let tmp = tempfile::tempdir().unwrap();
    small_nordland(tmp.path());
    let ds = Dataset::open(tmp.path(), nordland_spec(false)).unwrap();
    let mut stream = ds.stream(Split::Train, "spring", [6, 8]).unwrap();
    assert!(stream.next().unwrap().is_ok());
    drop(stream); // joins the producer thread; the test hangs if it does not stop
}

#[test]
fn relevance_cache_round_trips_and_keys_on_frames() {
    let tmp = tempfile::tempdir().unwrap();
    small_nordland(tmp.path());
    let ds = Dataset::open(tmp.path(), nordland_spec(false)).unwrap();
    let frames = ds.frames(Split::Train, "spring").unwrap();
    let rule = ds.relevance_rule();
    let cache = RelevanceCache::new(tmp.path().join("cache"));
    let compute = || -> viper_datasets::Result<Vec<f32>> {
        let geo: Vec<FrameGeometry> = ds.geometries("spring", &frames)?;
        Ok(rule.matrix(&geo, &|_| {}))
    };
    let first = cache
        .get_or_compute(&rule, [240, 320], &frames, compute)
        .unwrap();
    let path = cache.path_for(&rule, [240, 320], &frames);
    let (on_disk, n) = read_matrix_npy(&path).unwrap();
    assert_eq!((n, &on_disk), (17, &first));
    // A second call reads the file: a compute that fails proves it is not called.
    let again = cache
        .get_or_compute(&rule, [240, 320], &frames, || {
            Err(viper_datasets::DatasetError::Invalid("recomputed".into()))
        })
        .unwrap();
    assert_eq!(again, first);
    // Another frame list or rule gives another key.
    assert_ne!(cache.path_for(&rule, [240, 320], &frames[..5]), path);
    let other = viper_datasets::RelevanceRule::from_spec(&{
        let mut s = nordland_spec(false);
        s.nordland = Some(viper_datasets::spec::NordlandSpec {
            test_window: 3,
            ..Default::default()
        });
        s
    });
    assert_ne!(cache.path_for(&other, [240, 320], &frames), path);
    // Only the matrix is left in the cache folder (the temp file was renamed).
    assert_eq!(
        std::fs::read_dir(tmp.path().join("cache")).unwrap().count(),
        1
    );
}
