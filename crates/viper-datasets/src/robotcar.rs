//! Oxford RobotCar: `robotcar/{train,test}/<YYYY-MM-DD-HH-MM-SS>/{tags.csv, gps/ins.csv,
//! stereo/centre/<µs>.png}`. The environment is the single weather tag on the first line of
//! `tags.csv`; positions are (northing, easting) from the INS, linearly interpolated at each image
//! timestamp; images outside the INS span are dropped; short traversals are dropped and test
//! traversals capped, as AirLoop does. Images are raw GBRG Bayer mosaics, demosaiced at half
//! resolution.

use crate::dataset::{Environment, Frame, FrameMeta, Sequence, Split};
use crate::error::{require_dir, sorted_entries, DatasetError, Result};
use crate::spec::{DatasetSpec, HeadingPolicy};
use std::path::Path;

/// The exact header of `gps/ins.csv`.
pub const INS_HEADER: [&str; 15] = [
    "timestamp",
    "ins_status",
    "latitude",
    "longitude",
    "altitude",
    "northing",
    "easting",
    "down",
    "utm_zone",
    "velocity_north",
    "velocity_east",
    "velocity_down",
    "roll",
    "pitch",
    "yaw",
];

/// The weather tags that define environments.
pub const WEATHER_TAGS: [&str; 3] = ["sun", "overcast", "night"];

/// One INS sample (the columns AirLoop uses).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InsRecord {
    /// UNIX time, µs.
    pub timestamp_us: i64,
    /// UTM northing, m (f64: ≈ 5.7e6, f32 would lose ~0.5 m).
    pub northing: f64,
    /// UTM easting, m.
    pub easting: f64,
    /// Yaw, radians.
    pub yaw_rad: f64,
}

/// Per-frame RobotCar metadata.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotcarPose {
    /// Image timestamp, µs.
    pub timestamp_us: i64,
    /// Interpolated northing, m.
    pub northing: f64,
    /// Interpolated easting, m.
    pub easting: f64,
    /// Heading in degrees, by the spec's heading policy.
    pub heading_deg: f64,
}

/// Parses `gps/ins.csv`: checks the 15-column header, reads columns 0, 5, 6, 14, then sorts by
/// timestamp (stable) and drops repeated timestamps (keeping the first).
pub fn parse_ins(bytes: &[u8], path: &Path) -> Result<Vec<InsRecord>> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_reader(bytes);
    let csv_error = |e: csv::Error| {
        let line = e.position().map(|p| p.line() as usize).unwrap_or(1);
        DatasetError::parse(path, line, e.to_string())
    };
    let header = reader.headers().map_err(csv_error)?.clone();
    if header.iter().ne(INS_HEADER.iter().copied()) {
        return Err(DatasetError::parse(
            path,
            1,
            format!(
                "header is '{}', expected '{}'",
                header.iter().collect::<Vec<_>>().join(","),
                INS_HEADER.join(",")
            ),
        ));
    }
    let mut records = Vec::new();
    for row in reader.records() {
        let row = row.map_err(csv_error)?;
        let line = row.position().map(|p| p.line() as usize).unwrap_or(0);
        let field = |i: usize| row.get(i).unwrap_or("");
        let timestamp_us: i64 = field(0).parse().map_err(|_| {
            DatasetError::parse(
                path,
                line,
                format!("timestamp '{}' is not an integer", field(0)),
            )
        })?;
        let float = |i: usize| -> Result<f64> {
            match field(i).parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(DatasetError::parse(
                    path,
                    line,
                    format!("{} '{}' is not a finite number", INS_HEADER[i], field(i)),
                )),
            }
        };
        records.push(InsRecord {
            timestamp_us,
            northing: float(5)?,
            easting: float(6)?,
            yaw_rad: float(14)?,
        });
    }
    records.sort_by_key(|r| r.timestamp_us);
    records.dedup_by_key(|r| r.timestamp_us);
    if records.len() < 2 {
        return Err(DatasetError::format(
            path,
            format!(
                "{} distinct INS rows; at least 2 are needed to interpolate",
                records.len()
            ),
        ));
    }
    Ok(records)
}

/// Tags on the first line of `tags.csv` (comma separated, trimmed, empty ones dropped).
pub fn parse_tags(text: &str) -> Vec<String> {
    let first = text.lines().next().unwrap_or("");
    first
        .split(',')
        .map(|t| t.trim().trim_start_matches('\u{feff}').to_string())
        .filter(|t| !t.is_empty())
        .collect()
}

