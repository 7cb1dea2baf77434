//! Billboard landmarks: trees, lamps, poles, signs, cacti, potted plants, barrels.
//!
//! A sprite is a flat cut-out standing at (n, e) and always facing the camera (the usual
//! ray-caster billboard). Its depth is the forward distance of its centre, exact for the plane it
//! is drawn on; a thin round object (pole, trunk) is well approximated by that plane.

use crate::look::Look;
use crate::noise::{fbm, hash_f, mix, Rgb};
use crate::texture::{foliage, Surface};

/// Shape of a sprite.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SpriteKind {
    /// Deciduous tree: trunk and a round crown (seasonal; leafless in winter).
    Tree {
        /// Crown radius, metres.
        crown: f32,
        /// Trunk height below the crown, metres.
        trunk: f32,
    },
    /// Conifer: a tall triangle, evergreen, holds snow.
    Conifer {
        /// Total height, metres.
        height: f32,
    },
    /// Street lamp with an arm; glows at night and lights the ground around it.
    Lamp {
        /// Height, metres.
        height: f32,
    },
    /// Wooden or metal pole with a cross-arm (telegraph / catenary).
    Pole {
        /// Height, metres.
        height: f32,
    },
    /// Sign or billboard on two posts; colourful pattern, lit at night.
    Sign {
        /// Panel width, metres.
        width: f32,
        /// Panel height, metres.
        height: f32,
        /// Height of the panel's lower edge, metres.
        bottom: f32,
    },
    /// Saguaro cactus.
    Cactus {
        /// Height, metres.
        height: f32,
    },
    /// Potted plant (indoor).
    Plant {
        /// Height, metres.
        height: f32,
    },
    /// Oil barrel.
    Barrel,
}

/// A landmark in the world.
#[derive(Clone, Copy, Debug)]
pub struct Sprite {
    /// North coordinate, metres.
    pub n: f32,
    /// East coordinate, metres.
    pub e: f32,
    /// Shape.
    pub kind: SpriteKind,
    /// Main colour (sign panel, barrel).
    pub colour: Rgb,
    /// Second colour (sign pattern).
    pub accent: Rgb,
    /// Seed of the sprite's texture hashes.
    pub seed: u32,
}

impl Sprite {
    /// Whether this sprite is a light source at night.
    pub fn is_lamp(&self) -> bool {
        matches!(self.kind, SpriteKind::Lamp { .. })
    }

    /// Half of the widest horizontal extent, metres.
    pub fn half_width(&self) -> f32 {
        match self.kind {
            SpriteKind::Tree { crown, .. } => crown,
            SpriteKind::Conifer { height } => 0.22 * height,
            SpriteKind::Lamp { .. } => 1.0,
            SpriteKind::Pole { .. } => 0.8,
            SpriteKind::Sign { width, .. } => 0.5 * width,
            SpriteKind::Cactus { height } => 0.3 * height,
            SpriteKind::Plant { height } => 0.35 * height,
            SpriteKind::Barrel => 0.35,
        }
    }

    /// Top height, metres.
    pub fn top(&self) -> f32 {
        match self.kind {
            SpriteKind::Tree { crown, trunk } => trunk + 2.0 * crown,
            SpriteKind::Conifer { height }
            | SpriteKind::Lamp { height }
            | SpriteKind::Pole { height } => height,
            SpriteKind::Sign { height, bottom, .. } => bottom + height,
            SpriteKind::Cactus { height } | SpriteKind::Plant { height } => height,
            SpriteKind::Barrel => 0.9,
        }
    }

