use std::io::Write;
use std::path::PathBuf;

use super::common::{QueryArgs, SearchArgs};
use super::output::{
    all_located, csv_row, feature, fix_json, write_collection, Format, CSV_HEADER,
};
use skyfix::catalog::assemble::{self, Assembled, CatalogFrames};
use skyfix::catalog::Catalog;
use skyfix::localize::{Assembly, LocateOptions, Locator};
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
    // A catalog: what the photos' searches need of its shards, assembled into one gallery.
    let (mut loc, _assembled) = if skyfix::catalog::is_catalog(&a.q.db) {
        let (l, g) = catalog_locator(&a.q.db, &a.images, &o, &a.q)?;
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
    // Through a catalog, a photo whose neighbour search falls back to a global one is
    // located again on an assembly of its own that holds that search's tiles.
    let mut alone: Option<(CatalogFrames, Locator)> = None;
    for img in &a.images {
        let mut located = loc.locate(img, None, &o);
        if located.is_err() && loc.fallback_refused.get() {
            if alone.is_none() {
                alone = Some(CatalogFrames::open(&a.q.db, a.q.model.as_deref())?);
            }
            let (fr, l) = alone.as_mut().expect("just opened");
            located = fr.locate(l, img, None, &o);
            loc.warnings.append(&mut l.warnings);
        }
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

/// A locator on a gallery assembled from `catalog` for `images`: the tiles around each
/// photo's prior (`--near`, else its EXIF GPS unless `--no-gps-prior`) and, for the photos
/// searched globally (no prior, or `--strategy global`), each of their searches' top tiles
/// over the whole region, found by a fan-out over the shards with a locator on the first
/// shard embedding the photos ([`skyfix::catalog::assemble`]).
fn catalog_locator(
    catalog: &std::path::Path,
    images: &[PathBuf],
    o: &LocateOptions,
    q: &QueryArgs,
) -> Result<(Locator, Assembled)> {
    let cat = Catalog::load(catalog)?;
    let mut priors = Vec::new();
    let mut global = Vec::new();
    for img in images {
        // A photo that cannot be read fails later, with its own error.
        let meta = skyfix::localize::photo::read_meta_file(img).unwrap_or_default();
        match Locator::prior_for(&meta, None, o) {
            Some(p) if !Locator::searches_globally(o, Some(&p)) => priors.push((p.lat, p.lon)),
            _ => global.push(img),
        }
    }
    // A locator on the first shard embeds the photos searched globally (opened only then).
    let mut on_first: Option<Locator> = None;
    let mut tops = |imgs: &[&PathBuf]| -> Result<_> {
        if on_first.is_none() {
            let first = cat.shards.first().expect("a catalog lists its shards");
            on_first = Some(Locator::open(&cat.open(first)?, q.model.as_deref())?);
        }
        let by = on_first.as_mut().expect("just opened");
        let mut searches = Vec::new();
        let mut failed = None;
        for img in imgs {
            // A photo that cannot be prepared fails later, with its own error.
            match by.prepare_for(img, o) {
                Ok(p) => searches.extend(by.global_searches(&p, o, 0)?),
                Err(e) => failed = failed.or(Some(e)),
            }
        }
        match (searches.is_empty(), failed) {
            (true, Some(e)) => Err(e),
            _ => assemble::top_tiles(&cat, &searches, &by.index.model),
        }
    };
    let tiles = if global.is_empty() {
        Default::default()
    } else {
        tops(&global)?
    };
    let (g, fallback) = match assemble::assemble(catalog, &priors, o.radius_m, &tiles) {
        Ok(g) => (g, false),
        // No tile near any prior: every photo's search falls back to a global one.
        Err(skyfix::Error::NotFound(_)) if !priors.is_empty() => {
            let all: Vec<&PathBuf> = images.iter().collect();
            (
                assemble::assemble(catalog, &[], o.radius_m, &tops(&all)?)?,
                true,
            )
        }
        Err(e) => return Err(e),
    };
    let mut loc = super::common::open_locator(&g.path, &o.epochs, q.model.as_deref())?;
    // The region's scales (the assembly may hold tiles of only some).
    loc.scales = cat.gallery_scales()?;
    loc.assembled_from = Some(Assembly {
        catalog: catalog.to_path_buf(),
        global: true,
        fallback,
    });
    Ok((loc, g))
}
