//! [`cut_window`]: a window cut by skyfix's own resampling where it gives GDAL's pixels (one
//! source under the window, an affine map to it, no mask or overview in the way), else by
//! GDAL's warper.

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use gdal::raster::ColorInterpretation;
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::Dataset;

use super::resample::{cubic_taps, gdal_kernel_widening, min_max, resample_square, source_extent};
use super::warp::{warp_window, with_sources};
use super::{is_fill, Resampling, Window};
use crate::error::{Error, Result};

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
pub(super) struct SourceGrid {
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
    pub(super) static GRIDS: RefCell<HashMap<PathBuf, std::rc::Rc<SourceGrid>>> = RefCell::new(HashMap::new());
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

/// [`warp_window`], computed by skyfix's own rows where they give GDAL's pixels (cubic
/// resampling), else by GDAL's warper. The own rows are [`warp_affine`](super::warp_affine)'s (GDAL's cubic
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
        let Some(u) = Under::find(sources, ds, merc, size, rgb_bands) else {
            return Ok(None);
        };
        let Some(reg) = u.region(size) else {
            return Ok(None);
        };
        if !u.masks_valid(&reg)? {
            return Ok(None);
        }
        let Some(src) = u.read(&reg, rgb_bands)? else {
            return Ok(None);
        };
        let a = u.a;
        let (fx, fy) = (reg.x0 as f64, reg.y0 as f64);
        let at = |i: usize, j: usize| {
            let (u, v) = (i as f64 + 0.5, j as f64 + 0.5);
            (
                a[0] + a[1] * u + a[2] * v - fx,
                a[3] + a[4] * u + a[5] * v - fy,
            )
        };
        // A source in Web Mercator or geographic coordinates, north up, keeps the axes.
        let keeps_axes = a[2] == 0.0 && a[4] == 0.0;
        let dims = (reg.rw, reg.rh);
        let mut win = resample_square(&src.raw, dims, size, reg.widen, at, keeps_axes);
        if !src.holes.is_empty()
            && !fill_holes(
                &mut win, &src.raw, dims, &src.bits, &src.holes, reg.widen, at,
            )
        {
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

/// The one source under a window: its dataset, grid, the affine map from window pixels to
/// source pixels, and the bounding box of the window's pixel centres on it (lo/hi pixel,
/// lo/hi line).
struct Under<'a> {
    d: &'a Dataset,
    grid: std::rc::Rc<SourceGrid>,
    a: [f64; 6],
    centres: [f64; 4],
}

/// The source pixels read for a window: from (`x0`, `y0`), `rw` x `rh`, whether the
/// source's edges cut the kernels short, and GDAL's kernel widening per axis.
struct Region {
    x0: usize,
    y0: usize,
    rw: usize,
    rh: usize,
    clipped: bool,
    widen: (f64, f64),
}

/// The colour bands read: RGB interleaved, and the pixels holding a band's no-data value
/// (bit c for channel c) with their indices.
struct Read {
    raw: Vec<u8>,
    bits: Vec<u8>,
    holes: Vec<usize>,
}

impl<'a> Under<'a> {
    /// The single source under the window; None where there is none, where two are (GDAL
    /// draws one over the other) or where a source is GDAL's to cut (its CRS or bands
    /// cannot be read here, or no affine map fits).
    fn find(
        sources: &[PathBuf],
        ds: &[&'a Dataset],
        merc: [f64; 4],
        size: usize,
        rgb_bands: [usize; 3],
    ) -> Option<Under<'a>> {
        let mut under = None;
        for (path, &d) in sources.iter().zip(ds) {
            let grid = SourceGrid::of(path, d, rgb_bands).ok()?;
            let a = grid.affine(merc, size)?;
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
                return None;
            }
            under = Some(Under {
                d,
                grid,
                a,
                centres: [lo_p, hi_p, lo_l, hi_l],
            });
        }
        under
    }

