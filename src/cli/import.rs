use std::path::PathBuf;

use skyfix::denseuav::{self, ImportOptions};
use skyfix::imagery::TileFormat;
use skyfix::{Error, Result};

/// `skyfix import`
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    what: What,
}

#[derive(Debug, clap::Subcommand)]
enum What {
    /// A DenseUAV dataset's test gallery (test/gallery_satellite) with Dense_GPS_ALL.txt.
    Denseuav(DenseArgs),
}

#[derive(Debug, clap::Args)]
struct DenseArgs {
    /// Dataset root (holds Dense_GPS_ALL.txt and test/).
    #[arg(long)]
    root: PathBuf,
    /// Gallery database (created when absent; a rerun adds what is missing).
    #[arg(long)]
    db: PathBuf,
    /// Also embed the tiles with this model: `default`, a shipped model's name
    /// (`dinov2-vits14-int8`) or a manifest path.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Zoom whose resolution the satellite images have (DenseUAV: level 20).
    #[arg(long, default_value_t = 20)]
    zoom: u8,
    /// Stored tile side in pixels.
    #[arg(long, default_value_t = 256)]
    out_px: u32,
    /// Stored tile encoding.
    #[arg(long, value_parser = super::named::<TileFormat>(), default_value = "jpeg")]
    format: TileFormat,
    /// Epoch labels of the current and of the `_old` images, CURRENT,OLD.
    #[arg(long, default_value = "current,old")]
    epochs: String,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

impl Args {
    /// The gallery written.
    pub fn db(&self) -> &std::path::Path {
        let What::Denseuav(a) = &self.what;
        &a.db
    }
}

pub fn run(a: Args) -> Result<()> {
    let What::Denseuav(a) = a.what;
    let (epoch, old_epoch) = a
        .epochs
        .split_once(',')
        .map(|(x, y)| (x.trim().to_string(), y.trim().to_string()))
        .ok_or_else(|| Error::invalid("epochs", &a.epochs, "expected CURRENT,OLD"))?;
    let manifest = super::embed::model_for(a.model.as_deref(), &a.db)?;
    let o = ImportOptions {
        root: a.root,
        db: a.db.clone(),
        zoom: a.zoom,
        out_px: a.out_px,
        format: a.format,
        epoch,
        old_epoch,
    };
    let r = denseuav::import(&o, &super::progress_bar(a.quiet, "import"))?;
    let embedded = super::embed::after(&a.db, manifest, a.quiet)?;
    if a.json {
        super::embed::print_with(&r, &embedded)?;
    } else if !a.quiet {
        outln!(
            "{}: {} classes, {} tiles written, {} already present, spacing {:.1} m, {:.1} s",
            r.db,
            r.classes,
            r.written,
            r.existing,
            r.spacing_m,
            r.seconds
        )?;
        if r.inherited_positions > 0 {
            outln!(
                "{} images took the position of another image of their class",
                r.inherited_positions
            )?;
        }
        if let Some(e) = &embedded {
            super::embed::report(e, false, false)?;
        }
    }
    Ok(())
}
