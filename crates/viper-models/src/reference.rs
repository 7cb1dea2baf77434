//! Import of whole models trained by the public PyTorch code: AirLoop (`sair-lab/AirLoop`,
//! VGG-19 + GeM) and the official VIPeR release (VGG-19 + GeM or NetVLADLoupe). Both save
//! `FeatureNet.state_dict()` (see [`crate::pth`] for the file), whose names map onto ours:
//!
//! | reference (`module.` stripped)        | ours                         |
//! |---------------------------------------|------------------------------|
//! | `features.{i}.weight/bias`            | the same (torchvision VGG-19) |
//! | `global_desc.whiten.{0,2}.weight/bias` | `aggregator.mlp.{0,2}.*` (GeM) |
//! | `global_desc.{cluster_weights, cluster_weights2, hidden1_weights, bn1.*, bn2.*}` | `aggregator.*` (NetVLADLoupe) |
//!
//! No tensor is transposed: our Linear keeps PyTorch's `[out, in]`, and our NetVLADLoupe
//! keeps PointNetVLAD's layouts (`hidden1_weights [C·K, d]` used as `x @ W`, the VLAD vector
//! flattened C-major as theirs). BatchNorm's `num_batches_tracked` counters are ignored.

use crate::model::{AggregatorKind, Model};
use crate::profile::BackboneKind;
use crate::pth::StateDict;
use anyhow::bail;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::str::FromStr;

/// Which code wrote the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceSource {
    /// `sair-lab/AirLoop`: VGG-19 + GeM only.
    AirLoop,
    /// The official VIPeR code (`X-mak/VIPeR_code`): VGG-19 + GeM or NetVLADLoupe.
    ViperOfficial,
}

impl ReferenceSource {
    /// Every source with its command-line name.
    pub const ALL: [(&'static str, ReferenceSource); 2] = [
        ("airloop", ReferenceSource::AirLoop),
        ("viper-official", ReferenceSource::ViperOfficial),
    ];

    fn label(self) -> &'static str {
        match self {
            ReferenceSource::AirLoop => "an AirLoop",
            ReferenceSource::ViperOfficial => "an official VIPeR",
        }
    }
}

impl FromStr for ReferenceSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .iter()
            .find(|(n, _)| *n == s)
            .map(|(_, k)| *k)
            .ok_or_else(|| format!("unknown source '{s}' (expected airloop or viper-official)"))
    }
}

/// What [`import_reference`] loaded.
#[derive(Debug, Clone)]
pub struct ReferenceImport {
    /// Tensors set in the model (all of them).
    pub loaded: usize,
    /// File tensors deliberately not used (BatchNorm `num_batches_tracked`).
    pub ignored: Vec<String>,
    /// The checkpoint-dict key the state dict was under (`None`: a bare state dict).
    pub key: Option<String>,
    /// Whether the names had DataParallel's `module.` prefix.
    pub stripped_module: bool,
}

/// Our name of a reference tensor (`module.` already stripped), if it has one.
pub fn our_name(aggregator: AggregatorKind, name: &str) -> Option<String> {
    if name.starts_with("features.") {
        return Some(name.to_string());
    }
    let rest = name.strip_prefix("global_desc.")?;
    match aggregator {
        AggregatorKind::Gem => rest
            .strip_prefix("whiten.")
            .map(|r| format!("aggregator.mlp.{r}")),
        AggregatorKind::NetVlad if !rest.starts_with("whiten.") => {
            Some(format!("aggregator.{rest}"))
        }
        _ => None,
    }
}

/// The reference name of one of our tensors (inverse of [`our_name`]).
pub fn reference_name(aggregator: AggregatorKind, ours: &str) -> String {
    match ours.strip_prefix("aggregator.") {
        None => ours.to_string(),
        Some(rest) => match (aggregator, rest.strip_prefix("mlp.")) {
            (AggregatorKind::Gem, Some(r)) => format!("global_desc.whiten.{r}"),
            _ => format!("global_desc.{rest}"),
        },
    }
}

fn ignored(name: &str) -> bool {
    name.ends_with(".num_batches_tracked")
}

