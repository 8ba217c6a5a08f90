//! PNG plots of an evaluation (plotters, drawn into a buffer and encoded by `image`):
//! the SDM@K curve, the error CDFs, a map of truth vs estimate over the gallery, and the
//! reliability of the stated sigmas.
//!
//! Labels need a TrueType font: `SKYFIX_FONT`, else DejaVu Sans or Liberation Sans from the
//! usual system folders (Debian: `fonts-dejavu-core`).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;

use super::run::EvalReport;
use crate::error::{Error, Result};
use crate::geo::{self, BBox};

const W: u32 = 900;
const H: u32 = 640;
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation/LiberationSans-Regular.ttf",
];

/// Registers the label font once; an error says where one was looked for.
fn font() -> Result<()> {
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<PathBuf> = std::env::var_os("SKYFIX_FONT")
            .map(PathBuf::from)
            .into_iter()
            .chain(FONT_PATHS.iter().map(PathBuf::from))
            .collect();
        for p in &candidates {
            if let Ok(bytes) = crate::input::read(p, crate::input::TEXT) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err("no TrueType font for plot labels: install fonts-dejavu-core or set SKYFIX_FONT".into())
    })
    .clone()
    .map_err(|why| Error::Output {
        path: PathBuf::from("--plots"),
        why,
    })
}

/// Draws into an RGB buffer with `draw`, then writes it as PNG at `path`.
fn png(
    path: &Path,
    draw: impl FnOnce(
        &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    ) -> std::result::Result<(), Box<dyn std::error::Error>>,
) -> Result<()> {
    font()?;
    let out = |why: String| Error::Output {
        path: path.to_path_buf(),
        why,
    };
    let mut buf = vec![0u8; (W * H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| out(e.to_string()))?;
        draw(&root).map_err(|e| out(e.to_string()))?;
        root.present().map_err(|e| out(e.to_string()))?;
    }
    image::save_buffer_with_format(
        path,
        &buf,
        W,
        H,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| out(format!("cannot write: {e}")))
}

/// The SDM@K curve, K = 1..=depth.
pub fn sdm_curve(r: &EvalReport, path: &Path) -> Result<()> {
    png(path, |root| {
        let n = r.sdm_curve.len().max(2) as f64;
        let mut c = ChartBuilder::on(root)
            .caption(
                format!("SDM@K ({} queries, {})", r.evaluated, r.model),
                ("sans-serif", 22),
            )
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(1f64..n, 0f64..1f64)?;
        c.configure_mesh()
            .x_desc("K")
            .y_desc("SDM@K")
            .label_style(("sans-serif", 15))
            .draw()?;
        c.draw_series(LineSeries::new(
            r.sdm_curve
                .iter()
                .enumerate()
                .map(|(i, v)| ((i + 1) as f64, *v)),
            BLUE.stroke_width(2),
        ))?;
        Ok(())
    })
}

/// Cumulative share of queries within an error, for the top-1 tile and the fused estimate.
pub fn error_cdf(r: &EvalReport, path: &Path) -> Result<()> {
    let mut top1: Vec<f64> = r.rows.iter().map(|x| x.top1_error_m).collect();
    let mut fused: Vec<f64> = r.rows.iter().map(|x| x.error_m).collect();
    top1.sort_by(f64::total_cmp);
    fused.sort_by(f64::total_cmp);
    let max = top1
        .iter()
        .chain(&fused)
        .copied()
        .fold(10.0, f64::max)
        .min(1000.0);
    png(path, |root| {
        let mut c = ChartBuilder::on(root)
            .caption("Position error", ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..max, 0f64..1f64)?;
        c.configure_mesh()
            .x_desc("error (m)")
            .y_desc("share of queries")
            .label_style(("sans-serif", 15))
            .draw()?;
        for (v, colour, name) in [(&top1, RED, "top-1 tile"), (&fused, BLUE, "fused")] {
            let n = v.len() as f64;
            let mut pts = vec![(0.0, 0.0)];
            for (i, e) in v.iter().enumerate() {
                pts.push((*e, i as f64 / n));
                pts.push((*e, (i + 1) as f64 / n));
            }
            pts.push((max, 1.0));
            c.draw_series(LineSeries::new(pts, colour.stroke_width(2)))?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        c.configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font(("sans-serif", 15))
            .border_style(BLACK)
            .background_style(WHITE.mix(0.9))
            .draw()?;
        Ok(())
    })
}

/// Observed share of fixes within k sigma against the stated model's, per kind of fix:
/// a calibrated localizer lies on the diagonal, an overconfident one below it.
pub fn reliability(r: &EvalReport, path: &Path) -> Result<()> {
    let c = &r.calibration;
    // Okabe-Ito colours, told apart with colour-blindness too.
    let colours = [
        RGBColor(0, 0, 0),
        RGBColor(0, 114, 178),
        RGBColor(230, 159, 0),
        RGBColor(0, 158, 115),
    ];
    png(path, |root| {
        let mut ch = ChartBuilder::on(root)
            .caption(
                format!("Reliability ({} sigma, {} queries)", c.sigma, r.evaluated),
                ("sans-serif", 22),
            )
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..1f64, 0f64..1f64)?;
        ch.configure_mesh()
            .x_desc("stated share within k sigma")
            .y_desc("observed share")
            .label_style(("sans-serif", 15))
            .draw()?;
        ch.draw_series(LineSeries::new(
            [(0.0, 0.0), (1.0, 1.0)],
            RGBColor(150, 150, 150).stroke_width(1),
        ))?;
        for ((name, g), colour) in c.groups().into_iter().zip(colours) {
            let Some(g) = g else { continue };
            let pts: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
                .chain(g.reliability.iter().map(|p| (p.stated, p.observed)))
                .collect();
            ch.draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))?
                .label(format!("{name} ({})", g.fixes))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
            ch.draw_series(
                pts.into_iter()
                    .skip(1)
                    .map(|p| Circle::new(p, 3, colour.filled())),
            )?;
        }
        ch.configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(("sans-serif", 15))
            .border_style(BLACK)
            .background_style(WHITE.mix(0.9))
            .draw()?;
        Ok(())
    })
}