/// The environment of a tag list: the weather tag if exactly one is present.
pub fn weather_of(tags: &[String]) -> Option<&'static str> {
    let mut found = WEATHER_TAGS.iter().filter(|w| tags.iter().any(|t| t == *w));
    match (found.next(), found.next()) {
        (Some(w), None) => Some(w),
        _ => None,
    }
}

/// Wraps an angle in degrees to (−180, 180].
pub fn wrap_deg(angle: f64) -> f64 {
    let a = angle.rem_euclid(360.0);
    if a > 180.0 {
        a - 360.0
    } else {
        a
    }
}

/// (northing, easting, yaw in rad) linearly interpolated at `t`, or `None` outside the INS span.
/// The abscissa is `t − t_ins[0]` as AirLoop uses it; yaw is interpolated along the short arc.
pub fn interpolate(ins: &[InsRecord], t: i64) -> Option<(f64, f64, f64)> {
    let (first, last) = (ins.first()?, ins.last()?);
    if t < first.timestamp_us || t > last.timestamp_us {
        return None;
    }
    let hi = ins.partition_point(|r| r.timestamp_us < t);
    if ins[hi].timestamp_us == t {
        let r = ins[hi];
        return Some((r.northing, r.easting, r.yaw_rad));
    }
    let (a, b) = (ins[hi - 1], ins[hi]);
    let t0 = first.timestamp_us;
    let (xa, xb, x) = (
        (a.timestamp_us - t0) as f64,
        (b.timestamp_us - t0) as f64,
        (t - t0) as f64,
    );
    let f = (x - xa) / (xb - xa);
    let dyaw = wrap_deg((b.yaw_rad - a.yaw_rad).to_degrees()).to_radians();
    Some((
        a.northing + f * (b.northing - a.northing),
        a.easting + f * (b.easting - a.easting),
        a.yaw_rad + f * dyaw,
    ))
}

/// Poses of the kept images of one traversal with their positions in `image_timestamps`, in
/// timestamp order, or `None` when fewer than
/// `min_frames` images lie inside the INS span. `cap` (test split) invalidates positions ≥ cap of
/// the sorted full image list, after the minimum-count check, as AirLoop does.
pub fn traversal_poses(
    ins: &[InsRecord],
    image_timestamps: &[i64],
    heading: HeadingPolicy,
    min_frames: usize,
    cap: Option<usize>,
    ins_path: &Path,
) -> Result<Option<Vec<(usize, RobotcarPose)>>> {
    let located: Vec<Option<(f64, f64, f64)>> = image_timestamps
        .iter()
        .map(|&t| interpolate(ins, t))
        .collect();
    if located.iter().flatten().count() < min_frames {
        return Ok(None);
    }
    let limit = cap.unwrap_or(usize::MAX);
    let mut poses = Vec::new();
    for (position, (&t, loc)) in image_timestamps.iter().zip(&located).enumerate() {
        let Some((northing, easting, yaw)) = *loc else {
            continue;
        };
        if position >= limit {
            break;
        }
        let heading_deg = match heading {
            HeadingPolicy::Interpolated => wrap_deg(yaw.to_degrees()),
            HeadingPolicy::AirloopIndex => {
                // AirLoop: image index i (among kept images) takes the yaw of INS row i.
                let row = ins.get(poses.len()).ok_or_else(|| {
                    DatasetError::format(
                        ins_path,
                        format!(
                            "heading policy airloop-index needs an INS row per image, but there \
                             are only {} rows",
                            ins.len()
                        ),
                    )
                })?;
                row.yaw_rad.to_degrees()
            }
        };
        poses.push((
            position,
            RobotcarPose {
                timestamp_us: t,
                northing,
                easting,
                heading_deg,
            },
        ));
    }
    Ok(Some(poses))
}

