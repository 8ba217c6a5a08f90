//! Fixes as JSON lines, GeoJSON and CSV (shared by `locate` and `track`), and the end of a
//! batch whose failures were reported one by one.

use std::io::Write;

use serde_json::json;

use skyfix::localize::Fix;
use skyfix::{Error, Result};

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

pub fn fix_json(f: &Fix) -> serde_json::Value {
    skyfix::json::to_value(f).expect("fix serialises")
}

pub fn feature(f: &Fix) -> serde_json::Value {
    json!({
        "type": "Feature",
        "geometry": {"type": "Point", "coordinates": [f.lon, f.lat]},
        "properties": {
            "image": f.image, "error_m": f.error_m, "score": f.score, "strategy": f.strategy,
            "heading_deg": f.heading_deg, "scale": f.scale, "refined": f.refined,
            "integrity": f.accuracy.integrity, "protection_m": f.accuracy.protection_m,
            "fit_sigma_m": f.accuracy.fit_sigma_m, "map_sigma_m": f.accuracy.map_sigma_m,
        }
    })
}

pub const CSV_HEADER: &str =
    "image,lat,lon,error_m,score,strategy,heading_deg,scale,refined,integrity,protection_m";

pub fn csv_row(f: &Fix) -> String {
    let q = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    format!(
        "{},{:.8},{:.8},{:.2},{:.5},{},{},{},{},{},{:.2}",
        q(&f.image),
        f.lat,
        f.lon,
        f.error_m,
        f.score,
        f.strategy,
        f.heading_deg.map(|h| format!("{h:.1}")).unwrap_or_default(),
        f.scale.map(|s| s.to_string()).unwrap_or_default(),
        f.refined,
        f.accuracy.integrity,
        f.accuracy.protection_m
    )
}

/// Writes a GeoJSON FeatureCollection as one line.
pub fn write_collection(out: &mut impl Write, features: Vec<serde_json::Value>) -> Result<()> {
    let mut v = json!({"type": "FeatureCollection", "features": features});
    skyfix::json::tidy(&mut v);
    writeln!(out, "{v}")?;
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
