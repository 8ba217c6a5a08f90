//! Query preparation: from a UAV photo to the north-up square(s) that are compared with the
//! gallery.
//!
//! The photo is placed on a local ground plane centred on its nadir point (the photo centre
//! for a nadir camera) with GDAL's six-coefficient geotransform: ground sample distance
//! `gsd = 2 * altitude * tan(hfov / 2) / width_px`, rotated so the photo's top edge faces its
//! heading `psi` (clockwise from north):
//! `E = gsd * (col * cos psi - row * sin psi)`, `N = -gsd * (col * sin psi + row * cos psi)`
//! (plus the offsets that put the centre at 0). GDAL's warper then cuts the north-up square
//! of the gallery tile's ground width around the centre. The largest square that stays
//! inside the rotated photo has side `min(w, h) * gsd / (|cos psi| + |sin psi|)`.
//!
//! With a footprint, the square is cut at the widest gallery tile width that fits (so query
//! and tiles cover the same ground) and matched against that scale only. Without a heading,
//! the photo is tried at `rotations` headings (best score wins); without an altitude and
//! focal length, the inscribed square is matched against every gallery scale.

use std::path::Path;

use image::RgbImage;
use serde::Serialize;

use super::look::Look;
use super::nodata;
use super::photo::{self, PhotoMeta};
use crate::error::{Error, Result};
use crate::imagery;
use crate::mosaic;

/// Width of the 35 mm frame's equivalent for a 4:3 sensor: 43.27 mm diagonal x 4/5.
const FRAME_WIDTH_4_3_MM: f64 = 34.62;

/// A known look's error, 1-sigma per axis, degrees: a flight controller's attitude
/// estimate, or a gimbal's, in steady flight.
pub const DEFAULT_LOOK_SIGMA_DEG: f64 = 0.5;

/// How to prepare queries.
#[derive(Debug, Clone)]
pub struct QueryOptions {
    /// Headings tried when the photo's is unknown (4 or 8 are typical).
    pub rotations: usize,
    /// Horizontal field of view, overriding the one from EXIF.
    pub hfov_deg: Option<f64>,
    /// Height above ground, overriding XMP `RelativeAltitude`.
    pub altitude_m: Option<f64>,
    /// Ground width of the photo (its horizontal extent), metres: overrides altitude and
    /// field of view.
    pub footprint_m: Option<f64>,
    /// Heading of the photo's top edge, overriding XMP yaw.
    pub heading_deg: Option<f64>,
    /// Use the photo's own yaw (XMP) when present.
    pub use_heading: bool,
    /// Use the photo's altitude and focal length when present.
    pub use_footprint: bool,
    /// Cut each heading's square at the full tile width that the photo's inscribed circle
    /// holds (for models that pool and verify inside the circle), rather than the smaller
    /// square that fits inside the turned photo.
    pub circle: bool,
    /// How far the camera may lean from nadir without knowing it, degrees (0: level, as a
    /// gimbal holds it): above 0 the refinement of a photo without a gimbal pitch fits the
    /// camera's pose where its matches show tilt.
    pub max_tilt_deg: f64,
    /// Where the camera looks ([`Look`]: its attitude known), overriding the gimbal pitch of
    /// the photo's XMP: the refinement turns the photo to nadir and fixes the camera's nadir.
    pub look: Option<Look>,
    /// The look's error, 1-sigma per axis, degrees: what it moves the nadir at the camera's
    /// height enters the fix's uncertainty.
    pub look_sigma_deg: f64,
    /// Keep the photo for refinement ([`Prepared::photo`]); off when nothing will refine
    /// it, which saves its copy or resize (58 / 112 ms for 2000 / 4000 px photos).
    pub refinement_photo: bool,
}

