use std::path::PathBuf;

use skyfix::export::{self, area::Area, ExportOptions, Format};
use skyfix::imagery::TileFormat;
use skyfix::mosaic::Resampling;
use skyfix::{Error, Result};

/// `skyfix export`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Area W,S,E,N in degrees (default, without --route: the whole gallery, as `info`
    /// prints it).
    #[arg(
        long,
        value_name = "W,S,E,N",
        allow_hyphen_values = true,
        conflicts_with = "route"
    )]
    bbox: Option<String>,
    /// A flight route (GeoJSON LineString/MultiLineString/Polygon, KML LineString, ...).
    #[arg(long, value_name = "ROUTE")]
    route: Option<PathBuf>,
    /// Buffer around the route, true ground metres.
    #[arg(long, default_value_t = 300.0)]
    buffer_m: f64,
    /// mbtiles, gpkg, xyz (map tiles of one epoch) or gallery (an onboard skyfix database).
    #[arg(long, value_parser = super::named::<Format>())]
    format: Format,
    /// Epoch whose mosaics are drawn (needed when the gallery has several).
    #[arg(long)]
    epoch: Option<String>,
    /// Zoom levels, MIN-MAX or Z (default: build zoom - 4 to build zoom).
    #[arg(long, value_name = "MIN-MAX")]
    zoom: Option<String>,
    /// Encoding of the map tiles.
    #[arg(long, value_parser = super::named::<TileFormat>(), default_value = "png")]
    tile_format: TileFormat,
    /// GDAL resampling of the highest zoom (default: the gallery's).
    #[arg(long, value_parser = super::named::<Resampling>())]
    resampling: Option<Resampling>,
    /// MBTiles attribution (default: the mosaic's TIFFTAG_COPYRIGHT, when it has one).
    #[arg(long)]
    attribution: Option<String>,
    /// Output file (mbtiles, gpkg, gallery) or folder (xyz).
    #[arg(short, long)]
    out: PathBuf,
    /// Replace OUT when it exists.
    #[arg(long)]
    force: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

/// The gallery's whole extent (its tiles' footprints; a catalog's: its shards' tile
/// centres) as the area.
fn whole_gallery(db: &std::path::Path) -> Result<Area> {
    let b = if skyfix::catalog::is_catalog(db) {
        // Grown by one grid step, so the centres on its edges lie inside.
        let c = skyfix::catalog::Catalog::load(db)?;
        let grow = |b: skyfix::geo::BBox| {
            let r = c.params.spacing_m;
            let lo = skyfix::geo::radius_bbox(b.min_lat, b.min_lon, r);
            b.union(&lo)
                .union(&skyfix::geo::radius_bbox(b.max_lat, b.max_lon, r))
        };
        c.centres_bbox().map(grow)
    } else {
        skyfix::store::Store::open_read(db)?.footprint()?
    }
    .ok_or_else(|| Error::gallery(db, "has no tiles: nothing to export"))?;
    Area::from_bbox(&format!(
        "{},{},{},{}",
        b.min_lon, b.min_lat, b.max_lon, b.max_lat
    ))
}

pub fn run(a: Args) -> Result<()> {
    let mut inputs = vec![("db", a.db.as_path())];
    inputs.extend(a.route.as_deref().map(|r| ("route", r)));
    skyfix::outfile::distinct(&[("out", &a.out)], &inputs)?;
    let area = match (&a.bbox, &a.route) {
        (Some(b), _) => Area::from_bbox(b)?,
        (None, Some(r)) => Area::from_route(r, a.buffer_m)?,
        (None, None) => whole_gallery(&a.db)?,
    };
    let o = ExportOptions {
        db: a.db,
        area,
        format: a.format,
        epoch: a.epoch,
        zooms: a.zoom.as_deref().map(export::parse_zooms).transpose()?,
        tile_format: a.tile_format,
        resampling: a.resampling,
        attribution: a.attribution,
        out: a.out,
        force: a.force,
    };
    let r = export::export(&o, &super::progress_bar(a.quiet, "export"))?;
    if a.json {
        return super::print_json(&r);
    }
    if !a.quiet {
        let mb = r.bytes as f64 / 1e6;
        match r.format {
            Format::Gallery => outln!(
                "{}: {} tiles, {} embeddings, {} feature blocks, {mb:.1} MB",
                r.out,
                r.tiles,
                r.embeddings.unwrap_or(0),
                r.feature_blocks.unwrap_or(0)
            )?,
            _ => outln!(
                "{}: {} tiles of epoch {}, zoom {}-{}, {mb:.1} MB, {:.1} s",
                r.out,
                r.tiles,
                r.epoch.as_deref().unwrap_or(""),
                r.min_zoom.unwrap_or(0),
                r.max_zoom.unwrap_or(0),
                r.seconds
            )?,
        }
    }
    Ok(())
}
