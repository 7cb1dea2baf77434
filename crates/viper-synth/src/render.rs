//! The ray caster: one horizontal ray per image column through the grid, per-row classification
//! into wall / ground / ceiling / sky, billboards with a depth test, then lighting, fog, blur and
//! sensor noise. Yields 8-bit RGB and the exact z-depth (metres along the optical axis) per pixel.

use crate::camera::{Intrinsics, Pose};
use crate::look::Look;
use crate::noise::{add, hash_f, luma, mix, mul, scale, value_noise, Rgb};
use crate::texture::{self, Surface};
use crate::world::{Hit, Normal, World};

/// Depth written for sky pixels (TartanAir writes a large finite value for the sky, too).
pub const SKY_DEPTH: f32 = 10_000.0;

/// Rays are cast up to this forward distance (metres); the worlds are bounded well inside it.
const MAX_DEPTH: f32 = 1_500.0;

/// One rendered view.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Row-major RGB, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Row-major z-depth in metres; [`SKY_DEPTH`] for the sky.
    pub depth: Vec<f32>,
}

/// Renders `world` under `look` from `pose`. `noise_seed` seeds the sensor noise of this frame.
pub fn render(world: &World, look: &Look, k: &Intrinsics, pose: &Pose, noise_seed: u32) -> Frame {
    let (w, h) = (k.width, k.height);
    let mut colour = vec![[0.0f32; 3]; w * h];
    let mut depth = vec![SKY_DEPTH; w * h];
    let origin = [pose.n as f32, pose.e as f32];
    let (fwd, right) = (pose.forward(), pose.right());
    let (fwd, right) = (
        [fwd[0] as f32, fwd[1] as f32],
        [right[0] as f32, right[1] as f32],
    );
    let cam_h = pose.height as f32;
    let mut hits: Vec<Hit> = Vec::with_capacity(16);
    for c in 0..w {
        let xn = (c as f32 - k.cx) / k.fx;
        let dir = [fwd[0] + xn * right[0], fwd[1] + xn * right[1]];
        world.cast(origin, dir, MAX_DEPTH, &mut hits);
        for r in 0..h {
            let yv = (r as f32 - k.cy) / k.fy; // downwards slope of the pixel ray per metre forward
            let (surface, z, lamp) = shade_pixel(world, look, &hits, origin, dir, cam_h, xn, yv);
            let idx = r * w + c;
            depth[idx] = z;
            colour[idx] = light(look, &surface, z, xn, yv, lamp, false);
        }
    }
    draw_sprites(
        world,
        look,
        k,
        origin,
        fwd,
        right,
        cam_h,
        &mut colour,
        &mut depth,
    );
    Frame {
        width: w,
        height: h,
        rgb: finish(look, k, &colour, &depth, noise_seed),
        depth,
    }
}

/// What the pixel ray (forward 1, right `xn`, down `yv`) sees: surface, z-depth, lamp light.
#[allow(clippy::too_many_arguments)]
fn shade_pixel(
    world: &World,
    look: &Look,
    hits: &[Hit],
    origin: [f32; 2],
    dir: [f32; 2],
    cam_h: f32,
    xn: f32,
    yv: f32,
) -> (Surface, f32, f32) {
    let ceiling = world.ceiling.unwrap_or(f32::INFINITY);
    for hit in hits {
        let v = cam_h - yv * hit.t; // height where the ray meets this wall
        if v > ceiling {
            break;
        }
        if v < 0.0 {
            break; // the ray met the ground before this wall
        }
        let block = &world.blocks[hit.block];
        if v <= block.height {
            let facade = &world.facades[block.facade];
            let mut s = facade.shade(hit.u, v, block.height, look);
            s.albedo = scale(s.albedo, wall_light(look, hit.normal));
            let lamp = world.lamp_light(hit.at[0], hit.at[1]) / (1.0 + 0.3 * v);
            if s.glass {
                s.albedo = mix(s.albedo, look.sky_horizon, 0.35);
            }
            return (s, hit.t, lamp);
        }
    }
    // No wall: a descending ray meets the ground, a rising one the ceiling or the sky. (Walls are
    // taller than the camera, so a ray that passes over a wall was rising there.)
    if yv > 0.0 {
        let t = cam_h / yv;
        let (n, e) = (origin[0] + t * dir[0], origin[1] + t * dir[1]);
        let track = world
            .track
            .map(|[e0, amp, wl]| e - (e0 + amp * (std::f32::consts::TAU * n / wl).sin()));
        let kind = world.ground_at(n, e);
        let mut s = texture::ground(kind, n, e, track, world.seed, look);
        s.albedo = scale(s.albedo, ground_light(look));
        return (s, t, world.lamp_light(n, e));
    }
    if let (Some(ceil), true) = (world.ceiling, yv < 0.0) {
        let t = (ceil - cam_h) / -yv;
        let (n, e) = (origin[0] + t * dir[0], origin[1] + t * dir[1]);
        let base = world.facades.first().map_or([0.6; 3], |f| f.accent);
        let mut s = texture::ceiling(mix(base, [0.8; 3], 0.5), n, e, world.seed);
        s.albedo = scale(s.albedo, 0.8);
        return (s, t, 0.0);
    }
    (Surface::diffuse(sky(look, dir, xn, yv)), SKY_DEPTH, 0.0)
}

