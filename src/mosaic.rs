//! Mosaics: GDAL datasets of georeferenced imagery, their footprints, and warped window reads.
//!
//! A gallery tile is `GDALWarp`'s (the library form of `gdalwarp`) cut into an in-memory
//! dataset in EPSG:3857 with the tile's exact Mercator bounds and output size: a tile equals
//! `gdalwarp -t_srs EPSG:3857 -te ... -ts N N -r cubic -dstalpha` of the same square, to the
//! rounding where skyfix resamples it itself ([`cut_window`], which gallery tiles and
//! refinement windows are cut by; [`warp_affine`] for query squares), faster. Sources are
//! read block by block by GDAL, so memory does not grow with the mosaic's size.

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::{c_char, c_int, CString};
use std::path::{Path, PathBuf};
use std::ptr::null_mut;
use std::sync::Once;

use gdal::raster::{ColorInterpretation, GdalDataType, ResampleAlg};
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::Dataset;

use crate::error::{Error, Result};
use crate::geo::{self, BBox};

static INIT: Once = Once::new();

/// One-time GDAL set-up: silence GDAL's own stderr printing (errors reach the user through
/// our messages) and bound GDAL's block cache so memory stays flat on huge mosaics.
pub fn init_gdal() {
    INIT.call_once(|| {
        gdal::config::set_error_handler(|_, _, _| {});
        if std::env::var_os("GDAL_CACHEMAX").is_none() {
            let _ = gdal::config::set_config_option("GDAL_CACHEMAX", "256");
        }
    });
}

/// What skyfix needs to know about one mosaic file.
#[derive(Debug, Clone)]
pub struct MosaicInfo {
    pub path: PathBuf,
    pub width: usize,
    pub height: usize,
    pub bands: usize,
    /// Source CRS as WKT.
    pub srs_wkt: String,
    /// Short CRS name for reports (e.g. `EPSG:32615`).
    pub srs_name: String,
    /// Footprint of the raster's extent in WGS84 degrees.
    pub bbox: BBox,
    /// 1-based source band numbers used as R, G, B (the same band thrice for grey).
    pub rgb_bands: [usize; 3],
    /// Approximate share of valid (non-nodata) pixels, from a decimated read of the mask.
    pub valid_fraction: f64,
}

fn gdal_msg(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// The colour interpretation of every band; a band that is not 8-bit or is
/// palette-coloured is an error naming the conversion that fixes it.
fn band_interps(ds: &Dataset, path: &Path) -> Result<Vec<ColorInterpretation>> {
    let mut interps = Vec::with_capacity(ds.raster_count());
    for i in 1..=ds.raster_count() {
        let b = ds.rasterband(i)?;
        if b.band_type() != GdalDataType::UInt8 {
            return Err(Error::mosaic(
                path,
                format!(
                    "band {i} is {}, not 8-bit; convert with gdal_translate -ot Byte -scale",
                    b.band_type().name()
                ),
            ));
        }
        if b.color_interpretation() == ColorInterpretation::PaletteIndex {
            return Err(Error::mosaic(
                path,
                "is palette-coloured; expand it with gdal_translate -expand rgb",
            ));
        }
        interps.push(b.color_interpretation());
    }
    Ok(interps)
}

/// The raster's extent in WGS84 degrees (densified edges, clipped to Web Mercator's range),
/// with the CRS's short name.
fn extent_wgs84(
    srs_wkt: &str,
    gt: [f64; 6],
    (width, height): (usize, usize),
    path: &Path,
) -> Result<(BBox, String)> {
    let src = SpatialRef::from_wkt(srs_wkt)
        .map_err(|e| Error::mosaic(path, format!("unusable CRS ({})", gdal_msg(e))))?;
    let srs_name = match (src.auth_name(), src.auth_code()) {
        (Some(a), Ok(c)) => format!("{a}:{c}"),
        _ => src.name().unwrap_or_else(|| "unknown".into()),
    };
    let mut src_t = src.clone();
    src_t.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let mut wgs = SpatialRef::from_epsg(4326)?;
    wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let ct = CoordTransform::new(&src_t, &wgs)
        .map_err(|e| Error::mosaic(path, format!("cannot transform its CRS to WGS84 ({e})")))?;
    let xs = [gt[0], gt[0] + gt[1] * width as f64 + gt[2] * height as f64];
    let ys = [gt[3], gt[3] + gt[4] * width as f64 + gt[5] * height as f64];
    let bounds = [
        xs[0].min(xs[1]),
        ys[0].min(ys[1]),
        xs[0].max(xs[1]),
        ys[0].max(ys[1]),
    ];
    let b = ct
        .transform_bounds(&bounds, 21)
        .map_err(|e| Error::mosaic(path, format!("extent cannot be placed on Earth ({e})")))?;
    let bbox = BBox {
        min_lon: b[0].max(-180.0),
        min_lat: b[1].max(-geo::MAX_LAT),
        max_lon: b[2].min(180.0),
        max_lat: b[3].min(geo::MAX_LAT),
    };
    if !(bbox.min_lat < bbox.max_lat && bbox.min_lon < bbox.max_lon) {
        return Err(Error::mosaic(
            path,
            "covers nothing inside Web Mercator's range (|lat| <= 85.05)",
        ));
    }
    Ok((bbox, srs_name))
}

/// Opens and validates a mosaic: readable, georeferenced, 8-bit, not entirely no-data.
pub fn inspect(path: &Path, fill_rgb: Option<[u8; 3]>) -> Result<MosaicInfo> {
    init_gdal();
    if !path.exists() {
        return Err(Error::mosaic(path, "no such file"));
    }
    if let Some(kind) = crate::input::special_file(path) {
        return Err(Error::mosaic(path, format!("is {kind}, not a raster file")));
    }
    let ds = Dataset::open(path)
        .map_err(|e| Error::mosaic(path, format!("GDAL cannot open it ({})", gdal_msg(e))))?;
    let (width, height) = ds.raster_size();
    let bands = ds.raster_count();
    if bands == 0 || width == 0 || height == 0 {
        return Err(Error::mosaic(path, "has no raster bands"));
    }
    let srs_wkt = ds.projection();
    let gt = ds
        .geo_transform()
        .ok()
        .filter(|g| *g != [0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    let Some(gt) = gt.filter(|_| !srs_wkt.trim().is_empty()) else {
        return Err(Error::mosaic(
            path,
            "has no georeferencing (no CRS or geotransform); assign one with gdal_translate -a_srs/-a_ullr or gdal_edit.py",
        ));
    };
    let rgb_bands = pick_rgb(&band_interps(&ds, path)?);
    let (bbox, srs_name) = extent_wgs84(&srs_wkt, gt, (width, height), path)?;
    let valid_fraction = valid_fraction(&ds, &rgb_bands, fill_rgb)?;
    if valid_fraction == 0.0 {
        return Err(Error::mosaic(
            path,
            "covers nothing: every pixel is no-data",
        ));
    }
    Ok(MosaicInfo {
        // Stored absolute so exports and rebuilds find it from any working directory.
        path: std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf()),
        width,
        height,
        bands,
        srs_wkt,
        srs_name,
        bbox,
        rgb_bands,
        valid_fraction,
    })
}

/// R, G, B bands by colour interpretation, else the first three, else the grey band thrice.
fn pick_rgb(interps: &[ColorInterpretation]) -> [usize; 3] {
    let find = |c: ColorInterpretation| interps.iter().position(|i| *i == c).map(|p| p + 1);
    if let (Some(r), Some(g), Some(b)) = (
        find(ColorInterpretation::RedBand),
        find(ColorInterpretation::GreenBand),
        find(ColorInterpretation::BlueBand),
    ) {
        return [r, g, b];
    }
    let colour: Vec<usize> = interps
        .iter()
        .enumerate()
        .filter(|(_, c)| **c != ColorInterpretation::AlphaBand)
        .map(|(i, _)| i + 1)
        .collect();
    match colour.len() {
        0 => [1, 1, 1],
        1 | 2 => [colour[0]; 3],
        _ => [colour[0], colour[1], colour[2]],
    }
}

/// A pixel of the `--fill-rgb` colour counts as no-data.
fn is_fill(px: [u8; 3], fill: Option<[u8; 3]>) -> bool {
    fill == Some(px)
}

/// Share of valid pixels in a decimated (<= 256 px) read of the mask and colour bands.
fn valid_fraction(ds: &Dataset, rgb: &[usize; 3], fill: Option<[u8; 3]>) -> Result<f64> {
    let (w, h) = ds.raster_size();
    let scale = (256.0 / w.max(h) as f64).min(1.0);
    let (ow, oh) = (
        ((w as f64 * scale).round() as usize).max(1),
        ((h as f64 * scale).round() as usize).max(1),
    );
    let band = ds.rasterband(rgb[0])?;
    let mask = band.open_mask_band()?;
    let m = mask.read_as::<u8>(
        (0, 0),
        (w, h),
        (ow, oh),
        Some(ResampleAlg::NearestNeighbour),
    )?;
    let mut colour = Vec::new();
    if fill.is_some() {
        for &bi in rgb {
            let b = ds.rasterband(bi)?;
            colour.push(
                b.read_as::<u8>(
                    (0, 0),
                    (w, h),
                    (ow, oh),
                    Some(ResampleAlg::NearestNeighbour),
                )?
                .data()
                .to_vec(),
            );
        }
    }
    let md = m.data();
    let mut valid = 0usize;
    for i in 0..md.len() {
        let ok = md[i] > 0
            && (fill.is_none() || !is_fill([colour[0][i], colour[1][i], colour[2][i]], fill));
        valid += ok as usize;
    }
    Ok(valid as f64 / md.len() as f64)
}

/// GDAL resampling for tile cutting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resampling {
    Nearest,
    Bilinear,
    Cubic,
    Lanczos,
    Average,
}

crate::named_enum!(Resampling {
    Nearest => "nearest",
    Bilinear => "bilinear",
    Cubic => "cubic",
    Lanczos => "lanczos",
    Average => "average",
});

impl Resampling {
    pub fn gdal_name(self) -> &'static str {
        match self {
            Resampling::Nearest => "near",
            Resampling::Bilinear => "bilinear",
            Resampling::Cubic => "cubic",
            Resampling::Lanczos => "lanczos",
            Resampling::Average => "average",
        }
    }

    /// Its GDAL name (as stored in a gallery) or its own name.
    pub fn parse(s: &str) -> Option<Self> {
        use crate::named::Named;
        Self::ALL
            .iter()
            .copied()
            .find(|r| r.gdal_name() == s || r.name().eq_ignore_ascii_case(s))
    }
}

