use std::path::PathBuf;

use skyfix::build::{self, BuildOptions, MapAccuracySpec, MosaicSpec};
use skyfix::mosaic::Resampling;
use skyfix::store::TileFormat;
use skyfix::{Error, Result};

/// `skyfix build`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database (created when absent; an existing one is extended).
    #[arg(long)]
    pub db: PathBuf,
    /// A mosaic and its epoch label, PATH@EPOCH (repeat for more mosaics or epochs).
    #[arg(long = "mosaic", required = true, value_name = "PATH@EPOCH")]
    mosaics: Vec<String>,
    /// Web Mercator zoom level whose resolution the tiles use (default 20).
    #[arg(long)]
    zoom: Option<u8>,
    /// Grid spacing in true ground metres (default 20).
    #[arg(long)]
    spacing_m: Option<f64>,
    /// Tile side in pixels of the zoom's resolution at scale 1 (default 768).
    #[arg(long)]
    tile_px: Option<u32>,
    /// Comma-separated scales; a tile of scale s covers tile-px*s pixels.
    #[arg(long, value_delimiter = ',', default_value = "0.75,1,1.25")]
    scales: Vec<f64>,
    /// Stored tile side in pixels (default 256).
    #[arg(long)]
    out_px: Option<u32>,
    /// Stored tile encoding (default jpeg).
    #[arg(long, value_parser = super::named::<TileFormat>())]
    format: Option<TileFormat>,
    /// GDAL resampling used to cut tiles (default cubic).
    #[arg(long, value_parser = super::named::<Resampling>())]
    resampling: Option<Resampling>,
    /// Skip tiles with more than this share of no-data pixels.
    #[arg(long, default_value_t = 0.3)]
    max_nodata: f64,
    /// A colour that also counts as no-data, R,G,B (e.g. 255,255,255 for white collars).
    #[arg(long, value_name = "R,G,B")]
    fill_rgb: Option<String>,
    /// How accurately the mosaics are georeferenced: the radius holding 95% of position
    /// errors (CE95), metres. `M` for every epoch of this build, `EPOCH=M` for one (wins
    /// over `M`); repeatable. Recorded with the epoch (default: what the gallery has, or not
    /// stated).
    #[arg(
        long = "map-accuracy-m",
        value_name = "M|EPOCH=M",
        allow_hyphen_values = true
    )]
    map_accuracy_m: Vec<String>,
    /// Also embed the tiles with this model: `default`, a shipped model's name
    /// (`dinov2-vits14-int8`) or a manifest path.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Cells committed per transaction.
    #[arg(long, default_value_t = 64, hide = true)]
    batch: usize,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

pub fn parse_rgb(s: &str) -> Result<[u8; 3]> {
    let parts: Vec<_> = s.split(',').map(|p| p.trim().parse::<u8>()).collect();
    match parts.as_slice() {
        [Ok(r), Ok(g), Ok(b)] => Ok([*r, *g, *b]),
        _ => Err(Error::invalid(
            "fill-rgb",
            s,
            "expected R,G,B with values 0..=255",
        )),
    }
}

pub fn run(a: Args) -> Result<()> {
    let mosaics = a
        .mosaics
        .iter()
        .map(|m| MosaicSpec::parse(m))
        .collect::<Result<Vec<_>>>()?;
    let mut o = BuildOptions::new(&a.db, mosaics);
    o.zoom = a.zoom;
    o.spacing_m = a.spacing_m;
    o.tile_px = a.tile_px;
    o.scales = a.scales;
    o.out_px = a.out_px;
    o.format = a.format;
    o.resampling = a.resampling;
    o.max_nodata = a.max_nodata;
    o.fill_rgb = a.fill_rgb.as_deref().map(parse_rgb).transpose()?;
    o.map_accuracy = a
        .map_accuracy_m
        .iter()
        .map(|s| MapAccuracySpec::parse(s))
        .collect::<Result<_>>()?;
    o.batch = a.batch;
    // Load the model first, so a bad manifest fails before any tile is cut.
    let manifest = super::embed::model_for(a.model.as_deref(), &a.db)?;
    let pb = super::progress_bar(a.quiet, "build");
    let report = build::build(&o, &pb)?;
    let embedded = super::embed::after(&a.db, manifest, a.quiet)?;
    if a.json {
        super::embed::print_with(&report, &embedded)?;
    } else if !a.quiet {
        outln!(
            "{}: {} tiles written, {} skipped (no-data), {} already present, {:.1} s",
            report.db,
            report.written,
            report.skipped,
            report.existing,
            report.seconds
        )?;
        outln!(
            "{:<12} {:>6} {:>8} {:>8} {:>9}",
            "epoch",
            "scale",
            "written",
            "skipped",
            "existing"
        )?;
        for r in &report.per_scale {
            outln!(
                "{:<12} {:>6} {:>8} {:>8} {:>9}",
                r.epoch,
                r.scale,
                r.written,
                r.skipped,
                r.existing
            )?;
        }
        if let Some(e) = &embedded {
            super::embed::report(e, false, false)?;
        }
    }
    Ok(())
}
