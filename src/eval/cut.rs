//! `skyfix cut-queries`: an evaluation set cut from a (newer) mosaic, the honest test of a
//! gallery against imagery of another year or sensor.
//!
//! Each query is a square of `footprint_m` ground metres around a random centre, `px` pixels,
//! its top edge facing a random (or fixed) heading, warped by GDAL from the mosaic (cubic) and
//! written as a JPEG without metadata. Centres are drawn uniformly in the part of the mosaic
//! that the gallery's tile centres span (the whole mosaic without a gallery), at least
//! `margin_m` plus half the square's diagonal inside it; a candidate with a single no-data
//! pixel (alpha, GDAL nodata, or `fill_rgb`) is drawn again. Candidates are drawn in order
//! from a seeded generator and cut in parallel batches, so a seed gives the same set on any
//! machine and thread count.
//!
//! With a [`Camera`] (tilt, distortion, footprint error, blur, JPEG quality, photometric
//! jitter, rectified frames: [`super::camera`]) each query is instead rendered as a photo
//! taken from above its centre, which stays the truth (the camera's nadir).
//!
//! Outputs: `DIR/q0001.jpg`..., `DIR/queries.csv` (`path,lat,lon`, what `eval --queries`
//! reads) and `DIR/headings.csv` (`path,heading_deg`, the direction the top edge faces,
//! for `eval --headings`); with the camera also `DIR/footprints.csv` (`path,footprint_m`:
//! the ground width the localizer is told, error included, for `eval --footprints`),
//! `DIR/looks.csv` (`path,forward_deg,right_deg`: the camera's pitch and roll as the
//! localizer is told them, `look_error_deg` included, for `eval --looks`; not for rectified
//! frames) and
//! `DIR/camera.csv` (`path,nadir_lat,nadir_lon,camera_heading_deg,pitch_deg,roll_deg,
//! altitude_m,footprint_m,told_footprint_m`: the shot's truth; the nadir is the query's
//! truth but for rectified frames, whose truth is their canvas centre). The folder appears
//! whole or not at all.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::camera::{self, Camera, Rng, Scene, Shot};
use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::mosaic::{self, Resampling};
use crate::outfile::TempOut;
use crate::progress::Progress;
use crate::store::Store;

/// Most queries one set may hold.
pub const MAX_QUERIES: usize = 100_000;
/// Candidates drawn per query before giving up (no-data rejections).
const ATTEMPTS_PER_QUERY: usize = 50;

/// The heading of the queries' top edges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Heading {
    /// Uniform in [0, 360).
    Random,
    /// The same for every query, degrees clockwise from north (0 = north-up).
    Fixed(f64),
}

impl Heading {
    /// `random`, `north`, or degrees.
    pub fn parse(s: &str) -> Result<Heading> {
        match s.trim() {
            "random" => Ok(Heading::Random),
            "north" => Ok(Heading::Fixed(0.0)),
            t => match t.parse::<f64>() {
                Ok(d) if d.is_finite() => Ok(Heading::Fixed(crate::geo::wrap_deg(d))),
                _ => Err(Error::invalid(
                    "heading",
                    s,
                    "expected random, north or degrees clockwise from north",
                )),
            },
        }
    }
}

/// What to cut.
#[derive(Debug, Clone)]
pub struct CutOptions {
    pub mosaic: PathBuf,
    /// A gallery: queries fall where it has tiles; its tile width is the default footprint.
    pub db: Option<PathBuf>,
    pub n: usize,
    pub footprint_m: Option<f64>,
    pub px: u32,
    pub heading: Heading,
    pub seed: u64,
    pub margin_m: f64,
    pub fill_rgb: Option<[u8; 3]>,
    pub out: PathBuf,
    /// Height of the camera above ground, metres: with the camera's field of view, the
    /// footprint (instead of `footprint_m`).
    pub altitude_m: Option<f64>,
    /// The camera (plain: squares cut straight from the mosaic).
    pub camera: Camera,
}

/// What `skyfix cut-queries --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct CutReport {
    pub out: String,
    pub mosaic: String,
    pub queries: usize,
    pub footprint_m: f64,
    pub px: u32,
    /// Candidates drawn (the others touched no-data).
    pub drawn: usize,
    /// W, S, E, N of the area the centres were drawn in.
    pub area: [f64; 4],
    pub seed: u64,
    pub seconds: f64,
    /// The camera, when one renders the queries (with its altitude, metres).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraReport>,
}

/// The camera of a set, as `--json` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct CameraReport {
    #[serde(flatten)]
    pub camera: Camera,
    pub altitude_m: f64,
}

/// A camera's shot of a query: its nadir, heading, random parts and the image's true
/// ground width.
struct Taken {
    nadir: (f64, f64),
    heading: f64,
    shot: Shot,
    width: f64,
}

