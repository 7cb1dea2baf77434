//! Procedural materials: facades (bricks, plaster, stripes, panels, planks, corrugated metal, rock,
//! tiles, with windows, doors and shop signs), ground and ceiling. Every function is pure in its
//! world coordinates, so a place looks the same from every pose and under every camera.

use crate::look::{Look, Season};
use crate::noise::{fbm, hash2, hash_f, hsv, mix, value_noise, Rgb};
use crate::world::Ground;

/// Base pattern of a facade.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pattern {
    /// Running-bond bricks with mortar lines.
    Bricks,
    /// Smooth render with weathering stains.
    Plaster,
    /// Horizontal bands alternating base and accent.
    Stripes,
    /// Vertical stripes alternating base and accent.
    VStripes,
    /// Large cladding panels with seams.
    Panels,
    /// Horizontal wooden planks.
    Planks,
    /// Corrugated metal sheets.
    Corrugated,
    /// Bare layered rock (mesas).
    Rock,
    /// Mountain side: forest low, rock above, snow on top (season-dependent).
    Mountain,
    /// Square tiles.
    Tiles,
}

/// Windows laid out in floors and bays.
#[derive(Clone, Copy, Debug)]
pub struct Windows {
    /// Bay width (window spacing), metres.
    pub spacing: f32,
    /// Window width, metres.
    pub width: f32,
    /// Window height, metres.
    pub height: f32,
    /// Storey height, metres.
    pub floor: f32,
    /// Frame colour.
    pub frame: Rgb,
    /// Glass colour.
    pub glass: Rgb,
}

/// A facade style.
#[derive(Clone, Debug)]
pub struct Facade {
    /// Base pattern.
    pub pattern: Pattern,
    /// Main colour.
    pub base: Rgb,
    /// Second colour (stripes, brick variation, panel seams).
    pub accent: Rgb,
    /// Pattern scale multiplier.
    pub scale: f32,
    /// Window grid, if any.
    pub windows: Option<Windows>,
    /// Shop sign band `(bottom, top, colour)` with block letters, if any.
    pub band: Option<(f32, f32, Rgb)>,
    /// Hazard stripes (yellow/black) up to this height, if any.
    pub hazard: Option<f32>,
    /// Seed of this facade's hashes (copied facades share it: identical texture).
    pub seed: u32,
}

/// What a pixel sees on a surface before lighting.
#[derive(Clone, Copy, Debug)]
pub struct Surface {
    /// Diffuse colour.
    pub albedo: Rgb,
    /// Light emitted regardless of illumination (lit windows, lamps, signs at night).
    pub emissive: Rgb,
    /// Window glass (reflects the sky by day).
    pub glass: bool,
}

impl Surface {
    /// A plain diffuse surface.
    pub fn diffuse(albedo: Rgb) -> Surface {
        Surface {
            albedo,
            emissive: [0.0; 3],
            glass: false,
        }
    }
}

const SNOW: Rgb = [0.92, 0.94, 0.97];

/// Vegetation colour for the look's season; `h` in [0, 1) varies the hue per plant.
pub fn foliage(look: &Look, h: f32) -> Rgb {
    match look.season {
        Season::Spring => hsv(0.25 + 0.05 * h, 0.55, 0.62),
        Season::Summer => hsv(0.30 + 0.05 * h, 0.65, 0.38),
        Season::Fall => hsv(0.01 + 0.12 * h, 0.8, 0.62),
        Season::Winter => hsv(0.08, 0.25, 0.32),
    }
}

impl Facade {
    /// A single-colour plaster facade (tests).
    pub fn plain(base: Rgb) -> Facade {
        Facade {
            pattern: Pattern::Plaster,
            base,
            accent: base,
            scale: 1.0,
            windows: None,
            band: None,
            hazard: None,
            seed: 0,
        }
    }

