//! TartanAir-like dataset: five worlds with their own layout and look, several trajectories each
//! (random walks over the same street or corridor lattice, so they cross one another).
//!
//! Layout: `tartanair/<world>/<Easy|Hard>/P<nnn>/{image_left/<%06d>_left.png,
//! depth_left/<%06d>_left_depth.npy, pose_left.txt}`; depth is float32 z-depth in metres,
//! poses are `tx ty tz qx qy qz qw` camera→world in NED (x north/forward, y east/right, z down).
//! The camera rotates about the vertical only (the renderer is 2.5-D); Hard trajectories move
//! faster, sway in yaw and bob in height.

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::config::TartanAirConfig;
use crate::path::Path as Trajectory;
use crate::render::render;
use crate::worlds::{lattice, random_walk, tartanair_world, TARTANAIR_WORLDS};
use crate::{EnvStats, Sequence};

/// A planned trajectory: intersections, start offset along them and lateral offset (metres).
type Walk = (Vec<(usize, usize)>, f64, f64);

/// One trajectory: `Easy|Hard`, `P<nnn>`, and its poses.
pub struct Track {
    /// `Easy` or `Hard`.
    pub difficulty: &'static str,
    /// `P000`, `P001`, …
    pub name: String,
    /// Camera poses.
    pub poses: Vec<Pose>,
}

/// A world with its trajectories.
pub struct Scene {
    /// World name.
    pub name: &'static str,
    /// Layout.
    pub lattice: lattice::Lattice,
    /// Look.
    pub look: crate::look::Look,
    /// Trajectories, Easy first.
    pub tracks: Vec<Track>,
}

/// The trajectories this config writes per world, in loader order: `(difficulty, P<nnn>)`.
pub fn trajectory_names(cfg: &TartanAirConfig) -> Vec<(&'static str, String)> {
    let easy = (0..cfg.easy).map(|i| ("Easy", format!("P{i:03}")));
    easy.chain((0..cfg.hard).map(|i| ("Hard", format!("P{i:03}"))))
        .collect()
}

/// The test trajectories of the synthetic tree, by the rule used in `datasets-spec/synth-tartanair.toml`:
/// in every world, the last Easy and the last Hard trajectory.
pub fn test_trajectories(cfg: &TartanAirConfig) -> Vec<String> {
    let mut out = Vec::new();
    for world in TARTANAIR_WORLDS {
        if cfg.easy > 0 {
            out.push(format!("{world}/Easy/P{:03}", cfg.easy - 1));
        }
        if cfg.hard > 0 {
            out.push(format!("{world}/Hard/P{:03}", cfg.hard - 1));
        }
    }
    out
}

/// Builds the five worlds and their trajectories for `seed`.
pub fn scenes(cfg: &TartanAirConfig, seed: u64) -> Vec<Scene> {
    TARTANAIR_WORLDS
        .iter()
        .enumerate()
        .filter_map(|(wi, &name)| {
            let (spec, look, cam_h) = tartanair_world(name)?;
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ (0x5441_5254 + wi as u64 * 0x1_0000_0001));
            let lat = lattice::build(&spec, &mut rng);
            let names = trajectory_names(cfg);
            let mut walks: Vec<Walk> = Vec::new();
            let tracks = names
                .into_iter()
                .enumerate()
                .map(|(ti, (difficulty, tname))| {
                    let hard = difficulty == "Hard";
                    // Metres per frame: a fraction of the block period, at most 1.6 m (Easy) / 2.6 m (Hard).
                    let step = cfg.step_scale
                        * if hard {
                            (0.13 * lat.period()).min(2.6)
                        } else {
                            (0.08 * lat.period()).min(1.6)
                        };
                    let len = step * cfg.frames as f64;
                    // The last Hard trajectory drives the last Easy one's route from the same
                    // start (both are test trajectories: revisits across the test set); the
                    // others share two street segments with their predecessor w.p. 0.7.
                    let test_pair = hard && ti + 1 == cfg.easy + cfg.hard && cfg.easy > 0;
                    let prefix: Option<Vec<(usize, usize)>> = if test_pair {
                        walks.get(cfg.easy - 1).map(|w| w.0.clone())
                    } else if ti > 0 && rng.random::<f64>() < 0.7 {
                        walks.last().filter(|w| w.0.len() >= 3).map(|w| {
                            let i = rng.random_range(0..w.0.len() - 2);
                            w.0[i..i + 3].to_vec()
                        })
                    } else {
                        None
                    };
                    let walk = random_walk(&lat, len, prefix.as_deref(), &mut rng);
                    let start = match (test_pair, walks.get(cfg.easy.saturating_sub(1))) {
                        (true, Some(w)) => w.1,
                        _ => rng.random_range(0.0..0.5) * lat.period(),
                    };
                    let nodes: Vec<[f64; 2]> = walk.iter().map(|&(a, b)| lat.node(a, b)).collect();
                    let lateral = match (test_pair, walks.get(cfg.easy.saturating_sub(1))) {
                        (true, Some(w)) => w.2 + rng.random_range(-0.5..0.5),
                        _ => rng.random_range(-0.3..0.3) * lat.street_half(),
                    };
                    walks.push((walk, start, lateral));
                    let path = Trajectory::rounded(&nodes, 0.8 * lat.street_half(), false);
                    let (sway, bob) = if hard {
                        (25f64.to_radians(), 0.3)
                    } else {
                        (5f64.to_radians(), 0.0)
                    };
                    let (ph1, ph2) = (rng.random_range(0.0..6.3), rng.random_range(0.0..6.3));
                    let poses = (0..cfg.frames)
                        .map(|i| {
                            let s = start + i as f64 * step;
                            let (p, yaw) = path.pose(s);
                            let (rn, re) = (-yaw.sin(), yaw.cos());
                            // the sway's period is a distance, not a frame count
                            let x = i as f64 * cfg.step_scale / 30.0 * std::f64::consts::TAU;
                            Pose {
                                n: p[0] + rn * lateral,
                                e: p[1] + re * lateral,
                                height: cam_h + bob * (x * 1.3 + ph2).sin(),
                                yaw: crate::writers::robotcar::wrap(yaw + sway * (x + ph1).sin()),
                            }
                        })
                        .collect();
                    Track {
                        difficulty,
                        name: tname,
                        poses,
                    }
                })
                .collect();
            Some(Scene {
                name,
                lattice: lat,
                look,
                tracks,
            })
        })
        .collect()
}