/// A north-up RGB window cut from one or more mosaics, with its validity mask.
pub struct Window {
    pub size: usize,
    /// `size*size*3` bytes, row-major RGB.
    pub rgb: Vec<u8>,
    /// `size*size` flags: the pixel came from valid source data.
    pub valid: Vec<bool>,
}

impl Window {
    /// Share of pixels that are no-data.
    pub fn nodata_fraction(&self) -> f64 {
        let bad = self.valid.iter().filter(|v| !**v).count();
        bad as f64 / self.valid.len() as f64
    }
}

thread_local! {
    /// Each worker thread keeps its own GDAL handles: GDAL datasets are not shareable
    /// between threads, but opening once per thread keeps the block cache useful.
    static OPEN: RefCell<HashMap<PathBuf, Dataset>> = RefCell::new(HashMap::new());
}

/// Drops this thread's cached GDAL handles.
pub fn close_thread_datasets() {
    OPEN.with(|o| o.borrow_mut().clear());
    GRIDS.with(|g| g.borrow_mut().clear());
}

/// Cuts the Web Mercator square `merc` = [min_x, min_y, max_x, max_y] from `sources` (later
/// sources drawn over earlier ones) into `size` x `size` pixels with `resampling`.
/// `rgb_bands` picks the colour bands; `fill_rgb` marks a colour as no-data. GDAL's warper
/// computes on `threads` threads (its `NUM_THREADS` option: the same pixels): all of them
/// for one large window wanted at once, one for callers that cut many windows in parallel.
#[allow(clippy::too_many_arguments)]
pub fn warp_window(
    sources: &[PathBuf],
    merc: [f64; 4],
    size: usize,
    resampling: Resampling,
    rgb_bands: [usize; 3],
    fill_rgb: Option<[u8; 3]>,
    threads: usize,
) -> Result<Window> {
    with_sources(sources, |ds| {
        let mut handles = handles_of(ds);
        let mut args = square_args(Some("EPSG:3857"), merc, size, resampling);
        if threads > 1 {
            args.extend(["-wo".into(), format!("NUM_THREADS={threads}")]);
        }
        let out = gdal_warp(&mut handles, &args).map_err(|why| Error::mosaic(&sources[0], why))?;
        read_window(&out, size, rgb_bands, fill_rgb)
    })
}

/// Runs `f` with `sources` open (kept open per thread between calls), in order.
fn with_sources<T>(sources: &[PathBuf], f: impl FnOnce(&[&Dataset]) -> Result<T>) -> Result<T> {
    init_gdal();
    OPEN.with(|open| {
        let mut open = open.borrow_mut();
        for p in sources {
            if !open.contains_key(p) {
                let ds = Dataset::open(p).map_err(|e| Error::mosaic(p, gdal_msg(e)))?;
                open.insert(p.clone(), ds);
            }
        }
        let ds: Vec<&Dataset> = sources.iter().map(|p| &open[p]).collect();
        f(&ds)
    })
}

/// The GDAL handles of open datasets, for `GDALWarp`.
fn handles_of(ds: &[&Dataset]) -> Vec<gdal_sys::GDALDatasetH> {
    ds.iter().map(|d| d.c_dataset()).collect()
}

/// Cuts a square of `size` x `size` pixels from `sources`, centred at Web Mercator `centre`,
/// `side` Mercator metres wide, its top edge facing `heading_deg` (clockwise from north):
/// the destination is an in-memory EPSG:3857 dataset with a rotated geotransform (column
/// step `ps * (cos h, -sin h)`, row step `ps * (-sin h, -cos h)` in (x, y), `ps = side /
/// size`), filled by GDAL's warper with an alpha band for the valid pixels.
#[allow(clippy::too_many_arguments)]
pub fn warp_rotated(
    sources: &[PathBuf],
    centre: (f64, f64),
    side: f64,
    heading_deg: f64,
    size: usize,
    resampling: Resampling,
    rgb_bands: [usize; 3],
    fill_rgb: Option<[u8; 3]>,
) -> Result<Window> {
    with_sources(sources, |ds| {
        let mut handles = handles_of(ds);
        let bands = ds[0].raster_count() + 1;
        let drv = gdal::DriverManager::get_driver_by_name("MEM")?;
        let mut dst = drv.create_with_band_type::<u8, _>("", size, size, bands)?;
        let ps = side / size as f64;
        let (s, c) = heading_deg.to_radians().sin_cos();
        let (a, b, d, e) = (ps * c, -ps * s, -ps * s, -ps * c);
        let half = size as f64 / 2.0;
        let (x, y) = centre;
        dst.set_geo_transform(&[x - (a + d) * half, a, d, y - (b + e) * half, b, e])?;
        dst.set_spatial_ref(&SpatialRef::from_epsg(3857)?)?;
        dst.rasterband(bands)?
            .set_color_interpretation(ColorInterpretation::AlphaBand)?;
        let args = vec![
            "-r".to_string(),
            resampling.gdal_name().into(),
            "-dstalpha".into(),
        ];
        gdal_warp_into(&dst, &mut handles, &args).map_err(|why| Error::mosaic(&sources[0], why))?;
        read_window(&dst, size, rgb_bands, fill_rgb)
    })
}

/// Warps an in-memory RGB image placed on a plane by `geo_transform` (GDAL's six
/// coefficients, any rotation) into the north-up square `bounds` of that plane, `size` px.
/// Query photos' plane is local ground metres around the camera's nadir; their squares
/// come from [`warp_affine`], the same resampling without GDAL's warper (this is its
/// reference in the tests).
pub fn warp_image(
    img: &image::RgbImage,
    geo_transform: [f64; 6],
    bounds: [f64; 4],
    size: usize,
    resampling: Resampling,
) -> Result<Window> {
    init_gdal();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let drv = gdal::DriverManager::get_driver_by_name("MEM")?;
    let mut ds = drv.create_with_band_type::<u8, _>("", w, h, 3)?;
    ds.set_geo_transform(&geo_transform)?;
    let raw = img.as_raw();
    for b in 0..3 {
        let plane: Vec<u8> = raw.iter().skip(b).step_by(3).copied().collect();
        let mut buf = gdal::raster::Buffer::new((w, h), plane);
        ds.rasterband(b + 1)?.write((0, 0), (w, h), &mut buf)?;
    }
    let args = square_args(None, bounds, size, resampling);
    let mut handles = [ds.c_dataset()];
    let out = gdal_warp(&mut handles, &args).map_err(|why| Error::Image {
        path: PathBuf::from("<query>"),
        why,
    })?;
    read_window(&out, size, [1, 2, 3], None)
}

/// GDAL's cubic kernel (Keys, a = -0.5).
fn cubic(x: f32) -> f32 {
    let x = x.abs();
    if x < 1.0 {
        (1.5 * x - 2.5) * x * x + 1.0
    } else if x < 2.0 {
        ((-0.5 * x + 2.5) * x - 4.0) * x + 2.0
    } else {
        0.0
    }
}