impl Default for QueryOptions {
    fn default() -> Self {
        QueryOptions {
            rotations: 4,
            hfov_deg: None,
            altitude_m: None,
            footprint_m: None,
            heading_deg: None,
            use_heading: true,
            use_footprint: true,
            circle: false,
            max_tilt_deg: 0.0,
            look: None,
            look_sigma_deg: DEFAULT_LOOK_SIGMA_DEG,
            refinement_photo: true,
        }
    }
}

/// A gallery scale and its tile ground width.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct GalleryScale {
    pub scale: f64,
    pub width_m: f64,
}

/// One north-up square to embed.
pub struct Variant {
    pub image: RgbImage,
    /// Heading assumed for the photo's top edge.
    pub heading_deg: f64,
    /// Gallery scale whose tiles it matches (None: compare with every scale).
    pub scale: Option<f64>,
    /// Ground side of the square in metres, when known.
    pub ground_m: Option<f64>,
    /// Pixels of the square that come from the photo, when some do not (a full square
    /// turned to a heading: its corners lie outside the photo and hold its mean colour).
    pub valid: Option<Vec<bool>>,
}

/// A prepared query.
pub struct Prepared {
    pub meta: PhotoMeta,
    pub variants: Vec<Variant>,
    /// Ground sample distance of the photo, m/px, when known.
    pub gsd_m: Option<f64>,
    /// Ground width of the photo, metres, when known (`gsd_m` times its width).
    pub footprint_m: Option<f64>,
    /// Horizontal field of view of the photo, degrees, when known (the caller's, or from
    /// the EXIF 35 mm focal length): the camera's intrinsics for a pose from a perspective
    /// fit.
    pub hfov_deg: Option<f64>,
    /// [`QueryOptions::max_tilt_deg`].
    pub max_tilt_deg: f64,
    /// Where the camera looks: [`QueryOptions::look`], else the photo's gimbal pitch.
    pub look: Option<Look>,
    /// [`QueryOptions::look_sigma_deg`].
    pub look_sigma_deg: f64,
    /// The heading came from the photo (or the caller), not from trying rotations.
    pub heading_known: bool,
    /// The photo itself (upright, at most [`PHOTO_MAX_PX`] on its long side) for geometric
    /// refinement, and its pixels per original pixel; empty (0 x 0) when prepared without
    /// [`QueryOptions::refinement_photo`].
    pub photo: RgbImage,
    pub photo_scale: f64,
    /// Where [`Self::photo`] holds data (255) and where no-data (0: black, white or
    /// transparent borders, flat fills; [`nodata`]); None when it all does.
    pub photo_valid: Option<image::GrayImage>,
    /// Time each preparation step took.
    pub stages: PrepStages,
}

/// Milliseconds of each step of a query's preparation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PrepStages {
    /// Reading the file.
    pub read: f64,
    /// EXIF and XMP.
    pub exif: f64,
    /// Decoding, orientation and the content check.
    pub decode: f64,
    /// Cutting the north-up squares (`mosaic::warp_affine`) and the refinement photo.
    pub warp: f64,
}

/// Milliseconds since `t`, restarting it.
pub(crate) fn lap(t: &mut std::time::Instant) -> f64 {
    let now = std::time::Instant::now();
    let ms = (now - *t).as_secs_f64() * 1e3;
    *t = now;
    ms
}

/// Long side of the photo kept for refinement.
pub const PHOTO_MAX_PX: u32 = 1600;

/// Horizontal field of view from a 35 mm equivalent focal length (4:3 sensor assumed).
pub fn hfov_from_35mm(f35: f64) -> f64 {
    2.0 * (FRAME_WIDTH_4_3_MM / (2.0 * f35)).atan().to_degrees()
}

