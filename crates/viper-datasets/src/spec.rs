//! The dataset spec (`datasets-spec/*.toml`): which loader, which environments in which order, the
//! network input size, and every positive-pair threshold. Schema documented in
//! `datasets-spec/README.md`; the paper's specs are embedded so `--dataset robotcar` needs no path.

use crate::error::{DatasetError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The three shipped specs with the paper's values, embedded at build time.
const BUILTIN: [(&str, &str); 3] = [
    (
        "robotcar",
        include_str!("../../../datasets-spec/robotcar.toml"),
    ),
    (
        "nordland",
        include_str!("../../../datasets-spec/nordland.toml"),
    ),
    (
        "tartanair",
        include_str!("../../../datasets-spec/tartanair.toml"),
    ),
];

/// Which loader reads the tree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Oxford RobotCar (`robotcar/{train,test}/<date>/…`).
    Robotcar,
    /// Nordland, Olid et al. partition (`nordland/{train,test}/<season>_images_<split>/…`).
    Nordland,
    /// TartanAir v1 (`tartanair/<env>/<Easy|Hard>/Pxxx/…`).
    Tartanair,
}

impl Format {
    /// The spec's spelling: `robotcar`, `nordland` or `tartanair`.
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Robotcar => "robotcar",
            Format::Nordland => "nordland",
            Format::Tartanair => "tartanair",
        }
    }
}

/// A whole dataset configuration. Unknown keys are rejected; optional keys have the defaults noted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// Identifier used in result files and tables.
    pub name: String,
    /// Loader to use.
    pub format: Format,
    /// Folder under the dataset root holding this dataset (default: the format's name).
    #[serde(default)]
    pub subdir: Option<String>,
    /// Environments in training order.
    pub environments: Vec<String>,
    /// Epochs per environment (default: 3 each).
    #[serde(default)]
    pub epochs: Option<Vec<u32>>,
    /// Network input `[H, W]` (default `[240, 320]`).
    #[serde(default = "default_image_size")]
    pub image_size: [usize; 2],
    /// Frames per batch (default 8).
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
    /// `true` = AirLoop's sampler, which drops the last 1–8 frames of each sequence (default false).
    #[serde(default)]
    pub drop_last_batch: bool,
    /// RobotCar options (only with `format = "robotcar"`).
    #[serde(default)]
    pub robotcar: Option<RobotcarSpec>,
    /// Nordland options (only with `format = "nordland"`).
    #[serde(default)]
    pub nordland: Option<NordlandSpec>,
    /// TartanAir options (only with `format = "tartanair"`).
    #[serde(default)]
    pub tartanair: Option<TartanairSpec>,
}

fn default_image_size() -> [usize; 2] {
    [240, 320]
}
fn default_batch_size() -> usize {
    8
}

/// How a RobotCar frame gets its heading.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeadingPolicy {
    /// Yaw interpolated at the image timestamp; yaw differences wrapped to [0°, 180°] (default).
    Interpolated,
    /// AirLoop's bug: image i takes the yaw of INS row i; plain absolute difference, no wrap.
    AirloopIndex,
}

/// RobotCar options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotcarSpec {
    /// Traversals with fewer valid frames are dropped (default 1000).
    pub min_frames: usize,
    /// Test traversals keep only images at positions < N of the sorted full image list (default 12000).
    pub test_cap: usize,
    /// Heading policy (default `interpolated`).
    pub heading: HeadingPolicy,
    /// Training positive: distance ≤ this (m) and yaw within `yaw_tol_deg` (default 20).
    pub train_pos_dist_m: f64,
    /// Training negative: distance ≥ this (m) or yaw off (default 40).
    pub train_neg_dist_m: f64,
    /// Yaw tolerance in degrees, strict `<` (default 15).
    pub yaw_tol_deg: f64,
    /// Test relevance: distance < this (m) and yaw within tolerance (default 10).
    pub test_dist_m: f64,
}

impl Default for RobotcarSpec {
    fn default() -> Self {
        RobotcarSpec {
            min_frames: 1000,
            test_cap: 12000,
            heading: HeadingPolicy::Interpolated,
            train_pos_dist_m: 20.0,
            train_neg_dist_m: 40.0,
            yaw_tol_deg: 15.0,
            test_dist_m: 10.0,
        }
    }
}

