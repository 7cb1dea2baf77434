//! Camera pose and pinhole intrinsics.
//!
//! Pixel convention: pixel `(c, r)` (column, row) has its centre at integer coordinates, and its
//! ray in camera axes (forward, right, down) is `(1, (c − cx)/fx, (r − cy)/fy)`. With
//! `cx = W/2, cy = H/2` this is the convention of TartanAir's K (fx = fy = W/2, cx = W/2,
//! cy = H/2 at 90° horizontal field of view), which the loaders use to back-project depth.

/// Camera pose in the world: position (n, e), height above ground, heading.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// North, metres.
    pub n: f64,
    /// East, metres.
    pub e: f64,
    /// Height of the optical centre above the ground, metres.
    pub height: f64,
    /// Heading: radians from north towards east (the RobotCar INS / NED yaw convention).
    pub yaw: f64,
}

impl Pose {
    /// Unit forward direction (n, e).
    pub fn forward(&self) -> [f64; 2] {
        [self.yaw.cos(), self.yaw.sin()]
    }

    /// Unit right direction (n, e).
    pub fn right(&self) -> [f64; 2] {
        [-self.yaw.sin(), self.yaw.cos()]
    }
}

/// Pinhole intrinsics and image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
}

impl Intrinsics {
    /// Square pixels, principal point at (W/2, H/2), given horizontal field of view (radians).
    pub fn with_hfov(height: usize, width: usize, hfov: f32) -> Intrinsics {
        let fx = 0.5 * width as f32 / (0.5 * hfov).tan();
        Intrinsics {
            width,
            height,
            fx,
            fy: fx,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
        }
    }

    /// Square pixels with a given focal length, principal point at (W/2, H/2).
    pub fn with_focal(height: usize, width: usize, focal: f32) -> Intrinsics {
        Intrinsics {
            width,
            height,
            fx: focal,
            fy: focal,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
        }
    }

    /// Horizontal half field of view, radians.
    pub fn half_hfov(&self) -> f32 {
        (self.cx.max(self.width as f32 - self.cx) / self.fx).atan()
    }
}
