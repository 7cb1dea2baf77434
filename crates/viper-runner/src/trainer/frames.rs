//! Frames as the memory sees them: a small serialisable id, with the geometry (for relevance)
//! and the decoded image looked up on demand. Checkpoints store ids only; images are decoded
//! again from the dataset on resume, with the same decoder, so they are bit-identical.
//!
//! In a multi-dataset run each frame keeps its own dataset's relevance rule and decoder;
//! frames of different datasets are never relevant to each other (relevance 0: a negative
//! under every rule, whose negative cuts all admit 0).

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use viper_datasets::{Frame, FrameDecoder, FrameGeometry, RelevanceRule, Split};
use viper_memory::Cuts;

use super::memory_cuts;
use super::sequence::EnvSequence;

/// One training frame: (global) environment index and position in that environment's served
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
    /// Per dataset of the sequence.
    rules: Vec<RelevanceRule>,
    decoders: Vec<FrameDecoder>,
    /// Per global environment: its dataset.
    env_dataset: Vec<usize>,
    frames: HashMap<usize, Vec<Frame>>,
    geometry: HashMap<usize, Vec<FrameGeometry>>,
    images: HashMap<FrameId, Arc<Vec<f32>>>,
}

impl FrameBook {
    /// An empty book decoding at `size` (`[H, W]`).
    pub fn new(sequence: &EnvSequence, size: [usize; 2]) -> Self {
        let datasets = sequence.datasets();
        Self {
            rules: datasets.iter().map(|d| d.relevance_rule()).collect(),
            decoders: datasets.iter().map(|d| d.decoder(size)).collect(),
            env_dataset: sequence.envs().iter().map(|e| e.dataset).collect(),
            frames: HashMap::new(),
            geometry: HashMap::new(),
            images: HashMap::new(),
        }
    }

    /// Loads the training frames and their geometry of environment `env` (once).
    pub fn load_environment(&mut self, sequence: &EnvSequence, env: usize) -> anyhow::Result<()> {
        if self.geometry.contains_key(&env) {
            return Ok(());
        }
        let (dataset, e) = sequence.env(env);
        let frames: Vec<&Frame> = dataset.frames(Split::Train, &e.local)?;
        let geometry = dataset
            .geometries(&e.local, &frames)
            .with_context(|| format!("geometry of the training frames of {}", e.name))?;
        self.frames
            .insert(env, frames.into_iter().cloned().collect());
        self.geometry.insert(env, geometry);
        Ok(())
    }

    /// Index of the dataset of environment `env`.
    pub fn dataset_of(&self, env: usize) -> usize {
        self.env_dataset[env]
    }

    /// The relevance rule of `id`'s dataset.
    pub fn rule_of(&self, id: &FrameId) -> &RelevanceRule {
        &self.rules[self.dataset_of(id.env)]
    }

    /// Relevance of `a` to `b` (row = `a`); 0 across datasets.
    pub fn relevance(&self, a: &FrameId, b: &FrameId) -> f32 {
        match (self.geometry_of(a), self.geometry_of(b)) {
            _ if self.dataset_of(a.env) != self.dataset_of(b.env) => 0.0,
            (Some(ga), Some(gb)) => self.rule_of(a).relevance(ga, gb),
            _ => f32::NAN,
        }
    }

