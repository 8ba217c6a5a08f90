use std::path::{Path, PathBuf};

use skyfix::build::shards::Plan;
use skyfix::build::{self, BuildOptions, MapAccuracySpec, MosaicSpec};
use skyfix::imagery::TileFormat;
use skyfix::mosaic::Resampling;
use skyfix::store::shard::short;
use skyfix::{Error, Result};

/// `skyfix build`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database (created when absent; an existing one is extended).
    #[arg(long)]
    pub db: PathBuf,
    #[command(flatten)]
    grid: GridFlags,
    /// Build from a plan (`skyfix plan`): its mosaics, grid and model, instead of the flags.
    #[arg(long, value_name = "PLAN", conflicts_with_all = GRID_FLAGS)]
    plan: Option<PathBuf>,
    /// With --plan: build only this shard (0-based; a job array's task index), its own cells
    /// and the margin around them.
    #[arg(long, value_name = "K", requires = "plan")]
    shard: Option<usize>,
    /// Also embed the tiles with this model: `default`, a shipped model's name
    /// (`dinov2-vits14-int8`) or a manifest path (with --plan: the plan's model, unless
    /// given here; it must be the same model).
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
    /// Write nothing: print the grid, the cells and tiles per epoch, the disk and the time
    /// it would take (measured by cutting a few cells, and embedding them with --model).
    #[arg(long)]
    dry_run: bool,
}

/// The flags a plan fixes for its shards (refused beside --plan).
const GRID_FLAGS: [&str; 11] = [
    "mosaics",
    "zoom",
    "spacing_m",
    "tile_px",
    "scales",
    "out_px",
    "format",
    "resampling",
    "max_nodata",
    "fill_rgb",
    "map_accuracy_m",
];

/// What to cut: the mosaics and the grid (shared by `build` and `plan`).
#[derive(Debug, clap::Args)]
pub struct GridFlags {
    /// A mosaic and its epoch label, PATH@EPOCH (repeat for more mosaics or epochs).
    #[arg(long = "mosaic", value_name = "PATH@EPOCH")]
    mosaics: Vec<String>,
    /// Web Mercator zoom level whose resolution the tiles use, or `auto` (the default): the
    /// coarsest zoom that keeps the finest mosaic's detail. An existing gallery keeps its own.
    #[arg(long, value_name = "Z|auto")]
    zoom: Option<String>,
    /// Grid spacing in true ground metres (default 20).
    #[arg(long)]
    spacing_m: Option<f64>,
    /// Tile side in pixels of the zoom's resolution at scale 1 (default 768 with a given
    /// --zoom; with auto the ground 768 px cover at zoom 20, at least 256 px).
    #[arg(long)]
    tile_px: Option<u32>,
    /// Comma-separated scales; a tile of scale s covers tile-px*s pixels (default
    /// 0.75,1,1.25).
    #[arg(long, value_delimiter = ',')]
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
    /// Skip tiles with more than this share of no-data pixels (default 0.3).
    #[arg(long)]
    max_nodata: Option<f64>,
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
}

/// `--zoom`: a level, or `auto`.
fn parse_zoom(s: &str) -> Result<(Option<u8>, bool)> {
    if s.eq_ignore_ascii_case("auto") {
        return Ok((None, true));
    }
    s.parse::<u8>()
        .map(|z| (Some(z), false))
        .map_err(|_| Error::invalid("zoom", s, "must be a zoom level 0..=24 or auto"))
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
    let (o, model) = match &a.plan {
        Some(p) => from_plan(&a, p)?,
        None => (a.grid.options(&a.db, a.batch)?, a.model.clone()),
    };
    if a.dry_run {
        return dry_run(&a, &o, model.as_deref());
    }
    let (plan, infos) = build::plan::plan(&o, false)?;
    if plan.zoom_auto && !a.quiet {
        eprintln!(
            "note: zoom {} ({:.2} m/px) from the mosaic's {:.2} m/px",
            plan.zoom, plan.zoom_res_m, plan.mosaic_res_m
        );
    }
    if let Some(w) = build::plan::upsampling_warning(plan.zoom, &infos).filter(|_| plan.new_gallery)
    {
        eprintln!("warning: {w}");
    }
    // Load the model first, so a bad manifest fails before any tile is cut.
    let manifest = super::embed::model_for(model.as_deref(), &a.db)?;
    if let (Some(p), Some(m)) = (&a.plan, &manifest) {
        check_plan_model(p, m)?;
    }
    let pb = super::progress_bar(a.quiet, "build");
    let report = build::build(&o, &pb).map_err(pb.kept("cells"))?;
    let embedded = super::embed::after(&a.db, manifest, a.quiet)?;
    if a.json {
        super::embed::print_with(&report, &embedded)?;
    } else if !a.quiet {
        print_report(&report)?;
        if let Some(e) = &embedded {
            super::embed::report(e, false, false)?;
        }
    }
    Ok(())
}

/// The build of a plan (`--plan`, one shard with `--shard`) and the model to embed with:
/// `--model`, else the plan's.
fn from_plan(a: &Args, path: &Path) -> Result<(BuildOptions, Option<PathBuf>)> {
    let plan = Plan::load(path)?;
    let mut o = plan.build_options(&a.db, a.shard)?;
    o.batch = a.batch;
    let inputs: Vec<_> = o
        .mosaics
        .iter()
        .map(|m| ("mosaic", m.path.as_path()))
        .collect();
    skyfix::outfile::distinct(&[("db", &a.db)], &inputs)?;
    let model = a
        .model
        .clone()
        .or_else(|| plan.build.model.as_ref().map(|m| PathBuf::from(&m.spec)));
    Ok((o, model))
}

