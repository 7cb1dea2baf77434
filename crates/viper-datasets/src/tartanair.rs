//! TartanAir v1: `tartanair/<env>/<Easy|Hard>/Pxxx/{image_left, depth_left, pose_left.txt}`.
//! Poses are NED camera→world (`tx ty tz qx qy qz qw`); the loader turns them into AirLoop's
//! world→optical extrinsic `E = [P·Rᵀ | −P·Rᵀ·t]` with `P = NED2EDN`. Depth is float32 `.npy`
//! read with `npyz`, resized like the image, and K is TartanAir's 90° camera scaled to the network
//! size. The split comes from the spec's explicit `test_trajectories` list.

use crate::dataset::{Environment, Frame, FrameMeta, Sequence};
use crate::error::{require_dir, sorted_entries, DatasetError, Result};
use crate::resample::resize_antialiased;
use crate::siou::{CovisFrame, Extrinsic, Intrinsics};
use crate::spec::DatasetSpec;
use std::path::{Path, PathBuf};

/// AirLoop's `NED2EDN`: optical x = body y (right), optical y = body z (down), optical z = body x.
const NED_TO_EDN: [[f64; 3]; 3] = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]];

/// Parses `pose_left.txt`: one `tx ty tz qx qy qz qw` line per frame (blank lines ignored).
pub fn parse_pose_file(text: &str, path: &Path) -> Result<Vec<[f64; 7]>> {
    let mut poses = Vec::new();
    for (index, line) in text.lines().enumerate() {
        let line_no = index + 1;
        if line.trim().is_empty() {
            continue;
        }
        let mut pose = [0.0f64; 7];
        let mut count = 0;
        for token in line.split_whitespace() {
            if count == 7 {
                return Err(DatasetError::parse(path, line_no, "more than 7 values"));
            }
            let value: f64 = token.parse().map_err(|_| {
                DatasetError::parse(path, line_no, format!("'{token}' is not a number"))
            })?;
            if !value.is_finite() {
                return Err(DatasetError::parse(path, line_no, "non-finite pose value"));
            }
            pose[count] = value;
            count += 1;
        }
        if count != 7 {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!("expected 7 values (tx ty tz qx qy qz qw), found {count}"),
            ));
        }
        let norm = (pose[3..].iter().map(|q| q * q).sum::<f64>()).sqrt();
        if norm <= 1e-6 {
            return Err(DatasetError::parse(
                path,
                line_no,
                "quaternion has zero norm",
            ));
        }
        poses.push(pose);
    }
    Ok(poses)
}

/// World→optical extrinsic of one NED camera→world pose (`tx ty tz qx qy qz qw`, Hamilton,
/// scalar last; normalised here).
pub fn pose_to_extrinsic(pose: &[f64; 7]) -> Extrinsic {
    let [tx, ty, tz, qx, qy, qz, qw] = *pose;
    let n = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
    let (x, y, z, w) = (qx / n, qy / n, qz / n, qw / n);
    // Camera→world rotation.
    let r_wc = [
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
    let t = [tx, ty, tz];
    let mut e = [[0.0f32; 4]; 3];
    for (row, p) in e.iter_mut().zip(NED_TO_EDN) {
        // (P·R_cw)[i][j] = Σ_m P[i][m]·R_wc[j][m]; t' = −(P·R_cw)·t.
        let mut shifted = 0.0;
        for j in 0..3 {
            let value: f64 = (0..3).map(|m| p[m] * r_wc[j][m]).sum();
            row[j] = value as f32;
            shifted -= value * t[j];
        }
        row[3] = shifted as f32;
    }
    e
}

/// TartanAir's camera (90° horizontal FoV: fx = fy = cx = W/2, cy = H/2 at the source size
/// `src_w×src_h`; 320, 320, 320, 240 at 640×480) scaled to the network size `net_w×net_h`.
pub fn network_intrinsics(src_w: usize, src_h: usize, net_w: usize, net_h: usize) -> Intrinsics {
    let (sx, sy) = (net_w as f32 / src_w as f32, net_h as f32 / src_h as f32);
    let f = src_w as f32 / 2.0;
    Intrinsics {
        fx: f * sx,
        fy: f * sy,
        cx: src_w as f32 / 2.0 * sx,
        cy: src_h as f32 / 2.0 * sy,
    }
}

/// The `(H, W)` of a depth `.npy` header, which must be little-endian float32, C order, 2-D.
pub(crate) fn depth_shape(header: &npyz::NpyHeader, path: &Path) -> Result<(usize, usize)> {
    let descr = header.dtype().descr().trim_matches('\'').to_string();
    if descr != "<f4" {
        return Err(DatasetError::format(
            path,
            format!("depth dtype is '{descr}', expected '<f4' (little-endian float32)"),
        ));
    }
    if header.order() != npyz::Order::C {
        return Err(DatasetError::format(
            path,
            "depth is in Fortran order, expected C order",
        ));
    }
    let shape = header.shape();
    if shape.len() != 2 || shape.contains(&0) {
        return Err(DatasetError::format(
            path,
            format!("depth shape is {shape:?}, expected (H, W)"),
        ));
    }
    Ok((shape[0] as usize, shape[1] as usize))
}

/// Reads a TartanAir depth `.npy`: little-endian float32, C order, 2-D; returns `(data, H, W)`.
/// NaN depths are an error (inf, as the sky may be, is kept: such probes never validate).
pub fn read_depth_npy(path: &Path) -> Result<(Vec<f32>, usize, usize)> {
    let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .map_err(|e| DatasetError::format(path, format!("not a valid .npy file: {e}")))?;
    let (h, w) = depth_shape(&npy, path)?;
    let data: Vec<f32> = npy
        .into_vec()
        .map_err(|e| DatasetError::format(path, format!("truncated depth data: {e}")))?;
    if data.len() != h * w {
        return Err(DatasetError::format(
            path,
            format!("depth holds {} values, shape says {h}×{w}", data.len()),
        ));
    }
    if let Some(i) = data.iter().position(|d| d.is_nan()) {
        return Err(DatasetError::format(
            path,
            format!("NaN depth at row {}, column {}", i / w, i % w),
        ));
    }
    Ok((data, h, w))
}

/// Per-frame TartanAir metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct TartanairFrame {
    /// `depth_left/%06d_left_depth.npy`.
    pub depth: PathBuf,
    /// World→optical extrinsic.
    pub extrinsic: Extrinsic,
}

