//! The bytes `viper synth` writes, read back without the loaders: layouts, headers, rates,
//! number formats, and that the metadata written equals the geometry rendered.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use viper_synth::writers::{nordland, robotcar, tartanair};
use viper_synth::{generate, Profile, Selection, SynthConfig};

fn only(robotcar: bool, nordland: bool, tartanair: bool) -> Selection {
    Selection {
        robotcar,
        nordland,
        tartanair,
    }
}

fn quick(seed: u64) -> SynthConfig {
    SynthConfig::profile(Profile::Quick, seed)
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

fn tree_hash(dir: &Path) -> String {
    let mut h = Sha256::new();
    for f in files_under(dir) {
        h.update(f.strip_prefix(dir).unwrap().to_string_lossy().as_bytes());
        h.update(fs::read(&f).unwrap());
    }
    format!("{:x}", h.finalize())
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    generate(a.path(), &quick(3), Selection::ALL, false).unwrap();
    generate(b.path(), &quick(3), Selection::ALL, false).unwrap();
    generate(c.path(), &quick(4), Selection::ALL, false).unwrap();
    for name in ["robotcar", "nordland", "tartanair"] {
        let (ha, hb, hc) = (
            tree_hash(&a.path().join(name)),
            tree_hash(&b.path().join(name)),
            tree_hash(&c.path().join(name)),
        );
        assert_eq!(ha, hb, "{name}: same seed must give the same bytes");
        assert_ne!(ha, hc, "{name}: another seed must give another world");
    }
    // Nothing but the three trees (no staging leftovers).
    let names: BTreeSet<String> = fs::read_dir(a.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        ["nordland", "robotcar", "tartanair"]
            .iter()
            .map(|s| s.to_string())
            .collect()
    );
}

/// Parses our ins.csv: header, then (timestamp, northing, easting, yaw) per row.
fn parse_ins(text: &str) -> Vec<(i64, f64, f64, f64)> {
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), robotcar::INS_HEADER);
    assert_eq!(robotcar::INS_HEADER.split(',').count(), 15);
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 15, "row {l}");
            assert_eq!((f[1], f[8]), ("INS_SOLUTION_GOOD", "30U"));
            assert_eq!(f[0].len(), 16, "16-digit µs timestamps: {}", f[0]);
            (
                f[0].parse().unwrap(),
                f[5].parse().unwrap(),
                f[6].parse().unwrap(),
                f[14].parse().unwrap(),
            )
        })
        .collect()
}