/// What to do with a frame number missing inside a Nordland section.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MissingFramePolicy {
    /// Fail, naming the missing file (default).
    Error,
    /// Substitute a black image, as AirLoop does.
    Black,
}

/// Nordland options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NordlandSpec {
    /// Sections of the train split (default `[1, 2]`).
    pub train_sections: Vec<u32>,
    /// Sections of the test split (default `[1, 2, 3]`).
    pub test_sections: Vec<u32>,
    /// Training positive: |Δn| ≤ this (default 4).
    pub train_pos_window: u32,
    /// Training negative: |Δn| ≥ this (default 5).
    pub train_neg_window: u32,
    /// Test relevance: |Δn| ≤ this (default 2; 3 = the paper's text).
    pub test_window: u32,
    /// Missing frame policy (default `error`).
    pub missing_frame: MissingFramePolicy,
    /// Centre crop to this W:H aspect before resizing (default `[4, 3]`).
    pub crop_aspect: [u32; 2],
}

impl Default for NordlandSpec {
    fn default() -> Self {
        NordlandSpec {
            train_sections: vec![1, 2],
            test_sections: vec![1, 2, 3],
            train_pos_window: 4,
            train_neg_window: 5,
            test_window: 2,
            missing_frame: MissingFramePolicy::Error,
            crop_aspect: [4, 3],
        }
    }
}

/// TartanAir training cut rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainCuts {
    /// The paper's fixed cuts: positive sIoU > `train_pos_siou`, negative < `train_neg_siou`.
    Fixed,
    /// AirLoop's per-anchor cuts over the anchor's non-zero relevances: positive ≥ clamp(q90, 0.4,
    /// 0.7), negative ≤ q10.
    Adaptive,
}

/// TartanAir options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TartanairSpec {
    /// Difficulty folders scanned, in order (default `["Easy", "Hard"]`).
    pub difficulties: Vec<String>,
    /// Trajectories (`env/Difficulty/Pxxx`) of the test split; all others are train.
    pub test_trajectories: Vec<String>,
    /// Training cut rule (default `fixed`).
    pub train_cuts: TrainCuts,
    /// Fixed positive cut, strict `>` (default 0.7).
    pub train_pos_siou: f32,
    /// Fixed negative cut, strict `<` (default 0.1).
    pub train_neg_siou: f32,
    /// Test relevance: sIoU > this (default 0.5).
    pub test_siou: f32,
}

impl Default for TartanairSpec {
    fn default() -> Self {
        TartanairSpec {
            difficulties: vec!["Easy".into(), "Hard".into()],
            test_trajectories: Vec::new(),
            train_cuts: TrainCuts::Fixed,
            train_pos_siou: 0.7,
            train_neg_siou: 0.1,
            test_siou: 0.5,
        }
    }
}

