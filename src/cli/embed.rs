use std::path::PathBuf;

use crate::embed::{gallery, Manifest};
use crate::error::Result;

/// `skyfix embed`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    db: PathBuf,
    /// Model manifest (TOML); the shipped DINOv2 ViT-S/14 when omitted or `default`.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Tiles per inference batch.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let manifest = Manifest::from_arg(a.model.as_deref())?;
    let pb = super::progress_bar(a.quiet, "embed");
    let r = gallery::embed_gallery(&a.db, manifest, a.batch, &pb)?;
    report(&r, a.json, a.quiet)
}

pub fn report(r: &gallery::EmbedReport, json: bool, quiet: bool) -> Result<()> {
    if json {
        super::print_json(r)
    } else {
        if !quiet {
            println!(
                "{}: {} tiles embedded with {} ({} already), {:.1} s, {:.1} tiles/s",
                r.db, r.embedded, r.model, r.existing, r.seconds, r.tiles_per_s
            );
        }
        Ok(())
    }
}
