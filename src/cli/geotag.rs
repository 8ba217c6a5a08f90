use std::io::Write;
use std::path::{Path, PathBuf};

use super::output::all_located;
use super::track::FlightArgs;
use skyfix::geotag::{self, Geotag};
use skyfix::localize::track::{self, TrackFix};
use skyfix::outfile::TempOut;
use skyfix::{Error, Result};

/// `skyfix geotag`
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub f: FlightArgs,
    /// Write the positions as CSV here (default: stdout).
    #[arg(long, value_name = "OUT")]
    csv: Option<PathBuf>,
    /// Write ODM's geo.txt here.
    #[arg(long, value_name = "OUT")]
    odm_geo: Option<PathBuf>,
    /// Write copies of the JPEGs with the positions in their EXIF GPS tags into DIR.
    #[arg(long, value_name = "DIR")]
    write_exif: Option<PathBuf>,
    /// Write the EXIF GPS tags into the original photos themselves.
    #[arg(long, conflicts_with = "write_exif")]
    in_place: bool,
    /// Replace outputs that exist.
    #[arg(long)]
    force: bool,
    /// One JSON object per photo on stdout instead of the CSV.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let (frames, o) = a.f.read()?;
    let outputs: Vec<_> = [("csv", &a.csv), ("odm-geo", &a.odm_geo)]
        .into_iter()
        .filter_map(|(f, p)| p.as_deref().map(|p| (f, p)))
        .collect();
    let mut inputs = vec![("flight", a.f.flight()), ("db", a.f.q.db.as_path())];
    inputs.extend(frames.iter().map(|f| ("flight", f.path.as_path())));
    skyfix::outfile::distinct(&outputs, &inputs)?;
    // Outputs are checked before any photo is located.
    let csv = a
        .csv
        .as_deref()
        .map(|p| TempOut::new(p, a.force))
        .transpose()?;
    let geo = a
        .odm_geo
        .as_deref()
        .map(|p| TempOut::new(p, a.force))
        .transpose()?;
    let exif_dir = exif_folder(&a, &frames)?;
    let (fixes, failed) = a.f.track(&frames, &o)?;
    let tags = fixes
        .into_iter()
        .map(|f| Ok((geotag_of(&f)?, f)))
        .collect::<Result<Vec<_>>>()?;
    let rows: Vec<Geotag> = tags.iter().map(|(g, _)| g.clone()).collect();
    let csv_text: String = std::iter::once(geotag::CSV_HEADER.to_string())
        .chain(rows.iter().map(geotag::csv_row))
        .map(|l| l + "\n")
        .collect();
    if let Some(t) = csv {
        write_out(t, csv_text.as_bytes())?;
    }
    if let Some(t) = geo {
        write_out(t, geotag::odm_geo(&rows).as_bytes())?;
    }
    if let Some(dir) = &exif_dir {
        for (g, f) in &tags {
            write_exif_copy(Path::new(&f.fix.image), g, dir, a.force || a.in_place)?;
        }
    }
    print(&a, &tags, &csv_text)?;
    all_located(failed, frames.len(), "frames")
}

/// Stdout: JSON lines with `--json`, else the CSV when it is not written to a file.
fn print(a: &Args, tags: &[(Geotag, TrackFix)], csv_text: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    if a.json {
        for (g, f) in tags {
            let mut v = serde_json::json!({
                "image": g.image, "path": f.fix.image, "lat": g.lat, "lon": g.lon,
                "alt_m": g.alt_m, "error_m": g.error_m, "heading_deg": g.heading_deg,
                "source": g.source, "refined": f.fix.refined, "rejected": f.rejected,
            });
            skyfix::json::tidy(&mut v);
            writeln!(out, "{v}")?;
        }
    } else if a.csv.is_none() {
        out.write_all(csv_text.as_bytes())?;
    }
    Ok(())
}

fn write_out(t: TempOut, bytes: &[u8]) -> Result<()> {
    std::fs::write(&t.tmp, bytes).map_err(|e| Error::Output {
        path: t.target.clone(),
        why: format!("cannot write: {e}"),
    })?;
    t.commit()
}

