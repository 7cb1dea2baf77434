//! Street-lattice worlds: blocks separated by streets (or corridors / aisles indoors), each block
//! split into lots that carry buildings with their own facade and height, landmarks along the
//! streets, and a tall boundary ring (mountains, mesas, towers or hall walls) as the skyline.
//!
//! Nodes of the lattice are street intersections; trajectories run along street centre lines
//! between them.

use rand::seq::IndexedRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::noise::{hsv, mix, Rgb};
use crate::sprite::{Sprite, SpriteKind};
use crate::texture::{Facade, Pattern, Windows};
use crate::world::{Ground, World};

/// Landmark types that can be scattered along streets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Landmark {
    /// Deciduous tree.
    Tree,
    /// Conifer.
    Conifer,
    /// Sign / billboard.
    Sign,
    /// Telegraph pole.
    Pole,
    /// Cactus.
    Cactus,
    /// Potted plant.
    Plant,
    /// Barrel.
    Barrel,
}

/// Everything that shapes a lattice world.
#[derive(Clone, Debug)]
pub struct LatticeSpec {
    /// Cell size, metres.
    pub cell: f32,
    /// Blocks along n and e.
    pub blocks: [usize; 2],
    /// Side of a block, cells.
    pub block_cells: usize,
    /// Street width, cells.
    pub street_cells: usize,
    /// Open ground between the outer streets and the boundary ring, cells.
    pub margin_cells: usize,
    /// Boundary ring: (pattern, height range, base colour, accent colour), thickness 2 cells.
    pub boundary: (Pattern, [f32; 2], Rgb, Rgb),
    /// Building height range, metres (keep above every camera height).
    pub height: [f32; 2],
    /// At most this many cuts per axis when a block is split into lots.
    pub lot_cuts: usize,
    /// Front yard depth between street and building, cells.
    pub setback: usize,
    /// Probability that a lot stays empty (a yard, plaza or park with trees).
    pub empty_lot: f32,
    /// Probability that a lot copies an earlier facade exactly (hard negatives).
    pub repeat: f32,
    /// Facade patterns to draw from.
    pub patterns: Vec<Pattern>,
    /// Palettes (base, accent) to draw from; each is jittered per building.
    pub palettes: Vec<(Rgb, Rgb)>,
    /// Probability of a window grid; storey height.
    pub windows: (f32, f32),
    /// Probability of a shop-sign band on the ground floor.
    pub band: f32,
    /// Probability of hazard stripes at the base.
    pub hazard: f32,
    /// Street ground; the first street cell row on each side is `kerb` (if any).
    pub street: Ground,
    /// Pavement at the street edges.
    pub kerb: Option<Ground>,
    /// Ground of lots (yards) and margins.
    pub lot_ground: Ground,
    /// Indoor ceiling height.
    pub ceiling: Option<f32>,
    /// Landmarks per 100 m of street edge, and the mix to draw from.
    pub landmarks: (f32, Vec<Landmark>),
    /// Street lamps every this many metres (on one side), if any.
    pub lamp_spacing: Option<f32>,
}

/// A generated lattice world and the coordinates of its intersections.
pub struct Lattice {
    /// The world.
    pub world: World,
    /// Number of intersections along n and e.
    pub nodes: [usize; 2],
    offset: f64,
    period: f64,
    street_half: f64,
}

impl Lattice {
    /// World position (n, e) of intersection (a, b).
    pub fn node(&self, a: usize, b: usize) -> [f64; 2] {
        let c = |k: usize| self.offset + k as f64 * self.period + self.street_half;
        [c(a), c(b)]
    }

    /// Distance between neighbouring intersections, metres.
    pub fn period(&self) -> f64 {
        self.period
    }

    /// Half the street width, metres.
    pub fn street_half(&self) -> f64 {
        self.street_half
    }

