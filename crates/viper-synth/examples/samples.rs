//! Renders one sample image per environment of every synthetic dataset (RGB PNG), to look at.
//!
//! `cargo run -p viper-synth --example samples -- OUT_DIR [HEIGHT]` (default height 240).

use std::path::PathBuf;

use viper_synth::camera::Intrinsics;
use viper_synth::render::render;
use viper_synth::worlds::{nordland_look, robotcar_look};
use viper_synth::writers::{nordland, robotcar, tartanair, write_png};
use viper_synth::{Profile, SynthConfig};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(args.next().unwrap_or_else(|| "/tmp/synth-samples".into()));
    let h: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(240);
    std::fs::create_dir_all(&out)?;
    let cfg = SynthConfig::profile(Profile::Default, 0);
    let k43 = Intrinsics::with_focal(h, h * 4 / 3, 0.75 * (h * 4 / 3) as f32);
    let (lat, plans) = robotcar::scene(&cfg.robotcar, cfg.seed);
    for plan in plans.iter().filter(|p| p.split == "test") {
        for idx in [10usize, plan.poses.len() / 3] {
            let f = render(
                &lat.world,
                &robotcar_look(plan.env),
                &k43,
                &plan.poses[idx],
                1,
            );
            write_png(
                &out.join(format!("robotcar_{}_{idx}.png", plan.env)),
                f.width,
                f.height,
                3,
                &f.rgb,
            )?;
        }
    }
    let (rail, shots) = nordland::scene(&cfg.nordland, cfg.seed);
    let k169 = Intrinsics::with_focal(h, h * 16 / 9, 2.0 * h as f32 / 3.0);
    for (si, season) in nordland::SEASONS.iter().enumerate() {
        let f = render(
            &rail.world,
            &nordland_look(season),
            &k169,
            &shots[shots.len() / 2].poses[si],
            1,
        );
        write_png(
            &out.join(format!("nordland_{season}.png")),
            f.width,
            f.height,
            3,
            &f.rgb,
        )?;
    }
    let kt = Intrinsics::with_focal(h, h * 4 / 3, (h * 2 / 3) as f32);
    for scene in tartanair::scenes(&cfg.tartanair, cfg.seed) {
        let pose = scene.tracks[0].poses[cfg.tartanair.frames / 2];
        let f = render(&scene.lattice.world, &scene.look, &kt, &pose, 1);
        write_png(
            &out.join(format!("tartanair_{}.png", scene.name)),
            f.width,
            f.height,
            3,
            &f.rgb,
        )?;
    }
    println!("samples written to {}", out.display());
    Ok(())
}
