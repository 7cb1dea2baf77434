//! Self-check of the worlds: how many queries have a positive that is *not* a temporal
//! neighbour (a revisit), computed from the exact geometry the images were rendered from.
//!
//! * RobotCar: positive = distance < 10 m and |Δyaw| < 15° (wrapped); temporal neighbours are
//!   frames less than 30 m apart along the driven route (three times the positive radius).
//! * Nordland: the rule is purely temporal (|Δn| ≤ 2), so the check reports frame
//!   synchronisation (every frame number shows the same place, within 1 m, in all four seasons)
//!   and geometric revisits within a split (frames > 2 apart yet < 10 m apart: none on a line).
//! * TartanAir: an sIoU proxy on a 24 × 32 depth render: A_x = the fraction of the query's
//!   pixels whose 3-D point is in the database frame's view and not occluded (depth test 3 % +
//!   5 cm), A_1 = the fraction of a 12 × 16 grid over the database image those points cover,
//!   sIoU = A_x / (1 + A_x/A_1 − A_x) as AirLoop; positive if > 0.5; temporal neighbours are
//!   frames of the same trajectory less than 20 frames apart. (The loaders' exact sIoU, with
//!   AirLoop's sampling quirks, is computed by the `selfcheck` example.)

use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::config::{NordlandConfig, RobotCarConfig, TartanAirConfig};
use crate::render::{render, SKY_DEPTH};
use crate::world::World;
use crate::writers::{nordland, robotcar, tartanair};

/// Fraction of frames with a positive (distance < `dist_m`, |Δyaw| < `yaw_deg`) at least
/// `gap_m` away along the route.
pub fn nontemporal_fraction(
    poses: &[Pose],
    driven: &[f64],
    dist_m: f64,
    yaw_deg: f64,
    gap_m: f64,
) -> f64 {
    if poses.is_empty() {
        return 0.0;
    }
    let yaw_tol = yaw_deg.to_radians();
    let hits = (0..poses.len())
        .into_par_iter()
        .filter(|&i| {
            (0..poses.len()).any(|j| {
                let (a, b) = (&poses[i], &poses[j]);
                let d = ((a.n - b.n).powi(2) + (a.e - b.e).powi(2)).sqrt();
                (driven[i] - driven[j]).abs() >= gap_m
                    && d < dist_m
                    && robotcar::wrap(a.yaw - b.yaw).abs() < yaw_tol
            })
        })
        .count();
    hits as f64 / poses.len() as f64
}

/// RobotCar self-check per `env/split`.
pub fn robotcar(cfg: &RobotCarConfig, seed: u64) -> Vec<(String, f64)> {
    let (_, plans) = robotcar::scene(cfg, seed);
    plans
        .iter()
        .map(|p| {
            (
                format!("{}/{}", p.env, p.split),
                nontemporal_fraction(&p.poses, &p.driven, 10.0, 15.0, 30.0),
            )
        })
        .collect()
}

/// Nordland self-check: synchronisation and geometric revisits per split.
pub fn nordland(cfg: &NordlandConfig, seed: u64) -> Vec<(String, f64)> {
    let (_, shots) = nordland::scene(cfg, seed);
    let synced = shots
        .iter()
        .filter(|s| {
            s.poses
                .iter()
                .all(|p| ((p.n - s.poses[0].n).powi(2) + (p.e - s.poses[0].e).powi(2)).sqrt() < 1.0)
        })
        .count();
    let mut out = vec![(
        "sync/all".to_string(),
        synced as f64 / shots.len().max(1) as f64,
    )];
    for split in ["train", "test"] {
        let of: Vec<&nordland::Shot> = shots.iter().filter(|s| s.split == split).collect();
        let poses: Vec<Pose> = of.iter().map(|s| s.poses[0]).collect();
        // Frame numbers in metres of "time": 3 frames apart = not a temporal neighbour.
        let driven: Vec<f64> = of.iter().map(|s| s.number as f64).collect();
        out.push((
            format!("revisits/{split}"),
            nontemporal_fraction(&poses, &driven, 10.0, 15.0, 3.0),
        ));
    }
    out
}