/// Prepares the photo at `path` for a gallery with `scales`, squares of `out_px`.
pub fn prepare(
    path: &Path,
    scales: &[GalleryScale],
    out_px: u32,
    opts: &QueryOptions,
) -> Result<Prepared> {
    let mut t = std::time::Instant::now();
    let bytes = crate::input::read(path, crate::input::IMAGE)?;
    let read = lap(&mut t);
    let meta = photo::read_meta(&bytes);
    let exif = lap(&mut t);
    let img = imagery::decode(&bytes).map_err(|why| Error::image(path, why))?;
    let img = photo::apply_orientation(img, meta.orientation);
    let img = nodata::paint_transparent(&img).unwrap_or_else(|| img.to_rgb8());
    imagery::check_content(&img).map_err(|why| Error::image(path, why))?;
    let decode = lap(&mut t);
    let mut p = prepare_image(&img, meta, scales, out_px, opts).map_err(|e| match e {
        Error::Image { why, .. } => Error::image(path, why),
        e => e,
    })?;
    p.stages.read = read;
    p.stages.exif = exif;
    p.stages.decode = decode;
    Ok(p)
}

/// Ground sample distance of the photo (m/px) from its altitude and field of view, the
/// caller's values first, then the photo's own when `use_footprint`.
fn ground_sample(meta: &PhotoMeta, opts: &QueryOptions, width_px: f64) -> Option<f64> {
    if let Some(f) = opts.footprint_m {
        return Some(f / width_px);
    }
    let altitude = opts.altitude_m.or(if opts.use_footprint {
        meta.relative_altitude_m
    } else {
        None
    });
    let hfov = opts.hfov_deg.or(if opts.use_footprint {
        meta.focal_35mm.map(hfov_from_35mm)
    } else {
        None
    });
    match (altitude, hfov) {
        (Some(a), Some(f)) if a > 0.0 && f > 0.0 && f < 180.0 => {
            Some(2.0 * a * (f.to_radians() / 2.0).tan() / width_px)
        }
        _ => None,
    }
}

/// The north-up square of the photo at heading `psi`: the widest gallery scale that fits
/// inside the rotated photo when the footprint is known (`gsd`), else the inscribed square.
#[allow(clippy::too_many_arguments)]
fn variant(
    img: &RgbImage,
    mask: Option<&RgbImage>,
    reduced: &mut Vec<(u32, RgbImage)>,
    psi: f64,
    gsd: Option<f64>,
    scales: &[GalleryScale],
    out_px: u32,
    circle: bool,
) -> Result<Variant> {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let unit = gsd.unwrap_or(1.0);
    let (s, c) = psi.to_radians().sin_cos();
    // The inscribed circle's diameter (any heading), or the turned photo's inscribed square.
    let side = if circle {
        w.min(h) * unit
    } else {
        w.min(h) * unit / (c.abs() + s.abs())
    };
    let (scale, crop) = match gsd {
        Some(_) if !scales.is_empty() => {
            let fits = scales
                .iter()
                .filter(|g| g.width_m <= side)
                .max_by(|a, b| a.width_m.total_cmp(&b.width_m));
            let pick =
                fits.or_else(|| scales.iter().min_by(|a, b| a.width_m.total_cmp(&b.width_m)));
            let g = pick.expect("scales not empty");
            if side * MAX_SCALE_GAP < g.width_m {
                return Err(too_small(side, g.width_m));
            }
            (Some(g.scale), g.width_m.min(side))
        }
        _ => (None, side),
    };
    if crop / unit < MIN_SQUARE_PX {
        return Err(too_coarse(crop, unit));
    }
    // Geotransform placing the photo centre at (0, 0), top edge facing psi.
    let (a, b) = (unit * c, -unit * s); // column step: east, north
    let (d, e) = (-unit * s, -unit * c); // row step
    let x0 = -(a * w / 2.0 + d * h / 2.0);
    let y0 = -(b * w / 2.0 + e * h / 2.0);
    let half = crop / 2.0;
    // The cubic kernel widens with the downsampling (4 taps a side per step), so a
    // photo many times finer than the square is first averaged in whole blocks of pixels,
    // as a mosaic's overviews are for the gallery, and the cubic only does the rest (less
    // than 2x; `mosaic::warp_affine`, GDAL's kernel and width). Same ground, same
    // geotransform origin, f times the pixel steps.
    let f = (crop / unit / f64::from(out_px)).floor().max(1.0) as u32;
    let src = if f >= 2 {
        let i = reduced
            .iter()
            .position(|(g, _)| *g == f)
            .unwrap_or_else(|| {
                reduced.push((f, box_reduce(img, f)));
                reduced.len() - 1
            });
        &reduced[i].1
    } else {
        img
    };
    let k = f64::from(f);
    let gt = [x0, a * k, d * k, y0, b * k, e * k];
    let bounds = [-half, -half, half, half];
    let mut win = mosaic::warp_affine(src, gt, bounds, out_px as usize)?;
    if let Some(m) = mask {
        and_valid(&mut win.valid, m, f, gt, bounds)?;
    }
    let (rgb, valid) = fill_invalid(win.rgb, win.valid);
    Ok(Variant {
        image: RgbImage::from_raw(out_px, out_px, rgb).expect("size matches"),
        heading_deg: crate::geo::wrap_deg(psi),
        scale,
        ground_m: gsd.map(|_| crop),
        valid,
    })
}

