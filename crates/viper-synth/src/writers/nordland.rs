//! Nordland-like dataset: one railway filmed in four seasons, frame-synchronised.
//!
//! Layout: `nordland/{train,test}/<season>_images_<split>/section<K>/<n>.png`, unpadded frame
//! numbers that continue across the sections of a split, identical in every season. Train
//! sections 1–2 and test sections 1–3 are different stretches of the line (as in the Olid
//! partition); a gap of track separates consecutive stretches.

use std::path::Path;

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::config::NordlandConfig;
use crate::render::render;
use crate::worlds::{nordland_look, rail};
use crate::{EnvStats, Sequence};

/// Seasons in training order.
pub const SEASONS: [&str; 4] = ["spring", "summer", "fall", "winter"];

/// Height of the camera in the driver's cab, metres.
pub const CAMERA_HEIGHT: f64 = 3.0;

/// Unfilmed track between consecutive stretches, metres.
const GAP_M: f64 = 120.0;

/// One filmed frame: split, section (1-based), frame number, and its pose in each season.
pub struct Shot {
    /// `train` or `test`.
    pub split: &'static str,
    /// Section number (1-based).
    pub section: usize,
    /// File number (continuous across the sections of a split).
    pub number: usize,
    /// Pose per season (the trains of different seasons pass within ±0.3 m of each other).
    pub poses: [Pose; 4],
}

/// The railway and every frame to film, for `seed`.
pub fn scene(cfg: &NordlandConfig, seed: u64) -> (rail::Railway, Vec<Shot>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4e4f_5244);
    let stretches: Vec<(&'static str, usize, usize)> = cfg
        .train_sections
        .iter()
        .enumerate()
        .map(|(k, &n)| ("train", k + 1, n))
        .chain(
            cfg.test_sections
                .iter()
                .enumerate()
                .map(|(k, &n)| ("test", k + 1, n)),
        )
        .collect();
    let filmed: f64 = stretches
        .iter()
        .map(|s| s.2 as f64 * cfg.frame_spacing_m)
        .sum();
    let length = filmed + GAP_M * stretches.len() as f64;
    let railway = rail::build(length, &mut rng);
    let mut shots = Vec::new();
    let mut s = GAP_M * 0.5;
    let (mut next_train, mut next_test) = (0, 0);
    for (split, section, frames) in stretches {
        for _ in 0..frames {
            let number = if split == "train" {
                &mut next_train
            } else {
                &mut next_test
            };
            let poses = std::array::from_fn(|_| {
                let (p, yaw) = railway.track.pose(s + rng.random_range(-0.3..0.3));
                Pose {
                    n: p[0],
                    e: p[1],
                    height: CAMERA_HEIGHT,
                    yaw,
                }
            });
            shots.push(Shot {
                split,
                section,
                number: *number,
                poses,
            });
            *number += 1;
            s += cfg.frame_spacing_m;
        }
        s += GAP_M;
    }
    (railway, shots)
}

/// Writes the dataset into `root` (the staging directory standing for `nordland/`).
pub fn write(
    root: &Path,
    cfg: &NordlandConfig,
    seed: u64,
    pb: &indicatif::ProgressBar,
) -> Result<Vec<EnvStats>> {
    let (railway, shots) = scene(cfg, seed);
    let [h, w] = cfg.image_size;
    // 90° horizontal field of view inside the 4:3 centre crop the loader takes.
    let k = Intrinsics::with_focal(h, w, 2.0 * h as f32 / 3.0);
    let mut stats = Vec::new();
    for (si, season) in SEASONS.iter().enumerate() {
        let look = nordland_look(season);
        for split in ["train", "test"] {
            let sections = if split == "train" {
                &cfg.train_sections
            } else {
                &cfg.test_sections
            };
            let mut seqs = Vec::new();
            for sec in 1..=sections.len() {
                let dir = root
                    .join(split)
                    .join(format!("{season}_images_{split}"))
                    .join(format!("section{sec}"));
                super::mkdirs(&dir)?;
                seqs.push(Sequence {
                    name: format!("section{sec}"),
                    frames: sections[sec - 1],
                });
            }
            stats.push(EnvStats {
                env: season.to_string(),
                split: split.to_string(),
                sequences: seqs,
            });
        }
        let noise_base = (seed as u32) ^ (si as u32 + 1).wrapping_mul(0x85EB_CA77);
        shots.par_iter().enumerate().try_for_each(|(i, shot)| {
            let frame = render(
                &railway.world,
                &look,
                &k,
                &shot.poses[si],
                noise_base.wrapping_add(i as u32),
            );
            let path = root
                .join(shot.split)
                .join(format!("{season}_images_{}", shot.split))
                .join(format!("section{}", shot.section))
                .join(format!("{}.png", shot.number));
            super::write_png(&path, frame.width, frame.height, 3, &frame.rgb)?;
            pb.inc(1);
            anyhow::Ok(())
        })?;
    }
    Ok(stats)
}

/// Frames the writer will render for `cfg`.
pub fn frame_count(cfg: &NordlandConfig) -> usize {
    4 * (cfg.train_sections.iter().sum::<usize>() + cfg.test_sections.iter().sum::<usize>())
}
