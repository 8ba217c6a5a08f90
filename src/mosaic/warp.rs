//! Cuts by GDAL's warper (`GDALWarp`, the library form of `gdalwarp`): north-up and turned
//! squares of the mosaics, and of an in-memory photo, through datasets each thread keeps open.

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::{c_char, c_int, CString};
use std::path::PathBuf;
use std::ptr::null_mut;

use gdal::raster::ColorInterpretation;
use gdal::spatial_ref::SpatialRef;
use gdal::Dataset;

use super::{gdal_msg, init_gdal, is_fill, Resampling, Window};
use crate::error::{Error, Result};

thread_local! {
    /// Each worker thread keeps its own GDAL handles: GDAL datasets are not shareable
    /// between threads, but opening once per thread keeps the block cache useful.
    pub(super) static OPEN: RefCell<HashMap<PathBuf, Dataset>> = RefCell::new(HashMap::new());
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
pub(super) fn with_sources<T>(
    sources: &[PathBuf],
    f: impl FnOnce(&[&Dataset]) -> Result<T>,
) -> Result<T> {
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
/// come from [`warp_affine`](super::warp_affine), the same resampling without GDAL's warper (this is its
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
    let out = gdal_warp(&mut handles, &args)
        .map_err(|why| Error::image("<query>", why).with_kind(crate::error::ErrorKind::Failed))?;
    read_window(&out, size, [1, 2, 3], None)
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
}
