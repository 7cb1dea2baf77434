//! RobotCar on a fixture tree in the real layout: 1280×960 GBRG Bayer PNGs named by 16-digit µs
//! timestamps, the 15-column `gps/ins.csv` (string columns, UTM-sized f64 positions, duplicated
//! and unsorted rows, 50 Hz vs the camera's 16 Hz), one-line `tags.csv`.

mod common;

use common::*;
use std::path::Path;
use viper_datasets::robotcar::{demosaic_gbrg_half, parse_ins, wrap_deg, INS_HEADER};
use viper_datasets::{Dataset, DatasetError, DatasetSpec, FrameGeometry, FrameMeta, Split};

const BASE: i64 = 1_418_721_249_000_000; // 2014-12-16, 16 digits
const IMAGE_DT: i64 = 62_500; // 16 Hz
const INS_DT: i64 = 20_000; // 50 Hz
const INS_START: i64 = 10_000; // first INS row after the first image
const INS_ROWS: i64 = 20; // last row at 390 000 µs: images 1..=6 inside, 0 and 7 outside

fn spec(min_frames: usize, test_cap: usize, heading: &str) -> DatasetSpec {
    let text = format!(
        r#"
name = "robotcar-fixture"
format = "robotcar"
environments = ["sun", "night", "overcast"]
[robotcar]
min_frames = {min_frames}
test_cap = {test_cap}
heading = "{heading}"
"#
    );
    DatasetSpec::from_toml_str(&text, "fixture").unwrap()
}

fn northing(i: i64) -> f64 {
    5_735_848.358489 + 0.2 * i as f64 + 0.05 * (i * i) as f64
}
fn easting(i: i64) -> f64 {
    620_057.410348 - 0.3 * i as f64
}
/// Yaw crosses ±π between rows 7 and 8.
fn yaw(i: i64) -> f64 {
    let y = 3.0 + 0.02 * i as f64;
    if y > std::f64::consts::PI {
        y - 2.0 * std::f64::consts::PI
    } else {
        y
    }
}
fn row_time(i: i64) -> i64 {
    BASE + INS_START + INS_DT * i
}

fn ins_csv() -> String {
    let mut rows: Vec<String> = (0..INS_ROWS)
        .map(|i| {
            format!(
                "{},INS_SOLUTION_GOOD,51.760642,-1.260381,114.696263,{:.6},{:.6},-114.696263,30U,\
                 0.352838,-0.028782,0.011870,0.034337,-0.018738,{:.9}",
                row_time(i),
                northing(i),
                easting(i),
                yaw(i)
            )
        })
        .collect();
    // A duplicated timestamp (garbage values; the first occurrence must win) and unsorted order.
    let dup = rows[5]
        .replace("INS_SOLUTION_GOOD,51.760642", "INS_SOLUTION_GOOD,0.0")
        .replace(&format!("{:.6}", northing(5)), "1.0");
    rows.insert(6, dup);
    rows.swap(0, 12);
    rows.swap(3, 17);
    format!("{}\n{}\n", INS_HEADER.join(","), rows.join("\n"))
}

/// GBRG cells: G0 = 100, B = 200, R = 2·(cell x) mod 256, G1 = 120.
fn bayer(x: u32, y: u32) -> u8 {
    match (y % 2, x % 2) {
        (0, 0) => 100,
        (0, 1) => 200,
        (1, 0) => ((x / 2) * 2 % 256) as u8,
        _ => 120,
    }
}

fn traversal(split_dir: &Path, name: &str, tags: &str, full_resolution: bool) {
    let images = 8;
    // Only the traversal whose images the tests decode is written at the real 1280×960; the
    // others are never decoded and stay small to keep the suite fast.
    let (w, h) = if full_resolution {
        (1280, 960)
    } else {
        (64, 48)
    };
    let dir = split_dir.join(name);
    write_text(&dir.join("tags.csv"), &format!("{tags}\n"));
    write_text(&dir.join("gps/ins.csv"), &ins_csv());
    write_text(
        &dir.join("vo/vo.csv"),
        "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw\n",
    );
    let mut stamps = String::new();
    for k in 0..images {
        let t = BASE + k * IMAGE_DT;
        write_gray_png(&dir.join(format!("stereo/centre/{t}.png")), w, h, bayer);
        stamps.push_str(&format!("{t} 1\n"));
    }
    write_text(&dir.join("stereo.timestamps"), &stamps);
    write_text(&dir.join("stereo/centre/README.txt"), "stray file");
}

