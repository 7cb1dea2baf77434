//! Exact geometry: depth is the true z-depth of what each pixel shows, and back-projecting it
//! through the written NED pose (AirLoop's extrinsic convention) lands on the surface it shows.

use viper_synth::camera::{Intrinsics, Pose};
use viper_synth::look::Look;
use viper_synth::render::{render, SKY_DEPTH};
use viper_synth::texture::Facade;
use viper_synth::world::{Ground, World};
use viper_synth::writers::tartanair;
use viper_synth::{Profile, SynthConfig};

/// 20 × 40 cells of 1 m; a 6 m high wall filling row 15 (n ∈ [15, 16)).
fn wall_world() -> World {
    let mut w = World::new(20, 40, 1.0, Ground::Concrete, 1);
    w.facades.push(Facade::plain([0.5; 3]));
    let b = w.add_block(6.0, 0);
    for j in 0..40 {
        w.set_solid(15, j, b);
    }
    w
}

#[test]
fn wall_at_known_distance_gives_exact_depth_and_ground_follows_the_plane() {
    let world = wall_world();
    let k = Intrinsics::with_focal(48, 64, 32.0); // 90° horizontal FoV, cx = 32, cy = 24
                                                  // Camera at n = 5, 1.5 m high, facing north: the wall face (n = 15) is 10 m ahead.
    let pose = Pose {
        n: 5.0,
        e: 20.0,
        height: 1.5,
        yaw: 0.0,
    };
    let f = render(&world, &Look::sun(), &k, &pose, 0);
    for c in 0..64 {
        // Row 24 looks horizontally: it meets the wall at height 1.5 < 6 → z = 10 exactly, in
        // every column (z-depth, not ray length).
        assert_eq!(f.depth[24 * 64 + c], 10.0, "column {c}");
        // Row r meets the wall at height 1.5 − (r − 24)·10/32; the wall is hit iff that is in
        // [0, 6]: rows 24 − 14.4 … 24 + 4.8, i.e. rows 10..=28. Rows below see the ground at
        // z = 1.5·32/(r − 24); rows above see the sky.
        for r in 0..48 {
            let z = f.depth[r * 64 + c];
            let hgt = 1.5 - (r as f32 - 24.0) * 10.0 / 32.0;
            if (0.0..=6.0).contains(&hgt) {
                assert_eq!(z, 10.0, "wall at ({r},{c})");
            } else if hgt < 0.0 {
                assert!(
                    (z - 1.5 * 32.0 / (r as f32 - 24.0)).abs() < 1e-5,
                    "ground at ({r},{c}): {z}"
                );
            } else {
                assert_eq!(z, SKY_DEPTH, "sky at ({r},{c})");
            }
        }
    }
    // Turning 90° right (east) the ray leaves the grid: no wall, ground and sky only.
    let f = render(
        &world,
        &Look::sun(),
        &k,
        &Pose {
            yaw: std::f64::consts::FRAC_PI_2,
            ..pose
        },
        0,
    );
    assert_eq!(f.depth[24 * 64 + 32], SKY_DEPTH);
}

/// AirLoop's extrinsic from a TartanAir pose line: R_wc from (qx, qy, qz, qw); world→optical =
/// P·R_wcᵀ·(X − t) with P = [[0,1,0],[0,0,1],[1,0,0]]. Returns the world point of pixel (u, v)
/// at z-depth d (K: fx, fy, cx, cy).
fn back_project(line: [f64; 7], k: &Intrinsics, u: f64, v: f64, d: f64) -> [f64; 3] {
    let [tx, ty, tz, x, y, z, w] = line;
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    // Optical point (right, down, forward) → body NED (forward, right, down) = Pᵀ·p.
    let p = [
        d * (u - k.cx as f64) / k.fx as f64,
        d * (v - k.cy as f64) / k.fy as f64,
        d,
    ];
    let body = [p[2], p[0], p[1]];
    let mut out = [tx, ty, tz];
    for (i, o) in out.iter_mut().enumerate() {
        *o += r[i][0] * body[0] + r[i][1] * body[1] + r[i][2] * body[2];
    }
    out
}

#[test]
fn written_pose_and_depth_back_project_onto_the_wall() {
    let world = wall_world();
    let k = Intrinsics::with_focal(48, 64, 32.0);
    // Facing north-east-ish (yaw 20°), 4 m from the wall.
    let pose = Pose {
        n: 11.0,
        e: 18.0,
        height: 1.2,
        yaw: 20f64.to_radians(),
    };
    let f = render(&world, &Look::sun(), &k, &pose, 0);
    let text = tartanair::pose_file(&[pose]);
    let line: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let line: [f64; 7] = line.try_into().unwrap();
    let mut wall = 0;
    for r in 0..48 {
        for c in 0..64 {
            let d = f.depth[r * 64 + c] as f64;
            if d >= SKY_DEPTH as f64 {
                continue;
            }
            let x = back_project(line, &k, c as f64, r as f64, d);
            let up = -x[2];
            if (x[0] - 15.0).abs() < 1e-3 {
                wall += 1;
                assert!(
                    (0.0..=6.0 + 1e-4).contains(&up),
                    "on the wall face: height {up}"
                );
            } else {
                assert!(
                    up.abs() < 1e-4,
                    "otherwise on the ground: {x:?} at ({r},{c})"
                );
                assert!(x[0] < 15.0);
            }
        }
    }
    assert!(
        wall > 500,
        "the wall fills a good part of the view ({wall} px)"
    );
}

#[test]
fn tartanair_world_pixels_land_on_walls_or_ground() {
    // Every non-sky pixel of a real synthetic world (without billboards) back-projects onto a
    // wall face (on a grid line next to a solid cell, below its top) or onto the ground/ceiling.
    let cfg = SynthConfig::profile(Profile::Quick, 5);
    let k = tartanair::intrinsics(&cfg.tartanair);
    for scene in tartanair::scenes(&cfg.tartanair, cfg.seed) {
        let mut world = scene.lattice.world.clone();
        world.sprites.clear();
        let pose = scene.tracks[1].poses[3];
        let f = render(&world, &scene.look, &k, &pose, 0);
        let line: Vec<f64> = tartanair::pose_file(&[pose])
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        let line: [f64; 7] = line.try_into().unwrap();
        let ceiling = world.ceiling.unwrap_or(f32::INFINITY) as f64;
        for r in 0..k.height {
            for c in 0..k.width {
                let d = f.depth[r * k.width + c] as f64;
                if d >= SKY_DEPTH as f64 {
                    continue;
                }
                let x = back_project(line, &k, c as f64, r as f64, d);
                let up = -x[2];
                let flat = up.abs() < 1e-3 * d.max(1.0) || (up - ceiling).abs() < 1e-3 * d.max(1.0);
                let cell = world.cell as f64;
                let on_line =
                    |v: f64| (v / cell - (v / cell).round()).abs() * cell < 2e-3 * d.max(1.0);
                let near_solid = [(-0.01, 0.0), (0.01, 0.0), (0.0, -0.01), (0.0, 0.01)]
                    .iter()
                    .any(|(dn, de)| !world.is_free((x[0] + dn) as f32, (x[1] + de) as f32));
                assert!(
                    flat || ((on_line(x[0]) || on_line(x[1])) && near_solid),
                    "{}: pixel ({r},{c}) at {x:?}",
                    scene.name
                );
            }
        }
    }
}