    /// The intersections adjacent to (a, b).
    pub fn neighbours(&self, a: usize, b: usize) -> Vec<(usize, usize)> {
        let mut v = Vec::with_capacity(4);
        if a > 0 {
            v.push((a - 1, b));
        }
        if b > 0 {
            v.push((a, b - 1));
        }
        if a + 1 < self.nodes[0] {
            v.push((a + 1, b));
        }
        if b + 1 < self.nodes[1] {
            v.push((a, b + 1));
        }
        v
    }
}

fn jitter(rng: &mut ChaCha8Rng, c: Rgb, amount: f32) -> Rgb {
    let mut out = c;
    for ch in &mut out {
        *ch = (*ch + rng.random_range(-amount..=amount)).clamp(0.02, 0.98);
    }
    out
}

/// A new facade drawn from the spec's patterns and palettes.
pub fn random_facade(spec: &LatticeSpec, rng: &mut ChaCha8Rng) -> Facade {
    let pattern = *spec.patterns.choose(rng).unwrap_or(&Pattern::Plaster);
    let (base, accent) = *spec.palettes.choose(rng).unwrap_or(&([0.6; 3], [0.4; 3]));
    let windows = (rng.random::<f32>() < spec.windows.0).then(|| {
        let spacing = rng.random_range(1.8..3.6);
        Windows {
            spacing,
            width: spacing * rng.random_range(0.35..0.7),
            height: spec.windows.1 * rng.random_range(0.35..0.6),
            floor: spec.windows.1,
            frame: jitter(rng, [0.85, 0.85, 0.82], 0.1),
            glass: hsv(
                rng.random_range(0.5..0.7),
                0.35,
                rng.random_range(0.15..0.35),
            ),
        }
    });
    let band = (rng.random::<f32>() < spec.band).then(|| {
        let b0 = rng.random_range(2.6..3.4);
        (
            b0,
            b0 + rng.random_range(0.6..1.1),
            hsv(rng.random(), 0.85, 0.8),
        )
    });
    let hazard = (rng.random::<f32>() < spec.hazard).then(|| rng.random_range(0.6..1.2));
    Facade {
        pattern,
        base: jitter(rng, base, 0.08),
        accent: jitter(rng, accent, 0.08),
        scale: rng.random_range(0.8..1.3),
        windows,
        band,
        hazard,
        seed: rng.random(),
    }
}