/// The photo's no-data `mask` (RGB, 255 valid) warped as the photo is (averaged in blocks
/// of `f`, then `gt` into `bounds`): a pixel of the square stays valid only where every
/// photo pixel it draws on is (a conservative threshold on the resampled mask).
fn and_valid(
    valid: &mut [bool],
    mask: &RgbImage,
    f: u32,
    gt: [f64; 6],
    bounds: [f64; 4],
) -> Result<()> {
    let size = (valid.len() as f64).sqrt().round() as usize;
    let m = if f >= 2 {
        box_reduce(mask, f)
    } else {
        mask.clone()
    };
    let mw = mosaic::warp_affine(&m, gt, bounds, size)?;
    for (v, px) in valid.iter_mut().zip(mw.rgb.chunks_exact(3)) {
        *v &= px[0] >= nodata::MASK_VALID;
    }
    Ok(())
}

/// `img` averaged over blocks of `f` x `f` pixels (rounded); the last row and column of
/// blocks average the pixels they have, so the result covers the whole photo.
fn box_reduce(img: &RgbImage, f: u32) -> RgbImage {
    let (w, h) = (img.width(), img.height());
    let (ow, oh) = (w.div_ceil(f), h.div_ceil(f));
    let raw = img.as_raw();
    let mut sums = vec![0u32; (ow * 3) as usize];
    let mut out = Vec::with_capacity((ow * oh * 3) as usize);
    for by in 0..oh {
        sums.fill(0);
        let rows = by * f..((by + 1) * f).min(h);
        let nrows = rows.len() as u32;
        for y in rows {
            let line = &raw[(y * w * 3) as usize..][..(w * 3) as usize];
            for (x, px) in line.chunks_exact(3).enumerate() {
                let o = (x as u32 / f * 3) as usize;
                for c in 0..3 {
                    sums[o + c] += u32::from(px[c]);
                }
            }
        }
        for bx in 0..ow {
            let n = nrows * (((bx + 1) * f).min(w) - bx * f);
            for c in 0..3 {
                out.push(((sums[(bx * 3) as usize + c] + n / 2) / n) as u8);
            }
        }
    }
    RgbImage::from_raw(ow, oh, out).expect("size matches")
}

/// Pixels outside the photo take the mean colour of those inside (no artificial edges for
/// the model to see); the validity mask is kept when any pixel is outside.
fn fill_invalid(mut rgb: Vec<u8>, valid: Vec<bool>) -> (Vec<u8>, Option<Vec<bool>>) {
    if valid.iter().all(|v| *v) {
        return (rgb, None);
    }
    nodata::fill_mean(&mut rgb, &valid);
    (rgb, Some(valid))
}

