//! RobotCar-like dataset: one city loop driven under sun, night and overcast; separate train and
//! test traversals; the test traversals drive part of the loop twice.
//!
//! Layout: `robotcar/{train,test}/<YYYY-MM-DD-HH-MM-SS>/{tags.csv, stereo.timestamps,
//! gps/ins.csv, stereo/centre/<µs>.png}`, PNGs are 8-bit Bayer GBRG mosaics at twice the image
//! size (the loaders demosaic at half resolution). The UK drives on the left: so does the car.

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::config::RobotCarConfig;
use crate::path::Path as Trajectory;
use crate::render::render;
use crate::worlds::{city_loop, city_spec, lattice, robotcar_look};
use crate::{EnvStats, Sequence};

/// The real 15-column header of `gps/ins.csv`.
pub const INS_HEADER: &str = "timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,velocity_north,velocity_east,velocity_down,roll,pitch,yaw";

/// UTM offsets added to the local coordinates (Oxford is near 5 735 000 N, 620 000 E, zone 30U).
pub const NORTHING0: f64 = 5_735_000.0;
/// See [`NORTHING0`].
pub const EASTING0: f64 = 620_000.0;

/// Camera height above the road, metres.
pub const CAMERA_HEIGHT: f64 = 1.7;

/// Traversals: (split, weather tag, folder name, tags.csv line).
pub const TRAVERSALS: [(&str, &str, &str, &str); 6] = [
    ("train", "sun", "2015-05-19-10-12-31", "sun"),
    ("train", "night", "2015-05-19-22-41-07", "night"),
    ("train", "overcast", "2015-05-20-14-03-52", "overcast"),
    ("test", "sun", "2015-06-02-11-20-45", "sun,partial"),
    ("test", "night", "2015-06-02-23-05-18", "night"),
    (
        "test",
        "overcast",
        "2015-06-03-15-47-09",
        "partial,overcast",
    ),
];

/// Focal length relative to the image width (≈ 67° horizontal field of view, like the
/// Bumblebee XB3 centre camera).
const FOCAL_PER_WIDTH: f32 = 0.75;

/// Unix time (seconds) of a `YYYY-MM-DD-HH-MM-SS` folder name (UTC).
pub fn folder_unix_seconds(name: &str) -> Option<i64> {
    let p: Vec<i64> = name
        .split('-')
        .map(|s| s.parse().ok())
        .collect::<Option<_>>()?;
    let [y, mo, d, h, mi, s] = p[..] else {
        return None;
    };
    // Days from civil (Howard Hinnant's algorithm).
    let y = if mo <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (mo + if mo > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some(days * 86_400 + h * 3600 + mi * 60 + s)
}

/// One planned traversal: where the car is at each camera frame.
pub struct Plan {
    /// Split (`train` / `test`).
    pub split: &'static str,
    /// Weather tag.
    pub env: &'static str,
    /// Folder name.
    pub folder: &'static str,
    tags: &'static str,
    /// Camera timestamps, µs.
    pub image_us: Vec<i64>,
    /// Camera poses.
    pub poses: Vec<Pose>,
    /// Arc length along the route driven at each frame, metres (for the temporal rule).
    pub driven: Vec<f64>,
    ins: Vec<(i64, Pose, [f64; 2])>,
}

/// Plans every traversal on the loop of `lap` (pure; used by the writer and the tests).
pub fn plan(cfg: &RobotCarConfig, lap: &Trajectory, rng: &mut ChaCha8Rng) -> Vec<Plan> {
    let speed = lap.length() * cfg.camera_hz / cfg.lap_frames as f64;
    let dt_cam = 1e6 / cfg.camera_hz;
    let dt_ins = 1e6 / cfg.ins_hz;
    TRAVERSALS
        .iter()
        .map(|&(split, env, folder, tags)| {
            let frames = if split == "test" {
                (cfg.lap_frames as f64 * (1.0 + cfg.repeat_fraction)).round() as usize
            } else {
                cfg.lap_frames
            };
            let lane = -2.0 + rng.random_range(-0.3..0.3);
            let wander = (
                rng.random_range(0.1..0.35),
                rng.random_range(40.0..90.0),
                rng.random_range(0.0..6.3),
            );
            let pose_at = |s: f64| {
                // The loop is driven repeatedly: wrap the arc length.
                let (p, yaw_path) = lap.pose(s.rem_euclid(lap.length()));
                let k = std::f64::consts::TAU / wander.1;
                let off = lane + wander.0 * (k * s + wander.2).sin();
                let slope = wander.0 * k * (k * s + wander.2).cos();
                let (rn, re) = (-yaw_path.sin(), yaw_path.cos());
                let yaw = wrap(yaw_path + slope.atan()); // drifting right = heading turned right (+yaw)
                Pose {
                    n: p[0] + rn * off,
                    e: p[1] + re * off,
                    height: CAMERA_HEIGHT,
                    yaw,
                }
            };
            let t0 = folder_unix_seconds(folder).unwrap_or(0) * 1_000_000
                + rng.random_range(0..1_000_000);
            let start_s = if split == "test" {
                0.0
            } else {
                rng.random_range(0.0..0.05) * lap.length()
            };
            let mut image_us = Vec::with_capacity(frames);
            let mut poses = Vec::with_capacity(frames);
            let mut driven = Vec::with_capacity(frames);
            for k in 0..frames {
                let t = t0 + (k as f64 * dt_cam).round() as i64 + rng.random_range(-150..=150);
                let s = start_s + speed * (t - t0) as f64 / 1e6;
                image_us.push(t);
                poses.push(pose_at(s));
                driven.push(s);
            }
            // INS from 0.3 s before the first image to 0.3 s after the last.
            let (first, last) = (image_us[0] - 300_000, image_us[frames - 1] + 300_000);
            let mut ins = Vec::new();
            let mut k = 0;
            loop {
                let t = first + (k as f64 * dt_ins).round() as i64 + rng.random_range(-40..=40);
                if t > last {
                    break;
                }
                let s = start_s + speed * (t - t0) as f64 / 1e6;
                let p = pose_at(s);
                ins.push((t, p, [speed * p.yaw.cos(), speed * p.yaw.sin()]));
                k += 1;
            }
            Plan {
                split,
                env,
                folder,
                tags,
                image_us,
                poses,
                driven,
                ins,
            }
        })
        .collect()
}

/// Wraps an angle to (−π, π].
pub fn wrap(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + std::f64::consts::TAU
    } else {
        w
    }
}

