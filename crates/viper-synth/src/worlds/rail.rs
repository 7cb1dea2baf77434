//! The Nordland-like world: a railway running north through countryside between mountain
//! ranges, past villages of wooden houses (some identical: hard negatives), stations with name
//! boards, forests, fields, lakes, catenary poles and signs.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::noise::{fbm, hsv};
use crate::path::Path;
use crate::sprite::{Sprite, SpriteKind};
use crate::texture::{Facade, Pattern, Windows};
use crate::world::{Ground, World};
use crate::worlds::lattice::{make_sprite, Landmark};

const CELL: f32 = 4.0;
const HALF_WIDTH: f32 = 130.0;
const AMPLITUDE: f32 = 22.0;
const WAVELENGTH: f32 = 950.0;

/// A railway world and its track.
pub struct Railway {
    /// The world.
    pub world: World,
    /// The track centre line from south to north.
    pub track: Path,
}

/// Builds a railway of `length` metres (plus run-in at both ends).
pub fn build(length: f64, rng: &mut ChaCha8Rng) -> Railway {
    let total = length as f32 + 120.0;
    let rows = (total / CELL).ceil() as usize + 4;
    let cols = (2.0 * HALF_WIDTH / CELL).ceil() as usize + 4;
    let mut world = World::new(rows, cols, CELL, Ground::Grass, rng.random());
    let e0 = 0.5 * cols as f32 * CELL;
    world.track = Some([e0, AMPLITUDE, WAVELENGTH]);
    let track_e = |n: f32| e0 + AMPLITUDE * (std::f32::consts::TAU * n / WAVELENGTH).sin();
    // Fields and lakes, then ballast along the track.
    for _ in 0..(total / 120.0) as usize {
        let (n, e, r) = (
            rng.random_range(0.0..total),
            rng.random_range(8.0..2.0 * HALF_WIDTH),
            rng.random_range(12.0..35.0),
        );
        let g = if rng.random::<f32>() < 0.3 {
            Ground::Water
        } else {
            Ground::Field
        };
        let (ri, rj) = ((r / CELL) as i64, (r * 1.6 / CELL) as i64);
        let (ci, cj) = ((n / CELL) as i64, (e / CELL) as i64);
        for i in ci - ri..=ci + ri {
            for j in cj - rj..=cj + rj {
                let (di, dj) = (
                    (i - ci) as f32 / ri.max(1) as f32,
                    (j - cj) as f32 / rj.max(1) as f32,
                );
                let (cn, ce) = ((i as f32 + 0.5) * CELL, (j as f32 + 0.5) * CELL);
                if i >= 0
                    && j >= 0
                    && (g == Ground::Field || di * di + dj * dj < 1.0)
                    && (ce - track_e(cn)).abs() > 14.0
                {
                    world.set_ground(i as usize, j as usize, g);
                }
            }
        }
    }
    for i in 0..rows {
        let n = (i as f32 + 0.5) * CELL;
        let te = track_e(n);
        for j in 0..cols {
            if ((j as f32 + 0.5) * CELL - te).abs() < 5.0 {
                world.set_ground(i, j, Ground::Ballast);
            }
        }
    }
    // Mountains on both sides and at both ends.
    world.facades.push(Facade {
        pattern: Pattern::Mountain,
        accent: [0.3, 0.28, 0.26],
        ..Facade::plain([0.45, 0.43, 0.42])
    });
    world.facades[0].seed = rng.random();
    let phase: f32 = rng.random_range(0.0..100.0);
    for i in 0..rows {
        for (k, j) in [0, 1, cols - 2, cols - 1].into_iter().enumerate() {
            let x = fbm(i as f32 * 0.05 + phase + 50.0 * (k / 2) as f32, 0.3, 21);
            let b = world.add_block(25.0 + 95.0 * x * x, 0);
            world.set_solid(i, j, b);
        }
    }
    for j in 0..cols {
        for i in [0, 1, rows - 2, rows - 1] {
            let b = world.add_block(60.0, 0);
            world.set_solid(i, j, b);
        }
    }
    add_villages(&mut world, total, &track_e, rng);
    add_vegetation_and_poles(&mut world, total, &track_e, rng);
    world.bake_lamps();
    let mut pts = Vec::new();
    let mut n = 60.0f32;
    while n <= 60.0 + length as f32 + 1.0 {
        pts.push([n as f64, track_e(n) as f64]);
        n += 1.0;
    }
    Railway {
        world,
        track: Path::from_points(pts),
    }
}