/// AirLoop's half-resolution GBRG demosaic of a `h×w` 8-bit mosaic (h, w even): in each 2×2 cell
/// G B / R G, R = raw[1::2, 0::2], B = raw[0::2, 1::2], G = mean of the two greens, all / 255.
/// Returns CHW RGB at `(h/2)×(w/2)`.
pub fn demosaic_gbrg_half(raw: &[u8], h: usize, w: usize) -> Vec<f32> {
    let (oh, ow) = (h / 2, w / 2);
    let plane = oh * ow;
    let mut out = vec![0.0f32; 3 * plane];
    for y in 0..oh {
        let top = &raw[2 * y * w..2 * y * w + w];
        let bottom = &raw[(2 * y + 1) * w..(2 * y + 1) * w + w];
        for x in 0..ow {
            let i = y * ow + x;
            out[i] = bottom[2 * x] as f32 / 255.0;
            out[plane + i] = (top[2 * x] as f32 + bottom[2 * x + 1] as f32) / 2.0 / 255.0;
            out[2 * plane + i] = top[2 * x + 1] as f32 / 255.0;
        }
    }
    out
}

/// Sorted image timestamps of `stereo/centre/*.png` (stray non-PNG files ignored).
fn image_timestamps(centre: &Path) -> Result<Vec<(i64, std::path::PathBuf)>> {
    let mut out = Vec::new();
    for entry in sorted_entries(centre)? {
        let path = entry.path();
        if path.extension().is_none_or(|e| e != "png") {
            continue;
        }
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let t: i64 = stem.parse().map_err(|_| {
            DatasetError::format(&path, "image name is not a µs timestamp (<digits>.png)")
        })?;
        out.push((t, path));
    }
    out.sort_by_key(|(t, _)| *t);
    Ok(out)
}

/// A traversal folder name: `YYYY-MM-DD-HH-MM-SS` (AirLoop globs `*-*-*-*-*-*`).
fn is_traversal_name(name: &str) -> bool {
    name.split('-').count() == 6 && name.split('-').all(|p| !p.is_empty())
}

/// Discovers the traversals of both splits under `root` (the `robotcar/` folder).
pub fn load(root: &Path, spec: &DatasetSpec) -> Result<Vec<Environment>> {
    load_splits(root, spec, &[Split::Train, Split::Test])
}

/// Discovers the traversals of `splits` only: `root/train/` is not required to evaluate on
/// `root/test/` (a user who downloaded only the test traversals; AirLoop too reads only the
/// split it is asked for). The other split's sequences stay empty.
pub fn load_splits(root: &Path, spec: &DatasetSpec, splits: &[Split]) -> Result<Vec<Environment>> {
    let options = spec.robotcar();
    require_dir(root, "RobotCar root")?;
    let mut envs: Vec<Environment> = spec.environments.iter().map(Environment::new).collect();
    for &split in splits {
        let split_dir = root.join(split.as_str());
        require_dir(
            &split_dir,
            &format!("RobotCar {} traversals", split.as_str()),
        )?;
        for entry in sorted_entries(&split_dir)? {
            let name = entry.file_name().to_string_lossy().into_owned();
            let dir = entry.path();
            if !dir.is_dir() || !is_traversal_name(&name) {
                continue;
            }
            let tags_path = dir.join("tags.csv");
            let tags_text =
                std::fs::read_to_string(&tags_path).map_err(|e| DatasetError::io(&tags_path, e))?;
            let Some(weather) = weather_of(&parse_tags(&tags_text)) else {
                continue;
            };
            let Some(env) = envs.iter_mut().find(|e| e.name == weather) else {
                continue; // a weather the spec does not train on
            };
            let ins_path = dir.join("gps").join("ins.csv");
            let bytes = std::fs::read(&ins_path).map_err(|e| DatasetError::io(&ins_path, e))?;
            let ins = parse_ins(&bytes, &ins_path)?;
            let centre = dir.join("stereo").join("centre");
            require_dir(&centre, "RobotCar stereo centre images")?;
            let images = image_timestamps(&centre)?;
            let stamps: Vec<i64> = images.iter().map(|(t, _)| *t).collect();
            let cap = (split == Split::Test).then_some(options.test_cap);
            let Some(poses) = traversal_poses(
                &ins,
                &stamps,
                options.heading,
                options.min_frames,
                cap,
                &ins_path,
            )?
            else {
                continue; // fewer than min_frames valid images: dropped, as AirLoop does
            };
            let frames = poses
                .into_iter()
                .map(|(position, pose)| Frame {
                    image: images[position].1.clone(),
                    meta: FrameMeta::Robotcar(pose),
                })
                .collect();
            env.sequences_mut(split)
                .push(Sequence { name, dir, frames });
        }
    }
    Ok(envs)
}
