//! Render throughput: one frame of each dataset's world at its default-profile size.
//! `cargo bench -p viper-synth --bench render`

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use viper_synth::camera::Intrinsics;
use viper_synth::render::render;
use viper_synth::worlds::{nordland_look, robotcar_look};
use viper_synth::writers::{nordland, robotcar, tartanair};
use viper_synth::{Profile, SynthConfig};

fn bench(c: &mut Criterion) {
    let cfg = SynthConfig::profile(Profile::Default, 0);
    let (lat, plans) = robotcar::scene(&cfg.robotcar, 0);
    let [h, w] = cfg.robotcar.image_size;
    let k = Intrinsics::with_focal(2 * h, 2 * w, 1.5 * w as f32);
    let pose = plans[0].poses[50];
    for env in ["sun", "night"] {
        let look = robotcar_look(env);
        c.bench_function(
            &format!("robotcar {env} {}x{} (Bayer source)", 2 * h, 2 * w),
            |b| b.iter(|| render(black_box(&lat.world), &look, &k, &pose, 1)),
        );
    }
    let (rail, shots) = nordland::scene(&cfg.nordland, 0);
    let [h, w] = cfg.nordland.image_size;
    let k = Intrinsics::with_focal(h, w, 2.0 * h as f32 / 3.0);
    let look = nordland_look("winter");
    c.bench_function(&format!("nordland winter {h}x{w}"), |b| {
        b.iter(|| render(black_box(&rail.world), &look, &k, &shots[40].poses[3], 1))
    });
    let k = tartanair::intrinsics(&cfg.tartanair);
    for scene in tartanair::scenes(&cfg.tartanair, 0).iter().take(3) {
        let pose = scene.tracks[0].poses[10];
        c.bench_function(
            &format!("tartanair {} {}x{}", scene.name, k.height, k.width),
            |b| b.iter(|| render(black_box(&scene.lattice.world), &scene.look, &k, &pose, 1)),
        );
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(2));
    targets = bench
}
criterion_main!(benches);