/// Intrinsics of the TartanAir-like camera: 90° horizontal field of view, fx = fy = W/2.
pub fn intrinsics(cfg: &TartanAirConfig) -> Intrinsics {
    Intrinsics::with_focal(
        cfg.image_size[0],
        cfg.image_size[1],
        0.5 * cfg.image_size[1] as f32,
    )
}

/// NED position and scalar-last quaternion (camera→world) of a pose: yaw about NED z (down).
pub fn ned_pose(p: &Pose) -> [f64; 7] {
    let (s, c) = (0.5 * p.yaw).sin_cos();
    [p.n, p.e, -p.height, 0.0, 0.0, s, c]
}

/// The `pose_left.txt` text of a trajectory.
pub fn pose_file(poses: &[Pose]) -> String {
    let mut out = String::new();
    for p in poses {
        let v = ned_pose(p);
        let line: Vec<String> = v.iter().map(|x| super::fmt_e18(*x)).collect();
        let _ = writeln!(out, "{}", line.join(" "));
    }
    out
}

/// Writes the dataset into `root` (the staging directory standing for `tartanair/`).
pub fn write(
    root: &Path,
    cfg: &TartanAirConfig,
    seed: u64,
    pb: &indicatif::ProgressBar,
) -> Result<Vec<EnvStats>> {
    let k = intrinsics(cfg);
    let mut stats = Vec::new();
    for (wi, scene) in scenes(cfg, seed).iter().enumerate() {
        let mut seqs = Vec::new();
        for (ti, track) in scene.tracks.iter().enumerate() {
            let dir = root
                .join(scene.name)
                .join(track.difficulty)
                .join(&track.name);
            let (img, dep) = (dir.join("image_left"), dir.join("depth_left"));
            super::mkdirs(&img)?;
            super::mkdirs(&dep)?;
            fs::write(dir.join("pose_left.txt"), pose_file(&track.poses))
                .with_context(|| format!("cannot write {}", dir.join("pose_left.txt").display()))?;
            let noise_base = (seed as u32) ^ ((wi * 16 + ti) as u32 + 1).wrapping_mul(0xC2B2_AE35);
            track
                .poses
                .par_iter()
                .enumerate()
                .try_for_each(|(i, pose)| {
                    let frame = render(
                        &scene.lattice.world,
                        &scene.look,
                        &k,
                        pose,
                        noise_base.wrapping_add(i as u32),
                    );
                    super::write_png(
                        &img.join(format!("{i:06}_left.png")),
                        frame.width,
                        frame.height,
                        3,
                        &frame.rgb,
                    )?;
                    super::write_npy_f32(
                        &dep.join(format!("{i:06}_left_depth.npy")),
                        frame.height,
                        frame.width,
                        &frame.depth,
                    )?;
                    pb.inc(1);
                    anyhow::Ok(())
                })?;
            seqs.push(Sequence {
                name: format!("{}/{}", track.difficulty, track.name),
                frames: track.poses.len(),
            });
        }
        stats.push(EnvStats {
            env: scene.name.to_string(),
            split: "all".to_string(),
            sequences: seqs,
        });
    }
    Ok(stats)
}

/// Frames the writer will render for `cfg`.
pub fn frame_count(cfg: &TartanAirConfig) -> usize {
    TARTANAIR_WORLDS.len() * (cfg.easy + cfg.hard) * cfg.frames
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Profile, SynthConfig};

    fn mean_step(cfg: &TartanAirConfig) -> f64 {
        let (mut sum, mut n) = (0.0, 0);
        for scene in scenes(cfg, 3) {
            for track in scene.tracks.iter().filter(|t| t.difficulty == "Easy") {
                for w in track.poses.windows(2) {
                    sum += ((w[1].n - w[0].n).powi(2) + (w[1].e - w[0].e).powi(2)).sqrt();
                    n += 1;
                }
            }
        }
        sum / n as f64
    }

    #[test]
    fn step_scale_scales_the_metres_per_frame_and_keeps_the_default_hash() {
        let base = SynthConfig::profile(Profile::Default, 3).tartanair;
        let mut half = base.clone();
        half.step_scale = 0.5;
        let ratio = mean_step(&half) / mean_step(&base);
        // curves and the lateral offset make the chord slightly shorter than the arc
        assert!((ratio - 0.5).abs() < 0.03, "ratio {ratio}");
        // absent at 1 (the worlds' hash is their serialised config), read back as 1
        let json = serde_json::to_value(&base).unwrap();
        assert!(json.get("step_scale").is_none(), "{json}");
        assert_eq!(serde_json::to_value(&half).unwrap()["step_scale"], 0.5);
        let back: TartanAirConfig = serde_json::from_value(json).unwrap();
        assert_eq!(back, base);
    }
}