/// One query cut.
struct Cut {
    lat: f64,
    lon: f64,
    /// The heading of the image's top edge.
    heading: f64,
    /// The camera's shot, when it has one.
    shot: Option<Taken>,
    jpeg: Vec<u8>,
}

fn check(o: &CutOptions) -> Result<()> {
    if o.n == 0 || o.n > MAX_QUERIES {
        return Err(Error::invalid(
            "n",
            o.n,
            format!("must be 1..={MAX_QUERIES}"),
        ));
    }
    crate::store::params::check_out_px(o.px).map_err(|_| {
        Error::invalid(
            "px",
            o.px,
            format!(
                "must be within {}..={}",
                crate::store::params::OUT_PX.start(),
                crate::store::params::OUT_PX.end()
            ),
        )
    })?;
    if let Some(f) = o.footprint_m {
        if !(f.is_finite() && f > 0.0 && f < 1e6) {
            return Err(Error::invalid("footprint-m", f, "must be > 0 and < 1e6"));
        }
    }
    if !(o.margin_m.is_finite() && o.margin_m >= 0.0) {
        return Err(Error::invalid("margin-m", o.margin_m, "must be >= 0"));
    }
    if let Some(a) = o.altitude_m {
        if !(a.is_finite() && a > 0.0 && a < 1e5) {
            return Err(Error::invalid("altitude-m", a, "must be > 0 and < 1e5"));
        }
        if o.footprint_m.is_some() {
            return Err(Error::invalid(
                "altitude-m",
                a,
                "give --altitude-m or --footprint-m, not both (the footprint is 2 altitude tan(hfov / 2))",
            ));
        }
    }
    o.camera.check()
}

/// The nadir footprint `altitude_m` gives with the camera's field of view.
fn footprint_at(camera: &Camera, altitude_m: f64) -> f64 {
    2.0 * altitude_m * (camera.hfov_deg.to_radians() / 2.0).tan()
}

/// The gallery's area (tile centres) and scale-1 tile width.
fn gallery_area(db: &Path) -> Result<(BBox, f64)> {
    let store = Store::open_read(db)?;
    let s = store.summary()?;
    let area = s
        .centres_bbox
        .ok_or_else(|| Error::gallery(db, "has no tiles (build it first)"))?;
    let width = store
        .scale_widths()?
        .into_iter()
        .min_by(|a, b| (a.scale - 1.0).abs().total_cmp(&(b.scale - 1.0).abs()))
        .map(|w| w.width_m)
        .ok_or_else(|| Error::gallery(db, "has no tiles (build it first)"))?;
    Ok((area, width))
}

/// The box centres are drawn in: `area` shrunk by `inset_m` on every side.
fn inset(area: &BBox, inset_m: f64) -> Option<BBox> {
    let mid = (area.min_lat + area.max_lat) / 2.0;
    let dlat = inset_m / geo::metres_per_deg_lat(mid);
    let dlon = inset_m / geo::metres_per_deg_lon(mid);
    let b = BBox {
        min_lat: area.min_lat + dlat,
        max_lat: area.max_lat - dlat,
        min_lon: area.min_lon + dlon,
        max_lon: area.max_lon - dlon,
    };
    (b.min_lat < b.max_lat && b.min_lon < b.max_lon).then_some(b)
}

/// Cuts the query set described by `o`.
pub fn cut_queries(o: &CutOptions, progress: &dyn Progress) -> Result<CutReport> {
    let t0 = Instant::now();
    check(o)?;
    let info = mosaic::inspect(&o.mosaic, o.fill_rgb)?;
    let (area, default_width) = match &o.db {
        Some(db) => {
            let (g, w) = gallery_area(db)?;
            let both = BBox {
                min_lat: g.min_lat.max(info.bbox.min_lat),
                max_lat: g.max_lat.min(info.bbox.max_lat),
                min_lon: g.min_lon.max(info.bbox.min_lon),
                max_lon: g.max_lon.min(info.bbox.max_lon),
            };
            if !(both.min_lat < both.max_lat && both.min_lon < both.max_lon) {
                return Err(Error::mosaic(
                    &o.mosaic,
                    format!("lies outside the gallery {}", db.display()),
                ));
            }
            (both, Some(w))
        }
        None => (info.bbox, None),
    };
    let footprint = o
        .footprint_m
        .or(o.altitude_m.map(|a| footprint_at(&o.camera, a)))
        .or(default_width)
        .ok_or_else(|| Error::MissingValue {
            what: "footprint-m",
            why: "the queries' ground side (or --db, to use the gallery's tile width)".into(),
        })?;
    let draw_in = inset(
        &area,
        o.margin_m + footprint * std::f64::consts::FRAC_1_SQRT_2,
    )
    .ok_or_else(|| {
        Error::mosaic(
            &o.mosaic,
            format!(
                "is too small for {footprint:.1} m queries with a {} m margin",
                o.margin_m
            ),
        )
    })?;
    let tmp = TempOut::fresh(&o.out)?;
    let (cuts, drawn) = draw(o, &info, &draw_in, footprint, progress)?;
    write_set(
        &tmp.tmp,
        &cuts,
        footprint / footprint_at(&o.camera, 1.0),
        o.camera.rectified,
    )?;
    tmp.commit()?;
    progress.finish();
    Ok(CutReport {
        out: o.out.display().to_string(),
        mosaic: info.path.display().to_string(),
        queries: cuts.len(),
        footprint_m: footprint,
        px: o.px,
        drawn,
        area: draw_in.wsen(),
        seed: o.seed,
        seconds: t0.elapsed().as_secs_f64(),
        camera: (!o.camera.is_plain()).then(|| CameraReport {
            camera: o.camera.clone(),
            altitude_m: footprint / footprint_at(&o.camera, 1.0),
        }),
    })
}

