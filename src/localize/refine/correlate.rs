//! Dense matching by orientation correlation, for a guided window where SIFT finds too few
//! pairs: across seasons and sensors the brightness of roofs, fields and roads changes
//! (often inverting), their edges stay. Each image becomes a field of unit vectors along its
//! gradients' doubled angle (`e^{2 i theta}`: the edge's orientation, blind to which side is
//! brighter), zero where the gradient is weaker than the image's median or the pixel is
//! no-data (Fitch, Kadyrov, Christmas and Kittler's orientation correlation, with the
//! contrast-blind angle). The photo is warped into the window by the guide (its look turned
//! to nadir, its heading and footprint scale), cut into blocks, and each block's field is
//! correlated with the window's over the guide's radius: the peak (to a sub-pixel by a
//! parabola) pairs the block's centre with a window point. Those pairs go to the RANSAC fit
//! of guided SIFT pairs and an a contrario test; a second round from the first fit, over a
//! small radius, sharpens it. Blocks whose edges share one orientation are left out (the
//! aperture problem: their peak slides along the edge).

use image::GrayImage;
use opencv::core::{self, Mat, Point, Point2f, Rect, Vec2f, Vector};
use opencv::prelude::*;

use super::cv;
use crate::error::Result;
use crate::localize::look::{self, Homography};

/// Blocks across the photo's long side.
const BLOCKS_ACROSS: f64 = 7.0;
/// A block's side, window pixels, at least and at most.
const BLOCK_PX: (i32, i32) = (16, 48);
/// A block is correlated when this share of it is the photo's data, and this share of it
/// holds an edge (a gradient above the median).
const BLOCK_DATA: f64 = 0.6;
const BLOCK_EDGES: f64 = 0.1;
/// A block is left out when its edges share one orientation this much: the length of the
/// mean of its doubled-angle vectors (1: all parallel, 0: no orientation prevails).
const MAX_COHERENCE: f64 = 0.5;
/// The search radius of the first round, window pixels, at least and at most.
const RADIUS_PX: (f64, f64) = (4.0, 40.0);
/// Scales of the told footprint the first round tries (a footprint from a barometric
/// altitude is off by 10-20%).
pub(super) const FOOTPRINT_SCALES: [f64; 5] = [0.87, 0.93, 1.0, 1.07, 1.15];
/// The second round's radius, window pixels.
pub(super) const SHARPEN_PX: f64 = 6.0;
/// Pre-smoothing of both images before their gradients (sigma, pixels).
const SMOOTH_SIGMA: f64 = 1.0;
/// Pixels of the warped photo's data edge left out (its border is an edge of no image).
const EDGE_MARGIN_PX: u32 = 3;

/// A window's orientation field (CV_32FC2).
pub(super) struct WindowField {
    field: Mat,
    w: i32,
    h: i32,
}

impl WindowField {
    pub(super) fn new(gray: &GrayImage, mask: &GrayImage) -> Result<WindowField> {
        let m = crate::localize::nodata::shrink_to(mask, mask.width(), mask.height(), 1);
        Ok(WindowField {
            field: field(gray, &m)?,
            w: gray.width() as i32,
            h: gray.height() as i32,
        })
    }
}

/// Block pairs of the photo in the window: photo points (the photo's fit coordinates: turned
/// to nadir where it is) and window points.
pub(super) struct Pairs {
    pub(super) src: Vector<Point2f>,
    pub(super) dst: Vector<Point2f>,
    /// The radius searched, window pixels.
    pub(super) radius_px: f64,
}

impl Pairs {
    /// The probability that a wrong pair's peak, anywhere in its searched square, lands
    /// within `t` pixels of a predicted point.
    pub(super) fn chance(&self, t: f64) -> f64 {
        let side = 2.0 * self.radius_px + 1.0;
        (std::f64::consts::PI * t * t / (side * side)).min(1.0)
    }
}

