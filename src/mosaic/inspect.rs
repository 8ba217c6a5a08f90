//! Opening a mosaic: what skyfix needs to know of it, and whether it can be used at all.

use std::path::{Path, PathBuf};

use gdal::raster::{ColorInterpretation, GdalDataType, ResampleAlg};
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::Dataset;

use super::{gdal_msg, init_gdal, is_fill};
use crate::error::{Error, Result};
use crate::geo::{self, BBox};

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