/// Draws candidates in seeded order, cuts them in parallel batches and keeps the first `n`
/// without no-data; returns them and the number drawn.
fn draw(
    o: &CutOptions,
    info: &mosaic::MosaicInfo,
    area: &BBox,
    footprint: f64,
    progress: &dyn Progress,
) -> Result<(Vec<Cut>, usize)> {
    let mut rng = Rng(o.seed);
    let mut cuts = Vec::with_capacity(o.n);
    let mut drawn = 0;
    progress.start(o.n as u64);
    let sources = [info.path.clone()];
    while cuts.len() < o.n && drawn < ATTEMPTS_PER_QUERY * o.n {
        crate::interrupt::check()?;
        let batch: Vec<Candidate> = (0..(o.n - cuts.len()).max(8))
            .map(|i| {
                let lat = area.min_lat + rng.next_f64() * (area.max_lat - area.min_lat);
                let lon = area.min_lon + rng.next_f64() * (area.max_lon - area.min_lon);
                let heading = match o.heading {
                    Heading::Random => rng.next_f64() * 360.0,
                    Heading::Fixed(h) => h,
                };
                let shot = Shot::draw(&o.camera, o.seed, (drawn + i) as u64);
                Candidate {
                    lat,
                    lon,
                    heading,
                    shot,
                }
            })
            .collect();
        drawn += batch.len();
        let made: Vec<Option<Cut>> = batch
            .par_iter()
            .map(|c| cut_one(&sources, info, o, c, footprint))
            .collect::<Result<_>>()?;
        for c in made.into_iter().flatten() {
            if cuts.len() < o.n {
                cuts.push(c);
                progress.advance(1);
            }
        }
    }
    rayon::broadcast(|_| mosaic::close_thread_datasets());
    if cuts.len() < o.n {
        return Err(Error::mosaic(
            &o.mosaic,
            format!(
                "only {} of {} query squares of {footprint:.1} m avoid no-data in {drawn} tries",
                cuts.len(),
                o.n
            ),
        ));
    }
    Ok((cuts, drawn))
}

/// A candidate query: where, which way, and the camera's random parts.
struct Candidate {
    lat: f64,
    lon: f64,
    heading: f64,
    shot: Shot,
}

/// One query, or None when it touches no-data.
fn cut_one(
    sources: &[PathBuf],
    info: &mosaic::MosaicInfo,
    o: &CutOptions,
    c: &Candidate,
    footprint: f64,
) -> Result<Option<Cut>> {
    if !o.camera.is_plain() {
        return shoot(sources, info, o, c, footprint);
    }
    // Mercator metres per ground metre at the centre.
    let side = footprint / c.lat.to_radians().cos();
    let win = mosaic::warp_rotated(
        sources,
        geo::to_mercator(c.lat, c.lon),
        side,
        c.heading,
        o.px as usize,
        Resampling::Cubic,
        info.rgb_bands,
        o.fill_rgb,
    )?;
    if win.valid.iter().any(|v| !v) {
        return Ok(None);
    }
    let img = image::RgbImage::from_raw(o.px, o.px, win.rgb).expect("size matches");
    Ok(Some(Cut {
        lat: c.lat,
        lon: c.lon,
        heading: c.heading,
        shot: None,
        jpeg: jpeg(&img, o.camera.jpeg_quality)?,
    }))
}