/// The first source pixel and the normalised cubic weights of one output sample at source
/// coordinate `c` (pixel `k` centred at `k + 0.5`), the kernel widened `s >= 1` times
/// (`inv_s` = 1 / s): the taps are the pixels `first..first + weights.len()`; those outside
/// `0..n` are left out and the rest renormalised. Writes into `weights`.
#[inline(always)]
fn cubic_taps(c: f64, s: f64, inv_s: f64, n: usize, weights: &mut Vec<f32>) -> usize {
    weights.clear();
    let centre = c - 0.5;
    let radius = 2.0 * s;
    let first = ((centre - radius).floor() as i64 + 1).max(0);
    let last = ((centre + radius).ceil() as i64 - 1).min(n as i64 - 1);
    let mut sum = 0f32;
    for k in first..=last {
        let w = cubic(((k as f64 - centre) * inv_s) as f32);
        weights.push(w);
        sum += w;
    }
    if sum != 0.0 {
        let inv = 1.0 / sum;
        weights.iter_mut().for_each(|w| *w *= inv);
    }
    first as usize
}

/// A row of [`warp_affine`]'s square: output pixel `i` samples the photo (`raw`, `w` x `h`
/// RGB) at `at(i)`, with [`cubic_taps`] widened `sx`, `sy` times.
#[inline(always)]
fn warp_row(
    raw: &[u8],
    (w, h): (usize, usize),
    at: impl Fn(usize) -> (f64, f64),
    (sx, sy): (f64, f64),
    out: &mut [u8],
    ok: &mut [bool],
) {
    let (isx, isy) = (1.0 / sx, 1.0 / sy);
    let (mut xw, mut yw, mut col) = (Vec::new(), Vec::new(), Vec::<f32>::new());
    for (i, ok) in ok.iter_mut().enumerate() {
        let (p, l) = at(i);
        if !(p >= 0.0 && p < w as f64 && l >= 0.0 && l < h as f64) {
            continue;
        }
        *ok = true;
        let x0 = cubic_taps(p, sx, isx, w, &mut xw);
        let y0 = cubic_taps(l, sy, isy, h, &mut yw);
        // The rows first, over the contiguous bytes they span (vectorised; the order of
        // the sums is the same whatever the vector width), then a pixel at a time.
        col.clear();
        col.resize(xw.len() * 3, 0.0);
        sum_down(raw, w, x0, (y0, &yw), &mut col);
        sum_across(&col, &xw, &mut out[3 * i..3 * i + 3]);
    }
}

/// Adds the RGB source rows `y0..` weighted by `yw`, each from source column `x0` on, to
/// `sums` (`sums.len() / 3` columns), row after row.
#[inline(always)]
fn sum_down(raw: &[u8], w: usize, x0: usize, (y0, yw): (usize, &[f32]), sums: &mut [f32]) {
    for (k, &wy) in yw.iter().enumerate() {
        let line = &raw[((y0 + k) * w + x0) * 3..][..sums.len()];
        for (c, &v) in sums.iter_mut().zip(line) {
            *c += wy * f32::from(v);
        }
    }
}

/// One RGB pixel from its kernel's column sums (`cols`, RGB) weighted by `xw`, rounded.
#[inline(always)]
fn sum_across(cols: &[f32], xw: &[f32], out: &mut [u8]) {
    let mut acc = [0f32; 3];
    for (px, &wx) in cols.chunks_exact(3).zip(xw) {
        acc[0] += wx * px[0];
        acc[1] += wx * px[1];
        acc[2] += wx * px[2];
    }
    for (o, v) in out.iter_mut().zip(acc) {
        *o = v.round().clamp(0.0, 255.0) as u8;
    }
}

/// Whether [`warp_row_avx2`] can run on this CPU.
#[cfg(target_arch = "x86_64")]
fn has_avx2_rows() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("sse4.1")
}

/// [`warp_row`] compiled for AVX2 (vector sums, inline rounding).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,sse4.1")]
fn warp_row_avx2(
    raw: &[u8],
    dims: (usize, usize),
    at: impl Fn(usize) -> (f64, f64),
    widen: (f64, f64),
    out: &mut [u8],
    ok: &mut [bool],
) {
    warp_row(raw, dims, at, widen, out, ok)
}

/// How many times GDAL's warper widens its cubic kernel along the source's columns and
/// rows for a `size` px square whose corners fall on source pixel coordinates `corners`:
/// GDAL's scale is the square's size over the source window it reads (the corners'
/// bounding box, outward to whole pixels and cut to the `w` x `h` source); below 0.95 on
/// either axis the kernel is widened by its inverse where it is under 1, otherwise it
/// keeps 4 taps.
fn gdal_kernel_widening(corners: [(f64, f64); 4], size: usize, w: usize, h: usize) -> (f64, f64) {
    let xs = size as f64 / source_extent(corners.map(|c| c.0), w);
    let ys = size as f64 / source_extent(corners.map(|c| c.1), h);
    if xs >= 0.95 && ys >= 0.95 {
        return (1.0, 1.0);
    }
    ((1.0 / xs).max(1.0), (1.0 / ys).max(1.0))
}

/// The least and the greatest of `v`.
fn min_max(v: [f64; 4]) -> (f64, f64) {
    v.iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        })
}

/// The whole source pixels spanned by coordinates `v` along an axis of `n` pixels, cut to
/// the source (at least 1).
fn source_extent(v: [f64; 4], n: usize) -> f64 {
    let (lo, hi) = min_max(v);
    let n = n as f64;
    (hi.ceil().clamp(0.0, n) - lo.floor().clamp(0.0, n)).max(1.0)
}

/// [`warp_image`]'s square, resampled here instead of by GDAL, with GDAL's cubic kernel
/// and the kernel width GDAL's warper gives it, about 5x faster on two cores (about 20 ms a
/// turned square of Brighton's photos through GDAL). The width is GDAL's reading of the
/// scale: the square's size over the photo window it covers (the bounding box of the
/// turned square, cut to the photo), the kernel widened by its inverse along each photo
/// axis below 0.95 (GDAL's 4-tap formula above). Turned squares get a wider kernel than the
/// map's true scale asks for (1.41x at 45 degrees), as they did from GDAL: a true-scale
/// kernel made sharper turned squares but refined fewer Brighton photos (README, query
/// warp), so the squares stay GDAL's. A pixel is valid where its centre falls on the photo
/// (GDAL's `-dstalpha`); taps off the photo are left out. Rows run in parallel.
pub fn warp_affine(
    img: &image::RgbImage,
    geo_transform: [f64; 6],
    bounds: [f64; 4],
    size: usize,
) -> Result<Window> {
    let [x0, a, d, y0, b, e] = geo_transform;
    let det = a * e - d * b;
    if !det.is_finite() || det == 0.0 || size == 0 {
        return Err(Error::Image {
            path: PathBuf::from("<query>"),
            why: format!("the photo's geotransform {geo_transform:?} cannot be inverted"),
        });
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    let [minx, miny, maxx, maxy] = bounds;
    let (dx, dy) = ((maxx - minx) / size as f64, (maxy - miny) / size as f64);
    // Plane (X, Y) -> photo (p, l): the inverse of X = x0 + p a + l d, Y = y0 + p b + l e.
    let to_photo = |x: f64, y: f64| {
        let (u, v) = (x - x0, y - y0);
        ((e * u - d * v) / det, (a * v - b * u) / det)
    };
    let corners =
        [(minx, miny), (minx, maxy), (maxx, miny), (maxx, maxy)].map(|(x, y)| to_photo(x, y));
    let (sx, sy) = gdal_kernel_widening(corners, size, w, h);
    // An unturned photo (no cross terms) keeps the axes: its p depends on X alone, l on Y.
    Ok(resample_square(
        img.as_raw(),
        (w, h),
        size,
        (sx, sy),
        |i, j| to_photo(minx + (i as f64 + 0.5) * dx, maxy - (j as f64 + 0.5) * dy),
        b == 0.0 && d == 0.0,
    ))
}

/// A `size` px square whose pixel (column `i`, row `j`) samples the RGB image `raw` (`w` x
/// `h`) at `at(i, j)` with [`cubic_taps`] widened `widen` times, valid where that point is
/// on the image; rows run in parallel. `keeps_axes`: the map's column coordinate depends on
/// `i` alone and its row coordinate on `j` alone, to the bit (an affine map whose cross
/// terms are zero), so the square is resampled a row at a time ([`resample_separable`], the
/// same pixels).
fn resample_square(
    raw: &[u8],
    (w, h): (usize, usize),
    size: usize,
    widen: (f64, f64),
    at: impl Fn(usize, usize) -> (f64, f64) + Sync,
    keeps_axes: bool,
) -> Window {
    use rayon::prelude::*;
    if keeps_axes {
        let ps: Vec<f64> = (0..size).map(|i| at(i, 0).0).collect();
        let ls: Vec<f64> = (0..size).map(|j| at(0, j).1).collect();
        return resample_separable(raw, (w, h), size, widen, &ps, &ls);
    }
    let mut rgb = vec![0u8; size * size * 3];
    let mut valid = vec![false; size * size];
    #[cfg(target_arch = "x86_64")]
    let avx2 = has_avx2_rows();
    rgb.par_chunks_mut(size * 3)
        .zip(valid.par_chunks_mut(size))
        .enumerate()
        .for_each(|(j, (out, ok))| {
            let at = |i: usize| at(i, j);
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2 and SSE4.1 (checked above).
                return unsafe { warp_row_avx2(raw, (w, h), at, widen, out, ok) };
            }
            warp_row(raw, (w, h), at, widen, out, ok)
        });
    Window { size, rgb, valid }
}

