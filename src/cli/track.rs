use std::io::Write;
use std::path::PathBuf;

use serde_json::json;

use super::common::{QueryArgs, TrackArgs};
use super::output::{all_located, csv_row, write_collection, Format, CSV_HEADER};
use skyfix::catalog::assemble::CatalogFrames;
use skyfix::localize::track::{self, TrackOptions};
use skyfix::Result;

/// A flight and how to track it (shared by track and geotag).
#[derive(Debug, clap::Args)]
pub struct FlightArgs {
    /// A folder of photos (ordered by EXIF capture time) or a CSV of path[,lat,lon].
    #[arg(long)]
    flight: PathBuf,
    #[command(flatten)]
    pub q: QueryArgs,
    #[command(flatten)]
    t: TrackArgs,
    /// No warnings on stderr (errors still print).
    #[arg(long, short)]
    quiet: bool,
}

/// `skyfix track`
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub f: FlightArgs,
    #[arg(long, value_enum, default_value = "geojson")]
    format: Format,
    /// Same as --format json.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let (frames, o) = a.f.read()?;
    let format = if a.json { Format::Json } else { a.format };
    let (fixes, failed) = a.f.track(&frames, &o)?;
    print(&fixes, format)?;
    all_located(failed, frames.len(), "frames")
}

impl FlightArgs {
    /// The flight as given: a folder or a CSV.
    pub fn flight(&self) -> &std::path::Path {
        &self.flight
    }

    /// The flight's frames and the track's options, each checked.
    pub fn read(&self) -> Result<(Vec<track::Frame>, TrackOptions)> {
        let o = self.t.options(self.q.options()?)?;
        Ok((track::read_flight(&self.flight)?, o))
    }

    /// Tracks `frames` with the gallery: the fixes in frame order and how many frames
    /// failed, each reported on stderr; a flight of one frame fails with that frame's
    /// error.
    pub fn track(
        &self,
        frames: &[track::Frame],
        o: &TrackOptions,
    ) -> Result<(Vec<track::TrackFix>, usize)> {
        let (results, warnings) = if skyfix::catalog::is_catalog(&self.q.db) {
            // Each frame's window (or global search) assembled from the catalog's shards.
            let (mut fr, mut loc) = CatalogFrames::open(&self.q.db, self.q.model.as_deref())?;
            let r = track::track_with(frames, o, |f, prior, lo| {
                fr.locate(&mut loc, &f.path, prior, lo)
            });
            (r, std::mem::take(&mut loc.warnings))
        } else {
            let mut loc = self.q.locator()?;
            let r = track::track(&mut loc, frames, o);
            (r, std::mem::take(&mut loc.warnings))
        };
        for w in warnings.iter().filter(|_| !self.quiet) {
            eprintln!("warning: {w}");
        }
        let mut failed = 0;
        let mut fixes = Vec::new();
        for r in results {
            match r {
                Ok(f) => fixes.push(f),
                Err(e) if frames.len() == 1 => return Err(e),
                Err(e) => {
                    failed += 1;
                    eprintln!("error: {}", super::one_line(&e));
                }
            }
        }
        Ok((fixes, failed))
    }
}

/// Prints the tracked fixes in `format`.
fn print(fixes: &[track::TrackFix], format: Format) -> Result<()> {
    let mut out = std::io::stdout().lock();
    match format {
        Format::Json => {
            for f in fixes {
                writeln!(
                    out,
                    "{}",
                    skyfix::json::to_value(f).map_err(std::io::Error::other)?
                )?;
            }
        }
        Format::Csv | Format::Text => {
            writeln!(out, "frame,{CSV_HEADER},rejected,lost,truth_error_m")?;
            for f in fixes {
                writeln!(
                    out,
                    "{},{},{},{},{}",
                    f.frame,
                    csv_row(&f.fix),
                    f.rejected,
                    f.lost,
                    f.truth_error_m
                        .map(|e| format!("{e:.2}"))
                        .unwrap_or_default()
                )?;
            }
        }
        Format::Geojson => {
            let line: Vec<[f64; 2]> = fixes
                .iter()
                .filter(|f| !f.lost)
                .map(|f| [f.fix.lon, f.fix.lat])
                .collect();
            let mut feats = vec![json!({
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": line},
                "properties": {"kind": "track", "frames": fixes.len(),
                               "lost": fixes.iter().filter(|f| f.lost).count()}
            })];
            for f in fixes {
                feats.push(json!({
                    "type": "Feature",
                    "geometry": {"type": "Point", "coordinates": [f.fix.lon, f.fix.lat]},
                    "properties": {
                        "kind": "fix", "frame": f.frame, "image": f.fix.image, "time_s": f.time_s,
                        "error_m": f.fix.error_m, "score": f.fix.score, "strategy": f.fix.strategy,
                        "heading_deg": f.fix.heading_deg, "lost": f.lost, "rejected": f.rejected,
                        "truth_error_m": f.truth_error_m,
                    }
                }));
            }
            write_collection(&mut out, feats)?;
        }
    }
    Ok(())
}
