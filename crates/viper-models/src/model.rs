//! A place-recognition model: backbone + aggregator, its parameters, save/load and import.

use crate::anyloc::AnyLocVlad;
use crate::gem::GemHead;
use crate::layers::Mode;
use crate::netvlad::{NetVladClassic, NetVladLoupe};
use crate::profile::{BackboneKind, ModelProfile};
use crate::store::{is_buffer, ParamStore};
use crate::vgg::Vgg19Features;
use crate::vit::DinoVit;
use crate::weights::{read_checked, read_metadata, write_atomic};
use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::str::FromStr;

/// The aggregation head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AggregatorKind {
    /// AirLoop GeM (p = 3 fixed, signed cube root) + MLP.
    Gem,
    /// Standard GeM with learnable p + MLP.
    GemLearnable,
    /// NetVLADLoupe (VIPeR's NetVLAD).
    NetVlad,
    /// Classic NetVLAD with k-means init + projection.
    NetVladClassic,
    /// AnyLoc hard VLAD over a k-means vocabulary (no training).
    AnyLoc,
}

impl AggregatorKind {
    /// Every kind with its command-line name.
    pub const ALL: [(&'static str, AggregatorKind); 5] = [
        ("gem", AggregatorKind::Gem),
        ("gem-learnable", AggregatorKind::GemLearnable),
        ("netvlad", AggregatorKind::NetVlad),
        ("netvlad-classic", AggregatorKind::NetVladClassic),
        ("anyloc", AggregatorKind::AnyLoc),
    ];

    /// The command-line / metadata name.
    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, k)| *k == self)
            .map(|(n, _)| *n)
            .unwrap_or("?")
    }
}

impl FromStr for AggregatorKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .iter()
            .find(|(n, _)| *n == s)
            .map(|(_, k)| *k)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|(n, _)| *n).collect();
                format!(
                    "unknown aggregator '{s}' (expected one of: {})",
                    names.join(", ")
                )
            })
    }
}

enum Backbone {
    Vgg(Vgg19Features),
    Vit(Box<DinoVit>),
}

enum Head {
    Gem(GemHead),
    Loupe(NetVladLoupe),
    Classic(NetVladClassic),
    AnyLoc(AnyLocVlad),
}

/// What [`Model::import_backbone`] did.
#[derive(Debug, Clone)]
pub struct ImportReport {
    /// Tensors loaded into the backbone.
    pub loaded: usize,
    /// File tensors deliberately not used (classifier, final norm, later blocks, …).
    pub ignored: Vec<String>,
    /// File tensors that match nothing in the model (probably a different architecture).
    pub unexpected: Vec<String>,
}

/// Backbone + aggregator with all tensors in one [`ParamStore`].
pub struct Model {
    profile: ModelProfile,
    aggregator: AggregatorKind,
    seed: u64,
    dtype: DType,
    device: Device,
    store: ParamStore,
    backbone: Backbone,
    head: Head,
    frozen: bool,
}

/// Metadata keys written into saved models.
/// One metadata entry (safetensors serialises its metadata map in hash order, so a single
/// key keeps saved files byte-identical for identical models): a JSON object with
/// `aggregator` and `profile` (the profile TOML), keys sorted.
const META_KEY: &str = "viper";

impl Model {
    /// Build a model with seeded PyTorch-default initial values.
    pub fn new(
        profile: &ModelProfile,
        aggregator: AggregatorKind,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let store = ParamStore::new(seed);
        let vb = store.var_builder(dtype, device);
        let backbone = match profile.backbone {
            BackboneKind::Vgg19 => Backbone::Vgg(Vgg19Features::new(vb.clone(), profile.channels)?),
            BackboneKind::Dinov2 => {
                let v = profile
                    .vit
                    .as_ref()
                    .context("profile has backbone = \"dinov2\" but no [vit] table")?;
                Backbone::Vit(Box::new(DinoVit::new(vb.clone(), v, v.imagenet_normalize)?))
            }
        };
        let (c, k, d) = (
            profile.feature_dim(),
            profile.netvlad_clusters,
            profile.descriptor_dim,
        );
        let hv = vb.pp("aggregator");
        let head = match aggregator {
            AggregatorKind::Gem => Head::Gem(GemHead::new(hv, c, profile.mlp_hidden, d, false)?),
            AggregatorKind::GemLearnable => {
                Head::Gem(GemHead::new(hv, c, profile.mlp_hidden, d, true)?)
            }
            AggregatorKind::NetVlad => Head::Loupe(NetVladLoupe::new(
                hv,
                c,
                k,
                d,
                profile.netvlad_normalize_input,
            )?),
            AggregatorKind::NetVladClassic => Head::Classic(NetVladClassic::new(hv, c, k, d)?),
            AggregatorKind::AnyLoc => Head::AnyLoc(AnyLocVlad::new(hv, c, k)?),
        };
        Ok(Self {
            profile: profile.clone(),
            aggregator,
            seed,
            dtype,
            device: device.clone(),
            store,
            backbone,
            head,
            frozen: false,
        })
    }