/// Fewest photo pixels the matched square may span: fewer hold no detail to match.
pub const MIN_SQUARE_PX: f64 = 16.0;

/// A photo whose footprint is this many times smaller than the gallery's smallest tiles
/// cannot be matched at their scale (an absurdly low altitude or narrow field of view).
const MAX_SCALE_GAP: f64 = 4.0;

/// The error for a footprint far smaller than any gallery tile.
fn too_small(side_m: f64, tile_m: f64) -> Error {
    Error::image(
        "<query>",
        format!(
            "its footprint ({side_m:.2} m across, from altitude and field of view) is more than {MAX_SCALE_GAP} times smaller than the gallery's smallest tiles ({tile_m:.1} m): check --altitude-m, --hfov-deg or the photo's RelativeAltitude"
        ),
    )
}

/// The error for a footprint so large (an absurd altitude) that the gallery's tiles cover
/// only a few pixels of the photo.
fn too_coarse(crop_m: f64, gsd: f64) -> Error {
    Error::image(
        "<query>",
        format!(
            "its footprint ({gsd:.3} m per pixel from altitude and field of view) puts the gallery's {crop_m:.1} m tiles on only {:.1} px of it, fewer than {MIN_SQUARE_PX}: check --altitude-m, --hfov-deg or the photo's RelativeAltitude",
            crop_m / gsd
        ),
    )
}

/// The photo kept for refinement: at most [`PHOTO_MAX_PX`] on its long side, and its scale.
fn refinement_photo(img: &RgbImage) -> (RgbImage, f64) {
    let long = img.width().max(img.height());
    if long <= PHOTO_MAX_PX {
        return (img.clone(), 1.0);
    }
    let f = f64::from(PHOTO_MAX_PX) / f64::from(long);
    let (pw, ph) = (
        (f64::from(img.width()) * f).round().max(1.0) as u32,
        (f64::from(img.height()) * f).round().max(1.0) as u32,
    );
    (
        image::imageops::resize(img, pw, ph, image::imageops::FilterType::Triangle),
        f,
    )
}

/// The photo with its no-data filled by the mean colour of its data, and the mask of its
/// data (255), when it has no-data ([`nodata`]); an error when it is mostly no-data.
fn without_nodata(img: &RgbImage) -> Result<(Option<RgbImage>, Option<image::GrayImage>)> {
    let Some(valid) = nodata::valid_mask(img) else {
        return Ok((None, None));
    };
    let share = nodata::valid_share(Some(&valid));
    if share < nodata::MIN_VALID_SHARE {
        return Err(Error::image(
            "<query>",
            format!(
                "is mostly no-data: {:.0}% of its pixels are black, white, transparent or a flat fill, nothing to match",
                (1.0 - share) * 100.0
            ),
        ));
    }
    let mut filled = img.clone();
    nodata::fill_mean(&mut filled, &valid);
    let mask = nodata::mask_image(&valid, img.width(), img.height());
    Ok((Some(filled), Some(mask)))
}

