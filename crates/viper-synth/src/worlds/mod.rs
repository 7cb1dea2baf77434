//! The benchmark worlds: the RobotCar-like city, the Nordland-like railway and the five
//! TartanAir-like worlds, each with its layout, look and trajectories.

pub mod lattice;
pub mod rail;

use rand::seq::IndexedRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::look::{Look, Season};
use crate::texture::Pattern;
use crate::world::Ground;
use lattice::{Landmark, Lattice, LatticeSpec};

/// The five TartanAir-like worlds, in the paper's training order.
pub const TARTANAIR_WORLDS: [&str; 5] = [
    "carwelding",
    "neighborhood",
    "office2",
    "abandonedfactory_night",
    "westerndesert",
];

/// The RobotCar-like city: 4 × 4 blocks of 27 m, 12 m streets with pavements, shops, trees,
/// signs, lamps, and a ring of towers as the skyline. Some facades repeat (hard negatives).
pub fn city_spec() -> LatticeSpec {
    LatticeSpec {
        cell: 3.0,
        blocks: [4, 4],
        block_cells: 9,
        street_cells: 4,
        margin_cells: 3,
        boundary: (
            Pattern::Panels,
            [30.0, 75.0],
            [0.45, 0.5, 0.58],
            [0.3, 0.33, 0.4],
        ),
        height: [7.0, 24.0],
        lot_cuts: 2,
        setback: 0,
        empty_lot: 0.08,
        repeat: 0.18,
        patterns: vec![
            Pattern::Bricks,
            Pattern::Plaster,
            Pattern::Stripes,
            Pattern::Panels,
            Pattern::VStripes,
            Pattern::Tiles,
        ],
        palettes: vec![
            ([0.55, 0.22, 0.16], [0.35, 0.14, 0.1]),
            ([0.82, 0.75, 0.6], [0.6, 0.55, 0.45]),
            ([0.9, 0.9, 0.88], [0.7, 0.7, 0.7]),
            ([0.45, 0.45, 0.47], [0.3, 0.3, 0.32]),
            ([0.88, 0.8, 0.45], [0.7, 0.55, 0.3]),
            ([0.35, 0.25, 0.18], [0.6, 0.45, 0.3]),
            ([0.45, 0.55, 0.68], [0.25, 0.3, 0.4]),
            ([0.6, 0.75, 0.6], [0.85, 0.85, 0.8]),
        ],
        windows: (0.85, 3.2),
        band: 0.4,
        hazard: 0.0,
        street: Ground::Road,
        kerb: Some(Ground::Sidewalk),
        lot_ground: Ground::Grass,
        ceiling: None,
        landmarks: (
            4.0,
            vec![
                Landmark::Tree,
                Landmark::Tree,
                Landmark::Tree,
                Landmark::Sign,
                Landmark::Sign,
                Landmark::Pole,
            ],
        ),
        lamp_spacing: Some(22.0),
    }
}