    /// Material at horizontal coordinate `u` and height `v` (metres) on a wall of height `top`.
    pub fn shade(&self, u: f32, v: f32, top: f32, look: &Look) -> Surface {
        let s = self.seed;
        if let Some(w) = &self.windows {
            if let Some(surface) = self.window(w, u, v, top, look) {
                return surface;
            }
        }
        if let Some((b0, b1, colour)) = self.band {
            if v >= b0 && v < b1 {
                // Block letters: a 0.35 m grid, letters on the middle 60 % of the band.
                let (gx, gy) = (
                    (u / 0.35).floor() as i32,
                    ((v - b0) / (b1 - b0) * 5.0) as i32,
                );
                let word = hash_f(gx / 6, 0, s ^ 0xa5) < 0.8 && gx.rem_euclid(6) != 5;
                let letter = word && (1..=3).contains(&gy) && hash_f(gx, gy, s) < 0.55;
                let albedo = if letter { [0.95, 0.95, 0.9] } else { colour };
                let emissive = if look.night {
                    mix(colour, [1.0; 3], 0.3)
                } else {
                    [0.0; 3]
                };
                return Surface {
                    albedo,
                    emissive: if letter { [0.0; 3] } else { emissive },
                    glass: false,
                };
            }
        }
        if let Some(h) = self.hazard {
            if v < h {
                let stripe = ((u + v) / 0.6).floor() as i32 & 1 == 0;
                return Surface::diffuse(if stripe {
                    [0.85, 0.7, 0.05]
                } else {
                    [0.08, 0.08, 0.08]
                });
            }
        }
        let mut albedo = self.pattern_colour(u, v, top, look);
        if look.snow > 0.0
            && v > top - 0.3
            && !matches!(self.pattern, Pattern::Rock | Pattern::Mountain)
        {
            albedo = mix(albedo, SNOW, look.snow); // snow on the roof edge
        }
        Surface::diffuse(albedo)
    }

    fn window(&self, w: &Windows, u: f32, v: f32, top: f32, look: &Look) -> Option<Surface> {
        if v < 0.8 || v > top - 0.8 {
            return None;
        }
        let (bay, floor) = ((u / w.spacing).floor(), (v / w.floor).floor());
        let (bu, bv) = (
            u - bay * w.spacing - 0.5 * w.spacing,
            v - floor * w.floor - 0.45 * w.floor,
        );
        let (hw, hh) = (0.5 * w.width, 0.5 * w.height);
        let frame = 0.08;
        if bu.abs() > hw + frame || bv.abs() > hh + frame {
            // Window sill: a ledge under the frame that holds snow.
            if look.snow > 0.0
                && bu.abs() < hw + frame
                && bv < -hh - frame
                && bv > -hh - frame - 0.1
            {
                return Some(Surface::diffuse(mix(w.frame, SNOW, look.snow)));
            }
            return None;
        }
        if bu.abs() > hw || bv.abs() > hh {
            return Some(Surface::diffuse(w.frame));
        }
        let key = hash2(bay as i32, floor as i32, self.seed ^ 0x77);
        let lit = look.night && ((key >> 8) as f32 / (1u32 << 24) as f32) < look.window_light;
        let emissive = if lit {
            mix(
                [1.0, 0.78, 0.42],
                [1.0, 0.95, 0.85],
                hash_f(key as i32, 1, 3),
            )
        } else {
            [0.0; 3]
        };
        // Mullion cross.
        if bu.abs() < 0.03 || bv.abs() < 0.03 {
            return Some(Surface {
                albedo: w.frame,
                emissive: [0.0; 3],
                glass: false,
            });
        }
        Some(Surface {
            albedo: w.glass,
            emissive,
            glass: !lit,
        })
    }