    /// Material at lateral offset `s` and height `h` on the billboard, `None` where transparent.
    pub fn shade(&self, s: f32, h: f32, look: &Look) -> Option<Surface> {
        let seed = self.seed;
        let bark = [0.28, 0.2, 0.14];
        let snow = [0.92, 0.94, 0.97];
        match self.kind {
            SpriteKind::Tree { crown, trunk } => {
                let (cx, cy) = (s / crown, (h - trunk - crown) / (1.1 * crown));
                let r2 = cx * cx + cy * cy;
                if r2 < 1.0 {
                    let n = fbm(s * 1.3, h * 1.3, seed);
                    if look.leafless {
                        // Bare branches: thin radial streaks, snow on some.
                        let ang = cy.atan2(cx);
                        let streak = ((ang * 7.0 + 3.0 * n).sin()).abs() < 0.12 + 0.1 * (1.0 - r2);
                        if streak && n > 0.35 {
                            return Some(Surface::diffuse(mix(
                                bark,
                                snow,
                                look.snow * (n - 0.35) * 1.5,
                            )));
                        }
                    } else if n > 0.28 + 0.3 * r2 {
                        let tone = hash_f(seed as i32, 0, 1);
                        let mut c = mix(foliage(look, tone), [0.0; 3], 0.35 * (1.0 - n));
                        let blossom = look.season == crate::look::Season::Spring && tone > 0.5;
                        if blossom && hash_f((s * 6.0) as i32, (h * 6.0) as i32, seed) < 0.25 {
                            c = [0.95, 0.75, 0.82];
                        }
                        return Some(Surface::diffuse(c));
                    }
                }
                (s.abs() < 0.12 + 0.03 * crown && h < trunk + crown).then(|| Surface::diffuse(bark))
            }
            SpriteKind::Conifer { height } => {
                let w = 0.22 * height * (1.0 - h / height);
                if h < 0.12 * height {
                    return (s.abs() < 0.15).then(|| Surface::diffuse(bark));
                }
                if s.abs() > w {
                    return None;
                }
                let n = fbm(s * 2.0, h * 2.0, seed);
                let c = mix([0.08, 0.22, 0.12], [0.14, 0.3, 0.16], n);
                let tier = (h * 1.4).fract() < 0.35;
                Some(Surface::diffuse(if tier && look.snow > 0.2 {
                    mix(c, snow, look.snow)
                } else {
                    c
                }))
            }
            SpriteKind::Lamp { height } => {
                let metal = [0.25, 0.26, 0.28];
                if s.abs() < 0.08 && h < height {
                    return Some(Surface::diffuse(metal));
                }
                if (0.0..0.8).contains(&s) && (height - 0.12..height).contains(&h) {
                    return Some(Surface::diffuse(metal));
                }
                if (0.5..0.95).contains(&s) && (height - 0.35..height - 0.12).contains(&h) {
                    let glow = if look.night {
                        [1.6, 1.4, 0.9]
                    } else {
                        [0.0; 3]
                    };
                    return Some(Surface {
                        albedo: [0.85, 0.85, 0.8],
                        emissive: glow,
                        glass: false,
                    });
                }
                None
            }
            SpriteKind::Pole { height } => {
                let wood = [0.32, 0.24, 0.16];
                if s.abs() < 0.12 && h < height {
                    return Some(Surface::diffuse(wood));
                }
                (s.abs() < 0.8 && (height - 0.7..height - 0.55).contains(&h))
                    .then(|| Surface::diffuse(wood))
            }
            SpriteKind::Sign {
                width,
                height,
                bottom,
            } => {
                let post = (s.abs() - 0.38 * width).abs() < 0.06 && h < bottom;
                if post {
                    return Some(Surface::diffuse([0.3; 3]));
                }
                if s.abs() > 0.5 * width || h < bottom || h > bottom + height {
                    return None;
                }
                let (x, y) = (s / width + 0.5, (h - bottom) / height);
                if !(0.05..=0.95).contains(&x) || !(0.07..=0.93).contains(&y) {
                    let edge = if y > 0.93 && look.snow > 0.0 {
                        snow
                    } else {
                        [0.9; 3]
                    };
                    return Some(Surface::diffuse(edge));
                }
                let c = match seed % 4 {
                    0 => {
                        if ((x * 6.0) as i32) & 1 == 0 {
                            self.colour
                        } else {
                            self.accent
                        }
                    }
                    1 => {
                        if (x - 0.5).powi(2) + (y - 0.5).powi(2) < 0.08 {
                            self.accent
                        } else {
                            self.colour
                        }
                    }
                    2 => {
                        if ((y * 4.0) as i32) & 1 == 0 {
                            self.colour
                        } else {
                            self.accent
                        }
                    }
                    _ => {
                        if hash_f((x * 5.0) as i32, (y * 3.0) as i32, seed) < 0.5 {
                            self.colour
                        } else {
                            self.accent
                        }
                    }
                };
                let emissive = if look.night {
                    mix(c, [0.0; 3], 0.3)
                } else {
                    [0.0; 3]
                };
                Some(Surface {
                    albedo: c,
                    emissive,
                    glass: false,
                })
            }
            SpriteKind::Cactus { height } => {
                let green = mix(
                    [0.2, 0.38, 0.18],
                    [0.3, 0.45, 0.22],
                    fbm(s * 4.0, h * 2.0, seed),
                );
                let trunk = s.abs() < 0.05 * height && h < height;
                let left = (s + 0.22 * height).abs() < 0.04 * height
                    && (0.35 * height..0.7 * height).contains(&h);
                let right = (s - 0.2 * height).abs() < 0.04 * height
                    && (0.45 * height..0.8 * height).contains(&h);
                let joins = s.abs() < 0.22 * height
                    && ((0.35 * height..0.42 * height).contains(&h) && s < 0.0
                        || (0.45 * height..0.52 * height).contains(&h) && s > 0.0);
                (trunk || left || right || joins).then(|| Surface::diffuse(green))
            }
            SpriteKind::Plant { height } => {
                if h < 0.3 * height {
                    return (s.abs() < 0.15 * height).then(|| Surface::diffuse([0.5, 0.3, 0.2]));
                }
                let (cx, cy) = (s / (0.35 * height), (h - 0.65 * height) / (0.35 * height));
                let n = fbm(s * 5.0, h * 5.0, seed);
                (cx * cx + cy * cy < 1.0 && n > 0.3)
                    .then(|| Surface::diffuse(mix([0.1, 0.35, 0.12], [0.2, 0.5, 0.2], n)))
            }
            SpriteKind::Barrel => {
                if s.abs() > 0.33 || h > 0.9 {
                    return None;
                }
                let band = (h - 0.2).abs() < 0.03 || (h - 0.7).abs() < 0.03;
                let rust = fbm(s * 6.0, h * 6.0, seed);
                let c = if band {
                    [0.2; 3]
                } else {
                    mix(self.colour, [0.4, 0.2, 0.1], rust * 0.7)
                };
                Some(Surface::diffuse(c))
            }
        }
    }
}
