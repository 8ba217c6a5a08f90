use std::path::PathBuf;

use skyfix::store::Store;
use skyfix::Result;

/// `skyfix info`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    if skyfix::catalog::is_catalog(&a.db) {
        return catalog_info(&a);
    }
    let store = Store::open_read(&a.db)?;
    let s = store.summary()?;
    if a.json {
        return super::print_json(&s);
    }
    outln!("gallery   {}", s.db)?;
    outln!("schema    {}", s.schema_version)?;
    grid_lines(s.params.as_ref(), &s.scales)?;
    outln!("tiles     {}", s.tiles)?;
    if let Some(b) = s.footprint_bbox {
        // W,S,E,N: what --bbox takes (export, search).
        outln!(
            "bbox      {:.7},{:.7},{:.7},{:.7} (W,S,E,N)",
            b.min_lon,
            b.min_lat,
            b.max_lon,
            b.max_lat
        )?;
    }
    if let Some(sh) = &s.shard {
        outln!(
            "shard     {} of plan {}{}",
            sh.index,
            skyfix::store::shard::short(&sh.plan_id),
            if sh.complete {
                ""
            } else {
                " (still being built)"
            }
        )?;
    }
    models(&s)?;
    for e in &s.epochs {
        epoch(e)?;
    }
    Ok(())
}

/// The models' lines.
fn models(s: &skyfix::store::Summary) -> Result<()> {
    for m in &s.models {
        outln!(
            "model     {} (dim {}, {} of {} tiles embedded, sha256 {})",
            m.id,
            m.dim,
            m.embedded,
            s.tiles,
            &m.file_sha256[..12.min(m.file_sha256.len())]
        )?;
        if let Some(f) = &m.fitted_on {
            let epochs: Vec<&str> = f["epochs"]
                .as_array()
                .map(|a| a.iter().filter_map(|e| e.as_str()).collect())
                .unwrap_or_default();
            outln!(
                "          adapted from {} on epochs {} ({} tiles, {} pairs{}, whitening {})",
                f["base"].as_str().unwrap_or("?"),
                epochs.join(", "),
                f["tiles"],
                f["pairs"],
                if f["augmented"] == true {
                    " of augmented views"
                } else {
                    ""
                },
                f["whiten"].as_str().unwrap_or("?"),
            )?;
        }
    }
    Ok(())
}

/// One epoch's lines: its mosaics, map accuracy, stored features and scales.
fn epoch(e: &skyfix::store::EpochSummary) -> Result<()> {
    outln!(
        "epoch {}: {} tiles, {} skipped",
        e.epoch,
        e.tiles,
        e.skipped
    )?;
    for m in &e.mosaics {
        outln!("  mosaic {} ({}, {}x{})", m.path, m.srs, m.width, m.height)?;
    }
    match e.map_accuracy_m {
        Some(m) => outln!("  map accuracy {m} m (95%)")?,
        None => outln!(
            "  map accuracy not stated ({} m assumed)",
            skyfix::store::DEFAULT_MAP_ACCURACY_M
        )?,
    }
    if let Some(f) = &e.features {
        outln!(
            "  features {} in {} of {} blocks ({:.1} MB, {:.3} m/px){}",
            f.features,
            f.stored_blocks,
            f.blocks,
            f.bytes as f64 / 1e6,
            f.res_m,
            if f.complete {
                ""
            } else {
                ", incomplete: rerun skyfix features"
            }
        )?;
    }
    for sc in &e.scales {
        outln!(
            "  scale {:<6} {:>8} tiles {:>8} skipped",
            sc.scale,
            sc.tiles,
            sc.skipped
        )?;
    }
    Ok(())
}

/// The grid's lines (zoom, spacing, tile sizes, format, resampling) and the scales.
fn grid_lines(p: Option<&skyfix::store::GalleryParams>, scales: &[f64]) -> Result<()> {
    if let Some(p) = p {
        outln!(
            "zoom      {} (spacing {} m, tile {} px, stored {} px {}, {} resampling)",
            p.zoom,
            p.spacing_m,
            p.tile_px,
            p.out_px,
            p.format,
            p.resampling.gdal_name()
        )?;
    }
    let scales: Vec<String> = scales.iter().map(|x| x.to_string()).collect();
    outln!("scales    {}", scales.join(", "))?;
    Ok(())
}

/// `info` of a catalog: its plan, grid, models, distinct tiles, extent and shards (each
/// opened, so a missing or replaced shard is an error here, not in a later search).
fn catalog_info(a: &Args) -> Result<()> {
    let c = skyfix::catalog::Catalog::load(&a.db)?;
    for s in &c.shards {
        c.open(s)?;
    }
    if a.json {
        return super::print_json(&c);
    }
    outln!("catalog   {}", a.db.display())?;
    outln!(
        "plan      {} ({} of {} shards)",
        skyfix::store::shard::short(&c.plan_id),
        c.shards.len(),
        c.plan_shards
    )?;
    grid_lines(Some(&c.params), &c.scales)?;
    outln!("epochs    {}", c.epochs.join(", "))?;
    outln!(
        "tiles     {} (each cell counted in the shard that owns it)",
        c.tiles
    )?;
    if let Some(b) = c.centres_bbox() {
        outln!(
            "centres   {:.7},{:.7},{:.7},{:.7} (W,S,E,N)",
            b.min_lon,
            b.min_lat,
            b.max_lon,
            b.max_lat
        )?;
    }
    for m in &c.models {
        outln!(
            "model     {} (dim {}, {})",
            m.id,
            m.dim,
            skyfix::store::shard::short(&m.file_sha256)
        )?;
    }
    super::catalog::print_shards(&c)
}
