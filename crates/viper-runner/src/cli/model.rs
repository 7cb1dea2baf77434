//! `viper model names` (every tensor of a model with its shape) and `viper model init`
//! (write an initialised model, optionally with imported backbone weights and fitted
//! NetVLAD / AnyLoc clusters) and `viper model import` (a whole model from a `.pth` checkpoint
//! of the reference PyTorch code).

use super::describe::{build_model, list_images, load_batch};
use anyhow::bail;
use candle_core::Tensor;
use clap::{Args, Subcommand};
use std::path::PathBuf;
use viper_models::reference::{import_reference, ReferenceSource};

/// Arguments of `viper model`.
#[derive(Args)]
pub struct ModelArgs {
    #[command(subcommand)]
    command: ModelCommand,
}

#[derive(Subcommand)]
enum ModelCommand {
    /// List every tensor name and shape (parameters and BatchNorm statistics).
    Names(NamesArgs),
    /// Write an initialised model (.safetensors).
    Init(InitArgs),
    /// Convert a checkpoint of the reference PyTorch code (.pth) to a model (.safetensors).
    Import(ImportArgs),
}

#[derive(Args)]
struct ImportArgs {
    /// Which code wrote the checkpoint: airloop (VGG-19 + GeM) or viper-official (VGG-19 + GeM
    /// or NetVLADLoupe).
    #[arg(long = "from", value_name = "SOURCE")]
    source: String,
    /// The checkpoint (torch.save of the state dict, or of a dict holding it).
    #[arg(value_name = "FILE.pth")]
    file: PathBuf,
    /// Aggregator of the checkpoint: gem or netvlad.
    #[arg(long)]
    aggregator: String,
    /// Model profile: a built-in name (paper for the reference code's models) or a profile TOML.
    #[arg(long)]
    profile: String,
    /// Output model file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct NamesArgs {
    /// Model profile: a built-in name or a path to a profile TOML.
    #[arg(long)]
    profile: String,
    /// Aggregator: gem, gem-learnable, netvlad, netvlad-classic or anyloc.
    #[arg(long)]
    aggregator: String,
}

#[derive(Args)]
struct InitArgs {
    /// Model profile: a built-in name or a path to a profile TOML.
    #[arg(long)]
    profile: String,
    /// Aggregator: gem, gem-learnable, netvlad, netvlad-classic or anyloc.
    #[arg(long)]
    aggregator: String,
    /// Seed of the initial values.
    #[arg(long)]
    seed: u64,
    /// Output model file.
    #[arg(long)]
    out: PathBuf,
    /// Backbone weights with reference names (torchvision VGG-19 `features.{i}.*`, or a
    /// DINOv2 backbone); see docs/weights.md.
    #[arg(long)]
    backbone: Option<PathBuf>,
    /// Images to sample local features from, to fit the classic NetVLAD centroids and α or
    /// the AnyLoc vocabulary (required for those two aggregators).
    #[arg(long)]
    fit_images: Option<PathBuf>,
    /// Local features sampled per image for the fit.
    #[arg(long, default_value_t = 100)]
    fit_per_image: usize,
}

/// Run `viper model …`.
pub fn run(args: ModelArgs) -> anyhow::Result<()> {
    match args.command {
        ModelCommand::Names(a) => {
            let model = build_model(&a.profile, &a.aggregator, 0)?;
            let trainable: std::collections::HashSet<String> =
                model.trainable_vars().into_iter().map(|(n, _)| n).collect();
            for (name, t) in model.named_tensors() {
                let kind = if trainable.contains(&name) {
                    "trainable"
                } else {
                    "frozen"
                };
                println!("{name}\t{:?}\t{kind}", t.dims());
            }
            Ok(())
        }
        ModelCommand::Init(a) => init(a),
        ModelCommand::Import(a) => import(a),
    }
}

fn import(a: ImportArgs) -> anyhow::Result<()> {
    let source: ReferenceSource = a.source.parse().map_err(anyhow::Error::msg)?;
    let model = build_model(&a.profile, &a.aggregator, 0)?;
    let r = import_reference(&model, source, &a.file)?;
    model.save(&a.out)?;
    eprintln!(
        "imported {} tensors from {}{}{} ({} ignored); wrote {}",
        r.loaded,
        a.file.display(),
        r.key
            .as_ref()
            .map(|k| format!(" (entry '{k}')"))
            .unwrap_or_default(),
        if r.stripped_module {
            " (DataParallel `module.` prefix stripped)"
        } else {
            ""
        },
        r.ignored.len(),
        a.out.display()
    );
    Ok(())
}

fn init(a: InitArgs) -> anyhow::Result<()> {
    let model = build_model(&a.profile, &a.aggregator, a.seed)?;
    if let Some(path) = &a.backbone {
        let r = model.import_backbone(path)?;
        eprintln!(
            "imported {} backbone tensors from {} ({} ignored)",
            r.loaded,
            path.display(),
            r.ignored.len()
        );
        if !r.unexpected.is_empty() {
            eprintln!(
                "warning: {} tensor(s) of {} match nothing in the model: {}",
                r.unexpected.len(),
                path.display(),
                r.unexpected.join(", ")
            );
        }
    }
    let needs_fit = matches!(
        model.aggregator(),
        viper_models::AggregatorKind::NetVladClassic | viper_models::AggregatorKind::AnyLoc
    );
    match (&a.fit_images, needs_fit) {
        (Some(dir), true) => {
            let files = list_images(dir)?;
            let p = model.profile();
            let mut samples = Vec::new();
            for (i, chunk) in files.chunks(16).enumerate() {
                let x = load_batch(chunk, p.input_height, p.input_width)?;
                samples.push(model.sample_local_features(
                    &x,
                    a.fit_per_image,
                    a.seed.wrapping_add(i as u64),
                )?);
            }
            let samples = Tensor::cat(&samples, 0)?;
            let alpha = model.fit_from_features(&samples, a.seed)?;
            eprintln!(
                "fitted {} clusters on {} local features from {} images (alpha {alpha:.3})",
                p.netvlad_clusters,
                samples.dim(0)?,
                files.len()
            );
        }
        (None, true) => bail!(
            "aggregator '{}' needs --fit-images DIR to fit its clusters",
            a.aggregator
        ),
        (Some(_), false) => bail!("--fit-images only applies to netvlad-classic and anyloc"),
        (None, false) => {}
    }
    model.save(&a.out)?;
    eprintln!(
        "wrote {} ({} tensors)",
        a.out.display(),
        model.named_tensors().len()
    );
    Ok(())
}