/// [`prepare`] for an already decoded image and its metadata.
pub fn prepare_image(
    img: &RgbImage,
    meta: PhotoMeta,
    scales: &[GalleryScale],
    out_px: u32,
    opts: &QueryOptions,
) -> Result<Prepared> {
    let t0 = std::time::Instant::now();
    let heading = opts
        .heading_deg
        .or(if opts.use_heading { meta.yaw_deg } else { None });
    let gsd = ground_sample(&meta, opts, img.width() as f64);
    let (filled, mask) = without_nodata(img)?;
    let img = filled.as_ref().unwrap_or(img);
    // The warps resample the mask as the photo, in colour.
    let mask_rgb = mask
        .as_ref()
        .map(|m| image::DynamicImage::ImageLuma8(m.clone()).to_rgb8());
    let headings: Vec<f64> = match heading {
        Some(hd) => vec![hd],
        None => {
            let n = opts.rotations.max(1);
            (0..n).map(|i| i as f64 * 360.0 / n as f64).collect()
        }
    };
    let mut reduced = Vec::new();
    let variants = headings
        .into_iter()
        .map(|psi| {
            let m = mask_rgb.as_ref();
            variant(img, m, &mut reduced, psi, gsd, scales, out_px, opts.circle)
        })
        .collect::<Result<_>>()?;
    let (photo, photo_scale) = if opts.refinement_photo {
        refinement_photo(img)
    } else {
        (RgbImage::new(0, 0), 1.0)
    };
    let photo_valid = match (&mask, opts.refinement_photo) {
        (Some(m), true) => Some(nodata::shrink_to(m, photo.width(), photo.height(), 0)),
        _ => None,
    };
    let hfov_deg = opts
        .hfov_deg
        .or(if opts.use_footprint {
            meta.focal_35mm.map(hfov_from_35mm)
        } else {
            None
        })
        .filter(|f| *f > 0.0 && *f < 180.0);
    let stages = PrepStages {
        warp: t0.elapsed().as_secs_f64() * 1e3,
        ..PrepStages::default()
    };
    let look = opts
        .look
        .or_else(|| meta.pitch_deg.map(Look::from_gimbal_pitch));
    Ok(Prepared {
        meta,
        variants,
        gsd_m: gsd,
        footprint_m: gsd.map(|g| g * f64::from(img.width())),
        hfov_deg,
        max_tilt_deg: opts.max_tilt_deg,
        look,
        look_sigma_deg: opts.look_sigma_deg,
        heading_known: heading.is_some(),
        photo,
        photo_scale,
        photo_valid,
        stages,
    })
}