fn house_facade(rng: &mut ChaCha8Rng, station: bool) -> Facade {
    let palettes = [
        [0.55, 0.12, 0.1],
        [0.8, 0.6, 0.2],
        [0.9, 0.9, 0.88],
        [0.5, 0.58, 0.65],
        [0.2, 0.35, 0.25],
        [0.75, 0.7, 0.55],
    ];
    let base = palettes[rng.random_range(0..palettes.len())];
    Facade {
        pattern: if rng.random::<f32>() < 0.75 {
            Pattern::Planks
        } else {
            Pattern::Plaster
        },
        base,
        accent: [base[0] * 0.8, base[1] * 0.8, base[2] * 0.8],
        scale: rng.random_range(0.9..1.2),
        windows: Some(Windows {
            spacing: rng.random_range(2.2..3.5),
            width: rng.random_range(0.8..1.3),
            height: rng.random_range(1.0..1.5),
            floor: 2.7,
            frame: [0.92, 0.92, 0.9],
            glass: hsv(0.6, 0.3, 0.2),
        }),
        band: station.then(|| (3.0, 3.9, hsv(rng.random(), 0.8, 0.6))),
        hazard: None,
        seed: rng.random(),
    }
}

fn add_villages(world: &mut World, total: f32, track_e: &dyn Fn(f32) -> f32, rng: &mut ChaCha8Rng) {
    let mut n = rng.random_range(40.0..120.0);
    let mut facades: Vec<usize> = Vec::new();
    let mut since_station = 0;
    while n < total - 20.0 {
        since_station += 1;
        let station = since_station >= 3 && rng.random::<f32>() < 0.5;
        let houses = if station { 1 } else { rng.random_range(2..7) };
        for h in 0..houses {
            let hn = n + rng.random_range(-40.0..40.0);
            let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
            let dist = if station {
                10.0
            } else {
                rng.random_range(12.0..45.0)
            };
            let he = track_e(hn) + side * dist;
            let facade = if !facades.is_empty() && rng.random::<f32>() < 0.25 && !station {
                facades[rng.random_range(0..facades.len())]
            } else {
                world.facades.push(house_facade(rng, station));
                world.facades.len() - 1
            };
            facades.push(facade);
            let height = if station {
                7.5
            } else {
                rng.random_range(4.5..8.0)
            };
            let blk = world.add_block(height, facade);
            let (si, sj) = (
                if station { 5 } else { rng.random_range(2..4) },
                rng.random_range(2..4),
            );
            let (i0, j0) = (
                (hn / CELL) as i64,
                (he / CELL) as i64 - if side < 0.0 { sj as i64 } else { 0 },
            );
            for i in i0..i0 + si {
                for j in j0..j0 + sj as i64 {
                    if i >= 2 && j >= 2 {
                        world.set_solid(i as usize, j as usize, blk);
                    }
                }
            }
            if station && h == 0 {
                since_station = 0;
                let sprite = make_sprite(Landmark::Sign, hn - 4.0, track_e(hn) + side * 6.0, rng);
                world.sprites.push(sprite);
            }
        }
        n += rng.random_range(90.0..200.0);
    }
}

fn add_vegetation_and_poles(
    world: &mut World,
    total: f32,
    track_e: &dyn Fn(f32) -> f32,
    rng: &mut ChaCha8Rng,
) {
    // Forest clusters: mostly conifers, some birches.
    let mut n = 0.0;
    while n < total {
        n += rng.random_range(12.0..35.0);
        let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let (cn, ce) = (n, track_e(n) + side * rng.random_range(10.0..60.0));
        for _ in 0..rng.random_range(8..36) {
            let (tn, te) = (
                cn + rng.random_range(-25.0..25.0),
                ce + rng.random_range(-20.0..20.0),
            );
            if (te - track_e(tn)).abs() < 8.0 || !world.is_free(tn, te) {
                continue;
            }
            let kind = if rng.random::<f32>() < 0.65 {
                Landmark::Conifer
            } else {
                Landmark::Tree
            };
            world.sprites.push(make_sprite(kind, tn, te, rng));
        }
    }
    // Catenary poles every 45 m on the left, signs now and then on the right.
    let mut n = 5.0;
    while n < total {
        world.sprites.push(Sprite {
            n,
            e: track_e(n) - 3.5,
            kind: SpriteKind::Pole { height: 7.0 },
            colour: [0.3; 3],
            accent: [0.3; 3],
            seed: rng.random(),
        });
        if rng.random::<f32>() < 0.25 {
            let s = make_sprite(Landmark::Sign, n + 10.0, track_e(n + 10.0) + 3.2, rng);
            world.sprites.push(s);
        }
        n += 45.0;
    }
}
