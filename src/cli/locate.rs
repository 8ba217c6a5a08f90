use std::io::Write;
use std::path::PathBuf;

use serde_json::json;

use crate::error::{Error, Result};
use crate::localize::{Fix, LocateOptions, Locator, Strategy};
use crate::store::Store;

/// Output formats of `locate` and `track`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// One JSON object per line.
    Json,
    /// A GeoJSON FeatureCollection.
    Geojson,
    /// CSV with a header line.
    Csv,
    /// A human table.
    Text,
}

/// Options shared by `locate` and `track`.
#[derive(Debug, clap::Args)]
pub struct QueryArgs {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Neighbour-search radius around the prior, metres.
    #[arg(long, default_value_t = 200.0)]
    pub radius_m: f64,
    /// Ignore the photos' EXIF GPS (it is only ever a prior, never the answer).
    #[arg(long)]
    pub no_gps_prior: bool,
    #[command(flatten)]
    pub prep: PrepArgs,
    #[command(flatten)]
    pub refine: RefineArgs,
    /// Candidates fused into the position.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Best score below which a neighbour search falls back to a global one.
    #[arg(long, default_value_t = 0.5)]
    pub min_score: f32,
    /// Only tiles of these epochs (repeatable).
    #[arg(long)]
    pub epoch: Vec<String>,
    /// Manifest to load the gallery's model from (when its file moved).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

/// How query photos are prepared (shared by locate, track and eval).
#[derive(Debug, clap::Args)]
pub struct PrepArgs {
    /// Ignore the photos' yaw: try --rotations headings instead.
    #[arg(long)]
    pub no_heading: bool,
    /// Headings tried when a photo has no yaw.
    #[arg(long, default_value_t = 4)]
    pub rotations: usize,
    /// Camera horizontal field of view in degrees (default: from EXIF focal length).
    #[arg(long)]
    pub hfov_deg: Option<f64>,
    /// Height above ground in metres (default: DJI XMP RelativeAltitude).
    #[arg(long)]
    pub altitude_m: Option<f64>,
}

/// Geometric refinement (shared by locate, track and eval).
#[derive(Debug, clap::Args)]
pub struct RefineArgs {
    /// Keep the retrieval fix: no feature matching against the candidates' imagery.
    #[arg(long)]
    pub no_refine: bool,
    /// Retrieval candidates verified by feature matching.
    #[arg(long, default_value_t = 10)]
    pub refine_candidates: usize,
    /// RANSAC inliers a match needs to replace the retrieval fix.
    #[arg(long, default_value_t = 15)]
    pub min_inliers: usize,
}

impl RefineArgs {
    pub fn apply(&self, r: &mut crate::localize::refine::RefineOptions) {
        r.enabled = !self.no_refine;
        r.candidates = self.refine_candidates.max(1);
        r.min_inliers = self.min_inliers.max(4);
    }
}

impl PrepArgs {
    pub fn apply(&self, q: &mut crate::localize::query::QueryOptions) {
        q.use_heading = !self.no_heading;
        q.rotations = self.rotations.max(1);
        q.hfov_deg = self.hfov_deg;
        q.altitude_m = self.altitude_m;
    }
}

impl QueryArgs {
    pub fn options(&self) -> Result<LocateOptions> {
        if !(self.radius_m.is_finite() && self.radius_m > 0.0) {
            return Err(Error::invalid("radius-m", self.radius_m, "must be > 0"));
        }
        if self.k == 0 {
            return Err(Error::invalid("k", 0, "must be > 0"));
        }
        let mut o = LocateOptions {
            radius_m: self.radius_m,
            gps_prior: !self.no_gps_prior,
            k: self.k,
            min_score: self.min_score,
            epochs: self.epoch.clone(),
            ..Default::default()
        };
        self.prep.apply(&mut o.query);
        self.refine.apply(&mut o.refine);
        Ok(o)
    }

    pub fn locator(&self) -> Result<Locator> {
        let store = Store::open_read(&self.db)?;
        Locator::open(&store, self.model.as_deref())
    }
}

/// `skyfix locate`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// UAV photos (down-looking).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    #[command(flatten)]
    q: QueryArgs,
    /// global, neighbor, or auto (neighbor when a prior exists).
    #[arg(long, value_enum, default_value = "auto")]
    strategy: Strategy,
    /// Prior position LAT,LON for the neighbour search (instead of the EXIF GPS).
    #[arg(long, value_name = "LAT,LON")]
    near: Option<String>,
    #[arg(long, value_enum, default_value = "text")]
    format: Format,
    /// Same as --format json.
    #[arg(long)]
    json: bool,
}

pub fn fix_json(f: &Fix) -> serde_json::Value {
    serde_json::to_value(f).expect("fix serialises")
}

fn feature(f: &Fix) -> serde_json::Value {
    json!({
        "type": "Feature",
        "geometry": {"type": "Point", "coordinates": [f.lon, f.lat]},
        "properties": {
            "image": f.image, "error_m": f.error_m, "score": f.score, "strategy": f.strategy,
            "heading_deg": f.heading_deg, "scale": f.scale, "refined": f.refined,
        }
    })
}

pub const CSV_HEADER: &str = "image,lat,lon,error_m,score,strategy,heading_deg,scale,refined";

pub fn csv_row(f: &Fix) -> String {
    let q = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    format!(
        "{},{:.8},{:.8},{:.2},{:.5},{},{},{},{}",
        q(&f.image),
        f.lat,
        f.lon,
        f.error_m,
        f.score,
        f.strategy,
        f.heading_deg.map(|h| format!("{h:.1}")).unwrap_or_default(),
        f.scale.map(|s| s.to_string()).unwrap_or_default(),
        f.refined
    )
}

pub fn run(a: Args) -> Result<()> {
    let mut o = a.q.options()?;
    o.strategy = a.strategy;
    o.near = a
        .near
        .as_deref()
        .map(super::search::parse_latlon)
        .transpose()?;
    let format = if a.json { Format::Json } else { a.format };
    let mut loc = a.q.locator()?;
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
        match loc.locate(img, None, &o) {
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
            Err(e) => {
                failed += 1;
                eprintln!("error: {e}");
            }
        }
        out.flush()?;
    }
    if format == Format::Geojson {
        write_collection(&mut out, feats)?;
    }
    all_located(failed, a.images.len(), "images")
}

/// Writes a GeoJSON FeatureCollection as one line.
pub fn write_collection(out: &mut impl Write, features: Vec<serde_json::Value>) -> Result<()> {
    writeln!(
        out,
        "{}",
        json!({"type": "FeatureCollection", "features": features})
    )?;
    Ok(())
}

/// The end of a batch whose failures were reported one by one: an error if any failed.
pub fn all_located(failed: usize, total: usize, what: &str) -> Result<()> {
    if failed > 0 {
        return Err(Error::Failed(format!(
            "{failed} of {total} {what} could not be located"
        )));
    }
    Ok(())
}
