use std::path::PathBuf;

use serde::Serialize;

use super::common::parse_latlon;
use skyfix::geo::BBox;
use skyfix::index::{Filter, Region, Scan, VectorIndex};
use skyfix::localize::query::embed_square;
use skyfix::store::Store;
use skyfix::{Error, Result};

/// `skyfix search`
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("query").required(true).args(["image", "tile"])))]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Query image (its centred square is embedded).
    #[arg(long)]
    image: Option<PathBuf>,
    /// Query with a gallery tile's own vector.
    #[arg(long)]
    tile: Option<i64>,
    /// Number of results.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Only tiles within --radius-m of LAT,LON.
    #[arg(long, value_name = "LAT,LON", requires = "radius_m")]
    near: Option<String>,
    /// Radius in metres for --near.
    #[arg(long, requires = "near")]
    radius_m: Option<f64>,
    /// Only tiles inside W,S,E,N (degrees).
    #[arg(long, value_name = "W,S,E,N", conflicts_with = "near")]
    bbox: Option<String>,
    /// Only these epochs (repeatable).
    #[arg(long)]
    epoch: Vec<String>,
    /// Only these scales (repeatable).
    #[arg(long)]
    scale: Vec<f64>,
    /// Model id, when the gallery holds several.
    #[arg(long)]
    model_id: Option<String>,
    /// Manifest to load the gallery's model from (when its file moved).
    #[arg(long)]
    model: Option<PathBuf>,
    /// How the vectors are read: `compact` (int8 codes, then f32 for the rows they cannot
    /// rule out), `exact` (every f32 row) or `auto` (exact for a one-shot search: making
    /// the codes costs some 40 f32 scans). The hits are the same either way.
    #[arg(long, value_parser = super::named::<Scan>(), default_value = "auto")]
    scan: Scan,
    /// One JSON object per hit.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Row<'a> {
    rank: usize,
    id: i64,
    lat: f64,
    lon: f64,
    epoch: &'a str,
    scale: f64,
    score: f32,
    /// Through a catalog: the shard the hit was read from (`id` is its id there).
    #[serde(skip_serializing_if = "Option::is_none")]
    shard: Option<usize>,
}

/// The hits as JSON lines, or as a table (with a shard column through a catalog).
fn print_rows<'a>(json: bool, shards: bool, rows: impl Iterator<Item = Row<'a>>) -> Result<()> {
    let shard_col = |v: String| {
        if shards {
            format!(" {v:>5}")
        } else {
            String::new()
        }
    };
    if !json {
        outln!(
            "{:>4} {:>8} {:>12} {:>13} {:<10} {:>5} {:>8}{}",
            "rank",
            "id",
            "lat",
            "lon",
            "epoch",
            "scale",
            "score",
            shard_col("shard".into())
        )?;
    }
    for r in rows {
        if json {
            super::print_json(&r)?;
            continue;
        }
        outln!(
            "{:>4} {:>8} {:>12.7} {:>13.7} {:<10} {:>5} {:>8.4}{}",
            r.rank,
            r.id,
            r.lat,
            r.lon,
            r.epoch,
            r.scale,
            r.score,
            shard_col(r.shard.map_or(String::new(), |k| k.to_string()))
        )?;
    }
    Ok(())
}

/// The filter of the flags, each value checked (exit 2 naming the flag).
fn filter(a: &Args) -> Result<Filter> {
    skyfix::value::count("k", a.k, 1, skyfix::localize::validate::MAX_K)?;
    for &s in &a.scale {
        skyfix::value::positive("scale", s)?;
    }
    let mut filter = Filter {
        epochs: a.epoch.clone(),
        scales: a.scale.clone(),
        region: None,
    };
    if let (Some(n), Some(r)) = (&a.near, a.radius_m) {
        let (lat, lon) = parse_latlon(n)?;
        skyfix::value::positive("radius-m", r)?;
        filter.region = Some(Region::Circle {
            lat,
            lon,
            radius_m: r,
        });
    }
    if let Some(b) = &a.bbox {
        filter.region = Some(Region::Box(BBox::parse_wsen(b)?));
    }
    Ok(filter)
}

pub fn run(a: Args) -> Result<()> {
    let filter = filter(&a)?;
    if skyfix::catalog::is_catalog(&a.db) {
        return run_catalog(&a, &filter);
    }
    let store = Store::open_read(&a.db)?;
    store.check_epochs(&a.epoch)?;
    let (q, mut index) = if let Some(id) = a.tile {
        let model = store.query_model(a.model_id.as_deref())?;
        let index = VectorIndex::load(&store, &model)?;
        let row = index.row_of(id).ok_or_else(|| {
            Error::NotFound(format!(
                "tile {id} has no embedding of model {} in {}",
                model.id,
                a.db.display()
            ))
        })?;
        (index.vector(row).to_vec(), index)
    } else {
        let path = a.image.as_ref().expect("clap requires --image or --tile");
        let (model, q) = embed_square(&store, path, a.model_id.as_deref(), a.model.as_deref())?;
        (q, VectorIndex::load(&store, &model)?)
    };
    super::common::warn_partial(&store, &index)?;
    index.set_scan(a.scan);
    let hits = index.search(&q, a.k, &filter)?;
    let rows = hits.iter().enumerate().map(|(i, h)| {
        let t = index.hit(h.row);
        Row {
            rank: i + 1,
            id: h.id,
            lat: t.lat,
            lon: t.lon,
            epoch: t.epoch,
            scale: t.scale,
            score: h.score,
            shard: None,
        }
    });
    print_rows(a.json, false, rows)
}

/// `search --db X.catalog --image IMG`: every shard the filter reaches, merged.
fn run_catalog(a: &Args, filter: &Filter) -> Result<()> {
    let Some(path) = &a.image else {
        return Err(Error::invalid(
            "tile",
            a.tile.unwrap_or_default(),
            "a tile id is one shard's: search a catalog with --image (or --tile on the shard)",
        ));
    };
    let cat = skyfix::catalog::Catalog::load(&a.db)?;
    let first = cat.shards.first().expect("a catalog has shards");
    let (model, q) = embed_square(
        &cat.open(first)?,
        path,
        a.model_id.as_deref(),
        a.model.as_deref(),
    )?;
    let hits = cat.search(&q, &model.id, a.k, filter, a.scan)?;
    let rows = hits.iter().enumerate().map(|(i, h)| Row {
        rank: i + 1,
        id: h.id,
        lat: h.lat,
        lon: h.lon,
        epoch: &h.epoch,
        scale: h.scale,
        score: h.score,
        shard: Some(h.shard),
    });
    print_rows(a.json, true, rows)
}
