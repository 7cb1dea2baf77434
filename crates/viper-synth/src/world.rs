//! The 2.5-D world: a grid of cells that are either empty (with a ground material) or part of a
//! building block (a vertical prism with a height and a facade), plus billboard sprites.
//!
//! World coordinates are metres in a local north-east frame: `n` (north, grid rows) and `e`
//! (east, grid columns), heights upwards from the ground plane at 0. Cell `(i, j)` covers
//! `n ∈ [i·cell, (i+1)·cell)`, `e ∈ [j·cell, (j+1)·cell)`.

use crate::sprite::Sprite;
use crate::texture::Facade;

/// Ground material of an empty cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ground {
    /// Asphalt with lane markings.
    Road,
    /// Paving slabs.
    Sidewalk,
    /// Lawn or meadow (season-dependent).
    Grass,
    /// Desert sand.
    Sand,
    /// Industrial concrete floor.
    Concrete,
    /// Office carpet.
    Carpet,
    /// Rail ballast (the Nordland track bed).
    Ballast,
    /// Open water (frozen in winter).
    Water,
    /// Ploughed field (season-dependent).
    Field,
}

/// A building block: every solid cell belongs to one.
#[derive(Clone, Debug)]
pub struct Block {
    /// Height of the prism in metres.
    pub height: f32,
    /// Index into [`World::facades`].
    pub facade: usize,
}

/// Which face of a cell a ray entered through (the outward normal of that face).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Normal {
    /// Face looking north (+n).
    North,
    /// Face looking south (−n).
    South,
    /// Face looking east (+e).
    East,
    /// Face looking west (−e).
    West,
}

impl Normal {
    /// The unit normal as (n, e).
    pub fn vector(self) -> [f32; 2] {
        match self {
            Normal::North => [1.0, 0.0],
            Normal::South => [-1.0, 0.0],
            Normal::East => [0.0, 1.0],
            Normal::West => [0.0, -1.0],
        }
    }
}

/// One wall surface met by a ray, nearer hits first.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Ray parameter: with the ray direction `forward + x·right` (unnormalised), this is exactly the
    /// z-depth of the hit along the camera's optical axis.
    pub t: f32,
    /// Index into [`World::blocks`].
    pub block: usize,
    /// Horizontal texture coordinate along the face (metres; the world coordinate along the face).
    pub u: f32,
    /// Face normal.
    pub normal: Normal,
    /// World position of the hit (n, e).
    pub at: [f32; 2],
}

/// A procedural world.
#[derive(Clone, Debug)]
pub struct World {
    /// Cell size in metres.
    pub cell: f32,
    /// Number of cell rows (along n).
    pub rows: usize,
    /// Number of cell columns (along e).
    pub cols: usize,
    cells: Vec<u32>,
    ground: Vec<Ground>,
    /// Building blocks.
    pub blocks: Vec<Block>,
    /// Facade styles (several blocks may share one: repeated facades are the hard negatives).
    pub facades: Vec<Facade>,
    /// Billboard landmarks.
    pub sprites: Vec<Sprite>,
    /// Ceiling height for indoor worlds (walls reach it; rows above see the ceiling).
    pub ceiling: Option<f32>,
    /// Lateral rail track `e = e0 + amp·sin(2π n / wavelength)`, drawn on ballast cells.
    pub track: Option<[f32; 3]>,
    /// Seed of all texture hashes.
    pub seed: u32,
    lamp_map: Vec<f32>,
}

impl World {
    /// An empty world of `rows × cols` cells of `cell` metres, all ground `ground`.
    pub fn new(rows: usize, cols: usize, cell: f32, ground: Ground, seed: u32) -> World {
        World {
            cell,
            rows,
            cols,
            cells: vec![0; rows * cols],
            ground: vec![ground; rows * cols],
            blocks: Vec::new(),
            facades: Vec::new(),
            sprites: Vec::new(),
            ceiling: None,
            track: None,
            seed,
            lamp_map: Vec::new(),
        }
    }

    /// Adds a block and returns its index.
    pub fn add_block(&mut self, height: f32, facade: usize) -> usize {
        self.blocks.push(Block { height, facade });
        self.blocks.len() - 1
    }

    /// Makes cell (i, j) part of `block` (ignored outside the grid).
    pub fn set_solid(&mut self, i: usize, j: usize, block: usize) {
        if i < self.rows && j < self.cols {
            self.cells[i * self.cols + j] = block as u32 + 1;
        }
    }

