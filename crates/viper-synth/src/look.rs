//! Appearance of an environment: illumination, season and weather, applied at shading time.
//!
//! The same world rendered under two looks must differ enough that a model trained on one
//! forgets the other: global colour and brightness, sky, vegetation palette, snow cover,
//! artificial lights at night, fog, noise and blur all change.

use crate::noise::Rgb;

/// Season of the vegetation and ground palette.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Season {
    /// Light green leaves, blossoms, wet brown fields.
    Spring,
    /// Dark green, lush.
    Summer,
    /// Orange/red/yellow leaves, straw-coloured grass.
    Fall,
    /// Snow on horizontal surfaces, leafless deciduous trees.
    Winter,
}

/// Everything that varies between environments of one layout.
#[derive(Clone, Debug)]
pub struct Look {
    /// Sky colour straight up.
    pub sky_zenith: Rgb,
    /// Sky colour at the horizon.
    pub sky_horizon: Rgb,
    /// Cloud cover in [0, 1] (0 = clear, 1 = uniform grey).
    pub clouds: f32,
    /// Direction towards the sun as a world yaw (radians from north towards east); `None` = diffuse.
    pub sun_azimuth: Option<f32>,
    /// Strength of direct sun on a face looking straight at it.
    pub sun_strength: f32,
    /// Colour of direct sunlight.
    pub sun_colour: Rgb,
    /// Ambient light (colour × level).
    pub ambient: Rgb,
    /// Night: stars, lit windows, glowing lamps and signs.
    pub night: bool,
    /// Strength of a vehicle headlight cone (0 = none).
    pub headlight: f32,
    /// Fraction of windows that are lit at night.
    pub window_light: f32,
    /// Strength of street-lamp light pools.
    pub lamp_light: f32,
    /// Vegetation and ground palette.
    pub season: Season,
    /// Snow cover of horizontal surfaces in [0, 1].
    pub snow: f32,
    /// Deciduous trees without leaves.
    pub leafless: bool,
    /// Fog: distance (m) at which 63 % of the colour is fog; 0 = no fog.
    pub fog_distance: f32,
    /// Fog colour.
    pub fog_colour: Rgb,
    /// Standard deviation of additive sensor noise (on the [0, 1] scale).
    pub noise: f32,
    /// Horizontal motion blur radius in pixels (0 = none).
    pub blur: usize,
    /// Saturation multiplier (1 = unchanged).
    pub saturation: f32,
    /// Global tint multiplied into the final colour (white balance).
    pub tint: Rgb,
}

impl Look {
    /// Clear sunny day.
    pub fn sun() -> Look {
        Look {
            sky_zenith: [0.22, 0.42, 0.85],
            sky_horizon: [0.70, 0.82, 0.95],
            clouds: 0.15,
            sun_azimuth: Some(2.4),
            sun_strength: 0.75,
            sun_colour: [1.0, 0.93, 0.78],
            ambient: [0.50, 0.55, 0.65],
            night: false,
            headlight: 0.0,
            window_light: 0.0,
            lamp_light: 0.0,
            season: Season::Summer,
            snow: 0.0,
            leafless: false,
            fog_distance: 0.0,
            fog_colour: [0.8, 0.85, 0.9],
            noise: 0.01,
            blur: 0,
            saturation: 1.15,
            tint: [1.05, 1.0, 0.92],
        }
    }

    /// Grey overcast day: diffuse light, low contrast, desaturated, light haze and drizzle noise.
    pub fn overcast() -> Look {
        Look {
            sky_zenith: [0.55, 0.57, 0.60],
            sky_horizon: [0.74, 0.75, 0.77],
            clouds: 0.9,
            sun_azimuth: None,
            sun_strength: 0.0,
            sun_colour: [1.0; 3],
            ambient: [0.52, 0.55, 0.6],
            fog_distance: 80.0,
            fog_colour: [0.66, 0.68, 0.71],
            noise: 0.03,
            saturation: 0.4,
            tint: [0.9, 0.96, 1.06],
            ..Look::sun()
        }
    }

    /// Night: dark sky with stars, very low ambient, headlight cone, lit windows and lamps,
    /// strong sensor noise and a little motion blur.
    pub fn night() -> Look {
        Look {
            sky_zenith: [0.01, 0.012, 0.03],
            sky_horizon: [0.06, 0.05, 0.07],
            clouds: 0.2,
            sun_azimuth: None,
            sun_strength: 0.0,
            ambient: [0.05, 0.05, 0.08],
            night: true,
            headlight: 1.6,
            window_light: 0.45,
            lamp_light: 0.9,
            noise: 0.05,
            blur: 1,
            saturation: 0.9,
            tint: [1.1, 0.95, 0.75],
            ..Look::sun()
        }
    }

    /// A Nordland-like season look.
    pub fn season(season: Season) -> Look {
        match season {
            Season::Spring => Look {
                sun_azimuth: Some(1.2),
                sun_strength: 0.6,
                sky_zenith: [0.35, 0.55, 0.85],
                season,
                snow: 0.15,
                ..Look::sun()
            },
            Season::Summer => Look {
                season,
                sun_azimuth: Some(3.0),
                ..Look::sun()
            },
            Season::Fall => Look {
                season,
                fog_distance: 250.0,
                fog_colour: [0.70, 0.68, 0.62],
                saturation: 1.0,
                tint: [1.08, 0.98, 0.85],
                ..Look::overcast()
            },
            Season::Winter => Look {
                season,
                snow: 1.0,
                leafless: true,
                sky_zenith: [0.62, 0.66, 0.72],
                sky_horizon: [0.85, 0.86, 0.88],
                ambient: [0.62, 0.66, 0.74],
                fog_distance: 180.0,
                fog_colour: [0.86, 0.87, 0.9],
                noise: 0.03,
                saturation: 0.7,
                tint: [0.92, 0.97, 1.08],
                ..Look::overcast()
            },
        }
    }
}