impl DatasetSpec {
    /// Parses a spec from TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self> {
        let spec: DatasetSpec = toml::from_str(text).map_err(|e| DatasetError::Spec {
            origin: origin.to_string(),
            message: e.to_string().trim().replace('\n', " "),
        })?;
        spec.validated(origin)
    }

    /// Parses a spec from JSON text; `origin` names it in errors.
    pub fn from_json_str(text: &str, origin: &str) -> Result<Self> {
        let spec: DatasetSpec = serde_json::from_str(text).map_err(|e| DatasetError::Spec {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        spec.validated(origin)
    }

    /// Reads a spec file: JSON if it ends in `.json`, TOML otherwise.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        let origin = path.display().to_string();
        if path.extension().is_some_and(|e| e == "json") {
            Self::from_json_str(&text, &origin)
        } else {
            Self::from_toml_str(&text, &origin)
        }
    }

    /// One of the embedded specs (`robotcar`, `nordland`, `tartanair`), or `None`.
    pub fn builtin(name: &str) -> Option<Self> {
        let (_, text) = BUILTIN.iter().find(|(n, _)| *n == name)?;
        // The embedded files are checked by the crate's tests; a failure here is a build defect.
        Self::from_toml_str(text, &format!("builtin:{name}")).ok()
    }

    /// Names of the embedded specs.
    pub fn builtin_names() -> Vec<&'static str> {
        BUILTIN.iter().map(|(n, _)| *n).collect()
    }

    /// Resolves a `--dataset` argument: an embedded spec's name, or a path to a `.toml`/`.json` file.
    pub fn resolve(name_or_path: &str) -> Result<Self> {
        if let Some(spec) = Self::builtin(name_or_path) {
            return Ok(spec);
        }
        let path = Path::new(name_or_path);
        if path.is_file() {
            return Self::from_file(path);
        }
        Err(DatasetError::Invalid(format!(
            "unknown dataset '{name_or_path}': not a built-in spec ({}) and not a spec file",
            Self::builtin_names().join(", ")
        )))
    }

    /// Folder under the dataset root holding this dataset.
    pub fn subdir(&self) -> &str {
        self.subdir.as_deref().unwrap_or(self.format.as_str())
    }

    /// Epochs per environment, in training order.
    pub fn epochs(&self) -> Vec<u32> {
        self.epochs
            .clone()
            .unwrap_or_else(|| vec![3; self.environments.len()])
    }

    /// RobotCar options, defaults if the table is absent.
    pub fn robotcar(&self) -> RobotcarSpec {
        self.robotcar.clone().unwrap_or_default()
    }

    /// Nordland options, defaults if the table is absent.
    pub fn nordland(&self) -> NordlandSpec {
        self.nordland.clone().unwrap_or_default()
    }

    /// TartanAir options, defaults if the table is absent.
    pub fn tartanair(&self) -> TartanairSpec {
        self.tartanair.clone().unwrap_or_default()
    }

    fn validated(self, origin: &str) -> Result<Self> {
        let fail = |message: String| DatasetError::Spec {
            origin: origin.to_string(),
            message,
        };
        if self.environments.is_empty() {
            return Err(fail("`environments` is empty".into()));
        }
        if let Some(epochs) = &self.epochs {
            if epochs.len() != self.environments.len() {
                return Err(fail(format!(
                    "`epochs` has {} entries but `environments` has {}",
                    epochs.len(),
                    self.environments.len()
                )));
            }
        }
        let mut seen = std::collections::HashSet::new();
        for env in &self.environments {
            if !seen.insert(env) {
                return Err(fail(format!("environment '{env}' is listed twice")));
            }
        }
        let [h, w] = self.image_size;
        if h < 8 || w < 8 {
            return Err(fail(format!(
                "`image_size` [{h}, {w}] is too small (at least 8×8)"
            )));
        }
        if self.batch_size == 0 {
            return Err(fail("`batch_size` must be at least 1".into()));
        }
        let foreign = [
            ("robotcar", self.robotcar.is_some(), Format::Robotcar),
            ("nordland", self.nordland.is_some(), Format::Nordland),
            ("tartanair", self.tartanair.is_some(), Format::Tartanair),
        ];
        for (table, present, format) in foreign {
            if present && format != self.format {
                return Err(fail(format!(
                    "table [{table}] does not apply to format {:?}",
                    self.format
                )));
            }
        }
        if let Some(r) = &self.robotcar {
            let ok = [
                r.train_pos_dist_m,
                r.train_neg_dist_m,
                r.test_dist_m,
                r.yaw_tol_deg,
            ]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0);
            if !ok || r.train_pos_dist_m > r.train_neg_dist_m {
                return Err(fail(
                    "[robotcar] distances and yaw tolerance must be positive, with \
                     train_pos_dist_m <= train_neg_dist_m"
                        .into(),
                ));
            }
        }
        if let Some(n) = &self.nordland {
            if n.train_pos_window >= n.train_neg_window {
                return Err(fail(
                    "[nordland] train_pos_window must be below train_neg_window".into(),
                ));
            }
            if n.crop_aspect.contains(&0) {
                return Err(fail("[nordland] crop_aspect must be positive".into()));
            }
            if n.train_sections.is_empty() || n.test_sections.is_empty() {
                return Err(fail("[nordland] section lists must not be empty".into()));
            }
        }
        if let Some(t) = &self.tartanair {
            let ok = [t.train_pos_siou, t.train_neg_siou, t.test_siou]
                .iter()
                .all(|v| v.is_finite());
            if !ok || t.difficulties.is_empty() {
                return Err(fail(
                    "[tartanair] needs finite sIoU cuts and at least one difficulty".into(),
                ));
            }
            for traj in &t.test_trajectories {
                if traj.split('/').count() != 3 {
                    return Err(fail(format!(
                        "[tartanair] test trajectory '{traj}' is not of the form env/Difficulty/Pxxx"
                    )));
                }
            }
        }
        Ok(self)
    }
}