/// The photo (grey, its data mask) matched block by block against `win`, placed by `place`
/// (photo fit coordinates to window pixels, 3x3 row-major) after `derotate` (scaled photo
/// pixels to fit coordinates) within `radius_px` of where `place` puts each block.
pub(super) fn pairs(
    photo: &GrayImage,
    mask: Option<&GrayImage>,
    derotate: Option<&Homography>,
    place: &Homography,
    win: &WindowField,
    radius_px: f64,
) -> Result<Pairs> {
    let r = radius_px.clamp(RADIUS_PX.0, RADIUS_PX.1).round() as i32;
    let m = match derotate {
        Some(d) => mul(place, d),
        None => *place,
    };
    let (mut src, mut dst) = (Vector::new(), Vector::new());
    let (warped, valid) = warp(photo, mask, &m, win.w, win.h)?;
    // A singular placement, or a photo placed outside the window: no pairs.
    let placed = super::plane_pose::inverse(place).zip(data_box(&valid));
    let Some((inv, (x0, y0, x1, y1))) = placed else {
        return Ok(Pairs {
            src,
            dst,
            radius_px: f64::from(r),
        });
    };
    let tf = field(&warped, &valid)?;
    let long = f64::from((x1 - x0).max(y1 - y0));
    let b = ((long / BLOCKS_ACROSS).floor() as i32).clamp(BLOCK_PX.0, BLOCK_PX.1);
    let mut by = y0;
    while by + b <= y1 {
        let mut bx = x0;
        while bx + b <= x1 {
            if let Some((dx, dy)) = block_peak(&tf, &valid, win, bx, by, b, r)? {
                let (cx, cy) = (
                    f64::from(bx) + f64::from(b) / 2.0,
                    f64::from(by) + f64::from(b) / 2.0,
                );
                if let Some((sx, sy)) = look::apply(&inv, cx, cy) {
                    src.push(Point2f::new(sx as f32, sy as f32));
                    dst.push(Point2f::new((cx + dx) as f32, (cy + dy) as f32));
                }
            }
            bx += b;
        }
        by += b;
    }
    Ok(Pairs {
        src,
        dst,
        radius_px: f64::from(r),
    })
}

