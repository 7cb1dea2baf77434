//! The self-check itself: revisit fractions on hand-made trajectories, then on the worlds.

use viper_synth::camera::Pose;
use viper_synth::revisits::{nontemporal_fraction, nordland, robotcar, tartanair};
use viper_synth::{Profile, SynthConfig};

fn line(n0: f64, step: f64, count: usize, yaw: f64) -> Vec<Pose> {
    (0..count)
        .map(|i| Pose {
            n: n0 + i as f64 * step * yaw.cos(),
            e: 0.0,
            height: 1.5,
            yaw,
        })
        .collect()
}

#[test]
fn nontemporal_positives_need_a_revisit_in_the_same_direction() {
    // 100 frames 1 m apart going north: every positive is within 10 m = a temporal neighbour.
    let p = line(0.0, 1.0, 100, 0.0);
    let s: Vec<f64> = (0..100).map(|i| i as f64).collect();
    assert_eq!(nontemporal_fraction(&p, &s, 10.0, 15.0, 30.0), 0.0);
    // Driving the same 100 m again (arc length 100..200): every frame has its twin 100 m of route away.
    let mut twice = p.clone();
    twice.extend(line(0.0, 1.0, 100, 0.0));
    let s2: Vec<f64> = (0..200).map(|i| i as f64).collect();
    assert_eq!(nontemporal_fraction(&twice, &s2, 10.0, 15.0, 30.0), 1.0);
    // Coming back the other way (yaw 180°): same places, but |Δyaw| = 180° ≥ 15°: no positive.
    let mut back = p.clone();
    back.extend((0..100).map(|i| Pose {
        n: 99.0 - i as f64,
        e: 0.0,
        height: 1.5,
        yaw: std::f64::consts::PI,
    }));
    assert_eq!(nontemporal_fraction(&back, &s2, 10.0, 15.0, 30.0), 0.0);
    // Only the first 50 m (n = 0…49) driven again: first-pass frames n = 0…58 lie < 10 m from
    // one of them, and all 50 second-pass frames have a twin: (59 + 50) / 150.
    let mut part = p.clone();
    part.extend(line(0.0, 1.0, 50, 0.0));
    let s3: Vec<f64> = (0..150).map(|i| i as f64).collect();
    assert!((nontemporal_fraction(&part, &s3, 10.0, 15.0, 30.0) - 109.0 / 150.0).abs() < 1e-12);
}

#[test]
fn the_worlds_have_revisits_where_the_design_puts_them() {
    let cfg = SynthConfig::profile(Profile::Quick, 2);
    for (label, frac) in robotcar(&cfg.robotcar, cfg.seed) {
        if label.ends_with("/test") {
            // 1.5 laps: frames of the last third revisit the first third and vice versa (2/3 of
            // the frames, give or take the seams), plus the loop closure.
            assert!(frac > 0.5, "{label}: {frac}");
        } else {
            // One lap: only the frames near the start/end closure revisit each other.
            assert!(frac < 0.2, "{label}: {frac}");
        }
    }
    let n = nordland(&cfg.nordland, cfg.seed);
    assert_eq!(n[0], ("sync/all".to_string(), 1.0));
    assert!(
        n[1..].iter().all(|(_, f)| *f == 0.0),
        "a railway line has no geometric revisits: {n:?}"
    );
    for (label, frac) in tartanair(&cfg.tartanair, cfg.seed) {
        // The Hard test trajectory starts on the Easy test trajectory's route.
        assert!(frac > 0.0, "{label}: {frac}");
    }
}

#[test]
fn night_and_winter_change_a_place_more_than_moving_to_another_place() {
    use viper_synth::camera::Intrinsics;
    use viper_synth::revisits::appearance_gap;
    use viper_synth::worlds::{nordland_look, robotcar_look};
    use viper_synth::writers::{nordland, robotcar};
    let cfg = SynthConfig::profile(Profile::Quick, 2);
    let k = Intrinsics::with_focal(24, 32, 24.0);
    let (lat, plans) = robotcar::scene(&cfg.robotcar, cfg.seed);
    let poses: Vec<_> = plans[3].poses.iter().step_by(3).copied().collect();
    let (same, other) = appearance_gap(
        &lat.world,
        &robotcar_look("sun"),
        &robotcar_look("night"),
        &poses,
        &k,
        10,
    );
    assert!(
        same > other,
        "sun→night at one place {same} vs another sunny place {other}"
    );
    let (rail, shots) = nordland::scene(&cfg.nordland, cfg.seed);
    let poses: Vec<_> = shots.iter().map(|s| s.poses[0]).collect();
    let (same, other) = appearance_gap(
        &rail.world,
        &nordland_look("summer"),
        &nordland_look("winter"),
        &poses,
        &k,
        10,
    );
    assert!(
        same > other,
        "summer→winter at one place {same} vs another summer place {other}"
    );
}