fn fixture(root: &Path) {
    let train = root.join("robotcar/train");
    traversal(&train, "2014-12-16-09-14-09", "sun", true);
    traversal(&train, "2014-12-10-18-10-50", "night", false);
    traversal(&train, "2014-11-28-12-07-13", "partial,overcast", false);
    traversal(&train, "2014-12-02-15-30-08", "rain,dusk", false); // no weather tag: skipped
    traversal(&train, "2014-12-09-13-21-02", "sun,overcast", false); // two weather tags: skipped
    let test = root.join("robotcar/test");
    traversal(&test, "2014-06-24-14-47-45", "sun, partial", false);
    traversal(&test, "2014-12-16-18-44-24", "night", false);
    traversal(&test, "2014-12-05-15-42-07", "partial , overcast", false);
    write_text(
        &root.join("robotcar/test/not-a-traversal/tags.csv"),
        "sun\n",
    );
}

/// Expected (northing, easting) at `t` by linear interpolation between INS rows, written out.
fn expected_position(t: i64) -> (f64, f64) {
    let i = (t - BASE - INS_START) / INS_DT;
    let f = ((t - row_time(i)) as f64) / INS_DT as f64;
    (
        northing(i) + f * (northing(i + 1) - northing(i)),
        easting(i) + f * (easting(i + 1) - easting(i)),
    )
}

#[test]
fn traversals_environments_and_valid_frames() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(6, 12000, "interpolated")).unwrap();
    for env in ["sun", "night", "overcast"] {
        let e = ds.environment(env).unwrap();
        assert_eq!(e.train.len(), 1, "{env}: one train traversal");
        assert_eq!(e.test.len(), 1, "{env}: one test traversal");
    }
    assert_eq!(
        ds.environment("overcast").unwrap().train[0].name,
        "2014-11-28-12-07-13"
    );
    // Images 0 (before the first INS row) and 7 (after the last) are dropped: 1..=6 remain.
    let frames = ds.frames(Split::Train, "sun").unwrap();
    let stamps: Vec<i64> = frames
        .iter()
        .map(|f| match &f.meta {
            FrameMeta::Robotcar(p) => p.timestamp_us,
            _ => unreachable!(),
        })
        .collect();
    assert_eq!(
        stamps,
        (1..=6).map(|k| BASE + k * IMAGE_DT).collect::<Vec<_>>()
    );
}

#[test]
fn positions_are_interpolated_in_f64_at_image_timestamps() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(6, 12000, "interpolated")).unwrap();
    for frame in ds.frames(Split::Train, "night").unwrap() {
        let FrameMeta::Robotcar(p) = &frame.meta else {
            unreachable!()
        };
        let (n, e) = expected_position(p.timestamp_us);
        // Millimetre agreement at northing ≈ 5.7e6 m needs f64 throughout.
        assert!((p.northing - n).abs() < 1e-6, "{} vs {n}", p.northing);
        assert!((p.easting - e).abs() < 1e-6, "{} vs {e}", p.easting);
    }
}

#[test]
fn interpolated_heading_crosses_the_wrap_on_the_short_arc() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(6, 12000, "interpolated")).unwrap();
    // E.g. image 2 at 125 000 µs lies between rows 5 (110 000) and 6 (130 000), f = 0.75;
    // the yaw wraps from +π to −π between rows 7 and 8.
    for (k, frame) in ds.frames(Split::Train, "sun").unwrap().iter().enumerate() {
        let FrameMeta::Robotcar(p) = &frame.meta else {
            unreachable!()
        };
        let t = p.timestamp_us;
        let i = (t - BASE - INS_START) / INS_DT;
        let f = ((t - row_time(i)) as f64) / INS_DT as f64;
        let (a, b) = (yaw(i).to_degrees(), yaw(i + 1).to_degrees());
        let expected = wrap_deg(a + f * wrap_deg(b - a));
        assert!(
            (p.heading_deg - expected).abs() < 1e-6, // yaw is written with 9 decimals
            "image {k}: {} vs {expected}",
            p.heading_deg
        );
        // Headings stay near ±180° (rows span 3.0 … 3.38 rad = 171.9° … −166.3°): a long-arc
        // interpolation would pass through 0°.
        assert!(p.heading_deg.abs() > 165.0, "image {k}: {}", p.heading_deg);
    }
}

