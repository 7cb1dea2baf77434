//! Frames as the memory sees them: a small serialisable id, with the geometry (for relevance)
//! and the decoded image looked up on demand. Checkpoints store ids only; images are decoded
//! again from the dataset on resume, with the same decoder, so they are bit-identical.

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use viper_datasets::{Dataset, Frame, FrameDecoder, FrameGeometry, RelevanceRule, Split};

/// One training frame: environment index and position in that environment's served
/// training frame list (the stream's `Batch::first + k`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct FrameId {
    /// Environment index in training order.
    pub env: usize,
    /// Position in the environment's served training frames.
    pub index: usize,
}

/// Geometry and images of the training frames of the environments seen so far.
pub struct FrameBook {
    rule: RelevanceRule,
    decoder: FrameDecoder,
    env_names: Vec<String>,
    frames: HashMap<usize, Vec<Frame>>,
    geometry: HashMap<usize, Vec<FrameGeometry>>,
    images: HashMap<FrameId, Arc<Vec<f32>>>,
}

impl FrameBook {
    /// An empty book decoding at `size` (`[H, W]`).
    pub fn new(dataset: &Dataset, size: [usize; 2]) -> Self {
        Self {
            rule: dataset.relevance_rule(),
            decoder: dataset.decoder(size),
            env_names: dataset.spec().environments.clone(),
            frames: HashMap::new(),
            geometry: HashMap::new(),
            images: HashMap::new(),
        }
    }

    /// Loads the training frames and their geometry of environment `env` (once).
    pub fn load_environment(&mut self, dataset: &Dataset, env: usize) -> anyhow::Result<()> {
        if self.geometry.contains_key(&env) {
            return Ok(());
        }
        let name = &self.env_names[env];
        let frames: Vec<&Frame> = dataset.frames(Split::Train, name)?;
        let geometry = dataset
            .geometries(name, &frames)
            .with_context(|| format!("geometry of the training frames of {name}"))?;
        self.frames
            .insert(env, frames.into_iter().cloned().collect());
        self.geometry.insert(env, geometry);
        Ok(())
    }

    /// The dataset's relevance rule.
    pub fn rule(&self) -> &RelevanceRule {
        &self.rule
    }

    /// Relevance of `a` to `b` (row = `a`).
    pub fn relevance(&self, a: &FrameId, b: &FrameId) -> f32 {
        match (self.geometry_of(a), self.geometry_of(b)) {
            (Some(ga), Some(gb)) => self.rule.relevance(ga, gb),
            _ => f32::NAN,
        }
    }

    fn geometry_of(&self, id: &FrameId) -> Option<&FrameGeometry> {
        self.geometry.get(&id.env)?.get(id.index)
    }

    /// Remembers an already decoded image.
    pub fn put_image(&mut self, id: FrameId, image: Vec<f32>) {
        self.images.insert(id, Arc::new(image));
    }

    /// The image of `id`, decoded from disk when not cached.
    pub fn image(&mut self, id: FrameId) -> anyhow::Result<Arc<Vec<f32>>> {
        if let Some(img) = self.images.get(&id) {
            return Ok(img.clone());
        }
        let frame = self
            .frames
            .get(&id.env)
            .and_then(|f| f.get(id.index))
            .with_context(|| {
                format!("frame {id:?} is not a training frame of a loaded environment")
            })?;
        let img = Arc::new(self.decoder.decode(frame)?.data);
        self.images.insert(id, img.clone());
        Ok(img)
    }

    /// Drops cached images not in `keep`, so memory use stays bounded by the replay memory.
    pub fn retain_images(&mut self, keep: &std::collections::HashSet<FrameId>) {
        self.images.retain(|id, _| keep.contains(id));
    }
}
