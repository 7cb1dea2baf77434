//! Revisit self-check with the *loaders'* rules (viper-datasets) on a tree `viper synth` wrote:
//! per environment, the fraction of test queries with at least one positive that is not a
//! temporal neighbour. RobotCar: < 10 m and < 15°, neighbours = frames < 30 m apart along the
//! drive (from the INS positions); Nordland: |Δn| ≤ 2 is temporal by definition (reported for
//! completeness); TartanAir: the loaders' sIoU > 0.5, neighbours = same trajectory and
//! |Δframe| < 20.
//!
//! Then, from the generator alone: the appearance gap between environments (mean absolute
//! pixel difference of the same pose under two looks, against two places 10 samples apart under
//! one look) and the repeated facades (hard negatives) of every world.
//!
//! `cargo run -p viper-synth --example selfcheck -- ROOT [DATASETS_SPEC_DIR]`

use std::path::PathBuf;

use viper_datasets::{Dataset, DatasetSpec, FrameGeometry, Split};
use viper_synth::camera::{Intrinsics, Pose};
use viper_synth::look::Look;
use viper_synth::revisits::appearance_gap;
use viper_synth::world::World;
use viper_synth::worlds::{nordland_look, robotcar_look};
use viper_synth::writers::{nordland, robotcar, tartanair};
use viper_synth::{Profile, SynthConfig};

/// Prints, per pair of looks, the same-place / other-place appearance gap.
fn gap(world: &World, looks: &[(&str, Look)], poses: &[Pose], k: &Intrinsics) {
    for (a, (name_a, look_a)) in looks.iter().enumerate() {
        let mut line = format!("  {name_a:<9}");
        for (name_b, look_b) in looks.iter().skip(a + 1) {
            let (same, other) = appearance_gap(world, look_a, look_b, poses, k, 10);
            line += &format!("  vs {name_b}: same place {same:.3} / other place {other:.3}");
        }
        println!("{line}");
    }
}

fn repeats(name: &str, world: &World) {
    let mut uses = vec![0usize; world.facades.len()];
    for b in &world.blocks {
        uses[b.facade] += 1;
    }
    // The boundary (mountains, towers, hall walls) is one facade on many blocks: not counted.
    let buildings: Vec<usize> = uses.iter().copied().filter(|u| *u > 0).collect();
    let shared = buildings
        .iter()
        .filter(|u| **u >= 2)
        .count()
        .saturating_sub(1);
    println!(
        "  {name:<24} facades {:>4}, used by ≥ 2 buildings {shared:>3}",
        buildings.len()
    );
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let root = PathBuf::from(args.next().unwrap_or_else(|| "/tmp/s".into()));
    let specs = PathBuf::from(
        args.next()
            .unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/../../datasets-spec").into()),
    );
    for name in ["synth-robotcar", "synth-nordland", "synth-tartanair"] {
        let spec = DatasetSpec::from_file(specs.join(format!("{name}.toml")))?;
        if !root.join(spec.subdir()).exists() {
            continue;
        }
        let ds = Dataset::open(&root, spec)?;
        let rule = ds.relevance_rule();
        let cut = rule.test_cut();
        for env in ds.environments() {
            let frames = ds.frames(Split::Test, &env.name)?;
            let geo = ds.geometries(&env.name, &frames)?;
            // Sequence index and position in it, for the temporal rule.
            let mut seq_of = Vec::new();
            for (si, s) in env.sequences(Split::Test).iter().enumerate() {
                seq_of.extend((0..s.frames.len()).map(|i| (si, i)));
            }
            // Along-track distance for RobotCar (cumulative INS distance).
            let mut along = vec![0.0f64; geo.len()];
            for i in 1..geo.len() {
                if let (
                    FrameGeometry::Place {
                        northing: a,
                        easting: b,
                        ..
                    },
                    FrameGeometry::Place {
                        northing: c,
                        easting: d,
                        ..
                    },
                ) = (&geo[i - 1], &geo[i])
                {
                    along[i] = along[i - 1] + (a - c).hypot(b - d);
                }
            }
            let temporal = |q: usize, d: usize| match &geo[q] {
                FrameGeometry::Place { .. } => {
                    seq_of[q].0 == seq_of[d].0 && (along[q] - along[d]).abs() < 30.0
                }
                FrameGeometry::FrameNumber(_) => true,
                FrameGeometry::Covisibility { .. } => {
                    seq_of[q].0 == seq_of[d].0 && seq_of[q].1.abs_diff(seq_of[d].1) < 20
                }
            };
            let n = geo.len();
            let hits = (0..n)
                .filter(|&q| {
                    (0..n).any(|d| {
                        d != q && !temporal(q, d) && cut.admits(rule.relevance(&geo[q], &geo[d]))
                    })
                })
                .count();
            println!(
                "{name:<16} {:<24} test queries {n:>5}  with a non-temporal positive {:.3}",
                env.name,
                hits as f64 / n.max(1) as f64
            );
        }
    }
    let cfg = SynthConfig::profile(Profile::Default, 0);
    let k = Intrinsics::with_focal(48, 64, 48.0);
    println!("appearance gap (mean |Δ| of 8-bit RGB / 255):");
    let (lat, plans) = robotcar::scene(&cfg.robotcar, cfg.seed);
    let poses: Vec<Pose> = plans[3].poses.iter().step_by(8).copied().collect();
    let looks: Vec<(&str, Look)> = ["sun", "night", "overcast"]
        .iter()
        .map(|e| (*e, robotcar_look(e)))
        .collect();
    gap(&lat.world, &looks, &poses, &k);
    let (rail, shots) = nordland::scene(&cfg.nordland, cfg.seed);
    let poses: Vec<Pose> = shots.iter().step_by(8).map(|s| s.poses[0]).collect();
    let looks: Vec<(&str, Look)> = nordland::SEASONS
        .iter()
        .map(|e| (*e, nordland_look(e)))
        .collect();
    gap(
        &rail.world,
        &looks,
        &poses,
        &Intrinsics::with_focal(48, 85, 32.0),
    );
    println!("hard negatives (identical facades on different buildings):");
    repeats("robotcar city", &lat.world);
    repeats("nordland railway", &rail.world);
    for scene in tartanair::scenes(&cfg.tartanair, cfg.seed) {
        repeats(scene.name, &scene.lattice.world);
    }
    Ok(())
}