#[test]
fn airloop_index_heading_takes_the_yaw_of_ins_row_i() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(6, 12000, "airloop-index")).unwrap();
    for (k, frame) in ds.frames(Split::Train, "sun").unwrap().iter().enumerate() {
        let FrameMeta::Robotcar(p) = &frame.meta else {
            unreachable!()
        };
        assert_eq!(p.heading_deg, yaw(k as i64).to_degrees(), "image {k}");
    }
}

#[test]
fn min_frames_drops_short_traversals_and_test_cap_cuts_the_test_split() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(7, 12000, "interpolated")).unwrap();
    assert!(
        ds.environment("sun").unwrap().train.is_empty(),
        "6 valid < 7"
    );
    // Cap 4: positions ≥ 4 of the sorted full image list go; image 0 is outside the INS span,
    // so images 1, 2, 3 remain. The cap applies after the min-frames check (6 ≥ 6) and only
    // to the test split.
    let ds = Dataset::open(tmp.path(), spec(6, 4, "interpolated")).unwrap();
    assert_eq!(ds.frames(Split::Test, "night").unwrap().len(), 3);
    assert_eq!(ds.frames(Split::Train, "night").unwrap().len(), 6);
}

#[test]
fn half_resolution_gbrg_demosaic() {
    // One 2×2 cell G0=10 B=20 / R=30 G1=41: R = 30/255, G = (10 + 41)/2/255, B = 20/255.
    let rgb = demosaic_gbrg_half(&[10, 20, 30, 41], 2, 2);
    assert_eq!(rgb, vec![30.0 / 255.0, 25.5 / 255.0, 20.0 / 255.0]);
}

#[test]
fn full_resolution_frames_decode_through_demosaic_and_resize() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(6, 12000, "interpolated")).unwrap();
    let frame = ds.frames(Split::Train, "sun").unwrap()[0].clone();
    // At 480×640 the image is the demosaic itself: R = 2·cx mod 256, G = 110, B = 200.
    let half = ds.load_image(&frame, [480, 640]).unwrap();
    let plane = 480 * 640;
    assert_eq!(half.data[77], (154.0f32) / 255.0);
    assert_eq!(half.data[plane + 5 * 640 + 9], 110.0 / 255.0);
    assert_eq!(half.data[2 * plane + 300], 200.0 / 255.0);
    // At 240×320 each output is the 2×2 mean of cells: R at x = (4x mod 256 + (4x+2) mod 256)/2.
    let small = ds.load_image(&frame, [240, 320]).unwrap();
    let x = 20usize;
    let expected = (((4 * x) % 256 + (4 * x + 2) % 256) as f32 / 2.0) / 255.0;
    assert!((small.data[3 * 320 + x] - expected).abs() < 1e-6);
}

#[test]
fn relevance_uses_the_ten_metre_and_fifteen_degree_rule_with_wrap() {
    let ds_spec = spec(6, 12000, "interpolated");
    let rule = viper_datasets::RelevanceRule::from_spec(&ds_spec);
    let place = |n: f64, h: f64| FrameGeometry::Place {
        northing: 5_735_848.0 + n,
        easting: 620_057.0,
        heading_deg: h,
    };
    let test = rule.test_cut();
    let r = |a, b| rule.relevance(&a, &b);
    // 9.9 m → 1/10.9 > 1/11 relevant; 10.1 m → 1/11.1 not.
    assert!(test.admits(r(place(0.0, 0.0), place(9.9, 0.0))));
    assert!(!test.admits(r(place(0.0, 0.0), place(10.1, 0.0))));
    // 179° vs −179°: 2° apart on the circle.
    assert!(test.admits(r(place(0.0, 179.0), place(1.0, -179.0))));
    assert!(
        !test.admits(r(place(0.0, 0.0), place(1.0, 15.0))),
        "15° is not < 15°"
    );
    // airloop-index: plain |Δ| = 358° fails.
    let bug = viper_datasets::RelevanceRule::from_spec(&spec(6, 12000, "airloop-index"));
    assert_eq!(bug.relevance(&place(0.0, 179.0), &place(1.0, -179.0)), 0.0);
    // Training: positive ≤ 20 m (rel ≥ 1/21), negative ≥ 40 m (rel ≤ 1/41) or heading off.
    let cuts = rule.train_cuts(&[]).unwrap();
    assert!(cuts.is_positive(r(place(0.0, 0.0), place(20.0, 0.0))));
    assert!(!cuts.is_positive(r(place(0.0, 0.0), place(20.5, 0.0))));
    assert!(!cuts.is_negative(r(place(0.0, 0.0), place(39.0, 0.0))));
    assert!(cuts.is_negative(r(place(0.0, 0.0), place(40.0, 0.0))));
    assert!(cuts.is_negative(r(place(0.0, 0.0), place(1.0, 90.0))));
}

