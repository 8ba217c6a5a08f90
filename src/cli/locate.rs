use std::io::Write;
use std::path::PathBuf;

use super::common::{QueryArgs, SearchArgs};
use super::output::{
    all_located, csv_row, feature, fix_json, write_collection, Format, CSV_HEADER,
};
use skyfix::Result;

/// `skyfix locate`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// UAV photos (down-looking).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    #[command(flatten)]
    pub q: QueryArgs,
    #[command(flatten)]
    search: SearchArgs,
    #[arg(long, value_enum, default_value = "text")]
    format: Format,
    /// Same as --format json.
    #[arg(long)]
    json: bool,
    /// No warnings on stderr (errors still print).
    #[arg(long, short)]
    quiet: bool,
}

pub fn run(a: Args) -> Result<()> {
    let mut o = a.q.options()?;
    a.search.apply(&mut o)?;
    let format = if a.json { Format::Json } else { a.format };
    // A catalog: the shards around each photo's prior, assembled into one gallery.
    let (mut loc, _assembled) = if skyfix::catalog::is_catalog(&a.q.db) {
        let priors = photo_priors(&a.images, &o, &a.q.db)?;
        let (l, g) = super::common::catalog_locator(
            &a.q.db,
            &priors,
            o.radius_m,
            &o.epochs,
            a.q.model.as_deref(),
        )?;
        (l, Some(g))
    } else {
        (a.q.locator()?, None)
    };
    let mut out = std::io::stdout().lock();
    let mut failed = 0usize;
    let mut feats = Vec::new();
    let width = a
        .images
        .iter()
        .map(|p| p.display().to_string().len())
        .max()
        .unwrap_or(5)
        .max(5);
    match format {
        Format::Csv => writeln!(out, "{CSV_HEADER}")?,
        Format::Text => writeln!(
            out,
            "{:<w$} {:>12} {:>13} {:>8} {:>6} {:<16} {:>7} {:<9}",
            "image",
            "lat",
            "lon",
            "error_m",
            "score",
            "strategy",
            "heading",
            "fix",
            w = width
        )?,
        _ => {}
    }
    for img in &a.images {
        let located = loc.locate(img, None, &o);
        for w in loc.warnings.drain(..).filter(|_| !a.quiet) {
            eprintln!("warning: {w}");
        }
        match located {
            Ok(f) => match format {
                Format::Json => writeln!(out, "{}", fix_json(&f))?,
                Format::Geojson => feats.push(feature(&f)),
                Format::Csv => writeln!(out, "{}", csv_row(&f))?,
                Format::Text => writeln!(
                    out,
                    "{:<w$} {:>12.7} {:>13.7} {:>8.1} {:>6.3} {:<16} {:>7} {:<9}",
                    f.image,
                    f.lat,
                    f.lon,
                    f.error_m,
                    f.score,
                    f.strategy,
                    f.heading_deg.map(|h| format!("{h:.1}")).unwrap_or_default(),
                    if f.refined { "refined" } else { "retrieval" },
                    w = width
                )?,
            },
            // One photo: its error is the command's (one line, not two).
            Err(e) if a.images.len() == 1 => return Err(e),
            Err(e) => {
                failed += 1;
                eprintln!("error: {}", super::one_line(&e));
            }
        }
        out.flush()?;
    }
    if format == Format::Geojson {
        write_collection(&mut out, feats)?;
    }
    all_located(failed, a.images.len(), "images")
}

/// Each photo's prior for a search through `catalog`: `--near`, else its EXIF GPS (unless
/// `--no-gps-prior`); a photo without one, or `--strategy global`, is refused.
fn photo_priors(
    images: &[PathBuf],
    o: &skyfix::localize::LocateOptions,
    catalog: &std::path::Path,
) -> Result<Vec<(f64, f64)>> {
    super::common::neighbour_only(catalog, o.strategy)?;
    images
        .iter()
        .map(|img| {
            let gps = || {
                o.gps_prior
                    .then(|| skyfix::localize::photo::read_meta_file(img).ok())
                    .flatten()
                    .and_then(|m| m.gps)
            };
            o.near.or_else(gps).ok_or_else(|| {
                skyfix::Error::input(
                    img,
                    format!(
                        "has no prior (EXIF GPS) and no --near is given: a catalog ({}) answers neighbour searches only",
                        catalog.display()
                    ),
                )
            })
        })
        .collect()
}