/// The shift (window pixels) at which block (`bx`, `by`, side `b`) of the photo's field
/// `tf` correlates best with the window's within `r`; None for a block short of data or
/// edges, too near the window's border, or whose peak lies on the search's rim (the true
/// one may be beyond it).
fn block_peak(
    tf: &Mat,
    valid: &GrayImage,
    win: &WindowField,
    bx: i32,
    by: i32,
    b: i32,
    r: i32,
) -> Result<Option<(f64, f64)>> {
    if bx - r < 0 || by - r < 0 || bx + b + r > win.w || by + b + r > win.h {
        return Ok(None);
    }
    let (mut data, mut edges, mut sum) = (0usize, 0usize, (0f64, 0f64));
    for y in by..by + b {
        for x in bx..bx + b {
            if valid.get_pixel(x as u32, y as u32).0[0] > 0 {
                data += 1;
                let v = tf.at_2d::<Vec2f>(y, x).map_err(cv)?;
                edges += usize::from(v[0] != 0.0 || v[1] != 0.0);
                sum = (sum.0 + f64::from(v[0]), sum.1 + f64::from(v[1]));
            }
        }
    }
    let area = f64::from(b * b);
    if (data as f64) < BLOCK_DATA * area || (edges as f64) < BLOCK_EDGES * area {
        return Ok(None);
    }
    // Edges of one orientation (a road's) fix the block only across them: its peak slides
    // along them, and lands near any prediction on that line far more often than chance.
    if sum.0.hypot(sum.1) > MAX_COHERENCE * edges as f64 {
        return Ok(None);
    }
    let templ = Mat::roi(tf, Rect::new(bx, by, b, b)).map_err(cv)?;
    let search =
        Mat::roi(&win.field, Rect::new(bx - r, by - r, b + 2 * r, b + 2 * r)).map_err(cv)?;
    let mut res = Mat::default();
    opencv::imgproc::match_template(
        &search,
        &templ,
        &mut res,
        opencv::imgproc::TM_CCORR,
        &core::no_array(),
    )
    .map_err(cv)?;
    let (mut best, mut at) = (0.0, Point::default());
    core::min_max_loc(
        &res,
        None,
        Some(&mut best),
        None,
        Some(&mut at),
        &core::no_array(),
    )
    .map_err(cv)?;
    let n = 2 * r;
    if best <= 0.0 || at.x <= 0 || at.y <= 0 || at.x >= n || at.y >= n {
        return Ok(None);
    }
    let v = |x: i32, y: i32| -> Result<f64> { Ok(f64::from(*res.at_2d::<f32>(y, x).map_err(cv)?)) };
    let c = v(at.x, at.y)?;
    let sub = |a: f64, z: f64| {
        let d = a - 2.0 * c + z;
        if d < 0.0 {
            (0.5 * (a - z) / d).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let dx = sub(v(at.x - 1, at.y)?, v(at.x + 1, at.y)?);
    let dy = sub(v(at.x, at.y - 1)?, v(at.x, at.y + 1)?);
    Ok(Some((f64::from(at.x - r) + dx, f64::from(at.y - r) + dy)))
}

/// The orientation field of `gray` (CV_32FC2): `(cos 2 theta, sin 2 theta)` of the smoothed
/// gradient where it is at least the median of the gradients in `mask` (255), else 0.
fn field(gray: &GrayImage, mask: &GrayImage) -> Result<Mat> {
    let (w, h) = (gray.width() as i32, gray.height() as i32);
    let src = super::features::gray_mat(gray)?;
    let mut f = Mat::default();
    src.convert_to(&mut f, core::CV_32F, 1.0, 0.0).map_err(cv)?;
    let mut s = Mat::default();
    opencv::imgproc::gaussian_blur(
        &f,
        &mut s,
        core::Size::new(0, 0),
        SMOOTH_SIGMA,
        SMOOTH_SIGMA,
        core::BORDER_REFLECT,
    )
    .map_err(cv)?;
    let (mut gx, mut gy) = (Mat::default(), Mat::default());
    for (out, dx, dy) in [(&mut gx, 1, 0), (&mut gy, 0, 1)] {
        opencv::imgproc::sobel(
            &s,
            out,
            core::CV_32F,
            dx,
            dy,
            3,
            1.0,
            0.0,
            core::BORDER_REFLECT,
        )
        .map_err(cv)?;
    }
    let (gx, gy) = (
        gx.data_typed::<f32>().map_err(cv)?,
        gy.data_typed::<f32>().map_err(cv)?,
    );
    let m = mask.as_raw();
    let mag: Vec<f32> = gx.iter().zip(gy).map(|(a, b)| a * a + b * b).collect();
    let mut inside: Vec<f32> = mag
        .iter()
        .zip(m)
        .filter(|(_, &v)| v > 0)
        .map(|(&g, _)| g)
        .collect();
    let floor = if inside.is_empty() {
        f32::INFINITY
    } else {
        let k = inside.len() / 2;
        *inside.select_nth_unstable_by(k, f32::total_cmp).1
    };
    let v: Vec<Vec2f> = (0..mag.len())
        .map(|i| {
            let g = mag[i];
            if m[i] == 0 || g < floor || g <= 0.0 {
                return Vec2f::from([0.0, 0.0]);
            }
            let (a, b) = (gx[i], gy[i]);
            Vec2f::from([(a * a - b * b) / g, 2.0 * a * b / g])
        })
        .collect();
    let out = Mat::new_rows_cols_with_data(h, w, &v).map_err(cv)?;
    out.try_clone().map_err(cv)
}

/// The photo warped by `m` into a `w` x `h` canvas, with its data mask there (the photo's
/// own mask, or all of it), shrunk by [`EDGE_MARGIN_PX`].
fn warp(
    photo: &GrayImage,
    mask: Option<&GrayImage>,
    m: &Homography,
    w: i32,
    h: i32,
) -> Result<(GrayImage, GrayImage)> {
    let hm = Mat::from_slice_2d(&[[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]])
        .map_err(cv)?;
    let full;
    let mask = match mask {
        Some(k) => k,
        None => {
            full = GrayImage::from_pixel(photo.width(), photo.height(), image::Luma([255]));
            &full
        }
    };
    let mut out = Vec::new();
    for (img, interp) in [
        (photo, opencv::imgproc::INTER_LINEAR),
        (mask, opencv::imgproc::INTER_NEAREST),
    ] {
        let src = super::features::gray_mat(img)?;
        let mut dst = Mat::default();
        opencv::imgproc::warp_perspective(
            &src,
            &mut dst,
            &hm,
            core::Size::new(w, h),
            interp,
            core::BORDER_CONSTANT,
            core::Scalar::all(0.0),
        )
        .map_err(cv)?;
        let bytes = dst.data_bytes().map_err(cv)?.to_vec();
        out.push(GrayImage::from_raw(w as u32, h as u32, bytes).expect("warped size"));
    }
    let valid = crate::localize::nodata::shrink_to(&out[1], w as u32, h as u32, EDGE_MARGIN_PX);
    let gray = out.swap_remove(0);
    Ok((gray, valid))
}

/// The bounding box (x0, y0, x1, y1; x1 and y1 exclusive) of a mask's data; None when empty.
fn data_box(valid: &GrayImage) -> Option<(i32, i32, i32, i32)> {
    let mut b: Option<(u32, u32, u32, u32)> = None;
    for (x, y, p) in valid.enumerate_pixels() {
        if p.0[0] > 0 {
            b = Some(match b {
                None => (x, y, x + 1, y + 1),
                Some((a, c, d, e)) => (a.min(x), c.min(y), d.max(x + 1), e.max(y + 1)),
            });
        }
    }
    b.map(|(a, c, d, e)| (a as i32, c as i32, d as i32, e as i32))
}

/// `a * b` (3x3, row-major).
pub(super) fn mul(a: &Homography, b: &Homography) -> Homography {
    let mut o = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] = (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum();
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A textured scene: rectangles of random grey levels (edges in every orientation).
    fn scene(w: u32, h: u32, seed: u64) -> GrayImage {
        let mut img = GrayImage::from_pixel(w, h, image::Luma([128]));
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u32
        };
        for _ in 0..400 {
            let (x, y) = (next() % w, next() % h);
            let (rw, rh) = (4 + next() % 30, 4 + next() % 30);
            let v = (next() % 256) as u8;
            for j in y..(y + rh).min(h) {
                for i in x..(x + rw).min(w) {
                    img.put_pixel(i, j, image::Luma([v]));
                }
            }
        }
        img
    }

    #[test]
    fn blocks_find_a_shifted_and_inverted_photo_to_a_quarter_pixel() {
        // The window is the scene; the photo is its inverted-brightness crop at (60, 50)
        // (a season that turns bright into dark), placed by a guide 5 px off.
        let sceneimg = scene(300, 300, 7);
        let photo = GrayImage::from_fn(160, 160, |x, y| {
            image::Luma([255 - sceneimg.get_pixel(x + 60, y + 50).0[0]])
        });
        let mask = GrayImage::from_pixel(300, 300, image::Luma([255]));
        let win = WindowField::new(&sceneimg, &mask).unwrap();
        let guide = [1.0, 0.0, 65.0, 0.0, 1.0, 47.0, 0.0, 0.0, 1.0];
        let p = pairs(&photo, None, None, &guide, &win, 12.0).unwrap();
        assert!(p.src.len() >= 30, "{} pairs", p.src.len());
        let mut good = 0;
        for (s, d) in p.src.iter().zip(p.dst.iter()) {
            let (ex, ey) = (f64::from(s.x) + 60.0, f64::from(s.y) + 50.0);
            let e = (f64::from(d.x) - ex).hypot(f64::from(d.y) - ey);
            good += usize::from(e < 0.25);
        }
        assert!(
            good * 10 >= p.src.len() * 9,
            "{good} of {} within 0.25 px",
            p.src.len()
        );
    }

    #[test]
    fn an_unrelated_window_gives_pairs_no_shift_explains() {
        let photo = scene(160, 160, 11);
        let other = scene(300, 300, 12);
        let mask = GrayImage::from_pixel(300, 300, image::Luma([255]));
        let win = WindowField::new(&other, &mask).unwrap();
        let guide = [1.0, 0.0, 70.0, 0.0, 1.0, 70.0, 0.0, 0.0, 1.0];
        let p = pairs(&photo, None, None, &guide, &win, 12.0).unwrap();
        // The most pairs that agree on one shift (within the RANSAC threshold of it): far
        // fewer than the a contrario test of the fit asks (its number of false alarms >= 1).
        let t = super::super::fit::RANSAC_PX as f32;
        let shifts: Vec<(f32, f32)> = p
            .src
            .iter()
            .zip(p.dst.iter())
            .map(|(s, d)| (d.x - s.x, d.y - s.y))
            .collect();
        let most = shifts
            .iter()
            .map(|a| {
                shifts
                    .iter()
                    .filter(|b| (a.0 - b.0).hypot(a.1 - b.1) < t)
                    .count()
            })
            .max()
            .unwrap_or(0);
        let m = shifts.len();
        let chance = p.chance(f64::from(t));
        let log_nfa = crate::localize::verify::log_nfa(m * (m - 1) / 2, m, most, chance);
        assert!(
            m >= 10 && log_nfa >= 0.0,
            "{most} of {m} pairs agree: log NFA {log_nfa:.1}"
        );
    }

    #[test]
    fn a_product_with_the_inverse_is_the_identity() {
        let a = [1.1, 0.2, 3.0, -0.1, 0.9, 4.0, 0.001, 0.0005, 1.0];
        let p = mul(&a, &super::super::plane_pose::inverse(&a).unwrap());
        for (i, v) in p.iter().enumerate() {
            let want = if i % 4 == 0 { 1.0 } else { 0.0 };
            assert!((v - want).abs() < 1e-12, "{p:?}");
        }
    }
}