#[test]
fn cross_environment_pairs_get_real_relevance() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(6, 12000, "interpolated")).unwrap();
    let sun = ds.frames(Split::Train, "sun").unwrap()[0].clone();
    let night = ds.frames(Split::Train, "night").unwrap()[0].clone();
    let rule = ds.relevance_rule();
    let r = rule.relevance(
        &ds.geometry("sun", &sun).unwrap(),
        &ds.geometry("night", &night).unwrap(),
    );
    assert_eq!(r, 1.0, "same INS, same timestamp: same place, distance 0");
}

fn open_error(root: &Path) -> String {
    match Dataset::open(root, spec(6, 12000, "interpolated")) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn an_ins_row_with_a_bad_number_names_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let path = tmp
        .path()
        .join("robotcar/train/2014-12-10-18-10-50/gps/ins.csv");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut fields: Vec<&str> = lines[4].split(',').collect();
    fields[5] = "north";
    lines[4] = fields.join(",");
    std::fs::write(&path, lines.join("\n")).unwrap();
    let msg = open_error(tmp.path());
    assert!(
        msg.contains("ins.csv:5:") && msg.contains("northing 'north'"),
        "{msg}"
    );
}

#[test]
fn an_ins_row_with_missing_columns_names_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let path = tmp
        .path()
        .join("robotcar/train/2014-12-10-18-10-50/gps/ins.csv");
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.push_str("1418721249999999,INS_SOLUTION_GOOD,51.7\n");
    std::fs::write(&path, text).unwrap();
    let msg = open_error(tmp.path());
    // header + 21 rows, the short row is line 23.
    assert!(msg.contains("ins.csv:23:"), "{msg}");
}

#[test]
fn a_wrong_ins_header_is_an_error() {
    let err = parse_ins(
        b"timestamp,northing,easting\n1,2,3\n",
        Path::new("x/ins.csv"),
    )
    .unwrap_err();
    assert!(
        err.to_string().starts_with("x/ins.csv:1: header is"),
        "{err}"
    );
}

#[test]
fn a_missing_split_or_image_directory_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    std::fs::remove_dir_all(tmp.path().join("robotcar/train/2014-12-16-09-14-09/stereo")).unwrap();
    let msg = open_error(tmp.path());
    assert!(
        msg.contains("stereo/centre") && msg.contains("missing directory"),
        "{msg}"
    );
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    std::fs::remove_dir_all(tmp.path().join("robotcar/test")).unwrap();
    let msg = open_error(tmp.path());
    assert!(
        msg.contains("robotcar/test") && msg.contains("missing directory"),
        "{msg}"
    );
}

#[test]
fn a_truncated_bayer_png_is_an_error_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let ds = Dataset::open(tmp.path(), spec(6, 12000, "interpolated")).unwrap();
    let frame = ds.frames(Split::Train, "sun").unwrap()[2].clone();
    let bytes = std::fs::read(&frame.image).unwrap();
    std::fs::write(&frame.image, &bytes[..bytes.len() - 20]).unwrap();
    let err = ds.load_image(&frame, [240, 320]).unwrap_err();
    assert!(matches!(err, DatasetError::Image { .. }), "{err}");
    assert!(err.to_string().contains(&frame.image.display().to_string()));
}