    /// The source pixels under the kernels of every window pixel on the source; None where
    /// GDAL would read an overview instead, or where nothing is under them.
    fn region(&self, size: usize) -> Option<Region> {
        let (a, (w, h)) = (self.a, self.grid.size);
        let n = size as f64;
        let corners = [(0.0, 0.0), (n, 0.0), (0.0, n), (n, n)]
            .map(|(u, v)| (a[0] + a[1] * u + a[2] * v, a[3] + a[4] * u + a[5] * v));
        let shrink_x = source_extent(corners.map(|c| c.0), w) / n;
        let shrink_y = source_extent(corners.map(|c| c.1), h) / n;
        if self.grid.overviews && shrink_x.max(shrink_y) > OVERVIEW_DOWNSAMPLING {
            return None;
        }
        let widen = gdal_kernel_widening(corners, size, w, h);
        let span = |lo: f64, hi: f64, s: f64, len: usize| {
            let m = (2.0 * s).ceil() + 2.0;
            let (a, b) = (lo.floor() - m, hi.ceil() + m + 1.0);
            let clipped = a < 0.0 || b > len as f64;
            let a = (a.max(0.0) as usize).min(len);
            let b = (b.max(0.0) as usize).min(len);
            (a, b - a, clipped)
        };
        let [lo_p, hi_p, lo_l, hi_l] = self.centres;
        let (x0, rw, clipped_x) = span(lo_p, hi_p, widen.0, w);
        let (y0, rh, clipped_y) = span(lo_l, hi_l, widen.1, h);
        (rw > 0 && rh > 0).then_some(Region {
            x0,
            y0,
            rw,
            rh,
            clipped: clipped_x || clipped_y,
            widen,
        })
    }

    /// Whether the masks GDAL applies leave the pixels as they are: fully valid under every
    /// kernel, within the source (anywhere else they are GDAL's to apply).
    fn masks_valid(&self, reg: &Region) -> Result<bool> {
        if self.grid.masks.is_empty() {
            return Ok(true);
        }
        if reg.clipped {
            return Ok(false);
        }
        let mut buf = vec![0u8; reg.rw * reg.rh];
        for &m in &self.grid.masks {
            let colour;
            let band = match m {
                MaskRead::Alpha(b) => self.d.rasterband(b)?,
                MaskRead::Of(b) => {
                    colour = self.d.rasterband(b)?;
                    colour.open_mask_band()?
                }
            };
            let at = (reg.x0 as isize, reg.y0 as isize);
            band.read_into_slice(at, (reg.rw, reg.rh), (reg.rw, reg.rh), &mut buf, None)?;
            if buf.iter().any(|&v| v != 255) {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// The colour bands of the region and their no-data holes (GDAL leaves those out of
    /// that band's sums, as [`fill_holes`] does); None for an edge of no-data (more than
    /// [`MAX_HOLES`]), GDAL's to cut.
    fn read(&self, reg: &Region, rgb_bands: [usize; 3]) -> Result<Option<Read>> {
        let (rw, rh) = (reg.rw, reg.rh);
        let read = |b: usize| -> Result<Vec<u8>> {
            let mut buf = vec![0u8; rw * rh];
            let at = (reg.x0 as isize, reg.y0 as isize);
            self.d
                .rasterband(b)?
                .read_into_slice(at, (rw, rh), (rw, rh), &mut buf, None)?;
            Ok(buf)
        };
        let [r, g, b] = rgb_bands.map(read);
        let (r, g, b) = (&r?, &g?, &b?);
        let mut bits = vec![0u8; rw * rh];
        for (c, band) in [r, g, b].into_iter().enumerate() {
            if let Some(nd) = self.grid.nodata[rgb_bands[c] - 1] {
                for (bit, &v) in bits.iter_mut().zip(band) {
                    *bit |= u8::from(f64::from(v) == nd) << c;
                }
            }
        }
        let holes: Vec<usize> = (0..bits.len()).filter(|&i| bits[i] != 0).collect();
        if holes.len() > MAX_HOLES {
            return Ok(None);
        }
        let mut raw = vec![0u8; rw * rh * 3];
        for (((px, &r), &g), &b) in raw.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
            px.copy_from_slice(&[r, g, b]);
        }
        Ok(Some(Read { raw, bits, holes }))
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    use super::super::tests::level_diffs;
    use crate::mosaic::{init_gdal, inspect, Cut};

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
}