/// Loads one frame's sIoU geometry at the network size `[H, W]`.
pub fn covis_frame(image: &Path, meta: &TartanairFrame, size: [usize; 2]) -> Result<CovisFrame> {
    let (depth, h, w) = read_depth_npy(&meta.depth)?;
    let (img_w, img_h) = image::image_dimensions(image).map_err(|source| DatasetError::Image {
        path: image.to_path_buf(),
        source,
    })?;
    if (img_w as usize, img_h as usize) != (w, h) {
        return Err(DatasetError::format(
            &meta.depth,
            format!(
                "depth is {w}×{h} but its image {} is {img_w}×{img_h}",
                image.display()
            ),
        ));
    }
    let [nh, nw] = size;
    let resized = resize_antialiased(&depth, h, w, nh, nw);
    let k = network_intrinsics(w, h, nw, nh);
    Ok(CovisFrame::new(resized, nh, nw, meta.extrinsic, k))
}

/// Loads one trajectory folder (`<env>/<difficulty>/Pxxx`).
fn load_sequence(dir: &Path, name: String) -> Result<Sequence> {
    let images = dir.join("image_left");
    require_dir(&images, "TartanAir left images")?;
    let depths = dir.join("depth_left");
    require_dir(&depths, "TartanAir left depth")?;
    let count = sorted_entries(&images)?
        .iter()
        .filter(|e| e.path().extension().is_some_and(|x| x == "png"))
        .count();
    let pose_path = dir.join("pose_left.txt");
    let text = std::fs::read_to_string(&pose_path).map_err(|e| DatasetError::io(&pose_path, e))?;
    let poses = parse_pose_file(&text, &pose_path)?;
    if poses.len() < count {
        return Err(DatasetError::format(
            &pose_path,
            format!("short pose file: {} poses for {count} images", poses.len()),
        ));
    }
    let mut frames = Vec::with_capacity(count);
    for (k, pose) in poses.iter().take(count).enumerate() {
        let image = images.join(format!("{k:06}_left.png"));
        if !image.is_file() {
            return Err(DatasetError::format(
                &images,
                format!("{count} PNGs but frame {} is missing", image.display()),
            ));
        }
        frames.push(Frame {
            image,
            meta: FrameMeta::Tartanair(TartanairFrame {
                depth: depths.join(format!("{k:06}_left_depth.npy")),
                extrinsic: pose_to_extrinsic(pose),
            }),
        });
    }
    Ok(Sequence {
        name,
        dir: dir.to_path_buf(),
        frames,
    })
}

/// Discovers every environment of the spec under `root` (the `tartanair/` folder).
pub fn load(root: &Path, spec: &DatasetSpec) -> Result<Vec<Environment>> {
    let options = spec.tartanair();
    require_dir(root, "TartanAir root")?;
    let mut out = Vec::new();
    for env in &spec.environments {
        let env_dir = root.join(env);
        require_dir(&env_dir, &format!("TartanAir environment '{env}'"))?;
        let mut environment = Environment::new(env);
        for difficulty in &options.difficulties {
            let diff_dir = env_dir.join(difficulty);
            if !diff_dir.is_dir() {
                continue; // AirLoop's glob simply matches nothing
            }
            for entry in sorted_entries(&diff_dir)? {
                if !entry.path().is_dir() {
                    continue;
                }
                let traj = entry.file_name().to_string_lossy().into_owned();
                let id = format!("{env}/{difficulty}/{traj}");
                let sequence = load_sequence(&entry.path(), format!("{difficulty}/{traj}"))?;
                if options.test_trajectories.contains(&id) {
                    environment.test.push(sequence);
                } else {
                    environment.train.push(sequence);
                }
            }
        }
        if environment.train.is_empty() && environment.test.is_empty() {
            return Err(DatasetError::MissingDir {
                path: env_dir,
                what: format!("trajectories under {}", options.difficulties.join(" or ")),
            });
        }
        out.push(environment);
    }
    Ok(out)
}