/// Set every tensor of `model` from the reference checkpoint `path`. Every problem is
/// reported at once, in one error naming the file: each model tensor the file lacks, each
/// file tensor that matches nothing, each shape mismatch and each non-float tensor. The
/// model is left unchanged when that happens.
pub fn import_reference(
    model: &Model,
    source: ReferenceSource,
    path: &Path,
) -> anyhow::Result<ReferenceImport> {
    let agg = model.aggregator();
    let profile = model.profile();
    match (source, agg) {
        (ReferenceSource::AirLoop, AggregatorKind::NetVlad) => bail!(
            "AirLoop has no NetVLAD head (its FeatureNet is VGG-19 + GeM): use --aggregator gem, \
             or --from viper-official for a NetVLADLoupe checkpoint of the official VIPeR code"
        ),
        (_, AggregatorKind::Gem | AggregatorKind::NetVlad) => {}
        _ => bail!(
            "importing supports --aggregator gem or netvlad (the reference code's heads), not '{}'",
            agg.name()
        ),
    }
    if profile.backbone != BackboneKind::Vgg19 {
        bail!(
            "profile '{}' has a DINOv2 backbone; importing reads the VGG-19 FeatureNet of the \
             reference code (use a VGG-19 profile such as paper)",
            profile.name
        );
    }
    let sd = StateDict::open(path)?;
    let expected = model.expected_shapes(&|_| true);
    let (mut matched, mut ignored_names) = (BTreeMap::new(), Vec::new());
    let (mut unmatched, mut wrong_shape, mut not_float) = (Vec::new(), Vec::new(), Vec::new());
    for name in sd.names() {
        let target = our_name(agg, name).filter(|o| expected.contains_key(o));
        let Some(ours) = target else {
            if ignored(name) {
                ignored_names.push(name.to_string());
            } else {
                unmatched.push(name.to_string());
            }
            continue;
        };
        let shape = sd.shape(name).unwrap_or_default();
        if !sd.is_float(name) {
            let dtype = sd.info(name).map(|i| i.dtype);
            not_float.push(format!("{name} ({dtype:?})"));
        } else if shape != expected[&ours] {
            wrong_shape.push(format!(
                "{name} is {shape:?}, the model's {ours} is {:?}",
                expected[&ours]
            ));
        }
        matched.insert(ours, name.to_string());
    }
    let mut missing: Vec<String> = expected
        .iter()
        .filter(|(o, _)| !matched.contains_key(*o))
        .map(|(o, s)| format!("{} {s:?}", reference_name(agg, o)))
        .collect();
    missing.sort();
    if !(missing.is_empty()
        && unmatched.is_empty()
        && wrong_shape.is_empty()
        && not_float.is_empty())
    {
        let mut msg = format!(
            "{}: cannot import as {} {} model for profile '{}':",
            path.display(),
            source.label(),
            agg.name(),
            profile.name
        );
        for (what, list) in [
            ("missing from the file", &missing),
            ("in the file but matching nothing in the model", &unmatched),
            ("wrong shape", &wrong_shape),
            ("not a float tensor", &not_float),
        ] {
            if !list.is_empty() {
                msg.push_str(&format!("\n  {what} ({}): {}", list.len(), list.join(", ")));
            }
        }
        msg.push_str(&hint(agg, &sd, &wrong_shape));
        bail!(msg);
    }
    let names: BTreeSet<&String> = matched.keys().collect();
    for ours in &names {
        let t = sd.tensor(&matched[*ours])?;
        model.set_tensor(ours, &t)?;
    }
    Ok(ReferenceImport {
        loaded: names.len(),
        ignored: ignored_names,
        key: sd.key.clone(),
        stripped_module: sd.stripped_module,
    })
}

fn hint(agg: AggregatorKind, sd: &StateDict, wrong_shape: &[String]) -> String {
    let has = |n: &str| sd.names().any(|x| x == n);
    if agg == AggregatorKind::Gem && has("global_desc.cluster_weights") {
        return "\n  (the file holds a NetVLADLoupe head: use --aggregator netvlad)".into();
    }
    if agg == AggregatorKind::NetVlad && has("global_desc.whiten.0.weight") {
        return "\n  (the file holds a GeM head: use --aggregator gem)".into();
    }
    if !wrong_shape.is_empty() {
        return "\n  (the profile's widths differ from the file's: the reference code's models \
                match profile 'paper', or give a profile TOML with the file's widths)"
            .into();
    }
    String::new()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_map_both_ways() {
        let cases = [
            (
                AggregatorKind::Gem,
                "features.34.weight",
                "features.34.weight",
            ),
            (
                AggregatorKind::Gem,
                "global_desc.whiten.2.bias",
                "aggregator.mlp.2.bias",
            ),
            (
                AggregatorKind::NetVlad,
                "global_desc.hidden1_weights",
                "aggregator.hidden1_weights",
            ),
            (
                AggregatorKind::NetVlad,
                "global_desc.bn2.running_var",
                "aggregator.bn2.running_var",
            ),
        ];
        for (agg, theirs, ours) in cases {
            assert_eq!(our_name(agg, theirs).as_deref(), Some(ours));
            assert_eq!(reference_name(agg, ours), theirs);
        }
        assert_eq!(
            our_name(AggregatorKind::Gem, "global_desc.cluster_weights"),
            None
        );
        assert_eq!(
            our_name(AggregatorKind::NetVlad, "global_desc.whiten.0.weight"),
            None
        );
        assert_eq!(our_name(AggregatorKind::Gem, "classifier.0.weight"), None);
    }
}
