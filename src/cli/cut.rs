use std::path::PathBuf;

use skyfix::eval::camera::{self, Camera};
use skyfix::eval::cut::{self, CutOptions, Heading};
use skyfix::Result;

/// `skyfix cut-queries`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The (newer) mosaic to cut the queries from.
    #[arg(long)]
    mosaic: PathBuf,
    /// A gallery: queries fall inside its tiles' area, with its tile width as footprint.
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Number of queries.
    #[arg(long, default_value_t = 40)]
    n: usize,
    /// Ground side of each query square, metres (default: the gallery's scale-1 tile width).
    #[arg(long)]
    footprint_m: Option<f64>,
    /// Side of each query image, pixels.
    #[arg(long, default_value_t = 224)]
    px: u32,
    /// Heading of the queries' top edges: random, north, or degrees clockwise from north.
    #[arg(
        long,
        alias = "heading-deg",
        default_value = "random",
        allow_hyphen_values = true
    )]
    heading: String,
    /// Seed of the random positions and headings.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Distance the squares keep from the edge of the area, metres.
    #[arg(long, default_value_t = 0.0)]
    margin_m: f64,
    /// A colour that also counts as no-data, R,G,B.
    #[arg(long, value_name = "R,G,B")]
    fill_rgb: Option<String>,
    /// Height of the camera above ground, metres (instead of --footprint-m: the footprint
    /// is 2 altitude tan(hfov / 2)).
    #[arg(long, value_name = "M")]
    altitude_m: Option<f64>,
    /// The camera's horizontal field of view, degrees (used with the camera's flags or
    /// --altitude-m).
    #[arg(long, default_value_t = camera::DEFAULT_HFOV_DEG, value_name = "DEG")]
    hfov_deg: f64,
    /// Render through a camera pitched and rolled by up to this many degrees each (seeded,
    /// uniform), a pinhole at the altitude: the truth stays the camera's nadir.
    #[arg(long, value_name = "MAX", default_value_t = 0.0)]
    tilt_deg: f64,
    /// Radial lens distortion K1,K2 (x_d = x_u (1 + K1 r^2 + K2 r^4), normalised image
    /// coordinates; negative K1 is barrel).
    #[arg(long, value_name = "K1,K2", allow_hyphen_values = true)]
    distortion: Option<String>,
    /// The footprint the localizer is told (footprints.csv) is off by up to this many
    /// percent, as a barometric altitude is (seeded, uniform).
    #[arg(long, value_name = "PCT", default_value_t = 0.0)]
    footprint_error: f64,
    /// The camera's pitch and roll the localizer is told (looks.csv, for eval --looks) are
    /// off by up to this many degrees each, as an attitude estimate is (seeded, uniform).
    #[arg(long, value_name = "DEG", default_value_t = 0.0)]
    look_error: f64,
    /// Gaussian blur, sigma in pixels.
    #[arg(long, value_name = "PX", default_value_t = 0.0)]
    blur: f64,
    /// JPEG quality of the written queries.
    #[arg(long, value_name = "Q", default_value_t = camera::DEFAULT_JPEG_QUALITY)]
    jpeg_quality: u8,
    /// Jitter exposure (±0.5 EV), white balance (±8% per channel) and gamma (x0.82-1.22),
    /// seeded, per query.
    #[arg(long)]
    photometric: bool,
    /// Deliver each frame rectified: draped on the ground north-up, black (no-data)
    /// outside the camera's view, as other tools deliver them (headings.csv then says 0).
    #[arg(long)]
    rectified: bool,
    /// Output folder (must not exist): q0001.jpg..., queries.csv, headings.csv (and with the
    /// camera footprints.csv, camera.csv).
    #[arg(short, long)]
    out: PathBuf,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let db =
        a.db.as_ref()
            .map_or("GALLERY".to_string(), |d| d.display().to_string());
    let [k1, k2] = match a.distortion.as_deref() {
        Some(d) => skyfix::value::pair("distortion", d, "K1,K2 (two numbers)")?,
        None => [0.0, 0.0],
    };
    let o = CutOptions {
        mosaic: a.mosaic,
        db: a.db,
        n: a.n,
        footprint_m: a.footprint_m,
        px: a.px,
        heading: Heading::parse(&a.heading)?,
        seed: a.seed,
        margin_m: a.margin_m,
        fill_rgb: a
            .fill_rgb
            .as_deref()
            .map(super::build::parse_rgb)
            .transpose()?,
        out: a.out,
        altitude_m: a.altitude_m,
        camera: Camera {
            hfov_deg: a.hfov_deg,
            tilt_deg: a.tilt_deg,
            k1,
            k2,
            footprint_error: a.footprint_error / 100.0,
            look_error_deg: a.look_error,
            blur_px: a.blur,
            jpeg_quality: a.jpeg_quality,
            photometric: a.photometric,
            rectified: a.rectified,
        },
    };
    let r = cut::cut_queries(&o, &super::progress_bar(a.quiet, "cut"))?;
    if a.json {
        return super::print_json(&r);
    }
    if !a.quiet {
        outln!(
            "{}: {} queries of {:.1} m ({} px) from {} ({} drawn), {:.1} s",
            r.out,
            r.queries,
            r.footprint_m,
            r.px,
            r.mosaic,
            r.drawn,
            r.seconds
        )?;
        let footprint = if let Some(c) = &r.camera {
            let hfov = match (c.camera.rectified, c.camera.tilt_deg > 0.0) {
                (true, _) => String::new(),
                (false, false) => format!(" --hfov-deg {}", c.camera.hfov_deg),
                (false, true) => format!(
                    " --hfov-deg {} --looks {}/looks.csv",
                    c.camera.hfov_deg, r.out
                ),
            };
            format!("--footprints {}/footprints.csv{hfov}", r.out)
        } else {
            format!("--footprint-m {:.3}", r.footprint_m)
        };
        outln!(
            "evaluate with: skyfix eval --db {db} --queries {0}/queries.csv --headings {0}/headings.csv --known-headings {footprint}",
            r.out
        )?;
        outln!("  (without a compass: --rotations 8 instead of --known-headings)")?;
    }
    Ok(())
}