/// Builds a lattice world from `spec`.
pub fn build(spec: &LatticeSpec, rng: &mut ChaCha8Rng) -> Lattice {
    let (bc, sc) = (spec.block_cells, spec.street_cells);
    let period = bc + sc;
    let ring = 2;
    let off = ring + spec.margin_cells;
    let rows = 2 * off + spec.blocks[0] * period + sc;
    let cols = 2 * off + spec.blocks[1] * period + sc;
    let mut world = World::new(rows, cols, spec.cell, spec.lot_ground, rng.random());
    world.ceiling = spec.ceiling;
    // Streets along both axes; their outermost cell rows are pavement (except at crossings).
    let lane = |k: usize| ((k - off) % period < sc).then_some((k - off) % period);
    for i in off..rows - off {
        for j in off..cols - off {
            let (si, sj) = (lane(i), lane(j));
            let g = match (si, sj) {
                (None, None) => continue,
                (Some(l), None) | (None, Some(l)) if l == 0 || l == sc - 1 => {
                    spec.kerb.unwrap_or(spec.street)
                }
                _ => spec.street,
            };
            world.set_ground(i, j, g);
        }
    }
    // Boundary ring: tall blocks with smoothly varying heights.
    let bfac = world.facades.len();
    let (bp, bh, bbase, bacc) = spec.boundary;
    world.facades.push(Facade {
        pattern: bp,
        base: bbase,
        accent: bacc,
        ..Facade::plain(bbase)
    });
    world.facades[bfac].seed = rng.random();
    let phase: f32 = rng.random_range(0.0..100.0);
    let ring_block = |w: &mut World, i: usize, j: usize, t: f32| {
        let h = if spec.ceiling.is_some() {
            bh[1]
        } else {
            let x = crate::noise::fbm(t * 0.06 + phase, 0.5, 17);
            bh[0] + (bh[1] - bh[0]) * x
        };
        let b = w.add_block(h, bfac);
        w.set_solid(i, j, b);
    };
    for i in 0..rows {
        for r in 0..ring {
            ring_block(&mut world, i, r, i as f32);
            ring_block(&mut world, i, cols - 1 - r, 1000.0 + i as f32);
        }
    }
    for j in ring..cols - ring {
        for r in 0..ring {
            ring_block(&mut world, r, j, 2000.0 + j as f32);
            ring_block(&mut world, rows - 1 - r, j, 3000.0 + j as f32);
        }
    }
    // Blocks split into lots.
    let mut made: Vec<usize> = Vec::new();
    for bi in 0..spec.blocks[0] {
        for bj in 0..spec.blocks[1] {
            let (i0, j0) = (off + bi * period + sc, off + bj * period + sc);
            let cuts = |rng: &mut ChaCha8Rng| {
                let k = rng.random_range(1..=spec.lot_cuts.max(1));
                let mut c: Vec<usize> =
                    (0..k).map(|_| rng.random_range(2..bc.max(4) - 1)).collect();
                c.push(0);
                c.push(bc);
                c.sort_unstable();
                c.dedup();
                c
            };
            let (cn, ce) = (cuts(rng), cuts(rng));
            for a in 0..cn.len() - 1 {
                for b in 0..ce.len() - 1 {
                    if rng.random::<f32>() < spec.empty_lot {
                        scatter_trees(
                            &mut world,
                            rng,
                            spec,
                            [i0 + cn[a], j0 + ce[b]],
                            [cn[a + 1] - cn[a], ce[b + 1] - ce[b]],
                        );
                        continue;
                    }
                    let facade = if !made.is_empty() && rng.random::<f32>() < spec.repeat {
                        world.blocks[*made.choose(rng).unwrap_or(&0)].facade
                    } else {
                        world.facades.push(random_facade(spec, rng));
                        world.facades.len() - 1
                    };
                    let h = rng.random_range(spec.height[0]..=spec.height[1]);
                    let blk = world.add_block(h, facade);
                    made.push(blk);
                    let sb = spec.setback;
                    for i in i0 + cn[a]..i0 + cn[a + 1] {
                        for j in j0 + ce[b]..j0 + ce[b + 1] {
                            let yard = i < i0 + sb
                                || j < j0 + sb
                                || i >= i0 + bc - sb
                                || j >= j0 + bc - sb;
                            let gap =
                                sb > 0 && (i == i0 + cn[a] && a > 0 || j == j0 + ce[b] && b > 0);
                            if !(yard || gap) {
                                world.set_solid(i, j, blk);
                            }
                        }
                    }
                }
            }
        }
    }
    let lattice = Lattice {
        nodes: [spec.blocks[0] + 1, spec.blocks[1] + 1],
        offset: off as f64 * spec.cell as f64,
        period: period as f64 * spec.cell as f64,
        street_half: 0.5 * sc as f64 * spec.cell as f64,
        world,
    };
    place_landmarks(lattice, spec, rng)
}

fn scatter_trees(
    world: &mut World,
    rng: &mut ChaCha8Rng,
    spec: &LatticeSpec,
    at: [usize; 2],
    size: [usize; 2],
) {
    let c = spec.cell;
    let area = (size[0] * size[1]) as f32 * c * c;
    let count = (area / 40.0).round() as usize;
    let kinds: Vec<Landmark> = spec
        .landmarks
        .1
        .iter()
        .copied()
        .filter(|k| *k != Landmark::Sign)
        .collect();
    for _ in 0..count {
        let n = (at[0] as f32 + rng.random_range(0.2..size[0] as f32 - 0.2)) * c;
        let e = (at[1] as f32 + rng.random_range(0.2..size[1] as f32 - 0.2)) * c;
        if let Some(k) = kinds.choose(rng) {
            world.sprites.push(make_sprite(*k, n, e, rng));
        }
    }
}