    /// The profile.
    pub fn profile(&self) -> &ModelProfile {
        &self.profile
    }

    /// The aggregator kind.
    pub fn aggregator(&self) -> AggregatorKind {
        self.aggregator
    }

    /// Tensor dtype of the parameters.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Device of the parameters.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Dimension of the descriptors [`Self::forward`] returns (K·C for AnyLoc).
    pub fn descriptor_dim(&self) -> usize {
        match self.aggregator {
            AggregatorKind::AnyLoc => self.profile.netvlad_clusters * self.profile.feature_dim(),
            _ => self.profile.descriptor_dim,
        }
    }

    fn backbone_trainable(&self) -> bool {
        match &self.profile.vit {
            Some(v) if self.profile.backbone == BackboneKind::Dinov2 => v.trainable,
            _ => true,
        }
    }

    /// Local features B×N×C of NCHW images (N = positions of the feature map, row-major).
    pub fn local_features(&self, images: &Tensor) -> anyhow::Result<Tensor> {
        let (_, ch, h, w) = images.dims4().context("images must be a B×3×H×W tensor")?;
        if ch != 3 {
            bail!("images must have 3 channels (RGB), got {ch}");
        }
        let min = match (&self.backbone, &self.profile.vit) {
            (Backbone::Vit(_), Some(v)) => v.patch_size,
            _ => 16,
        };
        if h < min || w < min {
            bail!("images of {h}×{w} are too small for this backbone (at least {min}×{min})");
        }
        let images = images.to_dtype(self.dtype)?;
        let x = match &self.backbone {
            Backbone::Vgg(v) => v
                .forward(&images)?
                .flatten_from(2)?
                .transpose(1, 2)?
                .contiguous()?,
            Backbone::Vit(v) => v.forward(&images)?,
        };
        Ok(if self.backbone_trainable() {
            x
        } else {
            x.detach()
        })
    }

    /// Descriptors B×d of NCHW RGB images in \[0, 1\]. `Mode::Train` uses and updates the
    /// BatchNorm batch statistics (NetVLAD); `Mode::Eval` uses the running ones.
    pub fn forward(&self, images: &Tensor, mode: Mode) -> anyhow::Result<Tensor> {
        let x = self.local_features(images)?;
        let g = match &self.head {
            Head::Gem(h) => h.forward(&x)?,
            Head::Loupe(h) => h.forward(&x, mode)?,
            Head::Classic(h) => h.forward(&x)?,
            Head::AnyLoc(h) => h.forward(&x)?,
        };
        Ok(if self.frozen { g.detach() } else { g })
    }