/// The box around every query's truth (the map's frame when the gallery has no footprint).
fn truth_box(r: &EvalReport) -> BBox {
    let lats = || r.rows.iter().map(|x| x.truth.lat);
    let lons = || r.rows.iter().map(|x| x.truth.lon);
    BBox {
        min_lat: lats().fold(f64::INFINITY, f64::min),
        max_lat: lats().fold(f64::NEG_INFINITY, f64::max),
        min_lon: lons().fold(f64::INFINITY, f64::min),
        max_lon: lons().fold(f64::NEG_INFINITY, f64::max),
    }
}

/// Plot ranges (x0, x1, y0, y1) holding `pts` with equal metres per pixel on both axes and a
/// margin.
fn equal_ranges(pts: &[(f64, f64)]) -> (f64, f64, f64, f64) {
    let (x0, x1, y0, y1) = pts.iter().fold(
        (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ),
        |a, p| (a.0.min(p.0), a.1.max(p.0), a.2.min(p.1), a.3.max(p.1)),
    );
    let (w, h) = (f64::from(W - 80), f64::from(H - 100));
    let span = ((x1 - x0) / w).max((y1 - y0) / h) * 1.05;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    (
        cx - span * w / 2.0,
        cx + span * w / 2.0,
        cy - span * h / 2.0,
        cy + span * h / 2.0,
    )
}

/// Truth (green) vs fused estimate (red) per query, over the gallery's tile centres (grey)
/// and footprint, in metres east/north of the footprint's centre.
pub fn map(
    r: &EvalReport,
    centres: &[(f64, f64)],
    footprint: Option<BBox>,
    path: &Path,
) -> Result<()> {
    let bb = footprint.unwrap_or_else(|| truth_box(r));
    let (lat0, lon0) = (
        (bb.min_lat + bb.max_lat) / 2.0,
        (bb.min_lon + bb.max_lon) / 2.0,
    );
    let (my, mx) = (geo::metres_per_deg_lat(lat0), geo::metres_per_deg_lon(lat0));
    let xy = move |lat: f64, lon: f64| ((lon - lon0) * mx, (lat - lat0) * my);
    let corners = [xy(bb.min_lat, bb.min_lon), xy(bb.max_lat, bb.max_lon)];
    let mut pts: Vec<(f64, f64)> = corners.to_vec();
    for row in &r.rows {
        pts.push(xy(row.truth.lat, row.truth.lon));
        pts.push(xy(row.fused.lat, row.fused.lon));
    }
    let (x0, x1, y0, y1) = equal_ranges(&pts);
    let step = (centres.len() / 20000).max(1);
    png(path, |root| {
        let mut c = ChartBuilder::on(root)
            .caption("Truth (green) vs estimate (red)", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        c.configure_mesh()
            .x_desc("east (m)")
            .y_desc("north (m)")
            .label_style(("sans-serif", 14))
            .disable_mesh()
            .draw()?;
        c.draw_series(std::iter::once(Rectangle::new(
            [corners[0], corners[1]],
            RGBColor(120, 120, 120).stroke_width(1),
        )))?;
        c.draw_series(
            centres
                .iter()
                .step_by(step)
                .map(|&(lat, lon)| Circle::new(xy(lat, lon), 1, RGBColor(190, 190, 190).filled())),
        )?;
        for row in &r.rows {
            let t = xy(row.truth.lat, row.truth.lon);
            let e = xy(row.fused.lat, row.fused.lon);
            c.draw_series(std::iter::once(PathElement::new(
                vec![t, e],
                BLACK.mix(0.6),
            )))?;
            c.draw_series(std::iter::once(Circle::new(t, 5, GREEN.filled())))?;
            c.draw_series(std::iter::once(Cross::new(e, 5, RED.stroke_width(2))))?;
        }
        Ok(())
    })
}

/// Draws every plot into `dir` (created when absent); returns the file names.
pub fn all(
    r: &EvalReport,
    centres: &[(f64, f64)],
    footprint: Option<BBox>,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::Output {
        path: dir.to_path_buf(),
        why: format!("cannot create: {e}"),
    })?;
    let files = [
        dir.join("sdm_curve.png"),
        dir.join("error_cdf.png"),
        dir.join("map.png"),
        dir.join("reliability.png"),
    ];
    sdm_curve(r, &files[0])?;
    error_cdf(r, &files[1])?;
    map(r, centres, footprint, &files[2])?;
    reliability(r, &files[3])?;
    Ok(files.to_vec())
}