/// Refuses a model that is not the plan's (another id or file): its shards would not share
/// one vector space.
fn check_plan_model(plan: &Path, m: &skyfix::embed::Manifest) -> Result<()> {
    let Some(want) = Plan::load(plan)?.build.model else {
        return Ok(());
    };
    let sha = skyfix::embed::file_sha256(&m.model).map_err(|e| Error::model(&m.model, e))?;
    if m.id != want.id || sha != want.file_sha256 {
        return Err(Error::invalid(
            "model",
            format!("{} ({})", m.id, short(&sha)),
            format!(
                "the plan {} embeds with {} ({}); every shard needs the same model",
                plan.display(),
                want.id,
                short(&want.file_sha256)
            ),
        ));
    }
    Ok(())
}

impl GridFlags {
    /// The build's options from the flags; a `--mosaic` without `@EPOCH` is warned about.
    pub fn options(&self, db: &Path, batch: usize) -> Result<BuildOptions> {
        let a = self;
        if a.mosaics.is_empty() {
            return Err(Error::MissingValue {
                what: "mosaic",
                why: "give at least one --mosaic PATH@EPOCH (or build --plan)".into(),
            });
        }
        let mosaics = a
            .mosaics
            .iter()
            .map(|m| MosaicSpec::parse(m))
            .collect::<Result<Vec<_>>>()?;
        for (arg, m) in a
            .mosaics
            .iter()
            .zip(&mosaics)
            .filter(|(arg, _)| !arg.contains('@'))
        {
            eprintln!(
            "warning: --mosaic {arg} has no @EPOCH: its epoch is '{}', the file's name (use {arg}@EPOCH to choose)",
            m.epoch
        );
        }
        let inputs: Vec<_> = mosaics
            .iter()
            .map(|m| ("mosaic", m.path.as_path()))
            .collect();
        skyfix::outfile::distinct(&[("db", db)], &inputs)?;
        let mut o = BuildOptions::new(db, mosaics);
        (o.zoom, o.auto_zoom) = a.zoom.as_deref().map_or(Ok((None, true)), parse_zoom)?;
        o.spacing_m = a.spacing_m;
        o.tile_px = a.tile_px;
        if !a.scales.is_empty() {
            o.scales = a.scales.clone();
        }
        o.out_px = a.out_px;
        o.format = a.format;
        o.resampling = a.resampling;
        if let Some(m) = a.max_nodata {
            o.max_nodata = m;
        }
        o.fill_rgb = a.fill_rgb.as_deref().map(parse_rgb).transpose()?;
        o.map_accuracy = a
            .map_accuracy_m
            .iter()
            .map(|s| MapAccuracySpec::parse(s))
            .collect::<Result<_>>()?;
        o.batch = batch;
        Ok(o)
    }
}

/// The build's summary and its table per epoch and scale.
fn print_report(report: &build::BuildReport) -> Result<()> {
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
    Ok(())
}

/// `build --dry-run`: the plan, with the time measured on a sample of cells (and, with
/// `--model`, the sample embedded to time the model on this machine).
fn dry_run(a: &Args, o: &BuildOptions, model: Option<&Path>) -> Result<()> {
    let (plan, infos) = build::plan::plan(o, true)?;
    if let Some(w) = build::plan::upsampling_warning(plan.zoom, &infos).filter(|_| plan.new_gallery)
    {
        eprintln!("warning: {w}");
    }
    let embed_s = match model {
        Some(m) if !plan.sample.is_empty() => Some(time_model(m, &plan.sample)?),
        _ => None,
    };
    let total = plan
        .cut_seconds
        .map(|c| c + embed_s.unwrap_or(0.0) * plan.tiles as f64);
    if a.json {
        let mut v = serde_json::to_value(&plan).map_err(std::io::Error::other)?;
        v["embed_s_per_tile"] = serde_json::json!(embed_s);
        v["seconds"] = serde_json::json!(total);
        return super::print_json(&v);
    }
    let what = if plan.new_gallery {
        "new gallery"
    } else {
        "existing gallery"
    };
    outln!(
        "{} ({what}): zoom {}{} ({:.2} m/px; finest mosaic {:.2} m/px), tile {} px, stored {} px, spacing {} m, scales {:?}",
        plan.db,
        plan.zoom,
        if plan.zoom_auto { " auto" } else { "" },
        plan.zoom_res_m,
        plan.mosaic_res_m,
        plan.tile_px,
        plan.out_px,
        plan.spacing_m,
        plan.scales
    )?;
    for e in &plan.epochs {
        outln!("  epoch {:<12} {:>9} cells", e.epoch, e.cells)?;
    }
    let mb = plan
        .disk_bytes
        .map_or("?".into(), |b| format!("{:.1}", b as f64 / 1e6));
    let t = total.map_or("?".into(), |s| format!("{:.0} min", s / 60.0));
    outln!(
        "  {} tiles at most, about {mb} MB, about {t} on this machine{}",
        plan.tiles,
        if embed_s.is_some() {
            " (cut and embed)"
        } else {
            " (cut; embedding not timed without --model)"
        }
    )?;
    Ok(())
}

/// Seconds per tile of the model `m` on `tiles` (after one warm-up batch).
pub fn time_model(m: &std::path::Path, tiles: &[image::RgbImage]) -> Result<f64> {
    let manifest = skyfix::embed::Manifest::from_arg(Some(m))?;
    manifest.check_file()?;
    let mut e = skyfix::embed::Embedder::new(manifest, 0)?;
    let refs: Vec<&image::RgbImage> = tiles.iter().collect();
    e.embed_images(&refs[..1])?;
    let t0 = std::time::Instant::now();
    e.embed_images(&refs)?;
    Ok(t0.elapsed().as_secs_f64() / refs.len() as f64)
}