#[test]
fn robotcar_layout_rates_and_ins_match_rendered_poses() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = quick(1);
    generate(dir.path(), &cfg, only(true, false, false), false).unwrap();
    let (_, plans) = robotcar::scene(&cfg.robotcar, cfg.seed);
    let [h, w] = cfg.robotcar.image_size;
    for plan in &plans {
        let trav = dir
            .path()
            .join("robotcar")
            .join(plan.split)
            .join(plan.folder);
        let tags = fs::read_to_string(trav.join("tags.csv")).unwrap();
        let tags: Vec<&str> = tags
            .lines()
            .next()
            .unwrap()
            .split(',')
            .map(str::trim)
            .collect();
        let weather: Vec<&&str> = tags
            .iter()
            .filter(|t| ["sun", "night", "overcast"].contains(t))
            .collect();
        assert_eq!(weather, vec![&plan.env], "exactly one weather tag");
        let ins = parse_ins(&fs::read_to_string(trav.join("gps/ins.csv")).unwrap());
        // Rates: INS steps ≈ 20 000 µs (50 Hz), camera steps ≈ 62 500 µs (16 Hz), ±jitter.
        assert!(ins
            .windows(2)
            .all(|p| (p[1].0 - p[0].0 - 20_000).abs() <= 100));
        let mut stamps: Vec<i64> = fs::read_dir(trav.join("stereo/centre"))
            .unwrap()
            .map(|e| {
                e.unwrap()
                    .file_name()
                    .to_string_lossy()
                    .trim_end_matches(".png")
                    .parse()
                    .unwrap()
            })
            .collect();
        stamps.sort_unstable();
        assert_eq!(stamps, plan.image_us);
        assert!(stamps
            .windows(2)
            .all(|p| (p[1] - p[0] - 62_500).abs() <= 301));
        assert!(
            ins[0].0 < stamps[0] && ins[ins.len() - 1].0 > stamps[stamps.len() - 1],
            "INS spans every image"
        );
        // Folder name = start time: the first image lies within the folder's second.
        let t0 = robotcar::folder_unix_seconds(plan.folder).unwrap() * 1_000_000;
        assert!(stamps[0] >= t0 && stamps[0] < t0 + 1_100_000);
        // Linear interpolation of the INS at the image time = the pose the image was rendered from,
        // up to the chord error on corners: sagitta = s²/(8R) with s = v/50 Hz; quick drives
        // ≈ 39 m/s (s ≈ 0.78 m) round corners of R ≥ 4.8 m/√2 = 3.4 m → ≤ 2.3 cm.
        for (t, pose) in stamps.iter().zip(&plan.poses) {
            let k = ins.partition_point(|r| r.0 <= *t);
            let (a, b) = (ins[k - 1], ins[k]);
            let f = (t - a.0) as f64 / (b.0 - a.0) as f64;
            let n = a.1 + f * (b.1 - a.1) - robotcar::NORTHING0;
            let e = a.2 + f * (b.2 - a.2) - robotcar::EASTING0;
            assert!(
                (n - pose.n).hypot(e - pose.e) < 0.025,
                "{n},{e} vs {pose:?}"
            );
            let dyaw = robotcar::wrap(a.3 + f * robotcar::wrap(b.3 - a.3) - pose.yaw);
            // Yaw turns up to v/R ≈ 13 rad/s on quick's corners, not linearly in time; 2° bounds
            // the interpolation error there (the default profile drives 2.5× slower).
            assert!(dyaw.abs() < 2f64.to_radians(), "{}", dyaw.to_degrees());
        }
        // Bayer mosaic PNG: 8-bit single channel at twice the image size.
        let png = image::open(trav.join(format!("stereo/centre/{}.png", stamps[0]))).unwrap();
        assert_eq!(png.color(), image::ColorType::L8);
        assert_eq!(
            (png.width() as usize, png.height() as usize),
            (2 * w, 2 * h)
        );
    }
    // The test traversal drives 1.5 laps: its second part revisits the first.
    let test = plans.iter().find(|p| p.split == "test").unwrap();
    let train = plans.iter().find(|p| p.split == "train").unwrap();
    assert_eq!(
        test.poses.len(),
        (train.poses.len() as f64 * 1.5).round() as usize
    );
}

#[test]
fn bayer_gbrg_puts_each_channel_where_the_pattern_says() {
    // 2 × 2 RGB image: pixel k has colour (10k+1, 10k+2, 10k+3).
    let rgb: Vec<u8> = (0..4)
        .flat_map(|k| [10 * k + 1, 10 * k + 2, 10 * k + 3])
        .collect();
    // GBRG: (0,0) G of pixel 0 = 2, (0,1) B of pixel 1 = 13, (1,0) R of pixel 2 = 21, (1,1) G = 32.
    assert_eq!(robotcar::bayer_gbrg(&rgb, 2, 2), vec![2, 13, 21, 32]);
}

#[test]
fn nordland_layout_is_frame_synchronised_with_unpadded_names() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = quick(1);
    generate(dir.path(), &cfg, only(false, true, false), false).unwrap();
    let [h, w] = cfg.nordland.image_size;
    for (split, sections) in [
        ("train", &cfg.nordland.train_sections),
        ("test", &cfg.nordland.test_sections),
    ] {
        let mut reference: Option<Vec<Vec<String>>> = None;
        for season in nordland::SEASONS {
            let base = dir
                .path()
                .join("nordland")
                .join(split)
                .join(format!("{season}_images_{split}"));
            let secs: BTreeSet<String> = fs::read_dir(&base)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            let want: BTreeSet<String> = (1..=sections.len())
                .map(|k| format!("section{k}"))
                .collect();
            assert_eq!(secs, want);
            let mut names = Vec::new();
            let mut next = 0usize;
            for (k, &count) in sections.iter().enumerate() {
                let mut nums: Vec<usize> = fs::read_dir(base.join(format!("section{}", k + 1)))
                    .unwrap()
                    .map(|e| {
                        let n = e.unwrap().file_name().to_string_lossy().into_owned();
                        let stem = n.strip_suffix(".png").unwrap().to_string();
                        assert_eq!(
                            stem,
                            stem.parse::<usize>().unwrap().to_string(),
                            "unpadded: {n}"
                        );
                        stem.parse().unwrap()
                    })
                    .collect();
                nums.sort_unstable();
                // Contiguous and continuing across sections: 0..n1, n1..n1+n2, …
                assert_eq!(nums, (next..next + count).collect::<Vec<_>>());
                next += count;
                names.push(nums.iter().map(|n| n.to_string()).collect());
            }
            match &reference {
                None => reference = Some(names),
                Some(r) => assert_eq!(r, &names, "{season}: same frame numbers in every season"),
            }
            let img = image::open(base.join("section1/0.png")).unwrap();
            assert_eq!(img.color(), image::ColorType::Rgb8);
            assert_eq!((img.width() as usize, img.height() as usize), (w, h));
        }
    }
}

