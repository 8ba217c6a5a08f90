use std::path::PathBuf;

use skyfix::embed::{gallery, identity, Embedder, Manifest};
use skyfix::Result;

/// `skyfix embed`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Model: a shipped model's name (`dinov2-vits14-int8`: the int8 one) or a manifest
    /// (TOML) path; the shipped DINOv2 ViT-S/14 when omitted or `default`.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Tiles per inference batch.
    #[arg(long, default_value_t = gallery::DEFAULT_BATCH)]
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
    let r =
        gallery::embed_gallery(&a.db, manifest, a.batch, &pb).map_err(pb.kept("tiles to embed"))?;
    report(&r, a.json, a.quiet)
}

pub fn report(r: &gallery::EmbedReport, json: bool, quiet: bool) -> Result<()> {
    if json {
        super::print_json(r)
    } else {
        if !quiet {
            outln!(
                "{}: {} tiles embedded with {} ({} already), {:.1} s, {:.1} tiles/s",
                r.db,
                r.embedded,
                r.model,
                r.existing,
                r.seconds,
                r.tiles_per_s
            )?;
        }
        Ok(())
    }
}

/// The manifest of `--model` for a build or import that embeds afterwards, loaded and
/// checked before any tile is written (one forward pass, and its identity against the
/// gallery's model of the same id), so a bad model fails first and changes nothing. The
/// model is not kept loaded while tiles are cut.
pub fn model_for(
    model: Option<&std::path::Path>,
    db: &std::path::Path,
) -> Result<Option<Manifest>> {
    let Some(m) = model else { return Ok(None) };
    let manifest = Manifest::from_arg(Some(m))?;
    manifest.check_file()?;
    let mut e = Embedder::new(manifest, 0)?;
    identity::check_before_build(db, &mut e)?;
    Ok(Some(e.manifest))
}

/// Embeds a gallery just built or imported, when a model was asked for.
pub fn after(
    db: &std::path::Path,
    manifest: Option<Manifest>,
    quiet: bool,
) -> Result<Option<gallery::EmbedReport>> {
    manifest
        .map(|m| {
            let pb = super::progress_bar(quiet, "embed");
            gallery::embed_gallery(db, m, gallery::DEFAULT_BATCH, &pb)
                .map_err(pb.kept("tiles to embed"))
        })
        .transpose()
}

/// Prints `report` as one JSON line, with the embedding report under `embed`.
pub fn print_with(report: &impl serde::Serialize, e: &Option<gallery::EmbedReport>) -> Result<()> {
    let mut v = serde_json::to_value(report).map_err(std::io::Error::other)?;
    if let Some(e) = e {
        v["embed"] = serde_json::to_value(e).map_err(std::io::Error::other)?;
    }
    super::print_json(&v)
}