fn wall_light(look: &Look, normal: Normal) -> f32 {
    match look.sun_azimuth {
        Some(az) => {
            let nv = normal.vector();
            let cos = nv[0] * az.cos() + nv[1] * az.sin();
            1.0 + look.sun_strength * (cos.max(0.0) * 0.9 - 0.25)
        }
        None => 1.0,
    }
}

fn ground_light(look: &Look) -> f32 {
    if look.sun_azimuth.is_some() {
        1.0 + 0.4 * look.sun_strength
    } else {
        1.0
    }
}

fn sky(look: &Look, dir: [f32; 2], xn: f32, yv: f32) -> Rgb {
    let elev = (-yv / (1.0 + xn * xn).sqrt()).atan().max(0.0);
    let az = dir[1].atan2(dir[0]);
    let t = (elev / 1.2).min(1.0).powf(0.6);
    let base = mix(look.sky_horizon, look.sky_zenith, t);
    let cloud = value_noise(az * 6.0, elev * 14.0, 77) * 0.6
        + value_noise(az * 15.0, elev * 30.0, 78) * 0.4;
    let cover = (cloud - (1.0 - look.clouds)).max(0.0) / look.clouds.max(1e-3);
    let cloud_colour = if look.night {
        [0.05, 0.05, 0.07]
    } else {
        mix([0.95; 3], [0.6; 3], look.clouds)
    };
    let mut c = mix(base, cloud_colour, cover.min(1.0) * 0.9);
    if look.night && hash_f((az * 400.0) as i32, (elev * 400.0) as i32, 5) > 0.996 {
        c = [0.8, 0.8, 0.9];
    }
    c
}

/// Applies illumination (ambient, headlight, lamps), emission and fog.
fn light(look: &Look, s: &Surface, z: f32, xn: f32, yv: f32, lamp: f32, sprite: bool) -> Rgb {
    if z >= SKY_DEPTH {
        let fog = if look.fog_distance > 0.0 {
            1.0 - (-600.0 / look.fog_distance).exp()
        } else {
            0.0
        };
        return mix(s.albedo, look.fog_colour, fog * 0.8);
    }
    let mut lum = look.ambient;
    if look.sun_azimuth.is_some() {
        lum = add(lum, scale(look.sun_colour, 0.35 * look.sun_strength));
    }
    if look.headlight > 0.0 {
        // A cone around the optical axis, slightly downwards, falling off with distance.
        let cone = (-(xn * xn) / 0.18 - (yv - 0.08).powi(2) / 0.05).exp();
        let fall = 1.0 / (1.0 + (z / 14.0).powi(2));
        lum = add(lum, scale([1.0, 0.95, 0.8], look.headlight * cone * fall));
    }
    if look.lamp_light > 0.0 && lamp > 0.0 {
        lum = add(lum, scale([1.0, 0.75, 0.4], look.lamp_light * lamp));
    }
    let _ = sprite;
    let mut c = add(mul(s.albedo, lum), s.emissive);
    if look.fog_distance > 0.0 {
        c = mix(c, look.fog_colour, 1.0 - (-z / look.fog_distance).exp());
    }
    c
}

