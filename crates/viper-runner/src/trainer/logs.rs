//! The run's machine-readable logs, one JSON object a line:
//!
//! * `steps.jsonl`: every optimizer step (environment, step, each loss term as weighted into the
//!   total, total gradient norm, the adaptive miner's ranks, memory stage sizes, images, seconds);
//!   what `cargo xtask figures` draws as training curves.
//! * `memory.jsonl`: the memory's composition (per stage: size, capacity, frames per environment)
//!   at the end of every environment (before the switch) and at the start of the next (after it).
//!
//! Lines past the last checkpoint are dropped on resume ([`truncate_steps_after`]), so a resumed
//! run's log equals an uninterrupted one's.

use std::collections::BTreeMap;
use std::io::{BufRead, Write};
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use viper_memory::{AnyMemory, BalancedPairMemory, ReplayMemory, Stage};
use viper_mining::AnyMiner;

use super::FrameId;

/// One optimizer step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Environment name.
    pub env: String,
    /// Environment index in training order.
    pub env_index: usize,
    /// Epoch within the environment (0-based).
    pub epoch: usize,
    /// Incoming batch within the epoch (0-based).
    pub batch: usize,
    /// Global optimizer step (1-based).
    pub step: u64,
    /// Images through the model.
    pub images: usize,
    /// Each term's contribution to the total (λ · term; `triplet` unweighted).
    pub losses: BTreeMap<String, f64>,
    /// The loss minimised.
    pub total: f64,
    /// L2 norm of the gradient over every trainable parameter.
    pub grad_norm: f64,
    /// The adaptive miner's ranks used by this step (`None` for other miners).
    pub miner_rank: Option<MinerRank>,
    /// Occupied slots per memory stage.
    pub memory: BTreeMap<String, usize>,
    /// Wall seconds of the step (insertion, sampling, forward, backward, update).
    pub seconds: f64,
}

/// Ranks of the adaptive miner (0 = hardest).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MinerRank {
    /// Positive rank.
    pub positive: usize,
    /// Negative rank.
    pub negative: usize,
}

impl MinerRank {
    /// The ranks the miner will use next, if it is adaptive.
    pub fn of(miner: &AnyMiner) -> Option<MinerRank> {
        match miner {
            AnyMiner::Adaptive(m) => Some(MinerRank {
                positive: m.positive_rank(),
                negative: m.negative_rank(),
            }),
            _ => None,
        }
    }
}

/// One stage of a memory at one moment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageContents {
    /// Occupied slots.
    pub size: usize,
    /// Slots.
    pub capacity: usize,
    /// Frames per environment name (environments with none left out).
    pub environments: BTreeMap<String, usize>,
}

/// The memory's composition at an environment boundary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MemoryRecord {
    /// `end` (after training `env`, before the switch) or `start` (after the switch to `env`).
    pub when: String,
    /// Environment name.
    pub env: String,
    /// Environment index.
    pub env_index: usize,
    /// Frames written to the memory during the environment so far.
    pub writes: u64,
    /// Per stage (`sensory`, `working`, `long_term`; `queue`; InCloud's `pairs`).
    pub stages: BTreeMap<String, StageContents>,
}

fn count_envs<'a>(
    ids: impl Iterator<Item = &'a FrameId>,
    names: &[String],
) -> BTreeMap<String, usize> {
    let mut out = BTreeMap::new();
    for id in ids {
        let name = names
            .get(id.env)
            .cloned()
            .unwrap_or_else(|| id.env.to_string());
        *out.entry(name).or_insert(0) += 1;
    }
    out
}

/// Stage name → items of that stage.
fn stages(memory: &AnyMemory<FrameId>) -> Vec<(&'static str, usize, Vec<&FrameId>)> {
    match memory {
        AnyMemory::Naive(q) => vec![("queue", q.store().capacity(), q.items_oldest_first())],
        AnyMemory::MultiStage(m) => {
            let c = m.config();
            vec![
                ("sensory", c.sensory, m.stage_items(Stage::Sensory)),
                ("working", c.working, m.stage_items(Stage::Working)),
                ("long_term", c.long_term, m.stage_items(Stage::LongTerm)),
            ]
        }
    }
}