    /// The training cuts of the anchor whose relevance row over the memory's occupied slots is
    /// `row`, given the dataset index of every occupied slot (`slot_datasets`, same order).
    ///
    /// The memory hands the cut rule the row only, not the anchor. With one dataset that is
    /// all the rule needs. With several, any non-zero entry of the row is a frame of the
    /// anchor's own dataset (cross-dataset relevance is exactly 0), which names the rule; a row
    /// with no non-zero entry has no positive under any rule (every positive cut is above 0),
    /// so its cuts are NaN and the try fails, as it would with the anchor's own rule.
    pub fn cuts_for_row(&self, row: &[f32], slot_datasets: &[usize]) -> Cuts {
        if self.rules.len() == 1 {
            return memory_cuts(&self.rules[0], row);
        }
        match row.iter().position(|r| *r > 0.0) {
            Some(k) => memory_cuts(&self.rules[slot_datasets[k]], row),
            None => Cuts {
                pos: f32::NAN,
                neg: f32::NAN,
            },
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
        let decoder = &self.decoders[self.env_dataset[id.env]];
        let img = Arc::new(decoder.decode(frame)?.data);
        self.images.insert(id, img.clone());
        Ok(img)
    }

    /// Drops cached images not in `keep`, so memory use stays bounded by the replay memory.
    pub fn retain_images(&mut self, keep: &std::collections::HashSet<FrameId>) {
        self.images.retain(|id, _| keep.contains(id));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use viper_datasets::{Dataset, DatasetSpec};

    /// The quick synthetic RobotCar opened twice, under two spec names (the twin with a 10 m
    /// training positive radius): the same world, so geometry alone would make its frames
    /// relevant across the two "datasets".
    fn twin_robotcar(root: &std::path::Path) -> EnvSequence {
        let selection = viper_synth::Selection {
            robotcar: true,
            nordland: false,
            tartanair: false,
        };
        let cfg = viper_synth::SynthConfig::profile(viper_synth::Profile::Quick, 0);
        viper_synth::generate(root, &cfg, selection, false).unwrap();
        let text = include_str!("../../../../datasets-spec/synth-robotcar.toml");
        let a = DatasetSpec::from_toml_str(text, "a").unwrap();
        let b = DatasetSpec::from_toml_str(
            &text
                .replace("name = \"synth-robotcar\"", "name = \"twin\"")
                .replace("train_pos_dist_m = 20.0", "train_pos_dist_m = 10.0"),
            "b",
        )
        .unwrap();
        EnvSequence::new(vec![
            Dataset::open(root, a).unwrap(),
            Dataset::open(root, b).unwrap(),
        ])
        .unwrap()
    }

    #[test]
    fn frames_of_different_datasets_are_never_relevant_and_anchors_keep_their_rule() {
        let tmp = tempfile::tempdir().unwrap();
        let sequence = twin_robotcar(tmp.path());
        assert_eq!(sequence.len(), 6);
        assert_eq!(sequence.names()[3], "twin/sun");
        let mut book = FrameBook::new(&sequence, [32, 48]);
        book.load_environment(&sequence, 0).unwrap();
        book.load_environment(&sequence, 3).unwrap();
        // Frame k of env 0 and of env 3 are the same image of the same place.
        let a = FrameId { env: 0, index: 5 };
        let twin = FrameId { env: 3, index: 5 };
        // Same position and heading: 1 / (0 m + 1) = 1 within a dataset.
        assert_eq!(book.relevance(&a, &a), 1.0);
        assert_eq!(book.relevance(&twin, &twin), 1.0);
        assert_eq!(book.relevance(&a, &twin), 0.0);
        assert_eq!(book.relevance(&twin, &a), 0.0);
        assert_eq!(book.image(a).unwrap(), book.image(twin).unwrap());

        // The anchor's dataset is named by any non-zero entry of its row. RobotCar's cuts:
        // positive ≥ 1/(20+1), negative ≤ 1/(40+1); the twin's positive ≥ 1/(10+1).
        let first = book.cuts_for_row(&[0.3, 1.0, 0.0, 0.0], &[0, 0, 1, 1]);
        assert_eq!((first.pos, first.neg), (1.0 / 21.0, 1.0 / 41.0));
        let second = book.cuts_for_row(&[0.0, 0.0, 1.0, 0.3], &[0, 0, 1, 1]);
        assert_eq!((second.pos, second.neg), (1.0 / 11.0, 1.0 / 41.0));
        assert_eq!(second, memory_cuts(book.rule_of(&twin), &[]));
        // A row of zeros has no positive under any rule: the try fails (NaN cuts).
        assert!(book.cuts_for_row(&[0.0, 0.0], &[0, 1]).pos.is_nan());
    }
}