    fn pattern_colour(&self, u: f32, v: f32, top: f32, look: &Look) -> Rgb {
        let s = self.seed;
        let k = self.scale;
        match self.pattern {
            Pattern::Bricks => {
                let (bw, bh) = (0.5 * k, 0.22 * k);
                let row = (v / bh).floor();
                let uu = u / bw + 0.5 * (row as i32 & 1) as f32;
                let col = uu.floor();
                let (fu, fv) = (uu - col, v / bh - row);
                if fu < 0.06 || fv < 0.12 {
                    return mix(self.accent, [0.75, 0.72, 0.68], 0.6); // mortar
                }
                let t = hash_f(col as i32, row as i32, s);
                mix(self.base, self.accent, 0.35 * t)
            }
            Pattern::Plaster => {
                let n = fbm(u * 0.7, v * 0.7, s);
                let stain = value_noise(u * 0.3, v * 0.05, s ^ 9);
                mix(
                    self.base,
                    self.accent,
                    0.25 * n + 0.25 * (stain - 0.5).max(0.0),
                )
            }
            Pattern::Stripes => {
                let band = ((v / (0.9 * k)).floor() as i32) & 1;
                if band == 0 {
                    self.base
                } else {
                    self.accent
                }
            }
            Pattern::VStripes => {
                let band = ((u / (0.7 * k)).floor() as i32) & 1;
                if band == 0 {
                    self.base
                } else {
                    self.accent
                }
            }
            Pattern::Panels => {
                let (pw, ph) = (2.4 * k, 1.6 * k);
                let (fu, fv) = ((u / pw).fract().abs(), (v / ph).fract());
                if fu < 0.03 || fv < 0.04 {
                    return mix(self.base, [0.1; 3], 0.6);
                }
                let t = hash_f((u / pw).floor() as i32, (v / ph).floor() as i32, s);
                mix(self.base, self.accent, 0.3 * t)
            }
            Pattern::Planks => {
                let ph = 0.2 * k;
                let row = (v / ph).floor();
                let fv = v / ph - row;
                let seam = ((u + 3.1 * hash_f(row as i32, 0, s)) / 2.7).fract() < 0.02;
                if fv < 0.1 || seam {
                    return mix(self.base, [0.05; 3], 0.5);
                }
                let t = hash_f(row as i32, 7, s);
                mix(
                    self.base,
                    self.accent,
                    0.3 * t + 0.2 * value_noise(u * 3.0, row, s),
                )
            }
            Pattern::Corrugated => {
                let wave = (u * std::f32::consts::TAU / (0.15 * k)).sin();
                let rust = (fbm(u * 0.4, v * 0.8, s) - 0.45).max(0.0) * 2.0;
                mix(
                    mix(self.base, [0.05; 3], 0.12 * (wave + 1.0)),
                    self.accent,
                    rust.min(1.0),
                )
            }
            Pattern::Rock | Pattern::Mountain => {
                let strata = value_noise(u * 0.02, v * 0.35, s);
                let grain = fbm(u * 0.15, v * 0.15, s ^ 5);
                let rock = mix(self.base, self.accent, 0.6 * strata + 0.4 * grain);
                // Forest up to a third of the height, bare rock above, snow on the upper part.
                let line = top * (0.3 + 0.15 * value_noise(u * 0.03, 0.0, s));
                let veg = self.pattern == Pattern::Mountain && v < line;
                let c = if veg { foliage(look, grain) } else { rock };
                let snow_line = top * (1.0 - 0.7 * look.snow) + 8.0 * (grain - 0.5);
                if look.snow > 0.0 && v > snow_line {
                    mix(c, SNOW, 0.9)
                } else if look.snow > 0.9 {
                    mix(c, SNOW, 0.55 * grain)
                } else {
                    c
                }
            }
            Pattern::Tiles => {
                let t = 0.6 * k;
                let (fu, fv) = ((u / t).fract().abs(), (v / t).fract());
                if fu < 0.05 || fv < 0.05 {
                    return mix(self.accent, [0.2; 3], 0.3);
                }
                mix(
                    self.base,
                    self.accent,
                    0.15 * hash_f((u / t).floor() as i32, (v / t).floor() as i32, s),
                )
            }
        }
    }
}

