//! Property tests of every text parser: arbitrary bytes/lines never panic, they parse or return an
//! error naming the file. Case counts are fixed below (reported in the issue note).

use proptest::prelude::*;
use std::path::Path;
use viper_datasets::robotcar::{
    interpolate, parse_ins, parse_tags, weather_of, InsRecord, INS_HEADER,
};
use viper_datasets::tartanair::{parse_pose_file, pose_to_extrinsic};
use viper_datasets::{DatasetError, DatasetSpec};

/// Cases per raw-bytes property.
const RAW_CASES: u32 = 5000;
/// Cases per structured (near-valid) property.
const STRUCTURED_CASES: u32 = 2000;

fn names_the_file(err: &DatasetError, file: &str) -> bool {
    err.to_string().contains(file)
}

/// Tokens that look like INS fields, plus junk.
fn ins_token() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("INS_SOLUTION_GOOD".to_string()),
        Just("30U".to_string()),
        Just("".to_string()),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("1e400".to_string()),
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| v.to_string()),
        "[ -~]{0,12}",
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(RAW_CASES))]

    #[test]
    fn ins_csv_arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        if let Err(e) = parse_ins(&bytes, Path::new("t/ins.csv")) {
            prop_assert!(names_the_file(&e, "t/ins.csv"));
        }
    }

    #[test]
    fn tags_arbitrary_text_never_panics(text in "\\PC{0,200}") {
        let tags = parse_tags(&text);
        prop_assert!(tags.iter().all(|t| !t.is_empty() && !t.contains(',')));
        let _ = weather_of(&tags);
    }

    #[test]
    fn pose_file_arbitrary_text_never_panics(text in "\\PC{0,300}") {
        match parse_pose_file(&text, Path::new("t/pose_left.txt")) {
            Ok(poses) => prop_assert!(poses.iter().all(|p| p.iter().all(|v| v.is_finite()))),
            Err(e) => prop_assert!(names_the_file(&e, "t/pose_left.txt:")),
        }
    }

    #[test]
    fn spec_arbitrary_text_never_panics(text in "\\PC{0,300}") {
        if let Err(e) = DatasetSpec::from_toml_str(&text, "t/spec.toml") {
            prop_assert!(names_the_file(&e, "t/spec.toml"));
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(STRUCTURED_CASES))]

    #[test]
    fn ins_csv_with_valid_header_and_random_rows_never_panics(
        rows in proptest::collection::vec(proptest::collection::vec(ins_token(), 0..17), 0..8)
    ) {
        let mut text = INS_HEADER.join(",");
        for row in &rows {
            text.push('\n');
            text.push_str(&row.join(","));
        }
        match parse_ins(text.as_bytes(), Path::new("t/ins.csv")) {
            Ok(records) => {
                prop_assert!(records.len() >= 2);
                prop_assert!(records.windows(2).all(|w| w[0].timestamp_us < w[1].timestamp_us));
            }
            Err(e) => prop_assert!(names_the_file(&e, "t/ins.csv")),
        }
    }

    #[test]
    fn pose_lines_of_random_tokens_never_panic(
        lines in proptest::collection::vec(
            proptest::collection::vec(
                prop_oneof![any::<f64>().prop_map(|v| format!("{v:.18e}")), "[ -~]{0,6}"],
                0..9,
            ),
            0..6,
        )
    ) {
        let text: String = lines.iter().map(|l| l.join(" ") + "\n").collect();
        if let Err(e) = parse_pose_file(&text, Path::new("t/pose_left.txt")) {
            prop_assert!(names_the_file(&e, "t/pose_left.txt:"));
        }
    }

    #[test]
    fn spec_with_random_values_for_known_keys_never_panics(
        key in prop_oneof![
            Just("image_size"), Just("batch_size"), Just("epochs"), Just("drop_last_batch"),
            Just("subdir"), Just("environments"),
        ],
        value in prop_oneof![
            Just("[]".to_string()), Just("0".to_string()), Just("-1".to_string()),
            Just("true".to_string()), Just("[1, 2]".to_string()), Just("[0, 0]".to_string()),
            Just("\"x\"".to_string()), "[ -~]{0,10}",
        ],
        format in prop_oneof![Just("robotcar"), Just("nordland"), Just("tartanair"), Just("x")],
    ) {
        let text = format!("name = \"p\"\nformat = \"{format}\"\n{key} = {value}\n");
        let text = if key == "environments" { text } else { text + "environments = [\"a\"]\n" };
        if let Err(e) = DatasetSpec::from_toml_str(&text, "t/spec.toml") {
            prop_assert!(names_the_file(&e, "t/spec.toml"));
        }
    }

    #[test]
    fn interpolation_of_a_linear_track_is_exact(
        t0 in 1_000_000_000_000_000i64..2_000_000_000_000_000,
        steps in proptest::collection::vec(1i64..100_000, 2..20),
        speed in -30.0f64..30.0,
        at in 0.0f64..1.0,
    ) {
        let mut t = t0;
        let mut ins = Vec::new();
        for dt in &steps {
            ins.push(InsRecord {
                timestamp_us: t,
                northing: 5.7e6 + speed * (t - t0) as f64 * 1e-6,
                easting: 6.2e5,
                yaw_rad: 0.0,
            });
            t += dt;
        }
        let span = ins.last().unwrap().timestamp_us - t0;
        let query = t0 + (at * span as f64) as i64;
        let (n, e, _) = interpolate(&ins, query).unwrap();
        prop_assert!((n - (5.7e6 + speed * (query - t0) as f64 * 1e-6)).abs() < 1e-6);
        prop_assert_eq!(e, 6.2e5);
        prop_assert!(interpolate(&ins, t0 - 1).is_none());
        prop_assert!(interpolate(&ins, t0 + span + 1).is_none());
    }

    #[test]
    fn pose_extrinsic_rotation_is_orthonormal(
        q in proptest::array::uniform4(-1.0f64..1.0),
        t in proptest::array::uniform3(-100.0f64..100.0),
    ) {
        prop_assume!(q.iter().map(|v| v * v).sum::<f64>() > 1e-3);
        let e = pose_to_extrinsic(&[t[0], t[1], t[2], q[0], q[1], q[2], q[3]]);
        for i in 0..3 {
            for j in 0..3 {
                let dot: f32 = (0..3).map(|k| e[i][k] * e[j][k]).sum();
                let identity = if i == j { 1.0 } else { 0.0 };
                prop_assert!((dot - identity).abs() < 1e-5);
            }
        }
        // The camera centre maps to the optical origin: R·t + t' = 0.
        for row in &e {
            let v = row[0] * t[0] as f32 + row[1] * t[1] as f32 + row[2] * t[2] as f32 + row[3];
            prop_assert!(v.abs() < 1e-3);
        }
    }
}