/// Layout, look and camera height of a TartanAir-like world.
pub fn tartanair_world(name: &str) -> Option<(LatticeSpec, Look, f64)> {
    let city = city_spec();
    Some(match name {
        "carwelding" => (
            LatticeSpec {
                cell: 1.5,
                blocks: [3, 3],
                block_cells: 4,
                street_cells: 4,
                margin_cells: 1,
                boundary: (
                    Pattern::Corrugated,
                    [9.0, 9.0],
                    [0.4, 0.45, 0.5],
                    [0.45, 0.3, 0.2],
                ),
                height: [2.8, 5.5],
                lot_cuts: 1,
                empty_lot: 0.1,
                repeat: 0.3,
                patterns: vec![Pattern::Panels, Pattern::Corrugated, Pattern::Tiles],
                palettes: vec![
                    ([0.85, 0.45, 0.1], [0.3, 0.2, 0.1]),
                    ([0.15, 0.3, 0.6], [0.1, 0.1, 0.15]),
                    ([0.8, 0.7, 0.1], [0.3, 0.3, 0.3]),
                    ([0.5, 0.5, 0.5], [0.3, 0.3, 0.35]),
                ],
                windows: (0.0, 3.0),
                band: 0.25,
                hazard: 0.6,
                street: Ground::Concrete,
                kerb: None,
                lot_ground: Ground::Concrete,
                ceiling: Some(9.0),
                landmarks: (
                    8.0,
                    vec![Landmark::Barrel, Landmark::Sign, Landmark::Barrel],
                ),
                lamp_spacing: None,
                ..city
            },
            Look {
                sun_azimuth: None,
                ambient: [0.75, 0.62, 0.5],
                clouds: 0.0,
                fog_distance: 55.0,
                fog_colour: [0.55, 0.45, 0.35],
                noise: 0.02,
                saturation: 1.1,
                tint: [1.05, 0.95, 0.85],
                ..Look::sun()
            },
            1.8,
        ),
        "neighborhood" => (
            LatticeSpec {
                cell: 2.5,
                blocks: [2, 3],
                block_cells: 10,
                street_cells: 4,
                margin_cells: 10,
                boundary: (
                    Pattern::Mountain,
                    [25.0, 60.0],
                    [0.45, 0.45, 0.42],
                    [0.3, 0.3, 0.28],
                ),
                height: [5.0, 9.0],
                lot_cuts: 2,
                setback: 1,
                empty_lot: 0.15,
                repeat: 0.25,
                patterns: vec![Pattern::Planks, Pattern::Plaster, Pattern::Bricks],
                palettes: vec![
                    ([0.6, 0.72, 0.85], [0.5, 0.6, 0.7]),
                    ([0.9, 0.85, 0.7], [0.8, 0.75, 0.6]),
                    ([0.92, 0.85, 0.5], [0.8, 0.7, 0.4]),
                    ([0.93, 0.93, 0.9], [0.8, 0.8, 0.78]),
                    ([0.6, 0.7, 0.55], [0.5, 0.58, 0.45]),
                    ([0.85, 0.55, 0.45], [0.7, 0.45, 0.35]),
                ],
                windows: (0.9, 2.8),
                band: 0.0,
                landmarks: (
                    6.0,
                    vec![
                        Landmark::Tree,
                        Landmark::Tree,
                        Landmark::Tree,
                        Landmark::Tree,
                        Landmark::Sign,
                        Landmark::Pole,
                    ],
                ),
                lamp_spacing: Some(30.0),
                ..city
            },
            Look {
                fog_distance: 400.0,
                fog_colour: [0.8, 0.85, 0.92],
                sun_azimuth: Some(0.9),
                ..Look::sun()
            },
            1.7,
        ),
        "office2" => (
            LatticeSpec {
                cell: 1.0,
                blocks: [3, 3],
                block_cells: 6,
                street_cells: 3,
                margin_cells: 1,
                boundary: (
                    Pattern::Plaster,
                    [3.0, 3.0],
                    [0.85, 0.85, 0.82],
                    [0.75, 0.75, 0.72],
                ),
                height: [3.0, 3.0],
                lot_cuts: 1,
                empty_lot: 0.0,
                repeat: 0.3,
                patterns: vec![
                    Pattern::Plaster,
                    Pattern::Tiles,
                    Pattern::VStripes,
                    Pattern::Panels,
                ],
                palettes: vec![
                    ([0.92, 0.92, 0.9], [0.8, 0.8, 0.78]),
                    ([0.85, 0.78, 0.65], [0.7, 0.62, 0.5]),
                    ([0.7, 0.72, 0.75], [0.55, 0.57, 0.6]),
                    ([0.6, 0.7, 0.85], [0.85, 0.88, 0.92]),
                    ([0.55, 0.4, 0.25], [0.4, 0.28, 0.18]),
                ],
                windows: (0.5, 3.0),
                band: 0.3,
                hazard: 0.0,
                street: Ground::Carpet,
                kerb: None,
                lot_ground: Ground::Carpet,
                ceiling: Some(3.0),
                landmarks: (10.0, vec![Landmark::Plant, Landmark::Sign, Landmark::Plant]),
                lamp_spacing: None,
                ..city
            },
            Look {
                sun_azimuth: None,
                ambient: [0.95, 0.95, 1.0],
                clouds: 0.0,
                noise: 0.01,
                saturation: 0.9,
                tint: [0.95, 1.0, 1.05],
                ..Look::sun()
            },
            1.4,
        ),
        "abandonedfactory_night" => (
            LatticeSpec {
                cell: 3.0,
                blocks: [3, 3],
                block_cells: 8,
                street_cells: 5,
                margin_cells: 3,
                boundary: (
                    Pattern::Corrugated,
                    [15.0, 30.0],
                    [0.3, 0.3, 0.32],
                    [0.4, 0.22, 0.12],
                ),
                height: [8.0, 18.0],
                lot_cuts: 1,
                empty_lot: 0.15,
                repeat: 0.3,
                patterns: vec![
                    Pattern::Bricks,
                    Pattern::Corrugated,
                    Pattern::Panels,
                    Pattern::Plaster,
                ],
                palettes: vec![
                    ([0.45, 0.18, 0.12], [0.3, 0.12, 0.08]),
                    ([0.5, 0.3, 0.15], [0.35, 0.2, 0.1]),
                    ([0.5, 0.5, 0.48], [0.35, 0.35, 0.33]),
                    ([0.35, 0.45, 0.35], [0.25, 0.3, 0.25]),
                ],
                windows: (0.8, 4.0),
                band: 0.05,
                hazard: 0.2,
                street: Ground::Concrete,
                kerb: None,
                lot_ground: Ground::Ballast,
                landmarks: (
                    5.0,
                    vec![
                        Landmark::Barrel,
                        Landmark::Pole,
                        Landmark::Sign,
                        Landmark::Tree,
                    ],
                ),
                lamp_spacing: Some(35.0),
                ..city
            },
            Look {
                headlight: 0.0,
                ambient: [0.09, 0.09, 0.13],
                window_light: 0.08,
                lamp_light: 1.3,
                noise: 0.06,
                fog_distance: 90.0,
                fog_colour: [0.04, 0.05, 0.08],
                ..Look::night()
            },
            1.8,
        ),
        "westerndesert" => (
            LatticeSpec {
                cell: 3.0,
                blocks: [3, 3],
                block_cells: 6,
                street_cells: 8,
                margin_cells: 4,
                boundary: (
                    Pattern::Rock,
                    [30.0, 90.0],
                    [0.7, 0.38, 0.2],
                    [0.55, 0.3, 0.18],
                ),
                height: [4.5, 8.0],
                lot_cuts: 1,
                empty_lot: 0.45,
                repeat: 0.2,
                patterns: vec![Pattern::Planks, Pattern::Plaster],
                palettes: vec![
                    ([0.45, 0.32, 0.2], [0.35, 0.25, 0.15]),
                    ([0.6, 0.25, 0.18], [0.45, 0.2, 0.15]),
                    ([0.82, 0.72, 0.55], [0.7, 0.6, 0.45]),
                    ([0.9, 0.88, 0.82], [0.75, 0.72, 0.65]),
                ],
                windows: (0.6, 3.0),
                band: 0.35,
                street: Ground::Sand,
                kerb: None,
                lot_ground: Ground::Sand,
                landmarks: (
                    5.0,
                    vec![
                        Landmark::Cactus,
                        Landmark::Cactus,
                        Landmark::Cactus,
                        Landmark::Pole,
                        Landmark::Barrel,
                        Landmark::Sign,
                    ],
                ),
                lamp_spacing: None,
                ..city
            },
            Look {
                sky_zenith: [0.3, 0.5, 0.85],
                sky_horizon: [0.85, 0.82, 0.75],
                sun_strength: 0.9,
                sun_azimuth: Some(3.6),
                fog_distance: 300.0,
                fog_colour: [0.85, 0.75, 0.6],
                tint: [1.1, 1.0, 0.85],
                ..Look::sun()
            },
            2.0,
        ),
        _ => return None,
    })
}