/// The embedding of an image's centred square, with the gallery model that made it (the
/// query of `skyfix search --image`: no metadata, no rotation, no footprint).
pub fn embed_square(
    store: &crate::store::Store,
    path: &Path,
    model_id: Option<&str>,
    manifest: Option<&Path>,
) -> Result<(crate::store::ModelRow, Vec<f32>)> {
    let img = crate::imagery::open_image(path)?.to_rgb8();
    crate::imagery::check_content(&img).map_err(|why| Error::image(path, why))?;
    let (model, mut emb) = crate::embed::query_embedder(store, model_id, manifest)?;
    let q = emb
        .embed_images(&[&crate::imagery::centre_square(&img)])?
        .remove(0);
    Ok((model, q))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rectified frame's black corners are masked out of its squares (their pixels take
    /// the frame's mean colour), and out of the refinement photo; a frame that is mostly
    /// black is refused.
    #[test]
    fn black_corners_are_masked_and_a_mostly_black_frame_is_refused() {
        let img = RgbImage::from_fn(300, 300, |x, y| {
            let (dx, dy) = (f64::from(x) - 150.0, f64::from(y) - 150.0);
            // A square turned by 45 degrees: a diamond, black outside.
            if dx.abs() + dy.abs() > 150.0 {
                image::Rgb([0, 0, 0])
            } else {
                image::Rgb([60 + ((x * 7 + y * 13) % 50) as u8, 100, 80])
            }
        });
        let opts = QueryOptions {
            heading_deg: Some(0.0),
            circle: true,
            ..Default::default()
        };
        let p = prepare_image(&img, PhotoMeta::default(), &[], 64, &opts).unwrap();
        let v = &p.variants[0];
        let valid = v.valid.as_ref().expect("a mask");
        assert!(!valid[0] && !valid[63] && valid[32 * 64 + 32]);
        let share = valid.iter().filter(|b| **b).count() as f64 / valid.len() as f64;
        assert!((0.35..0.5).contains(&share), "{share}");
        assert!(
            v.image.get_pixel(0, 0).0[0] > 40,
            "the corner holds the mean colour"
        );
        let m = p.photo_valid.as_ref().expect("the photo's mask");
        assert_eq!((m.width(), m.height()), (300, 300));
        assert_eq!(
            (m.get_pixel(5, 5).0[0], m.get_pixel(150, 150).0[0]),
            (0, 255)
        );
        let black = RgbImage::from_fn(300, 300, |x, y| {
            let inside = (140..160).contains(&x) && (140..160).contains(&y);
            image::Rgb(if inside {
                [90, (x % 7) as u8 * 20, 50]
            } else {
                [0, 0, 0]
            })
        });
        let e = prepare_image(&black, PhotoMeta::default(), &[], 64, &opts)
            .err()
            .expect("refused");
        assert!(e.to_string().contains("mostly no-data"), "{e}");
    }

    /// Without the refinement photo the squares are the same and the photo is empty.
    #[test]
    fn refinement_photo_is_left_out_on_request() {
        let img = RgbImage::from_fn(2400, 1800, |x, y| {
            image::Rgb([(x % 251) as u8, (y % 241) as u8, 9])
        });
        let with = prepare_image(
            &img,
            PhotoMeta::default(),
            &[],
            64,
            &QueryOptions::default(),
        )
        .unwrap();
        let opts = QueryOptions {
            refinement_photo: false,
            ..Default::default()
        };
        let without = prepare_image(&img, PhotoMeta::default(), &[], 64, &opts).unwrap();
        assert_eq!(
            (with.photo.width(), with.photo.height()),
            (PHOTO_MAX_PX, 1200)
        );
        assert_eq!((without.photo.width(), without.photo.height()), (0, 0));
        assert_eq!(with.variants.len(), without.variants.len());
        for (a, b) in with.variants.iter().zip(&without.variants) {
            assert_eq!(a.image, b.image);
        }
    }

    /// Block means, rounded, with the partial last row and column averaging what they have.
    #[test]
    fn box_reduce_averages_blocks() {
        let img = RgbImage::from_fn(5, 3, |x, y| {
            image::Rgb([(10 * x + y) as u8, 7, (x * y) as u8])
        });
        let r = box_reduce(&img, 2);
        assert_eq!((r.width(), r.height()), (3, 2));
        // Block (0,0): x 0-1, y 0-1 -> red 0, 1, 10, 11: mean 5.5 -> 6.
        assert_eq!(r.get_pixel(0, 0).0, [6, 7, 0]);
        // Block (2,0): x 4, y 0-1 -> red 40, 41 -> 41 (40.5 rounded up); blue 0, 4 -> 2.
        assert_eq!(r.get_pixel(2, 0).0, [41, 7, 2]);
        // Block (2,1): x 4, y 2 -> the pixel itself.
        assert_eq!(r.get_pixel(2, 1).0, [42, 7, 8]);
        // Block (1,1): x 2-3, y 2 -> red 22, 32 -> 27; blue 4, 6 -> 5.
        assert_eq!(r.get_pixel(1, 1).0, [27, 7, 5]);
    }

    /// A photo many times finer than the square is averaged in blocks before the warp;
    /// the square shows the same ground as a warp of the whole photo (a misplaced origin
    /// or pixel step would move the bands by many pixels).
    #[test]
    fn reduced_photo_warps_to_the_same_square() {
        let img = RgbImage::from_fn(900, 700, |x, y| {
            let band = if y < 90 || x < 60 { 255 } else { 0 };
            image::Rgb([band, (x / 4) as u8, (y / 3) as u8])
        });
        for heading in [0.0, 30.0, 90.0] {
            let opts = QueryOptions {
                heading_deg: Some(heading),
                ..Default::default()
            };
            let p = prepare_image(&img, PhotoMeta::default(), &[], 100, &opts).unwrap();
            let direct = {
                let (s, c) = f64::to_radians(heading).sin_cos();
                let side = 700.0 / (c.abs() + s.abs());
                let (a, b, d, e) = (c, -s, -s, -c);
                let x0 = -(a * 450.0 + d * 350.0);
                let y0 = -(b * 450.0 + e * 350.0);
                let h = side / 2.0;
                mosaic::warp_affine(&img, [x0, a, d, y0, b, e], [-h, -h, h, h], 100).unwrap()
            };
            let got = p.variants[0].image.as_raw();
            let diff: f64 = got
                .iter()
                .zip(&direct.rgb)
                .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs())
                .sum::<f64>()
                / got.len() as f64;
            assert!(diff < 4.0, "heading {heading}: mean difference {diff:.2}");
        }
    }

    /// A photo whose top edge faces east (heading 90): its top row must end up on the
    /// right-hand (east) side of the north-up square.
    #[test]
    fn rotation_puts_the_top_edge_where_the_heading_points() {
        // Dark and light with a little texture: neither is no-data.
        let img = RgbImage::from_fn(200, 200, |x, y| {
            let n = ((x * 7 + y * 13) % 11) as u8;
            image::Rgb(if y < 20 { [215 + n; 3] } else { [40 + n; 3] })
        });
        let opts = QueryOptions {
            heading_deg: Some(90.0),
            ..Default::default()
        };
        let p = prepare_image(&img, PhotoMeta::default(), &[], 100, &opts).unwrap();
        assert_eq!(p.variants.len(), 1);
        let v = &p.variants[0].image;
        let mean = |x0: u32, x1: u32, y0: u32, y1: u32| {
            let mut s = 0u64;
            let mut n = 0u64;
            for x in x0..x1 {
                for y in y0..y1 {
                    s += v.get_pixel(x, y).0[0] as u64;
                    n += 1;
                }
            }
            s as f64 / n as f64
        };
        assert!(mean(92, 100, 10, 90) > 190.0, "east edge light");
        assert!(mean(0, 8, 10, 90) < 70.0, "west edge dark");
        assert!(mean(10, 90, 0, 8) < 70.0, "north edge dark");
    }

    #[test]
    fn footprint_picks_the_widest_scale_that_fits() {
        // 1000 x 562 px at 40 m with a 81.7 deg field of view: 69.2 m x 38.9 m.
        let img = RgbImage::from_fn(1000, 562, |x, y| {
            image::Rgb([90 + ((x * 7 + y * 13) % 11) as u8, 120, 60])
        });
        let meta = PhotoMeta {
            relative_altitude_m: Some(40.0),
            focal_35mm: Some(20.0),
            yaw_deg: Some(0.0),
            orientation: 1,
            ..Default::default()
        };
        let scales = [
            GalleryScale {
                scale: 0.75,
                width_m: 19.6,
            },
            GalleryScale {
                scale: 1.0,
                width_m: 26.1,
            },
            GalleryScale {
                scale: 1.25,
                width_m: 32.7,
            },
        ];
        let one = QueryOptions::default();
        let p = prepare_image(&img, meta.clone(), &scales, 64, &one).unwrap();
        let gsd = p.gsd_m.unwrap();
        assert!((gsd * 1000.0 - 69.24).abs() < 0.1, "{}", gsd * 1000.0);
        assert_eq!(p.variants[0].scale, Some(1.25));
        assert_eq!(p.variants.len(), 1);
        // At 45 degrees the inscribed square is 38.9/sqrt(2) = 27.5 m: scale 1 (26.1 m).
        let m45 = PhotoMeta {
            yaw_deg: Some(45.0),
            ..meta
        };
        let p = prepare_image(&img, m45, &scales, 64, &one).unwrap();
        assert_eq!(p.variants[0].scale, Some(1.0));
        assert_eq!(p.variants[0].ground_m, Some(26.1));
        // No heading: four rotations.
        let none = PhotoMeta::default();
        let p = prepare_image(&img, none, &scales, 64, &QueryOptions::default()).unwrap();
        assert_eq!(p.variants.len(), 4);
        assert!(p.variants.iter().all(|v| v.scale.is_none()));
    }
}