/// sIoU proxy of frame `q` in frame `d` (see the module docs).
pub fn overlap(k: &Intrinsics, q: &Pose, q_depth: &[f32], d: &Pose, d_depth: &[f32]) -> f64 {
    let (fq, rq) = (q.forward(), q.right());
    let (fd, rd) = (d.forward(), d.right());
    let (mut valid, mut total) = (0usize, 0usize);
    let mut covered = [false; 192];
    for r in 0..k.height {
        for c in 0..k.width {
            let z = q_depth[r * k.width + c] as f64;
            total += 1;
            if z >= SKY_DEPTH as f64 {
                // A point at infinity: seen if the same direction is sky in `d` too.
                let (xn, yn) = (
                    (c as f64 - k.cx as f64) / k.fx as f64,
                    (r as f64 - k.cy as f64) / k.fy as f64,
                );
                let dir = [fq[0] + xn * rq[0], fq[1] + xn * rq[1]];
                let zd = dir[0] * fd[0] + dir[1] * fd[1];
                if zd > 1e-6 {
                    let u = (k.cx as f64 + k.fx as f64 * (dir[0] * rd[0] + dir[1] * rd[1]) / zd)
                        .round();
                    let v = (k.cy as f64 + k.fy as f64 * yn / zd).round();
                    if u >= 0.0
                        && v >= 0.0
                        && u < k.width as f64
                        && v < k.height as f64
                        && d_depth[v as usize * k.width + u as usize] >= SKY_DEPTH
                    {
                        valid += 1;
                        covered[(v as usize * 12 / k.height) * 16 + u as usize * 16 / k.width] =
                            true;
                    }
                }
                continue;
            }
            let x = z * (c as f64 - k.cx as f64) / k.fx as f64;
            let y = z * (r as f64 - k.cy as f64) / k.fy as f64;
            let (n, e, up) = (
                q.n + z * fq[0] + x * rq[0],
                q.e + z * fq[1] + x * rq[1],
                q.height - y,
            );
            let (dn, de) = (n - d.n, e - d.e);
            let zd = dn * fd[0] + de * fd[1];
            if zd <= 0.05 {
                continue;
            }
            let u = k.cx as f64 + k.fx as f64 * (dn * rd[0] + de * rd[1]) / zd;
            let v = k.cy as f64 + k.fy as f64 * (d.height - up) / zd;
            let (ui, vi) = (u.round(), v.round());
            if ui < 0.0 || vi < 0.0 || ui >= k.width as f64 || vi >= k.height as f64 {
                continue;
            }
            let seen = d_depth[vi as usize * k.width + ui as usize] as f64;
            if zd <= seen * 1.03 + 0.05 {
                valid += 1;
                let (gx, gy) = (ui as usize * 16 / k.width, vi as usize * 12 / k.height);
                covered[gy * 16 + gx] = true;
            }
        }
    }
    if total == 0 || valid == 0 {
        return 0.0;
    }
    let a_x = valid as f64 / total as f64;
    let a_1 = covered.iter().filter(|c| **c).count() as f64 / 192.0;
    a_x / (1.0 + a_x / a_1 - a_x)
}

/// Low-resolution depth maps of `poses` (for the overlap proxy).
pub fn probe_depths(
    world: &World,
    look: &crate::look::Look,
    k: &Intrinsics,
    poses: &[Pose],
) -> Vec<Vec<f32>> {
    poses
        .par_iter()
        .map(|p| render(world, look, k, p, 0).depth)
        .collect()
}

/// TartanAir self-check per `world/test` (queries and database = the test trajectories) and
/// `world/all` (every trajectory).
pub fn tartanair(cfg: &TartanAirConfig, seed: u64) -> Vec<(String, f64)> {
    let k = Intrinsics::with_focal(24, 32, 16.0);
    let tests = tartanair::test_trajectories(cfg);
    let mut out = Vec::new();
    for scene in tartanair::scenes(cfg, seed) {
        // (trajectory index, frame index, pose, depth, is test)
        let mut frames = Vec::new();
        for (ti, t) in scene.tracks.iter().enumerate() {
            let is_test = tests.contains(&format!("{}/{}/{}", scene.name, t.difficulty, t.name));
            let depths = probe_depths(&scene.lattice.world, &scene.look, &k, &t.poses);
            for (fi, (p, d)) in t.poses.iter().zip(depths).enumerate() {
                frames.push((ti, fi, *p, d, is_test));
            }
        }
        for (label, only_test) in [("test", true), ("all", false)] {
            let sel: Vec<_> = frames.iter().filter(|f| !only_test || f.4).collect();
            let hits = sel
                .par_iter()
                .filter(|q| {
                    sel.iter().any(|d| {
                        let temporal = q.0 == d.0 && q.1.abs_diff(d.1) < 20;
                        !temporal && overlap(&k, &q.2, &q.3, &d.2, &d.3) > 0.5
                    })
                })
                .count();
            out.push((
                format!("{}/{label}", scene.name),
                hits as f64 / sel.len().max(1) as f64,
            ));
        }
    }
    out
}

/// Mean absolute difference of two 8-bit images, on the [0, 1] scale.
pub fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum::<f64>()
        / a.len().max(1) as f64
        / 255.0
}

/// Appearance gap between two looks of one world: `(same place under the other look, another
/// place — `offset` samples further — under the same look)`, mean absolute pixel differences
/// over `poses`. A shift "strong enough to forget" makes the first larger than the second.
pub fn appearance_gap(
    world: &World,
    a: &crate::look::Look,
    b: &crate::look::Look,
    poses: &[Pose],
    k: &Intrinsics,
    offset: usize,
) -> (f64, f64) {
    let ra: Vec<Vec<u8>> = poses
        .par_iter()
        .map(|p| render(world, a, k, p, 1).rgb)
        .collect();
    let rb: Vec<Vec<u8>> = poses
        .par_iter()
        .map(|p| render(world, b, k, p, 2).rgb)
        .collect();
    let same = ra
        .iter()
        .zip(&rb)
        .map(|(x, y)| mean_abs_diff(x, y))
        .sum::<f64>()
        / poses.len().max(1) as f64;
    let n = poses.len().saturating_sub(offset).max(1);
    let other = (0..poses.len().saturating_sub(offset))
        .map(|i| mean_abs_diff(&ra[i], &ra[i + offset]))
        .sum::<f64>()
        / n as f64;
    (same, other)
}