    /// Every tensor (parameters and BatchNorm statistics) with its name, sorted.
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        self.store
            .vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect()
    }

    /// The trainable variables with their names, sorted: everything except BatchNorm
    /// statistics, AnyLoc's vocabulary and a frozen backbone. Empty for a teacher copy.
    pub fn trainable_vars(&self) -> Vec<(String, Var)> {
        if self.frozen {
            return Vec::new();
        }
        let backbone_trainable = self.backbone_trainable();
        self.store
            .vars()
            .into_iter()
            .filter(|(n, _)| !is_buffer(n) && n != "aggregator.vocabulary")
            .filter(|(n, _)| backbone_trainable || n.starts_with("aggregator."))
            .collect()
    }

    /// A deep copy with no trainable variables whose outputs carry no gradient: the
    /// distillation teacher.
    pub fn frozen_copy(&self) -> anyhow::Result<Model> {
        let mut m = Model::new(
            &self.profile,
            self.aggregator,
            self.seed,
            self.dtype,
            &self.device,
        )?;
        for (name, t) in self.named_tensors() {
            if let Some(v) = m.store.get(&name) {
                v.set(&t.copy()?)?;
            }
        }
        m.frozen = true;
        Ok(m)
    }

    pub(crate) fn expected_shapes(
        &self,
        filter: &dyn Fn(&str) -> bool,
    ) -> BTreeMap<String, Vec<usize>> {
        self.store
            .vars()
            .into_iter()
            .filter(|(n, _)| filter(n))
            .map(|(n, v)| (n, v.dims().to_vec()))
            .collect()
    }

    /// Overwrite the tensor `name` (same shape; converted to the model's dtype).
    pub(crate) fn set_tensor(&self, name: &str, t: &Tensor) -> anyhow::Result<()> {
        let var = self
            .store
            .get(name)
            .with_context(|| format!("no tensor {name} in the model"))?;
        var.set(&t.to_dtype(self.dtype)?.to_device(&self.device)?)?;
        Ok(())
    }

    /// Save every tensor (f32) with the aggregator and profile as metadata, atomically.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let profile = toml::to_string(&self.profile).context("cannot encode the profile")?;
        let info = BTreeMap::from([
            ("aggregator", self.aggregator.name().to_string()),
            ("profile", profile),
        ]);
        let meta = HashMap::from([(META_KEY.to_string(), serde_json::to_string(&info)?)]);
        write_atomic(path, &self.named_tensors(), meta)
    }

    /// Load a whole model saved by [`Self::save`]: every tensor must be present with its
    /// shape, and no other tensor may be in the file.
    pub fn load(&self, path: &Path) -> anyhow::Result<()> {
        let info: Option<serde_json::Value> = read_metadata(path)?
            .get(META_KEY)
            .and_then(|v| serde_json::from_str(v).ok());
        if let Some(agg) = info.as_ref().and_then(|v| v["aggregator"].as_str()) {
            if agg != self.aggregator.name() {
                bail!(
                    "{}: saved with aggregator '{agg}', but the model uses '{}'",
                    path.display(),
                    self.aggregator.name()
                );
            }
        }
        let all = self.expected_shapes(&|_| true);
        let file = read_checked(path, &all, self.dtype, &self.device, &|_| false)?;
        if !file.unexpected.is_empty() {
            bail!(
                "{}: tensor(s) not in this model: {}",
                path.display(),
                file.unexpected.join(", ")
            );
        }
        for (name, t) in file.tensors {
            self.store.get(&name).context("tensor vanished")?.set(&t)?;
        }
        Ok(())
    }

    /// Load backbone weights with the reference names (torchvision `features.{i}.*` for
    /// VGG-19, facebookresearch/timm names for DINOv2), leaving the aggregator as is. The
    /// classifier (VGG) or the unused tail (ViT) is ignored; other unknown names are
    /// reported. Missing, mis-shaped or non-float tensors are errors naming the tensor.
    pub fn import_backbone(&self, path: &Path) -> anyhow::Result<ImportReport> {
        let expected = self.expected_shapes(&|n| !n.starts_with("aggregator."));
        let ignore = |n: &str| match &self.backbone {
            Backbone::Vgg(_) => n.starts_with("classifier."),
            Backbone::Vit(v) => v.is_unused_checkpoint_tensor(n),
        };
        let file = read_checked(path, &expected, self.dtype, &self.device, &ignore).map_err(|e| {
            if self.profile.backbone == BackboneKind::Vgg19 && e.to_string().contains("has shape") {
                e.context(format!(
                    "profile '{}' has VGG widths {:?}; torchvision's VGG-19 matches profile 'paper'",
                    self.profile.name, self.profile.channels
                ))
            } else {
                e
            }
        })?;
        let loaded = file.tensors.len();
        for (name, t) in file.tensors {
            self.store.get(&name).context("tensor vanished")?.set(&t)?;
        }
        Ok(ImportReport {
            loaded,
            ignored: file.ignored,
            unexpected: file.unexpected,
        })
    }

    /// Sample `per_image` random local features from each image (n·per_image × C), for
    /// k-means initialisation; positions drawn with a `ChaCha8Rng` from `seed`.
    pub fn sample_local_features(
        &self,
        images: &Tensor,
        per_image: usize,
        seed: u64,
    ) -> anyhow::Result<Tensor> {
        let x = self.local_features(images)?.detach();
        let (b, n, _) = x.dims3()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut rows = Vec::with_capacity(b * per_image);
        for i in 0..b {
            for _ in 0..per_image {
                rows.push((i * n + rng.random_range(0..n)) as u32);
            }
        }
        let idx = Tensor::from_vec(rows, b * per_image, &self.device)?;
        let c = x.dim(2)?;
        Ok(x.reshape((b * n, c))?.index_select(&idx, 0)?)
    }

    /// Initialise what is fitted from data: the classic NetVLAD's centroids and α (returns
    /// α), or AnyLoc's vocabulary (returns 0). `samples` are local features (n × C), e.g.
    /// from [`Self::sample_local_features`]. Other aggregators: an error.
    pub fn fit_from_features(&self, samples: &Tensor, seed: u64) -> anyhow::Result<f64> {
        match &self.head {
            Head::Classic(h) => Ok(h.init_from_features(samples, seed)?),
            Head::AnyLoc(h) => {
                h.fit(samples, seed)?;
                Ok(0.0)
            }
            _ => bail!(
                "aggregator '{}' has nothing to fit from features",
                self.aggregator.name()
            ),
        }
    }
}