/// Ground colour at world point (n, e). `track` is the signed lateral offset from the rail
/// centre line when the point is on ballast.
pub fn ground(kind: Ground, n: f32, e: f32, track: Option<f32>, seed: u32, look: &Look) -> Surface {
    let grain = fbm(n * 0.5, e * 0.5, seed);
    let fine = hash_f((n * 8.0).floor() as i32, (e * 8.0).floor() as i32, seed ^ 3);
    let snowy = |c: Rgb, cover: f32| {
        mix(
            c,
            mix(SNOW, [0.7, 0.72, 0.78], 0.3 * grain),
            look.snow * cover,
        )
    };
    let albedo = match kind {
        Ground::Road => {
            let c = mix(
                [0.22, 0.22, 0.23],
                [0.32, 0.31, 0.3],
                0.6 * grain + 0.4 * fine,
            );
            snowy(c, 0.6)
        }
        Ground::Sidewalk => {
            let slab = (n.rem_euclid(1.2) < 0.05) || (e.rem_euclid(1.2) < 0.05);
            let c = if slab {
                [0.35, 0.34, 0.33]
            } else {
                mix([0.55, 0.54, 0.5], [0.62, 0.6, 0.58], fine)
            };
            snowy(c, 0.9)
        }
        Ground::Grass => snowy(
            mix(foliage(look, grain), [0.35, 0.3, 0.18], 0.3 * fine),
            1.0,
        ),
        Ground::Sand => {
            let ripple = 0.5 + 0.5 * ((n * 1.3 + 2.0 * grain).sin());
            mix(
                [0.78, 0.62, 0.40],
                [0.86, 0.72, 0.5],
                0.5 * ripple + 0.3 * fine,
            )
        }
        Ground::Concrete => {
            let line = (n.rem_euclid(8.0) < 0.15) || (e.rem_euclid(8.0) < 0.15);
            if line {
                [0.75, 0.62, 0.1]
            } else {
                mix([0.42, 0.42, 0.4], [0.3, 0.29, 0.27], grain)
            }
        }
        Ground::Carpet => mix(
            [0.18, 0.22, 0.32],
            [0.25, 0.27, 0.33],
            0.5 * grain + 0.5 * fine,
        ),
        Ground::Ballast => {
            let gravel = mix([0.35, 0.32, 0.3], [0.5, 0.47, 0.44], fine);
            let c = match track {
                Some(x) if (x.abs() - 0.72).abs() < 0.05 => [0.55, 0.55, 0.58], // rail heads
                Some(x) if x.abs() < 1.2 && n.rem_euclid(0.6) < 0.22 => [0.28, 0.2, 0.14], // sleepers
                _ => gravel,
            };
            snowy(
                c,
                if track.is_some_and(|x| x.abs() < 1.2) {
                    0.5
                } else {
                    0.95
                },
            )
        }
        Ground::Water => {
            let c = mix([0.08, 0.15, 0.25], look.sky_horizon, 0.35 + 0.2 * grain);
            if look.season == Season::Winter {
                mix(c, [0.8, 0.85, 0.9], 0.85)
            } else {
                c
            }
        }
        Ground::Field => {
            let furrow = 0.5 + 0.5 * (e * 2.5).sin();
            let c = match look.season {
                Season::Spring => mix([0.35, 0.25, 0.16], [0.45, 0.35, 0.22], furrow),
                Season::Summer => mix([0.45, 0.6, 0.2], [0.55, 0.65, 0.25], furrow),
                Season::Fall => mix([0.75, 0.6, 0.25], [0.65, 0.5, 0.2], furrow),
                Season::Winter => [0.5, 0.45, 0.35],
            };
            snowy(c, 1.0)
        }
    };
    Surface::diffuse(albedo)
}

/// Ceiling of an indoor world at (n, e): tiles with a grid of light panels.
pub fn ceiling(base: Rgb, n: f32, e: f32, seed: u32) -> Surface {
    let (fn_, fe) = (n.rem_euclid(6.0), e.rem_euclid(6.0));
    if (2.0..4.0).contains(&fn_) && (2.6..3.4).contains(&fe) {
        return Surface {
            albedo: [0.9; 3],
            emissive: [0.9, 0.9, 0.85],
            glass: false,
        };
    }
    let grid = n.rem_euclid(1.2) < 0.05 || e.rem_euclid(1.2) < 0.05;
    let c = if grid {
        mix(base, [0.0; 3], 0.4)
    } else {
        mix(base, [0.0; 3], 0.1 * fbm(n, e, seed))
    };
    Surface::diffuse(c)
}