/// [`resample_square`] for a map that keeps the axes (column `i` samples source column
/// `ps[i]` in every row, row `j` source row `ls[j]` in every column, `ps` and `ls` of
/// `size` each): the same pixels bit for bit, computed a row at a time. A pixel's cubic sum
/// in [`warp_row`] is its kernel's source rows summed first (for each source column under
/// it, in the order of the rows), then those column sums across; here each output row's
/// column sums are made once for every source column its pixels reach, in the same order
/// with the same operations, and each pixel sums its own columns of them across. The taps
/// and weights of a column are worked out once for the whole square, not once per pixel.
fn resample_separable(
    raw: &[u8],
    (w, h): (usize, usize),
    size: usize,
    (sx, sy): (f64, f64),
    ps: &[f64],
    ls: &[f64],
) -> Window {
    use rayon::prelude::*;
    let (isx, isy) = (1.0 / sx, 1.0 / sy);
    let on = |c: f64, n: usize| c >= 0.0 && c < n as f64;
    // Each on-source column's first tap and weights.
    let cols: Vec<Option<(usize, Vec<f32>)>> = ps
        .iter()
        .map(|&p| {
            on(p, w).then(|| {
                let mut xw = Vec::new();
                let x0 = cubic_taps(p, sx, isx, w, &mut xw);
                (x0, xw)
            })
        })
        .collect();
    // The source columns any pixel of a row reaches.
    let reach = cols
        .iter()
        .flatten()
        .fold(None, |r: Option<(usize, usize)>, (x0, xw)| {
            let (a, b) = (*x0, x0 + xw.len());
            Some(r.map_or((a, b), |(lo, hi)| (lo.min(a), hi.max(b))))
        });
    let mut rgb = vec![0u8; size * size * 3];
    let mut valid = vec![false; size * size];
    let Some((lo, hi)) = reach else {
        return Window { size, rgb, valid };
    };
    let row = Row {
        raw,
        w,
        h,
        sy,
        isy,
        cols: &cols,
        reach: (lo, hi),
    };
    #[cfg(target_arch = "x86_64")]
    let avx2 = has_avx2_rows();
    rgb.par_chunks_mut(size * 3)
        .zip(valid.par_chunks_mut(size))
        .zip(ls.par_iter())
        .for_each(|((out, ok), &l)| {
            if !on(l, h) {
                return;
            }
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2 and SSE4.1 (checked above).
                return unsafe { separable_row_avx2(&row, l, out, ok) };
            }
            separable_row(&row, l, out, ok)
        });
    Window { size, rgb, valid }
}

/// What every row of [`resample_separable`] shares.
struct Row<'a> {
    raw: &'a [u8],
    w: usize,
    h: usize,
    sy: f64,
    isy: f64,
    /// Each output column's first source column and weights (None: off the source).
    cols: &'a [Option<(usize, Vec<f32>)>],
    /// The source columns the columns reach.
    reach: (usize, usize),
}

/// One output row of [`resample_separable`], at source row `l`.
#[inline(always)]
fn separable_row(r: &Row, l: f64, out: &mut [u8], ok: &mut [bool]) {
    let (lo, hi) = r.reach;
    let mut yw = Vec::new();
    let y0 = cubic_taps(l, r.sy, r.isy, r.h, &mut yw);
    let mut sums = vec![0f32; (hi - lo) * 3];
    sum_down(r.raw, r.w, lo, (y0, &yw), &mut sums);
    for (i, col) in r.cols.iter().enumerate() {
        let Some((x0, xw)) = col else { continue };
        ok[i] = true;
        let span = &sums[(x0 - lo) * 3..][..xw.len() * 3];
        sum_across(span, xw, &mut out[3 * i..3 * i + 3]);
    }
}

/// [`separable_row`] compiled for AVX2 (vector sums, inline rounding).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,sse4.1")]
fn separable_row_avx2(r: &Row, l: f64, out: &mut [u8], ok: &mut [bool]) {
    separable_row(r, l, out, ok)
}

/// How far a source's map from a window may stray from the affine map [`cut_window`]
/// resamples with, in source pixels (GDAL's own approximation allows 0.125).
const AFFINE_TOLERANCE_PX: f64 = 0.05;

/// Downsampling from which GDAL's warper may read a source's overview instead of the
/// source (it takes an overview from about 1.9x for a 2x one): [`cut_window`] leaves such
/// windows to GDAL.
const OVERVIEW_DOWNSAMPLING: f64 = 1.5;

/// Most source pixels with no-data in a colour band under a window that [`cut_window`]
/// resamples itself (single dark pixels of 8-bit imagery with no-data 0); more are an edge
/// of no-data, left to GDAL.
const MAX_HOLES: usize = 1024;

/// What [`cut_window`] needs of a source, made once per thread beside its dataset.
struct SourceGrid {
    /// Web Mercator to the source's CRS.
    from_merc: CoordTransform,
    /// The source CRS to source pixels (the inverse geotransform).
    inv_gt: [f64; 6],
    size: (usize, usize),
    /// Each band's no-data value, by band number - 1.
    nodata: Vec<Option<f64>>,
    /// The masks GDAL's warper applies beyond the colour bands' own no-data values.
    masks: Vec<MaskRead>,
    overviews: bool,
}

/// A mask band of a source that GDAL's warper applies (0 missing, 255 valid, an alpha
/// band's values in between weighing a pixel in).
#[derive(Debug, Clone, Copy, PartialEq)]
enum MaskRead {
    /// The last band, an alpha band: gdalwarp takes it as the source's alpha.
    Alpha(usize),
    /// GDAL's mask of a colour band (a mask file, a per-dataset NODATA_VALUES without a band
    /// no-data value).
    Of(usize),
}

thread_local! {
    static GRIDS: RefCell<HashMap<PathBuf, std::rc::Rc<SourceGrid>>> = RefCell::new(HashMap::new());
}

impl SourceGrid {
    fn of(path: &Path, ds: &Dataset, rgb_bands: [usize; 3]) -> Result<std::rc::Rc<SourceGrid>> {
        if let Some(g) = GRIDS.with(|g| g.borrow().get(path).cloned()) {
            return Ok(g);
        }
        let mut src = ds.spatial_ref()?;
        src.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let mut merc = SpatialRef::from_epsg(3857)?;
        merc.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let gt = ds.geo_transform()?;
        let mut inv_gt = [0.0; 6];
        // SAFETY: both arrays hold the six coefficients GDALInvGeoTransform reads and writes.
        if unsafe { gdal_sys::GDALInvGeoTransform(gt.as_ptr() as *mut f64, inv_gt.as_mut_ptr()) }
            == 0
        {
            return Err(Error::mosaic(path, "its geotransform cannot be inverted"));
        }
        let mut nodata = Vec::with_capacity(ds.raster_count());
        let mut overviews = false;
        for b in 1..=ds.raster_count() {
            let band = ds.rasterband(b)?;
            nodata.push(band.no_data_value());
            overviews |= band.overview_count()? > 0;
        }
        let mut masks = Vec::new();
        let last = ds.raster_count();
        if last > 0 && ds.rasterband(last)?.color_interpretation() == ColorInterpretation::AlphaBand
        {
            masks.push(MaskRead::Alpha(last));
        }
        for &b in &rgb_bands {
            let f = ds.rasterband(b)?.mask_flags()?;
            // GDAL's warper leaves out a band's own no-data value, and applies a mask (a
            // mask file, a per-dataset NODATA_VALUES: a pixel missing where all bands hold
            // their value) only where the band has no no-data value of its own.
            let own_nodata = nodata[b - 1].is_some();
            let ignored = f.is_all_valid() || (f.is_nodata() && own_nodata);
            // An alpha mask is the alpha band, read as such.
            let alpha = f.is_alpha() && masks.first().is_some_and(|m| *m == MaskRead::Alpha(last));
            if !ignored && !alpha {
                masks.push(MaskRead::Of(b));
                if f.is_per_dataset() {
                    break;
                }
            }
        }
        let g = std::rc::Rc::new(SourceGrid {
            from_merc: CoordTransform::new(&merc, &src)?,
            inv_gt,
            size: ds.raster_size(),
            nodata,
            masks,
            overviews,
        });
        GRIDS.with(|c| c.borrow_mut().insert(path.to_path_buf(), g.clone()));
        Ok(g)
    }