    /// Makes cell (i, j) empty with the given ground (ignored outside the grid).
    pub fn set_ground(&mut self, i: usize, j: usize, ground: Ground) {
        if i < self.rows && j < self.cols {
            self.cells[i * self.cols + j] = 0;
            self.ground[i * self.cols + j] = ground;
        }
    }

    /// The block at cell (i, j), if solid.
    pub fn block_at(&self, i: usize, j: usize) -> Option<usize> {
        let v = self.cells[i * self.cols + j];
        (v > 0).then(|| v as usize - 1)
    }

    /// The ground material under world point (n, e); outside the grid, that of the nearest cell.
    pub fn ground_at(&self, n: f32, e: f32) -> Ground {
        let i = ((n / self.cell).floor().max(0.0) as usize).min(self.rows - 1);
        let j = ((e / self.cell).floor().max(0.0) as usize).min(self.cols - 1);
        self.ground[i * self.cols + j]
    }

    /// Whether world point (n, e) lies in an empty cell inside the grid.
    pub fn is_free(&self, n: f32, e: f32) -> bool {
        if n < 0.0 || e < 0.0 {
            return false;
        }
        let (i, j) = ((n / self.cell) as usize, (e / self.cell) as usize);
        i < self.rows && j < self.cols && self.cells[i * self.cols + j] == 0
    }

    /// Precomputes the ground light of lamp sprites (call after placing sprites).
    pub fn bake_lamps(&mut self) {
        let mut map = vec![0.0f32; self.rows * self.cols];
        let reach = 10.0f32;
        for s in self.sprites.iter().filter(|s| s.is_lamp()) {
            let r = (reach / self.cell).ceil() as i64;
            let (ci, cj) = ((s.n / self.cell) as i64, (s.e / self.cell) as i64);
            for i in (ci - r).max(0)..=(ci + r).min(self.rows as i64 - 1) {
                for j in (cj - r).max(0)..=(cj + r).min(self.cols as i64 - 1) {
                    let dn = (i as f32 + 0.5) * self.cell - s.n;
                    let de = (j as f32 + 0.5) * self.cell - s.e;
                    let d2 = dn * dn + de * de;
                    map[i as usize * self.cols + j as usize] += 1.0 / (1.0 + d2 / 12.0);
                }
            }
        }
        self.lamp_map = map;
    }

    /// Light from street lamps on the ground at (n, e), bilinear over cell centres; 0 without lamps.
    pub fn lamp_light(&self, n: f32, e: f32) -> f32 {
        if self.lamp_map.is_empty() {
            return 0.0;
        }
        let x = (n / self.cell - 0.5).clamp(0.0, (self.rows - 1) as f32);
        let y = (e / self.cell - 0.5).clamp(0.0, (self.cols - 1) as f32);
        let (i, j) = (x as usize, y as usize);
        let (i1, j1) = ((i + 1).min(self.rows - 1), (j + 1).min(self.cols - 1));
        let (fx, fy) = (x - i as f32, y - j as f32);
        let m = |a: usize, b: usize| self.lamp_map[a * self.cols + b];
        let top = m(i, j) * (1.0 - fy) + m(i, j1) * fy;
        let bot = m(i1, j) * (1.0 - fy) + m(i1, j1) * fy;
        (top * (1.0 - fx) + bot * fx).min(1.5)
    }

