//! PNG plots of an evaluation (plotters, drawn into a buffer and encoded by `image`):
//! the SDM@K curve, the error CDFs, a map of truth vs estimate over the gallery's own
//! imagery, and the reliability of the stated sigmas; beside them a GeoJSON of the truths,
//! fixes and error lines for QGIS. Colours are Okabe-Ito's (told apart with colour
//! blindness too).
//!
//! Labels need a TrueType font: `SKYFIX_FONT`, else DejaVu Sans or Liberation Sans from the
//! usual system folders (Debian: `fonts-dejavu-core`).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::backdrop::{self, Frame, View};
use super::run::EvalReport;
use crate::error::{Error, Result};
use crate::geo::BBox;
use crate::store::Store;

const W: u32 = 900;
const H: u32 = 640;
/// Okabe-Ito: black, blue, orange, bluish green, vermillion.
const INK: RGBColor = RGBColor(0, 0, 0);
const BLUE_OI: RGBColor = RGBColor(0, 114, 178);
const ORANGE_OI: RGBColor = RGBColor(230, 159, 0);
const GREEN_OI: RGBColor = RGBColor(0, 158, 115);
const VERMILLION: RGBColor = RGBColor(213, 94, 0);

/// A tick label: integers without a decimal point, else as few decimals as the step needs.
fn tick(v: &f64) -> String {
    if (v - v.round()).abs() < 1e-9 {
        format!("{v:.0}")
    } else if (v * 10.0 - (v * 10.0).round()).abs() < 1e-6 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}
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

/// The SDM@K (DenseUAV's, in degrees) and SDM-m@K (metres) curves, K = 1..=depth, the
/// axis scaled to them (SDM is small where the gallery is large against its scale).
pub fn sdm_curve(r: &EvalReport, path: &Path) -> Result<()> {
    let top = r
        .sdm_curve
        .iter()
        .chain(&r.sdm_m_curve)
        .copied()
        .fold(0.0, f64::max);
    let ymax = if top <= 0.0 {
        1.0
    } else {
        (top * 1.15).min(1.0)
    };
    png(path, |root| {
        let n = r.sdm_curve.len().max(2) as f64;
        let mut c = ChartBuilder::on(root)
            .caption(
                format!("SDM@K ({} queries, {})", r.evaluated, r.model),
                ("sans-serif", 22),
            )
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(1f64..n, 0f64..ymax)?;
        c.configure_mesh()
            .x_desc("K")
            .y_desc("SDM@K")
            .x_label_formatter(&tick)
            .y_label_formatter(&|v| format!("{v:.2}"))
            .label_style(("sans-serif", 15))
            .draw()?;
        let m_name = format!("SDM-m (s = {}/m)", tick(&r.sdm_m_scale));
        for (curve, colour, name) in [
            (&r.sdm_curve, BLUE_OI, "SDM (degrees, s = 5000)".to_string()),
            (&r.sdm_m_curve, ORANGE_OI, m_name),
        ] {
            let pts = curve.iter().enumerate().map(|(i, v)| ((i + 1) as f64, *v));
            c.draw_series(LineSeries::new(pts, colour.stroke_width(2)))?
                .label(name)
                .legend(line_mark(colour));
        }
        legend(&mut c, SeriesLabelPosition::UpperRight)
    })
}

/// Cumulative share of queries within an error, for the top-1 tile and the fix; on a
/// log axis when the errors span more than two decades (a few refined fixes at metres
/// beside misses at hundreds).
pub fn error_cdf(r: &EvalReport, path: &Path) -> Result<()> {
    let mut top1: Vec<f64> = r.rows.iter().map(|x| x.top1_error_m).collect();
    let mut fused: Vec<f64> = r.rows.iter().map(|x| x.error_m).collect();
    top1.sort_by(f64::total_cmp);
    fused.sort_by(f64::total_cmp);
    let all = || top1.iter().chain(&fused).copied().filter(|e| e.is_finite());
    let max = all().fold(10.0, f64::max);
    let min = all().filter(|&e| e > 0.0).fold(f64::INFINITY, f64::min);
    let series = [(&top1, ORANGE_OI, "top-1 tile"), (&fused, BLUE_OI, "fix")];
    if max / min > 100.0 {
        let lo = 10f64.powf(min.max(0.01).log10().floor());
        let hi = 10f64.powf(max.log10().ceil());
        png(path, |root| {
            let mut c = cdf_chart::<LogCoord<f64>>(root, (lo..hi).log_scale())?;
            draw_cdf(&mut c, &series, lo, hi)
        })
    } else {
        png(path, |root| {
            let mut c = cdf_chart::<RangedCoordf64>(root, 0f64..max)?;
            draw_cdf(&mut c, &series, 0.0, max)
        })
    }
}

/// The legend's mark of a line series.
fn line_mark(colour: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour)
}

