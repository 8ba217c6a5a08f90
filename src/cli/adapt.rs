use std::path::PathBuf;

use skyfix::adapt::{self, AdaptOptions};
use skyfix::embed::fitted::Whitening;
use skyfix::embed::Manifest;
use skyfix::Result;

/// `skyfix adapt`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// An epoch to fit on (repeatable, or comma-separated; default every epoch of the
    /// gallery). Never the epoch the queries of an evaluation come from.
    #[arg(
        long = "epoch",
        alias = "epochs",
        value_delimiter = ',',
        value_name = "EPOCH"
    )]
    epochs: Vec<String>,
    /// Id of the adapted model (default: the base model's id + "-adapted").
    #[arg(long)]
    id: Option<String>,
    /// Backbone: a shipped model's name (`dinov2-vits14-int8`) or a manifest path
    /// (default: the shipped DINOv2 ViT-S/14).
    #[arg(long)]
    model: Option<PathBuf>,
    /// VLAD vocabulary size.
    #[arg(long, default_value_t = 32)]
    clusters: usize,
    /// Dimension of the adapted global vector (with whitening).
    #[arg(long, default_value_t = 256)]
    dim: usize,
    /// Projection of the VLAD vector: auto (learned whitening from other epochs of the same
    /// cells when the gallery has several, else none), none, pca, or pairs.
    #[arg(long, value_parser = super::named::<Whitening>(), default_value = "auto")]
    whiten: Whitening,
    /// Dimension of the patch descriptors kept for verification (384, the tokens' own:
    /// no projection).
    #[arg(long, default_value_t = 384)]
    patch_dim: usize,
    /// Most gallery tiles fitted on.
    #[arg(long, default_value_t = 1200)]
    sample: usize,
    /// Seed of the sample, the vocabulary and the augmentations.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let base = Manifest::from_arg(a.model.as_deref())?;
    let mut o = AdaptOptions::new(&a.db, base);
    o.id = a.id;
    o.epochs = a.epochs;
    o.clusters = a.clusters;
    o.dim = a.dim;
    o.whiten = a.whiten;
    o.patch_dim = a.patch_dim;
    o.sample = a.sample;
    o.seed = a.seed;
    let r = adapt::adapt(&o, &super::progress_bar(a.quiet, "adapt"))?;
    if a.json {
        return super::print_json(&r);
    }
    if !a.quiet {
        let f = &r.fitted_on;
        outln!(
            "{}: model {} (dim {}) fitted on epochs {} ({} tiles, {} pairs{}){}, {} tiles embedded, {:.1} s",
            r.db,
            r.model,
            r.dim,
            f.epochs.join(", "),
            f.tiles,
            f.pairs,
            if f.augmented { ", augmented views" } else { "" },
            if r.resumed { ", resumed" } else { "" },
            r.embed.embedded,
            r.seconds
        )?;
    }
    Ok(())
}
