//! Batches of one environment in sequence order, decoded on a background thread so the trainer
//! never waits on PNG decoding: a producer thread decodes batch k+1 (its frames in parallel with
//! rayon) while the consumer trains on batch k; a bounded channel keeps at most `prefetch`
//! decoded batches in memory. Dropping the stream stops the producer.

use crate::dataset::{served_len, Frame, Sequence};
use crate::decode::FrameDecoder;
use crate::error::{DatasetError, Result};
use rayon::prelude::*;
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;

/// One batch: consecutive frames of one sequence and their images.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Index of the sequence within the environment's split.
    pub sequence: usize,
    /// Position of the first frame within the environment's served frame list.
    pub first: usize,
    /// The frames (paths and metadata).
    pub frames: Vec<Frame>,
    /// `B×3×H×W` images, f32 in [0, 1].
    pub images: Vec<f32>,
    /// `[H, W]`.
    pub size: [usize; 2],
}

impl Batch {
    /// Number of frames in the batch.
    pub fn len(&self) -> usize {
        self.frames.len()
    }
    /// Whether the batch holds no frame (never produced by the stream).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// The batch layout of one environment: `(sequence index, first served position, frames)`.
pub fn plan_batches(
    sequences: &[Sequence],
    batch_size: usize,
    drop_last_batch: bool,
) -> Vec<(usize, usize, Vec<Frame>)> {
    let mut plan = Vec::new();
    let mut position = 0;
    for (s, sequence) in sequences.iter().enumerate() {
        let n = served_len(sequence.frames.len(), batch_size, drop_last_batch);
        for chunk in sequence.frames[..n].chunks(batch_size) {
            plan.push((s, position, chunk.to_vec()));
            position += chunk.len();
        }
    }
    plan
}

/// An iterator over decoded batches, produced on a background thread.
pub struct BatchStream {
    receiver: Option<Receiver<Result<Batch>>>,
    worker: Option<JoinHandle<()>>,
    total: usize,
}

impl BatchStream {
    /// Starts decoding `sequences` in order, `batch_size` frames per batch, at the decoder's size.
    pub fn new(
        sequences: &[Sequence],
        decoder: FrameDecoder,
        batch_size: usize,
        drop_last_batch: bool,
        prefetch: usize,
    ) -> Result<Self> {
        let plan = plan_batches(sequences, batch_size.max(1), drop_last_batch);
        let total = plan.len();
        let (sender, receiver) = sync_channel(prefetch.max(1));
        let worker = std::thread::Builder::new()
            .name("viper-decode".into())
            .spawn(move || {
                for (sequence, first, frames) in plan {
                    let size = decoder.size();
                    let decoded: Result<Vec<Vec<f32>>> = frames
                        .par_iter()
                        .map(|f| decoder.decode(f).map(|img| img.data))
                        .collect();
                    let batch = decoded.map(|images| Batch {
                        sequence,
                        first,
                        frames,
                        images: images.concat(),
                        size,
                    });
                    let failed = batch.is_err();
                    if sender.send(batch).is_err() || failed {
                        return; // consumer gone, or the error is delivered: stop
                    }
                }
            })
            .map_err(|e| DatasetError::Invalid(format!("cannot start the decode thread: {e}")))?;
        Ok(BatchStream {
            receiver: Some(receiver),
            worker: Some(worker),
            total,
        })
    }

    /// Number of batches the stream yields when nothing fails.
    pub fn batch_count(&self) -> usize {
        self.total
    }
}

impl Iterator for BatchStream {
    type Item = Result<Batch>;
    fn next(&mut self) -> Option<Self::Item> {
        self.receiver.as_ref()?.recv().ok()
    }
}

impl Drop for BatchStream {
    fn drop(&mut self) {
        // Dropping the receiver makes the producer's next send fail, so it exits promptly.
        self.receiver.take();
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}