    /// The map from a `size` px square over Web Mercator `merc` (column, row, from its top
    /// left corner) to source pixels, as `[p0, p_col, p_row, l0, l_col, l_row]`, when it is
    /// affine within [`AFFINE_TOLERANCE_PX`] over a 5 x 5 grid of the square.
    fn affine(&self, merc: [f64; 4], size: usize) -> Option<[f64; 6]> {
        let [minx, miny, maxx, maxy] = merc;
        let n = size as f64;
        let steps: Vec<f64> = (0..5).map(|k| n * f64::from(k) / 4.0).collect();
        let grid: Vec<(f64, f64)> = steps
            .iter()
            .flat_map(|&v| steps.iter().map(move |&u| (u, v)))
            .collect();
        let mut xs: Vec<f64> = grid
            .iter()
            .map(|(u, _)| minx + u / n * (maxx - minx))
            .collect();
        let mut ys: Vec<f64> = grid
            .iter()
            .map(|(_, v)| maxy - v / n * (maxy - miny))
            .collect();
        self.from_merc
            .transform_coords(&mut xs, &mut ys, &mut [])
            .ok()?;
        let g = &self.inv_gt;
        let px: Vec<(f64, f64)> = xs
            .iter()
            .zip(&ys)
            .map(|(&x, &y)| (g[0] + g[1] * x + g[2] * y, g[3] + g[4] * x + g[5] * y))
            .collect();
        // Corners: (0, 0) is grid point 0, (n, 0) point 4, (0, n) point 20.
        let (o, c, r) = (px[0], px[4], px[20]);
        let a = [
            o.0,
            (c.0 - o.0) / n,
            (r.0 - o.0) / n,
            o.1,
            (c.1 - o.1) / n,
            (r.1 - o.1) / n,
        ];
        let fits = grid.iter().zip(&px).all(|(&(u, v), &(p, l))| {
            let (ap, al) = (a[0] + a[1] * u + a[2] * v, a[3] + a[4] * u + a[5] * v);
            (ap - p).abs() <= AFFINE_TOLERANCE_PX && (al - l).abs() <= AFFINE_TOLERANCE_PX
        });
        (fits && a.iter().all(|v| v.is_finite())).then_some(a)
    }
}

/// The arguments and result [`warp_window`] and [`cut_window`] share (sources, Web Mercator
/// bounds, size, resampling, colour bands, fill colour, threads), for code that takes either.
pub type Cut = fn(
    &[PathBuf],
    [f64; 4],
    usize,
    Resampling,
    [usize; 3],
    Option<[u8; 3]>,
    usize,
) -> Result<Window>;

/// [`warp_window`], computed by skyfix's own rows where they give GDAL's pixels (cubic
/// resampling), else by GDAL's warper. The own rows are [`warp_affine`]'s (GDAL's cubic
/// kernel, widened as GDAL widens it), taken when one source alone lies under the window,
/// its map from the window is affine to `AFFINE_TOLERANCE_PX` (0.05 px) (the case over windows
/// of kilometres in any projected or geographic CRS), no alpha band or mask below full
/// lies under the window's kernels (on a source with either, the kernels lie within it:
/// read there, a fully valid mask leaves GDAL's pixels as they are without it), and GDAL
/// would not read an overview instead. Up to
/// `MAX_HOLES` source pixels holding a colour band's no-data value are left out of that
/// band's sums (`fill_holes`), as GDAL leaves them. A pixel is valid where its centre
/// falls on the source, as from GDAL. Several times faster than GDAL's warper, most where GDAL widens
/// its kernel (windows coarser than their source), which it computes per tap.
pub fn cut_window(
    sources: &[PathBuf],
    merc: [f64; 4],
    size: usize,
    resampling: Resampling,
    rgb_bands: [usize; 3],
    fill_rgb: Option<[u8; 3]>,
    threads: usize,
) -> Result<Window> {
    if resampling == Resampling::Cubic {
        if let Some(w) = own_window(sources, merc, size, rgb_bands, fill_rgb)? {
            return Ok(w);
        }
    }
    warp_window(
        sources, merc, size, resampling, rgb_bands, fill_rgb, threads,
    )
}

/// [`cut_window`]'s own resampling, or None where it is left to GDAL.
fn own_window(
    sources: &[PathBuf],
    merc: [f64; 4],
    size: usize,
    rgb_bands: [usize; 3],
    fill_rgb: Option<[u8; 3]>,
) -> Result<Option<Window>> {
    if size == 0 {
        return Ok(None);
    }
    with_sources(sources, |ds| {
        let mut under = None;
        for (path, d) in sources.iter().zip(ds) {
            // A source whose CRS or bands cannot be read here is GDAL's to cut (or refuse).
            let Ok(grid) = SourceGrid::of(path, d, rgb_bands) else {
                return Ok(None);
            };
            let Some(a) = grid.affine(merc, size) else {
                return Ok(None);
            };
            // The bounding box of the pixel centres, in source pixels.
            let n = size as f64 - 0.5;
            let centres = [(0.5, 0.5), (n, 0.5), (0.5, n), (n, n)]
                .map(|(u, v)| (a[0] + a[1] * u + a[2] * v, a[3] + a[4] * u + a[5] * v));
            let (w, h) = (grid.size.0 as f64, grid.size.1 as f64);
            let (lo_p, hi_p) = min_max(centres.map(|c| c.0));
            let (lo_l, hi_l) = min_max(centres.map(|c| c.1));
            if hi_p < 0.0 || lo_p >= w || hi_l < 0.0 || lo_l >= h {
                continue;
            }
            if under.is_some() {
                // Two sources under one window: GDAL draws one over the other.
                return Ok(None);
            }
            under = Some((d, grid, a, [lo_p, hi_p, lo_l, hi_l]));
        }
        let Some((d, grid, a, [lo_p, hi_p, lo_l, hi_l])) = under else {
            return Ok(None);
        };
        let (w, h) = grid.size;
        let n = size as f64;
        let corners = [(0.0, 0.0), (n, 0.0), (0.0, n), (n, n)]
            .map(|(u, v)| (a[0] + a[1] * u + a[2] * v, a[3] + a[4] * u + a[5] * v));
        let shrink_x = source_extent(corners.map(|c| c.0), w) / n;
        let shrink_y = source_extent(corners.map(|c| c.1), h) / n;
        if grid.overviews && shrink_x.max(shrink_y) > OVERVIEW_DOWNSAMPLING {
            return Ok(None);
        }
        let widen = gdal_kernel_widening(corners, size, w, h);
        // The source pixels under the kernels of every window pixel on the source, and
        // whether the source's edges cut them short.
        let span = |lo: f64, hi: f64, s: f64, len: usize| {
            let m = (2.0 * s).ceil() + 2.0;
            let (a, b) = (lo.floor() - m, hi.ceil() + m + 1.0);
            let clipped = a < 0.0 || b > len as f64;
            let a = (a.max(0.0) as usize).min(len);
            let b = (b.max(0.0) as usize).min(len);
            (a, b - a, clipped)
        };
        let (x0, rw, clipped_x) = span(lo_p, hi_p, widen.0, w);
        let (y0, rh, clipped_y) = span(lo_l, hi_l, widen.1, h);
        if rw == 0 || rh == 0 {
            return Ok(None);
        }
        // A mask GDAL applies leaves the pixels as they are where it is fully valid under
        // every kernel, within the source; anywhere else it is GDAL's to apply.
        if !grid.masks.is_empty() {
            if clipped_x || clipped_y {
                return Ok(None);
            }
            let mut buf = vec![0u8; rw * rh];
            let window = (x0 as isize, y0 as isize);
            for &m in &grid.masks {
                let colour;
                let band = match m {
                    MaskRead::Alpha(b) => d.rasterband(b)?,
                    MaskRead::Of(b) => {
                        colour = d.rasterband(b)?;
                        colour.open_mask_band()?
                    }
                };
                band.read_into_slice(window, (rw, rh), (rw, rh), &mut buf, None)?;
                if buf.iter().any(|&v| v != 255) {
                    return Ok(None);
                }
            }
        }
        let read = |b: usize| -> Result<Vec<u8>> {
            let mut buf = vec![0u8; rw * rh];
            d.rasterband(b)?.read_into_slice(
                (x0 as isize, y0 as isize),
                (rw, rh),
                (rw, rh),
                &mut buf,
                None,
            )?;
            Ok(buf)
        };
        let [r, g, b] = rgb_bands.map(read);
        let (r, g, b) = (&r?, &g?, &b?);
        // Source pixels holding a colour band's no-data value (bit c for channel c): GDAL
        // leaves them out of that band's sums, as [`fill_holes`] does.
        let mut bits = vec![0u8; rw * rh];
        for (c, band) in [r, g, b].into_iter().enumerate() {
            if let Some(nd) = grid.nodata[rgb_bands[c] - 1] {
                for (bit, &v) in bits.iter_mut().zip(band) {
                    *bit |= u8::from(f64::from(v) == nd) << c;
                }
            }
        }
        let holes: Vec<usize> = (0..bits.len()).filter(|&i| bits[i] != 0).collect();
        if holes.len() > MAX_HOLES {
            // An edge of no-data: GDAL's to cut.
            return Ok(None);
        }
        let mut raw = vec![0u8; rw * rh * 3];
        for (((px, &r), &g), &b) in raw.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
            px.copy_from_slice(&[r, g, b]);
        }
        let (fx, fy) = (x0 as f64, y0 as f64);
        let at = |i: usize, j: usize| {
            let (u, v) = (i as f64 + 0.5, j as f64 + 0.5);
            (
                a[0] + a[1] * u + a[2] * v - fx,
                a[3] + a[4] * u + a[5] * v - fy,
            )
        };
        // A source in Web Mercator or geographic coordinates, north up, keeps the axes.
        let keeps_axes = a[2] == 0.0 && a[4] == 0.0;
        let mut win = resample_square(&raw, (rw, rh), size, widen, at, keeps_axes);
        if !holes.is_empty() && !fill_holes(&mut win, &raw, (rw, rh), &bits, &holes, widen, at) {
            return Ok(None);
        }
        if fill_rgb.is_some() {
            for (ok, px) in win.valid.iter_mut().zip(win.rgb.chunks_exact(3)) {
                *ok &= !is_fill([px[0], px[1], px[2]], fill_rgb);
            }
        }
        Ok(Some(win))
    })
}