/// The looks of the RobotCar-like environments by weather tag.
pub fn robotcar_look(env: &str) -> Look {
    match env {
        "night" => Look::night(),
        "overcast" => Look::overcast(),
        _ => Look::sun(),
    }
}

/// The look of a Nordland-like season.
pub fn nordland_look(season: &str) -> Look {
    Look::season(match season {
        "spring" => Season::Spring,
        "fall" => Season::Fall,
        "winter" => Season::Winter,
        _ => Season::Summer,
    })
}

/// A closed loop of intersections around a "histogram" of blocks (columns of random heights
/// standing on one row), with about `edges` street segments: a simple loop with several turns,
/// driven the same way round every time.
pub fn city_loop(lat: &Lattice, edges: usize, rng: &mut ChaCha8Rng) -> Vec<[f64; 2]> {
    let (na, nb) = (lat.nodes[0] - 1, lat.nodes[1] - 1);
    let mut best: Option<(usize, Vec<(usize, usize)>)> = None;
    for _ in 0..200 {
        let m = rng.random_range(1..=nb);
        let b0 = rng.random_range(0..=nb - m);
        let heights: Vec<usize> = (0..m).map(|_| rng.random_range(1..=na)).collect();
        let mut nodes = vec![(0usize, b0), (0, b0 + m)];
        for c in (0..m).rev() {
            nodes.push((heights[c], b0 + c + 1));
            nodes.push((heights[c], b0 + c));
        }
        nodes.dedup();
        let len = nodes
            .windows(2)
            .map(|w| w[0].0.abs_diff(w[1].0) + w[0].1.abs_diff(w[1].1))
            .sum::<usize>()
            + heights[0];
        let score = len.abs_diff(edges);
        if best.as_ref().is_none_or(|(s, _)| score < *s) {
            best = Some((score, nodes));
        }
    }
    let nodes = best.map(|b| b.1).unwrap_or_default();
    nodes.iter().map(|&(a, b)| lat.node(a, b)).collect()
}

/// A random walk over intersections without U-turns, at least `length` metres long, that
/// starts with the intersections `prefix` (if any; e.g. part of another trajectory's walk, so
/// that the two trajectories share streets driven the same way).
pub fn random_walk(
    lat: &Lattice,
    length: f64,
    prefix: Option<&[(usize, usize)]>,
    rng: &mut ChaCha8Rng,
) -> Vec<(usize, usize)> {
    let mut nodes = match prefix {
        Some(p) if !p.is_empty() => p.to_vec(),
        _ => vec![(
            rng.random_range(0..lat.nodes[0]),
            rng.random_range(0..lat.nodes[1]),
        )],
    };
    let mut walked = (nodes.len() - 1) as f64 * lat.period();
    while walked < length + lat.period() {
        let cur = nodes[nodes.len() - 1];
        let prev = (nodes.len() >= 2).then(|| nodes[nodes.len() - 2]);
        let options: Vec<(usize, usize)> = lat
            .neighbours(cur.0, cur.1)
            .into_iter()
            .filter(|n| Some(*n) != prev)
            .collect();
        nodes.push(*options.choose(rng).unwrap_or(&cur));
        walked += lat.period();
    }
    nodes
}
