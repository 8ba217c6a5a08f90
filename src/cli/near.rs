use std::path::PathBuf;

use skyfix::store::Store;
use skyfix::{Error, Result};

/// `skyfix near`
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("how").required(true).args(["k", "radius_m"])))]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    #[arg(long, allow_hyphen_values = true)]
    lat: f64,
    #[arg(long, allow_hyphen_values = true)]
    lon: f64,
    /// The k nearest tile centres.
    #[arg(long)]
    k: Option<usize>,
    /// Every tile centre within this many metres.
    #[arg(long)]
    radius_m: Option<f64>,
    /// One JSON object per tile.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    if !(-90.0..=90.0).contains(&a.lat) || !(-180.0..=180.0).contains(&a.lon) {
        return Err(Error::invalid(
            "lat,lon",
            format!("{},{}", a.lat, a.lon),
            "not a position",
        ));
    }
    if let Some(k) = a.k {
        skyfix::value::count("k", k, 1, skyfix::localize::validate::MAX_K)?;
    }
    if skyfix::catalog::is_catalog(&a.db) {
        return catalog_near(&a);
    }
    let store = Store::open_read(&a.db)?;
    let tiles = match (a.k, a.radius_m) {
        (Some(k), r) => match r {
            Some(r) => store.near(a.lat, a.lon, r, Some(k))?,
            None => store.nearest(a.lat, a.lon, k)?,
        },
        (None, Some(r)) => store.near(a.lat, a.lon, r, None)?,
        (None, None) => unreachable!("clap requires --k or --radius-m"),
    };
    print_tiles(&a, tiles.iter().map(|t| (t, None)))
}

/// `near` through a catalog: only the shards within reach are opened; each tile is named
/// by its shard and its id there.
fn catalog_near(a: &Args) -> Result<()> {
    let c = skyfix::catalog::Catalog::load(&a.db)?;
    let tiles = match (a.k, a.radius_m) {
        (Some(k), Some(r)) => c.near(a.lat, a.lon, r, Some(k))?,
        (Some(k), None) => c.nearest(a.lat, a.lon, k)?,
        (None, Some(r)) => c.near(a.lat, a.lon, r, None)?,
        (None, None) => unreachable!("clap requires --k or --radius-m"),
    };
    if a.json {
        for t in &tiles {
            super::print_json(t)?;
        }
        return Ok(());
    }
    print_tiles(a, tiles.iter().map(|t| (&t.tile, Some(t.shard))))
}

/// The table (or JSON lines) of tiles, with their shard when read through a catalog.
fn print_tiles<'a>(
    a: &Args,
    tiles: impl Iterator<Item = (&'a skyfix::store::NearTile, Option<usize>)>,
) -> Result<()> {
    let mut tiles = tiles.peekable();
    let sharded = matches!(tiles.peek(), Some((_, Some(_))));
    let shard_col = |s: Option<usize>| match (sharded, s) {
        (true, Some(s)) => format!(" {s:>5}"),
        (true, None) => format!(" {:>5}", "shard"),
        _ => String::new(),
    };
    if !a.json {
        outln!(
            "{:>8} {:>12} {:>13} {:<10} {:>5} {:>10}{}",
            "id",
            "lat",
            "lon",
            "epoch",
            "scale",
            "distance_m",
            shard_col(None)
        )?;
    }
    for (t, shard) in tiles {
        if a.json {
            super::print_json(t)?;
        } else {
            outln!(
                "{:>8} {:>12.7} {:>13.7} {:<10} {:>5} {:>10.2}{}",
                t.id,
                t.lat,
                t.lon,
                t.epoch,
                t.scale,
                t.distance_m,
                shard_col(shard)
            )?;
        }
    }
    Ok(())
}