    /// Casts a horizontal ray from `origin` (n, e) along `dir` (unnormalised; `t` is measured in
    /// units of `dir`) and appends the wall surfaces it meets to `hits`, nearer first. Only faces
    /// taller than every nearer face are kept (the lower ones hide nothing above them). Stops at
    /// `t_max`, at the grid border, or when a face reaches the ceiling.
    pub fn cast(&self, origin: [f32; 2], dir: [f32; 2], t_max: f32, hits: &mut Vec<Hit>) {
        hits.clear();
        let inv = self.cell.recip();
        let (mut i, mut j) = (
            (origin[0] * inv).floor() as i64,
            (origin[1] * inv).floor() as i64,
        );
        let step_i: i64 = if dir[0] >= 0.0 { 1 } else { -1 };
        let step_j: i64 = if dir[1] >= 0.0 { 1 } else { -1 };
        let next_boundary = |k: i64, step: i64| (k + i64::from(step > 0)) as f32 * self.cell;
        let (mut t_n, dt_n) = if dir[0] != 0.0 {
            (
                (next_boundary(i, step_i) - origin[0]) / dir[0],
                self.cell / dir[0].abs(),
            )
        } else {
            (f32::INFINITY, f32::INFINITY)
        };
        let (mut t_e, dt_e) = if dir[1] != 0.0 {
            (
                (next_boundary(j, step_j) - origin[1]) / dir[1],
                self.cell / dir[1].abs(),
            )
        } else {
            (f32::INFINITY, f32::INFINITY)
        };
        let mut top = 0.0f32;
        let ceiling = self.ceiling.unwrap_or(f32::INFINITY);
        loop {
            let (t, normal) = if t_n < t_e {
                i += step_i;
                let t = t_n;
                t_n += dt_n;
                (
                    t,
                    if step_i > 0 {
                        Normal::South
                    } else {
                        Normal::North
                    },
                )
            } else {
                j += step_j;
                let t = t_e;
                t_e += dt_e;
                (
                    t,
                    if step_j > 0 {
                        Normal::West
                    } else {
                        Normal::East
                    },
                )
            };
            if t > t_max || i < 0 || j < 0 || i >= self.rows as i64 || j >= self.cols as i64 {
                return;
            }
            if let Some(block) = self.block_at(i as usize, j as usize) {
                let height = self.blocks[block].height;
                if height > top {
                    top = height;
                    // Snap the crossed coordinate exactly onto the grid line.
                    let at = match normal {
                        Normal::South | Normal::North => {
                            let n = (i + i64::from(step_i < 0)) as f32 * self.cell;
                            [n, origin[1] + t * dir[1]]
                        }
                        Normal::West | Normal::East => {
                            let e = (j + i64::from(step_j < 0)) as f32 * self.cell;
                            [origin[0] + t * dir[0], e]
                        }
                    };
                    let u = match normal {
                        Normal::South | Normal::North => at[1],
                        Normal::West | Normal::East => at[0],
                    };
                    hits.push(Hit {
                        t,
                        block,
                        u,
                        normal,
                        at,
                    });
                    if height >= ceiling {
                        return;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::texture::Facade;

    fn wall_world() -> World {
        // 10 × 10 cells of 2 m; a wall of height 5 m along row 6 (n ∈ [12, 14)), columns 0..10.
        let mut w = World::new(10, 10, 2.0, Ground::Road, 1);
        w.facades.push(Facade::plain([0.5; 3]));
        let b = w.add_block(5.0, 0);
        for j in 0..10 {
            w.set_solid(6, j, b);
        }
        w
    }

    #[test]
    fn ray_hits_wall_at_known_distance() {
        let w = wall_world();
        let mut hits = Vec::new();
        // From n = 3 looking north (+n): the wall face is at n = 12, so t = 9 exactly.
        w.cast([3.0, 5.0], [1.0, 0.0], 100.0, &mut hits);
        assert_eq!(hits.len(), 1);
        assert_eq!(hits[0].t, 9.0);
        assert_eq!(hits[0].normal, Normal::South);
        assert_eq!(hits[0].at, [12.0, 5.0]);
        // Oblique ray dir = (1, 0.5): t = 9 still (t counts units of the n component), e = 5 + 4.5.
        w.cast([3.0, 5.0], [1.0, 0.5], 100.0, &mut hits);
        assert_eq!(hits[0].t, 9.0);
        assert!((hits[0].u - 9.5).abs() < 1e-5);
    }

    #[test]
    fn ray_away_from_wall_misses_and_taller_wall_behind_is_kept() {
        let mut w = wall_world();
        let mut hits = Vec::new();
        w.cast([3.0, 5.0], [-1.0, 0.0], 100.0, &mut hits);
        assert!(hits.is_empty());
        let tall = w.add_block(9.0, 0);
        w.set_solid(8, 4, tall); // n ∈ [16, 18), e ∈ [8, 10)
        w.cast([3.0, 5.0], [1.0, 0.0], 100.0, &mut hits);
        assert_eq!(hits.len(), 1, "column 4 is not on this ray");
        w.cast([3.0, 9.0], [1.0, 0.0], 100.0, &mut hits);
        assert_eq!(hits.len(), 2);
        assert_eq!((hits[0].t, hits[1].t), (9.0, 13.0));
    }
}