/// Occupied slots per stage (what a step record holds).
pub fn stage_sizes(
    memory: &AnyMemory<FrameId>,
    pairs: Option<&BalancedPairMemory<FrameId>>,
) -> BTreeMap<String, usize> {
    let mut out: BTreeMap<String, usize> = stages(memory)
        .into_iter()
        .map(|(name, _, items)| (name.to_string(), items.len()))
        .collect();
    if let Some(p) = pairs {
        out.insert("pairs".into(), p.len());
    }
    out
}

/// The full composition (what a memory record holds).
pub fn composition(
    memory: &AnyMemory<FrameId>,
    pairs: Option<&BalancedPairMemory<FrameId>>,
    names: &[String],
) -> BTreeMap<String, StageContents> {
    let mut out: BTreeMap<String, StageContents> = stages(memory)
        .into_iter()
        .map(|(name, capacity, items)| {
            let contents = StageContents {
                size: items.len(),
                capacity,
                environments: count_envs(items.into_iter(), names),
            };
            (name.to_string(), contents)
        })
        .collect();
    if let Some(p) = pairs {
        let contents = StageContents {
            size: p.len(),
            capacity: p.capacity(),
            environments: count_envs(p.pairs().iter().map(|p| &p.anchor), names),
        };
        out.insert("pairs".into(), contents);
    }
    out
}