/// Recomputes, channel by channel, the pixels of `win` whose kernels reach a source pixel
/// with no-data in that channel (`holes`, indices into `bits`: channel `c` is bit `c`), as
/// GDAL's warper sums a band with no-data: those taps left out, the rest renormalised.
/// `raw` is the `w` x `h` RGB source that `at` maps the window's pixels onto, affinely.
/// False where a pixel's kernel holds no valid tap in a channel (GDAL writes nothing there).
fn fill_holes(
    win: &mut Window,
    raw: &[u8],
    (w, h): (usize, usize),
    bits: &[u8],
    holes: &[usize],
    (sx, sy): (f64, f64),
    at: impl Fn(usize, usize) -> (f64, f64),
) -> bool {
    let size = win.size;
    // Source -> window pixel coordinates: the inverse of `at`.
    let o = at(0, 0);
    let (c, r) = (at(1, 0), at(0, 1));
    let (m00, m01, m10, m11) = (c.0 - o.0, r.0 - o.0, c.1 - o.1, r.1 - o.1);
    let det = m00 * m11 - m01 * m10;
    let to_window = |p: f64, l: f64| {
        let (dp, dl) = (p - o.0, l - o.1);
        ((m11 * dp - m01 * dl) / det, (m00 * dl - m10 * dp) / det)
    };
    let (isx, isy) = (1.0 / sx, 1.0 / sy);
    let (mut xw, mut yw) = (Vec::new(), Vec::new());
    for &hole in holes {
        let (hx, hy) = (hole % w, hole / w);
        let (cx, cy) = (hx as f64 + 0.5, hy as f64 + 0.5);
        let (rx, ry) = (2.0 * sx + 1.0, 2.0 * sy + 1.0);
        let reach = [(-rx, -ry), (rx, -ry), (-rx, ry), (rx, ry)]
            .map(|(dx, dy)| to_window(cx + dx, cy + dy));
        let span = |v: [f64; 4]| {
            let (lo, hi) = min_max(v);
            let lo = lo.floor().max(0.0) as usize;
            let hi = (hi.ceil() + 1.0).clamp(0.0, size as f64) as usize;
            lo.min(size)..hi
        };
        for j in span(reach.map(|p| p.1)) {
            for i in span(reach.map(|p| p.0)) {
                let k = j * size + i;
                if !win.valid[k] {
                    continue;
                }
                let (p, l) = at(i, j);
                let x0 = cubic_taps(p, sx, isx, w, &mut xw);
                let y0 = cubic_taps(l, sy, isy, h, &mut yw);
                if !(x0..x0 + xw.len()).contains(&hx) || !(y0..y0 + yw.len()).contains(&hy) {
                    continue;
                }
                for ch in 0..3 {
                    let mut sum = 0f64;
                    let mut weight = 0f64;
                    for (dy, &wy) in yw.iter().enumerate() {
                        let row = (y0 + dy) * w + x0;
                        for (dx, &wx) in xw.iter().enumerate() {
                            if bits[row + dx] >> ch & 1 == 0 {
                                let ww = f64::from(wx) * f64::from(wy);
                                sum += ww * f64::from(raw[3 * (row + dx) + ch]);
                                weight += ww;
                            }
                        }
                    }
                    if weight < 1e-6 {
                        return false;
                    }
                    win.rgb[3 * k + ch] = (sum / weight).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    true
}

/// gdalwarp arguments for a `size` x `size` in-memory square over `bounds` (in `t_srs`, or
/// in the source's own plane when None), with an alpha band marking valid pixels.
fn square_args(t_srs: Option<&str>, bounds: [f64; 4], size: usize, r: Resampling) -> Vec<String> {
    let mut a: Vec<String> = vec!["-of".into(), "MEM".into()];
    if let Some(srs) = t_srs {
        a.extend(["-t_srs".into(), srs.into()]);
    }
    a.push("-te".into());
    a.extend(bounds.iter().map(|v| format!("{v:.9}")));
    a.extend(["-ts".into(), size.to_string(), size.to_string()]);
    a.extend(["-r".into(), r.gdal_name().into(), "-dstalpha".into()]);
    a
}

/// Reads an RGB + alpha warp result into a [`Window`].
fn read_window(
    out: &Dataset,
    size: usize,
    rgb_bands: [usize; 3],
    fill_rgb: Option<[u8; 3]>,
) -> Result<Window> {
    let n = out.raster_count();
    let alpha = out
        .rasterband(n)?
        .read_as::<u8>((0, 0), (size, size), (size, size), None)?;
    let mut chans = Vec::with_capacity(3);
    for &b in &rgb_bands {
        chans.push(
            out.rasterband(b)?
                .read_as::<u8>((0, 0), (size, size), (size, size), None)?,
        );
    }
    let npx = size * size;
    let mut rgb = vec![0u8; npx * 3];
    let mut valid = vec![false; npx];
    let (r, g, b, a) = (
        chans[0].data(),
        chans[1].data(),
        chans[2].data(),
        alpha.data(),
    );
    for i in 0..npx {
        rgb[3 * i] = r[i];
        rgb[3 * i + 1] = g[i];
        rgb[3 * i + 2] = b[i];
        valid[i] = a[i] >= 128 && !is_fill([r[i], g[i], b[i]], fill_rgb);
    }
    Ok(Window { size, rgb, valid })
}

/// Runs `GDALWarp` (gdalwarp as a library call) on open datasets with gdalwarp's arguments,
/// into a new dataset.
fn gdal_warp(
    sources: &mut [gdal_sys::GDALDatasetH],
    args: &[String],
) -> std::result::Result<Dataset, String> {
    // SAFETY: GDALWarp without a destination creates one whose handle we now own; the
    // Dataset wrapper closes it.
    run_warp(None, sources, args).map(|h| unsafe { Dataset::from_c_dataset(h) })
}

/// Runs `GDALWarp` into an existing destination dataset (its geotransform, CRS and size
/// decide the output; the last band is the alpha band).
fn gdal_warp_into(
    dst: &Dataset,
    sources: &mut [gdal_sys::GDALDatasetH],
    args: &[String],
) -> std::result::Result<(), String> {
    // GDALWarp returns the destination's own handle, which stays owned by `dst`.
    run_warp(Some(dst), sources, args).map(|_| ())
}

fn run_warp(
    dst: Option<&Dataset>,
    sources: &mut [gdal_sys::GDALDatasetH],
    args: &[String],
) -> std::result::Result<gdal_sys::GDALDatasetH, String> {
    let cargs: Vec<CString> = args
        .iter()
        .map(|a| CString::new(a.as_str()).expect("no NUL in warp args"))
        .collect();
    let mut argv: Vec<*mut c_char> = cargs
        .iter()
        .map(|a| a.as_ptr() as *mut c_char)
        .chain(std::iter::once(null_mut()))
        .collect();
    let empty = CString::new("").expect("no NUL");
    let (dest_name, dst_h) = match dst {
        Some(d) => (std::ptr::null(), d.c_dataset()),
        None => (empty.as_ptr(), null_mut()),
    };
    // SAFETY: argv is a NULL-terminated array of valid C strings that outlive the call;
    // the source (and destination) handles are open datasets owned by this thread.
    unsafe {
        let opts = gdal_sys::GDALWarpAppOptionsNew(argv.as_mut_ptr(), null_mut());
        if opts.is_null() {
            return Err(last_cpl_error("invalid warp options"));
        }
        let mut usage: c_int = 0;
        let h = gdal_sys::GDALWarp(
            dest_name,
            dst_h,
            sources.len() as c_int,
            sources.as_mut_ptr(),
            opts,
            &mut usage,
        );
        gdal_sys::GDALWarpAppOptionsFree(opts);
        if h.is_null() {
            return Err(last_cpl_error("warp failed"));
        }
        Ok(h)
    }
}

fn last_cpl_error(default: &str) -> String {
    // SAFETY: CPLGetLastErrorMsg returns a pointer to a thread-local, NUL-terminated buffer.
    let msg = unsafe { std::ffi::CStr::from_ptr(gdal_sys::CPLGetLastErrorMsg()) }
        .to_string_lossy()
        .into_owned();
    if msg.is_empty() {
        default.to_string()
    } else {
        msg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A photo-like test image: smooth gradients under fine xorshift texture.
    fn textured(w: u32, h: u32) -> image::RgbImage {
        let mut state = 0x2545_f491_u32;
        image::RgbImage::from_fn(w, h, |x, y| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let t = (state % 96) as u8;
            image::Rgb([
                t + (x % 160) as u8,
                t + (y % 160) as u8,
                t + ((x + y) % 160) as u8,
            ])
        })
    }

    /// Geotransform placing a `w` x `h` photo's centre at (0, 0), 1 unit a pixel, top edge
    /// facing `psi` degrees (as the query squares are made).
    fn turned(w: f64, h: f64, psi: f64) -> [f64; 6] {
        let (s, c) = psi.to_radians().sin_cos();
        let (a, b, d, e) = (c, -s, -s, -c);
        [-(a * w + d * h) / 2.0, a, d, -(b * w + e * h) / 2.0, b, e]
    }

    /// The mean and the largest difference, in levels, between two windows' colour values
    /// over `a`'s valid pixels (there must be some).
    fn level_diffs(a: &Window, b: &Window) -> (f64, i32) {
        let diffs: Vec<i32> = (0..a.rgb.len())
            .filter(|&i| a.valid[i / 3])
            .map(|i| (i32::from(a.rgb[i]) - i32::from(b.rgb[i])).abs())
            .collect();
        assert!(!diffs.is_empty(), "no valid pixels");
        let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
        (mean, diffs.iter().copied().max().unwrap())
    }

    /// The own window resampling against GDAL's warper on real mosaics: each case is (file,
    /// centre, side m, px, whether the own rows take it). The xBD windows hold single pixels
    /// of value 0 (its no-data value) in one band or in all three, which GDAL leaves out of
    /// that band's sums (left in, they are off by up to 78 levels).
    #[test]
    fn own_windows_are_gdals_cubic() {
        init_gdal();
        let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
        let xbd = data.join("xbd_joplin/joplin-tornado_00000000_pre.tif");
        let naip = data.join("naip_nd/m_4709963_se_14_1_20090818.tif");
        let hro = data.join("colorado_hro/201404_13SED190110_201404_0x1500m_CL_1.tif");
        let brighton = data.join("brighton_beach/ortho/webodm_fixture_orthophoto.tif");
        let centre = |p: &Path| {
            let b = inspect(p, None).unwrap().bbox;
            ((b.min_lat + b.max_lat) / 2.0, (b.min_lon + b.max_lon) / 2.0)
        };
        let cases = [
            // EPSG:4326 with no-data 0, a little coarser than the source (GDAL widens the
            // kernel, as for xBD's refinement windows).
            (&xbd, centre(&xbd), 277.0, 581, true),
            (&xbd, centre(&xbd), 150.0, 300, true),
            // NAD83 / UTM, no-data 0 and overviews, finer than the 5 m source.
            (&naip, centre(&naip), 900.0, 300, true),
            // UTM without a mask, twice coarser than the source, past its edges.
            (&hro, centre(&hro), 60.0, 200, true),
            (&hro, centre(&hro), 40.0, 120, true),
            // An alpha band: opaque under every kernel (upsampled, as refinement windows
            // are), the own rows'; reaching the transparent edges of the source, GDAL's.
            (&brighton, centre(&brighton), 30.0, 383, true),
            (&brighton, centre(&brighton), 90.0, 383, true),
            (&brighton, centre(&brighton), 104.0, 383, false),
        ];
        let mut worst = (0.0f64, 0);
        for (path, (lat, lon), side, px, own) in cases {
            let (x, y) = crate::geo::to_mercator(lat, lon);
            let half = side / 2.0 / lat.to_radians().cos();
            let merc = [x - half, y - half, x + half, y + half];
            let sources = std::slice::from_ref(path);
            let mine = own_window(sources, merc, px, [1, 2, 3], None).unwrap();
            assert_eq!(mine.is_some(), own, "{} {side} m", path.display());
            let gdal =
                warp_window(sources, merc, px, Resampling::Cubic, [1, 2, 3], None, 1).unwrap();
            let cut = cut_window(sources, merc, px, Resampling::Cubic, [1, 2, 3], None, 1).unwrap();
            let Some(mine) = mine else {
                assert_eq!(cut.rgb, gdal.rgb);
                assert_eq!(cut.valid, gdal.valid);
                continue;
            };
            assert_eq!(cut.rgb, mine.rgb);
            assert_eq!(mine.valid, gdal.valid, "{} {side} m", path.display());
            let (mean, max) = level_diffs(&mine, &gdal);
            eprintln!(
                "{} {side} m {px} px: mean {mean:.3} max {max}",
                path.display()
            );
            worst = (worst.0.max(mean), worst.1.max(max));
        }
        // To the rounding but on NAIP (GDAL's 4-tap sums with no-data differ by up to 3
        // levels on about 70 of its 270,000 values).
        assert!(
            worst.0 < 0.1 && worst.1 <= 3,
            "mean {:.3}, max {}",
            worst.0,
            worst.1
        );
        // GDAL's per-dataset no-data (NODATA_VALUES: a pixel missing where every band holds
        // its value), here the colour of a pixel under the window, is GDAL's to apply.
        let dir = tempfile::tempdir().unwrap();
        let copy = dir.path().join("nodata_values.tif");
        let hro_ds = Dataset::open(&hro).unwrap();
        let (w, h) = hro_ds.raster_size();
        let rgb = [1, 2, 3].map(|b| {
            hro_ds
                .rasterband(b)
                .unwrap()
                .read_as::<u8>((w as isize / 2, h as isize / 2), (1, 1), (1, 1), None)
                .unwrap()
                .data()[0]
        });
        use gdal::Metadata;
        let driver = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
        let mut c = hro_ds
            .create_copy(&driver, &copy, &Default::default())
            .unwrap();
        let values = format!("{} {} {}", rgb[0], rgb[1], rgb[2]);
        c.set_metadata_item("NODATA_VALUES", &values, "").unwrap();
        drop(c);
        // An alpha band, opaque but for the same pixel, transparent.
        let alpha = dir.path().join("alpha.tif");
        let mut c = driver
            .create_with_band_type::<u8, _>(&alpha, w, h, 4)
            .unwrap();
        c.set_geo_transform(&hro_ds.geo_transform().unwrap())
            .unwrap();
        c.set_spatial_ref(&hro_ds.spatial_ref().unwrap()).unwrap();
        for b in 1..=3 {
            let mut buf = hro_ds
                .rasterband(b)
                .unwrap()
                .read_as::<u8>((0, 0), (w, h), (w, h), None)
                .unwrap();
            c.rasterband(b)
                .unwrap()
                .write((0, 0), (w, h), &mut buf)
                .unwrap();
        }
        let mut opacity = vec![255u8; w * h];
        opacity[(h / 2) * w + w / 2] = 0;
        let mut band = c.rasterband(4).unwrap();
        band.set_color_interpretation(ColorInterpretation::AlphaBand)
            .unwrap();
        band.write(
            (0, 0),
            (w, h),
            &mut gdal::raster::Buffer::new((w, h), opacity),
        )
        .unwrap();
        drop(c);
        // 6 m windows (0.1 m a pixel) over that pixel, and 10 m west of it.
        let (lat, lon) = centre(&hro);
        let (x, y) = crate::geo::to_mercator(lat, lon);
        let half = 3.0 / lat.to_radians().cos();
        let over = [x - half, y - half, x + half, y + half];
        let west = [over[0] - 3.0 * half, over[1], over[2] - 3.0 * half, over[3]];
        // A 60 px cubic window of `sources` by `warp_window` or `cut_window`.
        let cubic = |cut: Cut, sources: &[PathBuf], merc| {
            cut(sources, merc, 60, Resampling::Cubic, [1, 2, 3], None, 1).unwrap()
        };
        for copy in [&copy, &alpha] {
            let sources = std::slice::from_ref(copy);
            let cuts = |merc| {
                (
                    own_window(sources, merc, 60, [1, 2, 3], None).unwrap(),
                    cubic(warp_window, sources, merc),
                    cubic(cut_window, sources, merc),
                )
            };
            // The masked pixel under the kernels: GDAL's to apply.
            let (mine, gdal, cut) = cuts(over);
            assert!(mine.is_none(), "{}: own rows over the mask", copy.display());
            let unmasked = cubic(cut_window, std::slice::from_ref(&hro), over);
            assert!(
                gdal.rgb != unmasked.rgb || gdal.valid != unmasked.valid,
                "{}: the mask changes nothing",
                copy.display()
            );
            assert_eq!((cut.rgb, cut.valid), (gdal.rgb, gdal.valid));
            // Fully valid under every kernel: the own rows', GDAL's pixels.
            let (mine, gdal, cut) = cuts(west);
            let mine = mine.unwrap_or_else(|| panic!("{}: GDAL's west", copy.display()));
            assert_eq!((&cut.rgb, &cut.valid), (&mine.rgb, &mine.valid));
            assert!(gdal.valid.iter().all(|v| *v));
            assert_eq!(mine.valid, gdal.valid);
            let (mean, max) = level_diffs(&mine, &gdal);
            eprintln!("{} west: mean {mean:.3} max {max}", copy.display());
            assert!(
                mean < 0.1 && max <= 3,
                "{}: mean {mean:.3}, max {max}",
                copy.display()
            );
        }
        // Two sources under one window are GDAL's to draw.
        let (x, y) = crate::geo::to_mercator(centre(&xbd).0, centre(&xbd).1);
        let merc = [x - 100.0, y - 100.0, x + 100.0, y + 100.0];
        let twice = [xbd.clone(), xbd.clone()];
        assert!(own_window(&twice, merc, 200, [1, 2, 3], None)
            .unwrap()
            .is_none());
    }

    /// GDAL's warper on several threads cuts the same window as on one (a real mosaic,
    /// reprojected to Web Mercator, cubic, past its edge).
    #[test]
    fn threaded_window_is_the_same() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/brighton_beach/ortho/webodm_fixture_orthophoto.tif");
        let (x, y) = crate::geo::to_mercator(46.84265, -91.993808);
        let half = 90.0;
        let merc = [x - half, y - half, x + half, y + half];
        let cut = |threads| {
            warp_window(
                std::slice::from_ref(&path),
                merc,
                383,
                Resampling::Cubic,
                [1, 2, 3],
                None,
                threads,
            )
            .unwrap()
        };
        let (one, two) = (cut(1), cut(2));
        assert_eq!(one.valid, two.valid);
        assert_eq!(one.rgb, two.rgb);
        let valid = one.valid.iter().filter(|v| **v).count();
        assert!(valid > 1000 && valid < 383 * 383, "{valid} valid pixels");
    }

    /// The AVX2 build of a warp row gives the portable one's bytes exactly (the sums run in
    /// the same order whatever the vector width), at 1x to 3.5x, on and off the photo.
    #[test]
    fn warp_rows_agree_across_instruction_sets() {
        #[cfg(target_arch = "x86_64")]
        if has_avx2_rows() {
            let img = textured(420, 300);
            for (k, widen) in [(1.0, 1.0), (1.47, 1.47), (3.5, 2.2)]
                .into_iter()
                .enumerate()
            {
                let at = |i: usize| (-5.0 + i as f64 * 1.71, 20.0 + i as f64 * (0.93 + k as f64));
                let (mut a, mut b) = (vec![0u8; 3 * 300], vec![0u8; 3 * 300]);
                let (mut va, mut vb) = (vec![false; 300], vec![false; 300]);
                warp_row(img.as_raw(), (420, 300), at, widen, &mut a, &mut va);
                // SAFETY: the CPU has AVX2 and SSE4.1 (checked above).
                unsafe { warp_row_avx2(img.as_raw(), (420, 300), at, widen, &mut b, &mut vb) };
                assert_eq!(va, vb);
                assert_eq!(a, b, "widened {widen:?}");
                assert!(va.iter().any(|v| *v) && va.iter().any(|v| !*v));
            }
        }
    }

    /// A map that keeps the axes is resampled a row at a time to the same pixels, bit for
    /// bit, as a pixel at a time: up- and downsampled, widened kernels, past every edge.
    #[test]
    fn separable_rows_are_the_pixelwise_rows() {
        let img = textured(420, 300);
        let size = 150;
        for (origin, step, widen) in [
            ((0.3, 0.7), (1.0, 1.0), (1.0, 1.0)),
            ((-20.0, -15.5), (3.1, 2.4), (3.1, 2.4)),
            ((100.25, 40.0), (0.61, 0.83), (1.0, 1.0)),
            ((-3.0, 250.0), (2.2, 1.0), (2.3, 1.0)),
        ] {
            let at = |i: usize, j: usize| {
                (
                    origin.0 + (i as f64 + 0.5) * step.0,
                    origin.1 + (j as f64 + 0.5) * step.1,
                )
            };
            let ps: Vec<f64> = (0..size).map(|i| at(i, 0).0).collect();
            let ls: Vec<f64> = (0..size).map(|j| at(0, j).1).collect();
            let rows = resample_separable(img.as_raw(), (420, 300), size, widen, &ps, &ls);
            let pixels = resample_square(img.as_raw(), (420, 300), size, widen, at, false);
            assert_eq!(rows.valid, pixels.valid, "{origin:?} {step:?}");
            assert_eq!(rows.rgb, pixels.rgb, "{origin:?} {step:?}");
            assert!(rows.valid.iter().any(|v| *v));
        }
        // Wholly off the source: nothing valid.
        let off = vec![-5.0; size];
        let w = resample_separable(img.as_raw(), (420, 300), size, (1.0, 1.0), &off, &off);
        assert!(w.valid.iter().all(|v| !v) && w.rgb.iter().all(|v| *v == 0));
    }

    /// The own resampling is GDAL's cubic warp to the rounding, north up and turned, at 1x
    /// and at 1.47x downsampling, and past the photo's edge, mask included (a pixel is valid
    /// where its centre is on the photo).
    #[test]
    fn affine_warp_is_gdals_cubic() {
        init_gdal();
        let img = textured(420, 300);
        let mut worst = (0.0f64, 0);
        for psi in [0.0, 17.0, 45.0, 120.0] {
            let gt = turned(420.0, 300.0, psi);
            for side in [120.0, 176.4, 320.0] {
                let h = side / 2.0;
                let bounds = [-h, -h, h, h];
                let own = warp_affine(&img, gt, bounds, 120).unwrap();
                let gdal = warp_image(&img, gt, bounds, 120, Resampling::Cubic).unwrap();
                assert_eq!(own.valid, gdal.valid, "psi {psi} side {side}");
                let (mean, max) = level_diffs(&own, &gdal);
                eprintln!("psi {psi} side {side}: mean {mean:.3} max {max}");
                worst = (worst.0.max(mean), worst.1.max(max));
            }
        }
        assert!(
            worst.0 < 0.25 && worst.1 <= 1,
            "mean {:.3}, max {}",
            worst.0,
            worst.1
        );
        let wide = [-160.0, -160.0, 160.0, 160.0];
        let own = warp_affine(&img, turned(420.0, 300.0, 45.0), wide, 120).unwrap();
        let invalid = own.valid.iter().filter(|v| !**v).count();
        assert!(invalid > 1000, "{invalid} pixels off the photo");
        // A geotransform that cannot be inverted is an error, not a square.
        assert!(warp_affine(&img, [0.0; 6], wide, 120).is_err());
    }
}