/// A landmark of kind `k` at (n, e) with random size and colours.
pub fn make_sprite(k: Landmark, n: f32, e: f32, rng: &mut ChaCha8Rng) -> Sprite {
    let kind = match k {
        Landmark::Tree => SpriteKind::Tree {
            crown: rng.random_range(1.5..3.0),
            trunk: rng.random_range(1.5..3.0),
        },
        Landmark::Conifer => SpriteKind::Conifer {
            height: rng.random_range(6.0..14.0),
        },
        Landmark::Sign => {
            let big = rng.random::<f32>() < 0.4;
            SpriteKind::Sign {
                width: if big {
                    rng.random_range(3.0..5.0)
                } else {
                    rng.random_range(0.8..1.6)
                },
                height: if big {
                    rng.random_range(1.8..3.0)
                } else {
                    rng.random_range(0.6..1.2)
                },
                bottom: rng.random_range(1.6..3.2),
            }
        }
        Landmark::Pole => SpriteKind::Pole {
            height: rng.random_range(6.0..9.0),
        },
        Landmark::Cactus => SpriteKind::Cactus {
            height: rng.random_range(2.0..5.0),
        },
        Landmark::Plant => SpriteKind::Plant {
            height: rng.random_range(0.8..1.6),
        },
        Landmark::Barrel => SpriteKind::Barrel,
    };
    let colour = hsv(
        rng.random(),
        rng.random_range(0.6..0.95),
        rng.random_range(0.5..0.9),
    );
    let accent = mix(
        hsv(rng.random(), 0.9, 0.9),
        [1.0; 3],
        rng.random_range(0.0..0.5),
    );
    Sprite {
        n,
        e,
        kind,
        colour,
        accent,
        seed: rng.random(),
    }
}

fn place_landmarks(mut lat: Lattice, spec: &LatticeSpec, rng: &mut ChaCha8Rng) -> Lattice {
    let edge = lat.street_half - 0.6 * spec.cell as f64;
    let period = lat.period;
    let mut sprites = Vec::new();
    // Street edges: for every street segment between two intersections, both sides.
    for a in 0..lat.nodes[0] {
        for b in 0..lat.nodes[1] {
            for (da, db) in [(1usize, 0usize), (0, 1)] {
                if a + da >= lat.nodes[0] || b + db >= lat.nodes[1] {
                    continue;
                }
                let p = lat.node(a, b);
                let dir = [da as f64, db as f64];
                let side = [-dir[1], dir[0]];
                let seg = period - 2.0 * lat.street_half;
                let count = (seg * spec.landmarks.0 as f64 / 100.0).round() as usize;
                for sgn in [-1.0f64, 1.0] {
                    for _ in 0..count {
                        let along = lat.street_half + rng.random_range(0.0..seg);
                        let pos = [
                            p[0] + dir[0] * along + side[0] * edge * sgn,
                            p[1] + dir[1] * along + side[1] * edge * sgn,
                        ];
                        if let Some(k) = spec.landmarks.1.choose(rng) {
                            sprites.push(make_sprite(*k, pos[0] as f32, pos[1] as f32, rng));
                        }
                    }
                }
                if let Some(gap) = spec.lamp_spacing {
                    let mut along = lat.street_half + rng.random_range(0.0..gap as f64);
                    while along < period - lat.street_half {
                        let pos = [
                            p[0] + dir[0] * along + side[0] * edge,
                            p[1] + dir[1] * along + side[1] * edge,
                        ];
                        let height = 6.5;
                        sprites.push(Sprite {
                            n: pos[0] as f32,
                            e: pos[1] as f32,
                            kind: SpriteKind::Lamp { height },
                            colour: [0.3; 3],
                            accent: [0.3; 3],
                            seed: rng.random(),
                        });
                        along += gap as f64;
                    }
                }
            }
        }
    }
    lat.world.sprites.extend(sprites);
    lat.world.bake_lamps();
    lat
}