/// One query through the camera, or None when it sees no-data.
fn shoot(
    sources: &[PathBuf],
    info: &mosaic::MosaicInfo,
    o: &CutOptions,
    c: &Candidate,
    footprint: f64,
) -> Result<Option<Cut>> {
    let scene = Scene {
        sources,
        info,
        fill_rgb: o.fill_rgb,
        lat: c.lat,
        lon: c.lon,
    };
    let Some(r) = camera::render(&o.camera, &c.shot, &scene, c.heading, footprint, o.px)? else {
        return Ok(None);
    };
    // The image's centre (a rectified canvas's lies off the nadir).
    let (e, n) = r.centre_m;
    let lat = c.lat + n / geo::metres_per_deg_lat(c.lat);
    let lon = c.lon + e / geo::metres_per_deg_lon(c.lat);
    Ok(Some(Cut {
        lat,
        lon,
        heading: r.heading_deg,
        shot: Some(Taken {
            nadir: (c.lat, c.lon),
            heading: c.heading,
            shot: c.shot,
            width: r.footprint_m,
        }),
        jpeg: jpeg(&r.image, o.camera.jpeg_quality)?,
    }))
}

fn jpeg(img: &image::RgbImage, quality: u8) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| Error::Failed(format!("cannot encode a query: {e}")))?;
    Ok(out)
}

/// Writes the images and the two CSVs into the (temporary) folder `dir`.
fn write_set(dir: &Path, cuts: &[Cut], altitude_m: f64, rectified: bool) -> Result<()> {
    let err = |p: &Path, e: std::io::Error| Error::Output {
        path: p.to_path_buf(),
        why: format!("cannot write: {e}"),
    };
    std::fs::create_dir_all(dir).map_err(|e| err(dir, e))?;
    let mut queries = String::from("path,lat,lon\n");
    let mut headings = String::from("path,heading_deg\n");
    let mut cameras = String::from(
        "path,nadir_lat,nadir_lon,camera_heading_deg,pitch_deg,roll_deg,altitude_m,footprint_m,told_footprint_m\n",
    );
    let mut footprints = String::from("path,footprint_m\n");
    let mut looks = String::from("path,forward_deg,right_deg\n");
    let digits = cuts.len().to_string().len().max(4);
    for (i, c) in cuts.iter().enumerate() {
        let name = format!("q{:0digits$}.jpg", i + 1);
        let p = dir.join(&name);
        std::fs::write(&p, &c.jpeg).map_err(|e| err(&p, e))?;
        queries.push_str(&format!("{name},{:.9},{:.9}\n", c.lat, c.lon));
        headings.push_str(&format!("{name},{:.3}\n", c.heading));
        if let Some(s) = &c.shot {
            let told = s.width * s.shot.told;
            cameras.push_str(&format!(
                "{name},{:.9},{:.9},{:.3},{:.3},{:.3},{altitude_m:.3},{:.3},{told:.3}\n",
                s.nadir.0, s.nadir.1, s.heading, s.shot.pitch_deg, s.shot.roll_deg, s.width
            ));
            footprints.push_str(&format!("{name},{told:.3}\n"));
            let (f, r) = s.shot.told_look;
            looks.push_str(&format!("{name},{f:.3},{r:.3}\n"));
        }
    }
    let mut files = vec![("queries.csv", queries), ("headings.csv", headings)];
    if cuts.iter().any(|c| c.shot.is_some()) {
        files.extend([("camera.csv", cameras), ("footprints.csv", footprints)]);
    }
    // A rectified frame has no camera left in it to look anywhere.
    if !rectified && cuts.iter().any(|c| c.shot.is_some()) {
        files.push(("looks.csv", looks));
    }
    for (file, text) in files {
        let p = dir.join(file);
        let mut f = std::fs::File::create(&p).map_err(|e| err(&p, e))?;
        f.write_all(text.as_bytes())
            .and_then(|_| f.sync_all())
            .map_err(|e| err(&p, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headings_parse() {
        assert_eq!(Heading::parse("random").unwrap(), Heading::Random);
        assert_eq!(Heading::parse("north").unwrap(), Heading::Fixed(0.0));
        assert_eq!(Heading::parse("-90").unwrap(), Heading::Fixed(270.0));
        for bad in ["NaN", "inf", "east", ""] {
            assert!(Heading::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_generator_is_seeded() {
        let (mut a, mut b) = (Rng(7), Rng(7));
        // The positions' stream: changing it changes every published set of a seed.
        assert_eq!(Rng(7).next_f64(), 0.3898297483912715);
        let xs: Vec<f64> = (0..5).map(|_| a.next_f64()).collect();
        assert_eq!(xs, (0..5).map(|_| b.next_f64()).collect::<Vec<_>>());
        assert!(xs.iter().all(|x| (0.0..1.0).contains(x)));
        assert_ne!(xs[0], Rng(8).next_f64());
    }
}