/// Where EXIF copies go: `--write-exif DIR` (created; never the flight's own folder), or
/// the photos' own folders with `--in-place`. Existing copies need `--force`.
fn exif_folder(a: &Args, frames: &[track::Frame]) -> Result<Option<PathBuf>> {
    if a.in_place {
        return Ok(Some(PathBuf::new()));
    }
    let Some(dir) = &a.write_exif else {
        return Ok(None);
    };
    let err = |why: String| Error::Output {
        path: dir.clone(),
        why,
    };
    std::fs::create_dir_all(dir).map_err(|e| err(format!("cannot create: {e}")))?;
    let canon = dir.canonicalize().map_err(|e| err(e.to_string()))?;
    for f in frames {
        let parent = f.path.parent().and_then(|p| p.canonicalize().ok());
        if parent.as_deref() == Some(canon.as_path()) {
            return Err(err(
                "holds the flight's photos: copies would replace the originals (use --in-place to write into them)".into(),
            ));
        }
        let copy = dir.join(f.path.file_name().unwrap_or_default());
        if copy.exists() && !a.force {
            return Err(Error::Output {
                path: copy,
                why: "exists (use --force to replace it)".into(),
            });
        }
    }
    Ok(Some(dir.clone()))
}

/// The position to write for a tracked frame, with the photo's own altitude and gimbal.
fn geotag_of(f: &TrackFix) -> Result<Geotag> {
    let path = Path::new(&f.fix.image);
    let bytes = skyfix::input::read(path, skyfix::input::IMAGE)?;
    let meta = skyfix::localize::photo::read_meta(&bytes);
    let kind = if f.rejected {
        "track prediction"
    } else if f.fix.refined {
        "refined"
    } else {
        "retrieval"
    };
    Ok(Geotag {
        image: path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        lat: f.fix.lat,
        lon: f.fix.lon,
        error_m: f.fix.error_m,
        alt_m: geotag::photo_altitude(&bytes),
        heading_deg: f.fix.heading_deg,
        pitch_deg: meta.pitch_deg,
        roll_deg: skyfix::localize::photo::xmp_value(&bytes, "GimbalRollDegree"),
        source: format!("skyfix {kind}"),
    })
}

/// Writes the copy of `photo` with `g` in its EXIF into `dir` (the photo itself when `dir`
/// is empty: `--in-place`); a photo that is not a JPEG is skipped with a warning.
fn write_exif_copy(photo: &Path, g: &Geotag, dir: &Path, replace: bool) -> Result<()> {
    let bytes = skyfix::input::read(photo, skyfix::input::IMAGE)?;
    let tagged = match geotag::write_gps(&bytes, g) {
        Ok(t) => t,
        Err(why) => {
            eprintln!("warning: {}: {why}: no EXIF copy", photo.display());
            return Ok(());
        }
    };
    if dir.as_os_str().is_empty() {
        return write_in_place(photo, &tagged);
    }
    let target = dir.join(photo.file_name().unwrap_or_default());
    write_out(TempOut::new(&target, replace)?, &tagged)
}

/// Replaces `photo` by `bytes` whole, keeping its mode and its access and modification
/// times (as `exiftool -P` does): an edit of the tags is not a new photo.
fn write_in_place(photo: &Path, bytes: &[u8]) -> Result<()> {
    let err = |e: std::io::Error| Error::Output {
        path: photo.to_path_buf(),
        why: format!("cannot keep its mode and times: {e}"),
    };
    let meta = std::fs::metadata(photo).map_err(err)?;
    let t = TempOut::new(photo, true)?;
    std::fs::write(&t.tmp, bytes).map_err(|e| Error::Output {
        path: photo.to_path_buf(),
        why: format!("cannot write: {e}"),
    })?;
    let times = std::fs::FileTimes::new()
        .set_accessed(meta.accessed().map_err(err)?)
        .set_modified(meta.modified().map_err(err)?);
    let f = std::fs::File::options()
        .write(true)
        .open(&t.tmp)
        .map_err(err)?;
    f.set_times(times).map_err(err)?;
    drop(f);
    std::fs::set_permissions(&t.tmp, meta.permissions()).map_err(err)?;
    t.commit()
}