#[allow(clippy::too_many_arguments)]
fn draw_sprites(
    world: &World,
    look: &Look,
    k: &Intrinsics,
    origin: [f32; 2],
    fwd: [f32; 2],
    right: [f32; 2],
    cam_h: f32,
    colour: &mut [Rgb],
    depth: &mut [f32],
) {
    let (w, h) = (k.width as i64, k.height as i64);
    let tan = k.half_hfov().tan();
    let mut visible: Vec<(f32, f32, usize)> = world
        .sprites
        .iter()
        .enumerate()
        .filter_map(|(i, s)| {
            let (dn, de) = (s.n - origin[0], s.e - origin[1]);
            let z = dn * fwd[0] + de * fwd[1];
            let x = dn * right[0] + de * right[1];
            (z > 0.5 && z < 250.0 && x.abs() - s.half_width() < z * tan).then_some((z, x, i))
        })
        .collect();
    visible.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (z, x, i) in visible {
        let s = &world.sprites[i];
        let hw = s.half_width();
        let c0 = ((k.cx + k.fx * (x - hw) / z).ceil() as i64).max(0);
        let c1 = ((k.cx + k.fx * (x + hw) / z).floor() as i64).min(w - 1);
        let r0 = ((k.cy + k.fy * (cam_h - s.top()) / z).ceil() as i64).max(0);
        let r1 = ((k.cy + k.fy * cam_h / z).floor() as i64).min(h - 1);
        let lamp = world.lamp_light(s.n, s.e);
        for c in c0..=c1 {
            let xn = (c as f32 - k.cx) / k.fx;
            let off = xn * z - x;
            for r in r0..=r1 {
                let idx = (r * w + c) as usize;
                if depth[idx] <= z {
                    continue;
                }
                let yv = (r as f32 - k.cy) / k.fy;
                if let Some(mut surf) = s.shade(off, cam_h - yv * z, look) {
                    if let Some(az) = look.sun_azimuth {
                        // Billboards face the camera: lit by the sun from behind the viewer.
                        let cos = -(fwd[0] * az.cos() + fwd[1] * az.sin());
                        surf.albedo = scale(
                            surf.albedo,
                            1.0 + look.sun_strength * (cos.max(0.0) * 0.9 - 0.25),
                        );
                    }
                    depth[idx] = z;
                    colour[idx] = light(look, &surf, z, xn, yv, lamp, true);
                }
            }
        }
    }
}

/// Blur, saturation, tint, sensor noise, 8-bit quantisation.
fn finish(look: &Look, k: &Intrinsics, colour: &[Rgb], _depth: &[f32], noise_seed: u32) -> Vec<u8> {
    let (w, h) = (k.width, k.height);
    let blurred: Vec<Rgb>;
    let src = if look.blur > 0 {
        let rad = look.blur as i64;
        blurred = (0..w * h)
            .map(|idx| {
                let (r, c) = (idx / w, (idx % w) as i64);
                let mut acc = [0.0f32; 3];
                let mut n = 0.0;
                for dc in -rad..=rad {
                    let cc = (c + dc).clamp(0, w as i64 - 1) as usize;
                    acc = add(acc, colour[r * w + cc]);
                    n += 1.0;
                }
                scale(acc, 1.0 / n)
            })
            .collect();
        &blurred
    } else {
        colour
    };
    let mut out = Vec::with_capacity(w * h * 3);
    let sigma = look.noise * 6f32.sqrt(); // the sum of two uniforms − 1 has variance 1/6
    for (idx, px) in src.iter().enumerate() {
        let y = luma(*px);
        let sat = mix([y; 3], *px, look.saturation);
        let tinted = mul(sat, look.tint);
        for (ch, v) in tinted.iter().enumerate() {
            let i = (idx * 3 + ch) as i32;
            let n = hash_f(i, 0, noise_seed) + hash_f(i, 1, noise_seed) - 1.0;
            let val = (v + sigma * n).clamp(0.0, 1.0);
            out.push((val * 255.0 + 0.5) as u8);
        }
    }
    out
}