/// Draws a chart's legend at `at`.
fn legend<'a, 'b: 'a, CT: plotters::coord::CoordTranslate>(
    c: &mut ChartContext<'a, BitMapBackend<'b>, CT>,
    at: SeriesLabelPosition,
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    c.configure_series_labels()
        .position(at)
        .label_font(("sans-serif", 15))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .draw()?;
    Ok(())
}

type Chart<'a, 'b, X> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<X, RangedCoordf64>>;

/// The error CDF's frame over an x axis of metres.
fn cdf_chart<'a, 'b, X>(
    root: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    x: impl Into<X>,
) -> std::result::Result<Chart<'a, 'b, X>, Box<dyn std::error::Error>>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut c = ChartBuilder::on(root)
        .caption("Position error", ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(x.into(), 0f64..1f64)?;
    c.configure_mesh()
        .x_desc("error (m)")
        .y_desc("share of queries")
        .x_label_formatter(&tick)
        .label_style(("sans-serif", 15))
        .draw()?;
    Ok(c)
}

/// The steps of each sorted error list, from `lo` to `hi`, and their legend.
fn draw_cdf<'a, 'b: 'a, X>(
    c: &mut Chart<'a, 'b, X>,
    series: &[(&Vec<f64>, RGBColor, &'static str)],
    lo: f64,
    hi: f64,
) -> std::result::Result<(), Box<dyn std::error::Error>>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    for &(v, colour, name) in series {
        let n = v.len() as f64;
        let mut pts = vec![(lo, 0.0)];
        for (i, e) in v.iter().enumerate() {
            let e = e.clamp(lo, hi);
            pts.push((e, i as f64 / n));
            pts.push((e, (i + 1) as f64 / n));
        }
        pts.push((hi, 1.0));
        c.draw_series(LineSeries::new(pts, colour.stroke_width(2)))?
            .label(name)
            .legend(line_mark(colour));
    }
    legend(c, SeriesLabelPosition::LowerRight)
}

/// Observed share of fixes within k sigma against the stated model's, per kind of fix:
/// a calibrated localizer lies on the diagonal, an overconfident one below it.
pub fn reliability(r: &EvalReport, path: &Path) -> Result<()> {
    let c = &r.calibration;
    let colours = [INK, BLUE_OI, ORANGE_OI, GREEN_OI];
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
                .legend(line_mark(colour));
            ch.draw_series(
                pts.into_iter()
                    .skip(1)
                    .map(|p| Circle::new(p, 3, colour.filled())),
            )?;
        }
        legend(&mut ch, SeriesLabelPosition::UpperLeft)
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

/// Where the map's background comes from: the gallery, and the epoch whose tiles it shows
/// (the newest when `None`).
pub struct Imagery<'a> {
    pub store: &'a Store,
    pub epoch: Option<String>,
}

/// A circle of `r` metres around `c`, as a closed path.
fn ring(c: (f64, f64), r: f64) -> Vec<(f64, f64)> {
    (0..=48)
        .map(|i| {
            let a = f64::from(i) / 48.0 * std::f64::consts::TAU;
            (c.0 + r * a.cos(), c.1 + r * a.sin())
        })
        .collect()
}