/// The `ins.csv` text of a plan.
pub fn ins_csv(plan: &Plan) -> String {
    let mut out = String::with_capacity(plan.ins.len() * 160);
    out.push_str(INS_HEADER);
    out.push('\n');
    for (t, p, v) in &plan.ins {
        let lat = 51.7600 + p.n / 111_132.0;
        let lon = -1.2600 + p.e / (111_320.0 * 51.76f64.to_radians().cos());
        let alt = 110.0 + 0.002 * p.n;
        let _ = writeln!(
            out,
            "{t},INS_SOLUTION_GOOD,{lat:.7},{lon:.7},{alt:.6},{:.6},{:.6},{:.6},30U,{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
            NORTHING0 + p.n,
            EASTING0 + p.e,
            -alt,
            v[0],
            v[1],
            0.0,
            0.0,
            0.0,
            p.yaw
        );
    }
    out
}

/// GBRG Bayer mosaic of an RGB image: row 0 = G B G B…, row 1 = R G R G….
pub fn bayer_gbrg(rgb: &[u8], width: usize, height: usize) -> Vec<u8> {
    let mut out = vec![0u8; width * height];
    for r in 0..height {
        for c in 0..width {
            let ch = match (r & 1, c & 1) {
                (0, 0) | (1, 1) => 1,
                (0, 1) => 2,
                _ => 0,
            };
            out[r * width + c] = rgb[(r * width + c) * 3 + ch];
        }
    }
    out
}

/// The city world, the loop and the traversal plans for `seed`.
pub fn scene(cfg: &RobotCarConfig, seed: u64) -> (lattice::Lattice, Vec<Plan>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5242_4341);
    let lat = lattice::build(&city_spec(), &mut rng);
    let nodes = city_loop(&lat, cfg.lap_edges, &mut rng);
    let lap = Trajectory::rounded(&nodes, 0.8 * lat.street_half(), true);
    let plans = plan(cfg, &lap, &mut rng);
    (lat, plans)
}

/// Writes the dataset into `root` (the staging directory standing for `robotcar/`).
pub fn write(
    root: &Path,
    cfg: &RobotCarConfig,
    seed: u64,
    pb: &indicatif::ProgressBar,
) -> Result<Vec<EnvStats>> {
    let (lat, plans) = scene(cfg, seed);
    let [h, w] = cfg.image_size;
    let k2 = Intrinsics::with_focal(2 * h, 2 * w, FOCAL_PER_WIDTH * 2.0 * w as f32);
    let mut stats = Vec::new();
    for (ti, plan) in plans.iter().enumerate() {
        let dir = root.join(plan.split).join(plan.folder);
        let img_dir = dir.join("stereo").join("centre");
        super::mkdirs(&img_dir)?;
        super::mkdirs(&dir.join("gps"))?;
        fs::write(dir.join("tags.csv"), format!("{}\n", plan.tags))
            .with_context(|| format!("cannot write {}", dir.join("tags.csv").display()))?;
        fs::write(dir.join("gps").join("ins.csv"), ins_csv(plan))
            .with_context(|| format!("cannot write {}", dir.display()))?;
        let stamps: String = plan.image_us.iter().map(|t| format!("{t} 1\n")).collect();
        fs::write(dir.join("stereo.timestamps"), stamps)
            .with_context(|| format!("cannot write {}", dir.display()))?;
        let look = robotcar_look(plan.env);
        let noise_base = (seed as u32) ^ (ti as u32).wrapping_mul(0x9E37_79B9);
        plan.image_us
            .par_iter()
            .zip(plan.poses.par_iter())
            .enumerate()
            .try_for_each(|(i, (t, pose))| {
                let frame = render(
                    &lat.world,
                    &look,
                    &k2,
                    pose,
                    noise_base.wrapping_add(i as u32),
                );
                let mosaic = bayer_gbrg(&frame.rgb, frame.width, frame.height);
                super::write_png(
                    &img_dir.join(format!("{t}.png")),
                    frame.width,
                    frame.height,
                    1,
                    &mosaic,
                )?;
                pb.inc(1);
                anyhow::Ok(())
            })?;
        stats.push(EnvStats {
            env: plan.env.to_string(),
            split: plan.split.to_string(),
            sequences: vec![Sequence {
                name: plan.folder.to_string(),
                frames: plan.image_us.len(),
            }],
        });
    }
    Ok(stats)
}

/// Frames the writer will render for `cfg`.
pub fn frame_count(cfg: &RobotCarConfig) -> usize {
    let test = (cfg.lap_frames as f64 * (1.0 + cfg.repeat_fraction)).round() as usize;
    3 * cfg.lap_frames + 3 * test
}
