//! Revisit self-check with the *loaders'* rules (viper-datasets) on a tree `viper synth` wrote:
//! per environment, the fraction of test queries with at least one positive that is not a
//! temporal neighbour. RobotCar: < 10 m and < 15°, neighbours = frames < 30 m apart along the
//! drive (from the INS positions); Nordland: |Δn| ≤ 2 is temporal by definition (reported for
//! completeness); TartanAir: the loaders' sIoU > 0.5, neighbours = same trajectory and
//! |Δframe| < 20.
//!
//! `cargo run -p viper-synth --example selfcheck -- ROOT [DATASETS_SPEC_DIR]`

use std::path::PathBuf;

use viper_datasets::{Dataset, DatasetSpec, FrameGeometry, Split};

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
    Ok(())
}