/// Truth (blue dots) vs fix (vermillion crosses, with the stated 1-sigma circle) per query,
/// over the gallery's own imagery of one epoch (its tile centres as grey dots when there is
/// none) and its footprint, in metres east/north of the footprint's centre, which the axis
/// titles name.
pub fn map(
    r: &EvalReport,
    centres: &[(f64, f64)],
    footprint: Option<BBox>,
    imagery: Option<&Imagery>,
    path: &Path,
) -> Result<()> {
    let bb = footprint.unwrap_or_else(|| truth_box(r));
    let f = Frame::of(&bb);
    let corners = [f.xy(bb.min_lat, bb.min_lon), f.xy(bb.max_lat, bb.max_lon)];
    let mut pts: Vec<(f64, f64)> = corners.to_vec();
    for row in &r.rows {
        pts.push(f.xy(row.truth.lat, row.truth.lon));
        pts.push(f.xy(row.fused.lat, row.fused.lon));
    }
    let (x0, x1, y0, y1) = equal_ranges(&pts);
    let epoch = match imagery {
        Some(i) => backdrop::epoch(i.store, i.epoch.as_deref())?,
        None => None,
    };
    png(path, |root| {
        let caption = match &epoch {
            Some(e) => format!("Truth vs fix over the gallery's {e} imagery"),
            None => "Truth vs fix".to_string(),
        };
        let mut c = ChartBuilder::on(root)
            .caption(caption, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        c.configure_mesh()
            .x_desc(format!(
                "metres east of {:.5}, {:.5} (lat, lon)",
                f.lat0, f.lon0
            ))
            .y_desc("metres north")
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style(("sans-serif", 14))
            .disable_mesh()
            .draw()?;
        let (xr, yr) = c.plotting_area().get_pixel_range();
        let view = View {
            w: (xr.end - xr.start).max(1) as u32,
            h: (yr.end - yr.start).max(1) as u32,
            x0,
            x1,
            y0,
            y1,
            frame: f,
        };
        let bg = match (imagery, &epoch) {
            (Some(i), Some(e)) => backdrop::render(i.store, e, &view)?,
            _ => None,
        };
        match &bg {
            Some(img) => {
                for (x, y, p) in img.enumerate_pixels() {
                    let at = (xr.start + x as i32, yr.start + y as i32);
                    root.draw_pixel(at, &RGBColor(p[0], p[1], p[2]))?;
                }
            }
            None => {
                let step = (centres.len() / 20000).max(1);
                c.draw_series(centres.iter().step_by(step).map(|&(lat, lon)| {
                    Circle::new(f.xy(lat, lon), 1, RGBColor(190, 190, 190).filled())
                }))?;
            }
        }
        c.draw_series(std::iter::once(Rectangle::new(
            [corners[0], corners[1]],
            RGBColor(120, 120, 120).stroke_width(1),
        )))?;
        draw_fixes(&mut c, r, &f)
    })
}

/// The error lines, sigma circles, truths and fixes, with their legend.
fn draw_fixes<'a, 'b: 'a>(
    c: &mut Chart<'a, 'b, RangedCoordf64>,
    r: &EvalReport,
    f: &Frame,
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let at = |row: &super::run::Row| {
        (
            f.xy(row.truth.lat, row.truth.lon),
            f.xy(row.fused.lat, row.fused.lon),
        )
    };
    c.draw_series(r.rows.iter().map(|row| {
        let (t, e) = at(row);
        PathElement::new(vec![t, e], INK.mix(0.7))
    }))?;
    c.draw_series(r.rows.iter().map(|row| {
        let (_, e) = at(row);
        PathElement::new(ring(e, row.fused.sigma_m), VERMILLION.mix(0.8))
    }))?
    .label("stated 1-sigma")
    .legend(|(x, y)| Circle::new((x + 10, y), 6, VERMILLION.mix(0.8)));
    c.draw_series(r.rows.iter().map(|row| {
        let (t, _) = at(row);
        Circle::new(t, 5, BLUE_OI.filled())
    }))?
    .label("truth")
    .legend(|(x, y)| Circle::new((x + 10, y), 5, BLUE_OI.filled()));
    c.draw_series(r.rows.iter().map(|row| {
        let (_, e) = at(row);
        Cross::new(e, 5, VERMILLION.stroke_width(2))
    }))?
    .label("fix")
    .legend(|(x, y)| Cross::new((x + 10, y), 5, VERMILLION.stroke_width(2)));
    legend(c, SeriesLabelPosition::UpperRight)
}

/// The truths, fixes and error lines as a GeoJSON FeatureCollection (RFC 7946, lon/lat),
/// for QGIS: each feature names its query and kind (`truth`, `fix`, `error`).
pub fn geojson(r: &EvalReport) -> serde_json::Value {
    let mut features = Vec::with_capacity(3 * r.rows.len());
    for row in &r.rows {
        let t = [row.truth.lon, row.truth.lat];
        let e = [row.fused.lon, row.fused.lat];
        let feature = |kind: &str, geometry: serde_json::Value| {
            serde_json::json!({
                "type": "Feature",
                "geometry": geometry,
                "properties": {
                    "query": row.query,
                    "kind": kind,
                    "error_m": row.error_m,
                    "sigma_m": row.fused.sigma_m,
                    "refined": row.refined,
                },
            })
        };
        features.push(feature(
            "truth",
            serde_json::json!({"type": "Point", "coordinates": t}),
        ));
        features.push(feature(
            "fix",
            serde_json::json!({"type": "Point", "coordinates": e}),
        ));
        features.push(feature(
            "error",
            serde_json::json!({"type": "LineString", "coordinates": [t, e]}),
        ));
    }
    serde_json::json!({"type": "FeatureCollection", "features": features})
}

/// Draws every plot into `dir` (created when absent), and the GeoJSON beside them; returns
/// the file names.
pub fn all(
    r: &EvalReport,
    centres: &[(f64, f64)],
    footprint: Option<BBox>,
    imagery: Option<&Imagery>,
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
        dir.join("fixes.geojson"),
    ];
    sdm_curve(r, &files[0])?;
    error_cdf(r, &files[1])?;
    map(r, centres, footprint, imagery, &files[2])?;
    reliability(r, &files[3])?;
    let json = serde_json::to_vec_pretty(&geojson(r)).map_err(std::io::Error::other)?;
    std::fs::write(&files[4], json).map_err(|e| Error::Output {
        path: files[4].clone(),
        why: format!("cannot write: {e}"),
    })?;
    Ok(files.to_vec())
}

#[cfg(test)]
mod tests {
    use super::tick;

    #[test]
    fn integer_ticks_print_as_integers() {
        let t: Vec<String> = [10.0, 0.5, 0.05, -20.0].iter().map(tick).collect();
        assert_eq!(t, ["10", "0.5", "0.05", "-20"]);
    }
}