/// Appends one JSON line to `path`.
pub fn append_line<T: Serialize>(path: &Path, record: &T) -> anyhow::Result<()> {
    let mut line = serde_json::to_string(record)?;
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    f.write_all(line.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Keeps only the lines of a JSON Lines log that parse and that `keep` accepts (atomic
/// rewrite); a missing log is left missing.
fn retain_lines(path: &Path, keep: impl Fn(&serde_json::Value) -> bool) -> anyhow::Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut kept = String::new();
    for line in std::io::BufReader::new(file).lines() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        // A line cut short by a kill is not valid JSON: dropped with everything after the
        // checkpoint.
        match serde_json::from_str::<serde_json::Value>(&line) {
            Ok(v) if keep(&v) => {
                kept.push_str(&line);
                kept.push('\n');
            }
            _ => {}
        }
    }
    crate::atomic::write_bytes(path, kept.as_bytes())
}

/// Drops the step records after `step` (resume from a checkpoint taken at that step).
pub fn truncate_steps_after(path: &Path, step: u64) -> anyhow::Result<()> {
    retain_lines(path, |v| v["step"].as_u64().is_some_and(|s| s <= step))
}

/// Drops the memory records of environments not finished at the checkpoint: an `end` record
/// of `env ≥ env_done` or a `start` record of `env > started` (`started` = the environment
/// whose start the checkpoint includes, if any).
pub fn truncate_memory_after(
    path: &Path,
    env_done: usize,
    started: Option<usize>,
) -> anyhow::Result<()> {
    retain_lines(path, |v| {
        let env = v["env_index"].as_u64().unwrap_or(u64::MAX) as usize;
        match v["when"].as_str() {
            Some("end") => env < env_done,
            Some("start") => env < env_done || Some(env) == started,
            _ => false,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use viper_memory::{MultiStageBank, MultiStageConfig};

    fn names() -> Vec<String> {
        vec!["a".into(), "b".into()]
    }

    #[test]
    fn composition_counts_frames_per_stage_and_environment() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let config = MultiStageConfig {
            sensory: 4,
            working: 3,
            long_term: 2,
            ..MultiStageConfig::default()
        };
        let mut bank = AnyMemory::MultiStage(MultiStageBank::new(config).unwrap());
        let rel = |_: &FrameId, _: &FrameId| 0.0;
        let ids = |env: usize, n: usize| (0..n).map(|index| FrameId { env, index }).collect();
        bank.insert_batch(ids(0, 10), &rel, &mut rng);
        let c = composition(&bank, None, &names());
        assert_eq!((c["sensory"].size, c["sensory"].capacity), (4, 4));
        assert_eq!(c["working"].size, 3, "6 frames left the sensory FIFO");
        assert_eq!(c["long_term"].size, 0);
        assert_eq!(c["sensory"].environments["a"], 4);
        bank.begin_environment(&mut rng);
        bank.insert_batch(ids(1, 5), &rel, &mut rng);
        let c = composition(&bank, None, &names());
        assert_eq!(c["long_term"].environments["a"], 2);
        assert_eq!(c["sensory"].environments["b"], 4);
        assert_eq!(c["working"].environments["b"], 1);
        assert!(!c["working"].environments.contains_key("a"));
        let sizes = stage_sizes(&bank, None);
        assert_eq!(
            (sizes["sensory"], sizes["working"], sizes["long_term"]),
            (4, 1, 2)
        );
    }

    #[test]
    fn resume_truncation_keeps_what_the_checkpoint_covers() {
        let dir = tempfile::tempdir().unwrap();
        let steps = dir.path().join("steps.jsonl");
        let mut text = String::new();
        for s in 1..=5 {
            text.push_str(&format!("{{\"step\":{s}}}\n"));
        }
        text.push_str("{\"step\":6, \"los"); // cut short by a kill
        std::fs::write(&steps, text).unwrap();
        truncate_steps_after(&steps, 3).unwrap();
        let kept = std::fs::read_to_string(&steps).unwrap();
        assert_eq!(kept, "{\"step\":1}\n{\"step\":2}\n{\"step\":3}\n");

        let memory = dir.path().join("memory.jsonl");
        let line =
            |when: &str, env: usize| format!("{{\"when\":\"{when}\",\"env_index\":{env}}}\n");
        let all = [
            line("start", 0),
            line("end", 0),
            line("start", 1),
            line("end", 1),
            line("start", 2),
        ]
        .concat();
        std::fs::write(&memory, &all).unwrap();
        // checkpoint inside environment 1 (started): keep env 0 and the start of 1
        truncate_memory_after(&memory, 1, Some(1)).unwrap();
        let kept = std::fs::read_to_string(&memory).unwrap();
        assert_eq!(
            kept,
            [line("start", 0), line("end", 0), line("start", 1)].concat()
        );
    }
}

/// The losses of one environment's steps, for the line `train.log` gets when it ends.
#[derive(Debug, Clone, PartialEq)]
pub struct LossSummary {
    /// Steps logged.
    pub steps: usize,
    /// Total loss of the first step.
    pub first: f64,
    /// Mean total loss.
    pub mean: f64,
    /// Total loss of the last step.
    pub last: f64,
}

/// Summarises the `steps.jsonl` lines of environment `env_index` (`None` when it has none).
/// A resumed run's `steps.jsonl` is truncated to its checkpoint, so this covers every step of
/// the environment exactly once.
pub fn loss_summary(path: &Path, env_index: usize) -> anyhow::Result<Option<LossSummary>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let losses: Vec<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["env_index"].as_u64() == Some(env_index as u64))
        .filter_map(|v| v["total"].as_f64())
        .collect();
    let (Some(&first), Some(&last)) = (losses.first(), losses.last()) else {
        return Ok(None);
    };
    Ok(Some(LossSummary {
        steps: losses.len(),
        first,
        mean: losses.iter().sum::<f64>() / losses.len() as f64,
        last,
    }))
}

/// `1h02m`, `3m05s`, `12s`: a duration for progress lines.
pub fn short_duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match (s / 3600, (s / 60) % 60, s % 60) {
        (0, 0, sec) => format!("{sec}s"),
        (0, m, sec) => format!("{m}m{sec:02}s"),
        (h, m, _) => format!("{h}h{m:02}m"),
    }
}

#[cfg(test)]
mod summary_tests {
    use super::*;

    #[test]
    fn loss_summary_covers_one_environment() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("steps.jsonl");
        std::fs::write(
            &p,
            "{\"env_index\":0,\"total\":1.0}\n{\"env_index\":1,\"total\":4.0}\n\
             {\"env_index\":1,\"total\":2.0}\nnot json\n",
        )
        .unwrap();
        let s = loss_summary(&p, 1).unwrap().unwrap();
        assert_eq!((s.steps, s.first, s.mean, s.last), (2, 4.0, 3.0, 2.0));
        assert_eq!(loss_summary(&p, 2).unwrap(), None);
        assert_eq!(loss_summary(&dir.path().join("none"), 0).unwrap(), None);
        assert_eq!(short_duration(12.4), "12s");
        assert_eq!(short_duration(185.0), "3m05s");
        assert_eq!(short_duration(3720.0), "1h02m");
    }
}