#[test]
fn tartanair_layout_depth_and_poses_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = quick(1);
    generate(dir.path(), &cfg, only(false, false, true), false).unwrap();
    let [h, w] = cfg.tartanair.image_size;
    let scenes = tartanair::scenes(&cfg.tartanair, cfg.seed);
    let worlds: BTreeSet<String> = fs::read_dir(dir.path().join("tartanair"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        worlds,
        viper_synth::worlds::TARTANAIR_WORLDS
            .iter()
            .map(|s| s.to_string())
            .collect()
    );
    for scene in &scenes {
        assert_eq!(scene.tracks.len(), 5);
        for track in &scene.tracks {
            let seq = dir
                .path()
                .join("tartanair")
                .join(scene.name)
                .join(track.difficulty)
                .join(&track.name);
            let pngs = fs::read_dir(seq.join("image_left")).unwrap().count();
            let npys = fs::read_dir(seq.join("depth_left")).unwrap().count();
            let text = fs::read_to_string(seq.join("pose_left.txt")).unwrap();
            assert_eq!(
                (pngs, npys, text.lines().count()),
                (
                    cfg.tartanair.frames,
                    cfg.tartanair.frames,
                    cfg.tartanair.frames
                )
            );
            for (line, pose) in text.lines().zip(&track.poses) {
                let v: Vec<f64> = line.split(' ').map(|t| t.parse().unwrap()).collect();
                assert!(
                    line.split(' ')
                        .all(|t| t.contains("e+") || t.contains("e-")),
                    "%.18e: {line}"
                );
                // NED: x = north, y = east, z = −height; yaw-only unit quaternion.
                assert!(
                    (v[0] - pose.n).abs() < 1e-12
                        && (v[1] - pose.e).abs() < 1e-12
                        && (v[2] + pose.height).abs() < 1e-12
                );
                assert_eq!((v[3], v[4]), (0.0, 0.0));
                assert!((v[5].powi(2) + v[6].powi(2) - 1.0).abs() < 1e-12);
                // yaw = 2·atan2(qz, qw), equal up to a full turn.
                let dyaw = robotcar::wrap(2.0 * v[5].atan2(v[6]) - pose.yaw);
                assert!(dyaw.abs() < 1e-9, "yaw off by {dyaw}");
            }
            // Depth: v1.0 .npy, '<f4', shape (H, W), read through npyz.
            let bytes = fs::read(seq.join("depth_left/000000_left_depth.npy")).unwrap();
            assert_eq!(&bytes[..6], b"\x93NUMPY");
            let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
            assert_eq!(npy.shape(), &[h as u64, w as u64]);
            assert_eq!(npy.dtype(), npyz::DType::new_scalar("<f4".parse().unwrap()));
            let depth: Vec<f32> = npy.into_vec().unwrap();
            // The depth on disk is the depth of a fresh render from the pose on disk.
            let k = tartanair::intrinsics(&cfg.tartanair);
            let again = viper_synth::render::render(
                &scene.lattice.world,
                &scene.look,
                &k,
                &track.poses[0],
                0,
            );
            assert_eq!(depth, again.depth);
            assert!(depth.iter().all(|d| d.is_finite() && *d > 0.0));
        }
    }
    assert_eq!(tartanair::test_trajectories(&cfg.tartanair).len(), 10);
}
