//! A camera's lean, unknown within `--max-tilt-deg` or left by a told look's error: its
//! pose over the ground from blocks of orientation correlation ([`correlate`]), each round
//! placed by the pose the round before found.
//!
//! A lean `e` moves the nadir `h tan e` from the photo's centre (105 m at 600 m and 10
//! degrees) and bends the matches away from a similarity by about `e x^2 / f` at `x` pixels
//! from the centre. Cross-season SIFT holds a few dozen inliers, most near the centre, where
//! the bend is least: a pose fitted to them tells the lean to a few degrees at best. Blocks
//! tile the whole photo instead. The first round places them by the similarity and searches
//! each over the bend a lean of the tilt searched gives at the photo's edge; RANSAC PnP fits
//! the camera's pose to the block pairs; the next rounds place the blocks by that pose over
//! smaller radii (what is left of the bend) and refit. The pose of the last round is taken
//! when its inliers are beyond chance (an a contrario test, as for a similarity of blocks)
//! and its tilt within the one searched; its position and sigma are the maximum a
//! posteriori pose's on those inliers ([`super::attitude::map_pose`]), the lean's prior a
//! disc of the tilt searched (or the told look's error).

use super::correlate::{self, WindowField};
use super::fit::{fit_pose, Fit, RANSAC_PX};
use super::plane_pose::plane_pose;
use crate::error::Result;
use crate::localize::look::Homography;
use image::GrayImage;
use opencv::core::{Point2f, Vector};

/// Pairs of another matcher (photo fit coordinates, window pixels).
pub(super) type Matches<'a> = (&'a Vector<Point2f>, &'a Vector<Point2f>);

/// The radii of the rounds after the first, window pixels: each placed by the pose of the
/// round before.
const ROUNDS_PX: [f64; 2] = [12.0, correlate::SHARPEN_PX];
/// The first round's radius, window pixels, at most (the correlation's own bound).
const FIRST_MAX_PX: f64 = 40.0;
/// Fewest inlier blocks of a pose: six parameters, and residuals to judge them by.
const MIN_BLOCKS: usize = 10;

/// The photo's side of the search: its grey image and data mask, its turn to the fit's
/// coordinates (when it has one), its focal length and principal point (pixels).
pub(super) struct Camera<'a> {
    pub(super) gray: &'a GrayImage,
    pub(super) mask: Option<&'a GrayImage>,
    pub(super) derotate: Option<&'a Homography>,
    pub(super) f: f64,
    pub(super) c: (f64, f64),
}

/// What is known of the camera's lean before the fit (in the fit's coordinates: what is
/// left of it once a told look turned the photo).
#[derive(Debug, Clone, Copy)]
pub(super) struct Lean {
    /// The largest lean searched, degrees: the first round's radius and the largest tilt
    /// a pose is taken at.
    pub(super) max_deg: f64,
    /// The tangent of the lean's 1-sigma per axis: the prior of the pose's fit.
    pub(super) prior: f64,
    /// Whether the lean is a told look's error (the fit says what it corrected).
    pub(super) told: bool,
}

impl Lean {
    /// A camera whose attitude is unknown within `max_tilt_deg`: a lean anywhere in that
    /// disc (a prior of half of it).
    pub(super) fn unknown(max_tilt_deg: f64) -> Lean {
        Lean {
            max_deg: max_tilt_deg,
            prior: (max_tilt_deg / 2.0).to_radians().tan(),
            told: false,
        }
    }

    /// A photo turned to nadir by a told look whose error is `t` (tangent of its 1-sigma):
    /// a lean within 3 sigmas.
    pub(super) fn told(t: f64) -> Lean {
        Lean {
            max_deg: 3.0 * t.atan().to_degrees(),
            prior: t,
            told: true,
        }
    }
}

/// The camera's pose over the window `field` from the similarity `sim` (photo fit
/// coordinates to window pixels), within `lean`'s largest of the vertical: a homography fit
/// with its posterior sigma, fitted to the blocks and to the pairs of `src -> dst` (the
/// SIFT pairs the similarity was fitted to) that the blocks' pose explains; None where the
/// blocks do not hold a pose beyond chance.
pub(super) fn pose(
    cam: &Camera,
    field: &WindowField,
    sim: &Fit,
    lean: Lean,
    (src, dst): Matches,
) -> Result<Option<Fit>> {
    let scale = sim.scale.max(1e-9);
    let mut place = sim.h;
    let mut last = None;
    for r in std::iter::once(first_radius(cam, scale, lean.max_deg)).chain(ROUNDS_PX) {
        let pr = correlate::pairs(cam.gray, cam.mask, cam.derotate, &place, field, r)?;
        if pr.src.len() < MIN_BLOCKS {
            return Ok(None);
        }
        let Some(p) = fit_pose(&pr.src, &pr.dst, cam.f, cam.c, RANSAC_PX / scale)? else {
            return Ok(None);
        };
        place = p.h;
        last = Some((pr, p));
    }
    let Some((pr, p)) = last else {
        return Ok(None);
    };
    let tilt_ok = plane_pose(&p.h, cam.f, cam.c).is_some_and(|t| t.tilt_deg <= lean.max_deg);
    if !tilt_ok || !beyond_chance(&pr, p.inliers) {
        return Ok(None);
    }
    // The other matcher's pairs the pose explains join its fit: another, independent
    // measurement of the same bend.
    let (mut all_src, mut all_dst) = (pr.src, pr.dst);
    all_src.extend(src.iter());
    all_dst.extend(dst.iter());
    let inl = inliers(&all_src, &all_dst, &p);
    let map = super::attitude::map_pose((cam.f, cam.c), &all_src, &all_dst, &inl, sim, lean.prior)?;
    // The posterior's pose must agree with the one whose inliers it was fitted on (a
    // Gauss-Newton that wandered off does not).
    Ok(map
        .filter(|m| m.rms_px <= p.rms_px + RANSAC_PX / 2.0)
        .map(|mut m| {
            if !lean.told {
                m.look_correction_deg = None;
            }
            m
        }))
}

/// The bend a lean of `max_tilt_deg` gives at the photo's edge (half its long side from the
/// centre), window pixels at `scale`, within the rounds' radii.
fn first_radius(cam: &Camera, scale: f64, max_tilt_deg: f64) -> f64 {
    let half = f64::from(cam.gray.width().max(cam.gray.height())) / 2.0;
    let bend = max_tilt_deg.to_radians().tan() * half * half / cam.f * scale;
    bend.clamp(ROUNDS_PX[0], FIRST_MAX_PX)
}

/// Whether `k` inliers of the block pairs `pr` are beyond chance: a wrong block's peak
/// lands within the RANSAC threshold of a prediction with probability `pr.chance`, and the
/// number of false alarms over the three-pair samples (the pose's minimal sample) stays
/// below 1.
fn beyond_chance(pr: &correlate::Pairs, k: usize) -> bool {
    let m = pr.src.len();
    let samples = m * m.saturating_sub(1) * m.saturating_sub(2) / 6;
    let p = pr.chance(RANSAC_PX);
    k >= MIN_BLOCKS && crate::localize::verify::log_nfa_of(3, samples, m, k, p) < 0.0
}

/// The pairs within the RANSAC threshold of the pose `p`.
fn inliers(src: &Vector<Point2f>, dst: &Vector<Point2f>, p: &Fit) -> Vec<usize> {
    src.iter()
        .zip(dst.iter())
        .enumerate()
        .filter(|(_, (s, d))| {
            let (u, v) = p.map(f64::from(s.x), f64::from(s.y));
            (u - f64::from(d.x)).hypot(v - f64::from(d.y)) <= RANSAC_PX
        })
        .map(|(i, _)| i)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::look::{self, Look};

    /// A textured ground: rectangles of random grey levels (edges in every orientation).
    fn ground(w: u32, h: u32, seed: u64) -> GrayImage {
        let mut img = GrayImage::from_pixel(w, h, image::Luma([128]));
        let mut r = crate::testutil::XorShift(seed);
        for _ in 0..900 {
            let (x, y) = (
                (r.unit() * f64::from(w)) as u32,
                (r.unit() * f64::from(h)) as u32,
            );
            let (rw, rh) = (4 + (r.unit() * 30.0) as u32, 4 + (r.unit() * 30.0) as u32);
            let v = (r.unit() * 255.0) as u8;
            for j in y..(y + rh).min(h) {
                for i in x..(x + rw).min(w) {
                    img.put_pixel(i, j, image::Luma([v]));
                }
            }
        }
        img
    }

    /// A camera of focal length `f` leaning `lean` over the window pixel (300, 300), its
    /// height `f` window pixels (1 window pixel per nadir photo pixel): its photo, inverted
    /// in brightness (another season), and the homography from photo to window.
    fn shot(win: &GrayImage, lean: Look, f: f64) -> (GrayImage, Homography) {
        let c = (128.0, 128.0);
        let to_nadir = lean.derotation(f, c);
        let shift = [1.0, 0.0, 300.0 - c.0, 0.0, 1.0, 300.0 - c.1, 0.0, 0.0, 1.0];
        let h = correlate::mul(&shift, &to_nadir);
        let photo = GrayImage::from_fn(256, 256, |x, y| {
            let (u, v) = look::apply(&h, f64::from(x), f64::from(y)).unwrap();
            let p = win.get_pixel(u.round() as u32, v.round() as u32).0[0];
            image::Luma([255 - p])
        });
        (photo, h)
    }

    /// A similarity of scale 1 and no turn shifting the photo by `(tx, ty)`.
    fn shift(tx: f64, ty: f64) -> Fit {
        Fit {
            h: [1.0, 0.0, tx, 0.0, 1.0, ty, 0.0, 0.0, 1.0],
            inliers: 30,
            rms_px: 2.0,
            scale: 1.0,
            homography: false,
            attitude_spread_px: 0.0,
            sigma_px: None,
            look_correction_deg: None,
        }
    }

    /// [`pose`] of the 256 px `photo` (focal length 180 px) over `win`, from `sim`, the
    /// attitude unknown within 20 degrees.
    fn pose_over(photo: &GrayImage, win: &GrayImage, sim: &Fit) -> Option<Fit> {
        let mask = GrayImage::from_pixel(win.width(), win.height(), image::Luma([255]));
        let field = WindowField::new(win, &mask).unwrap();
        let cam = Camera {
            gray: photo,
            mask: None,
            derotate: None,
            f: 180.0,
            c: (128.0, 128.0),
        };
        let none = Vector::new();
        pose(&cam, &field, sim, Lean::unknown(20.0), (&none, &none)).unwrap()
    }

    /// A camera leaning 8 degrees, placed by the similarity of its photo's centre (its
    /// nadir then 25 px off): the blocks find its pose, its nadir within a pixel and a
    /// sigma that covers the error.
    #[test]
    fn blocks_find_the_pose_of_a_leaning_camera() {
        let win = ground(600, 600, 3);
        let lean = Look {
            forward_deg: 6.0,
            right_deg: -5.3,
        };
        let (photo, truth) = shot(&win, lean, 180.0);
        let (cu, cv) = look::apply(&truth, 128.0, 128.0).unwrap();
        assert!((cu - 300.0).hypot(cv - 300.0) > 20.0);
        let p = pose_over(&photo, &win, &shift(cu - 128.0, cv - 128.0)).expect("a pose");
        let got = plane_pose(&p.h, 180.0, (128.0, 128.0)).unwrap();
        let err = (got.nadir.0 - 300.0).hypot(got.nadir.1 - 300.0);
        assert!(err < 1.0, "nadir {:?}", got.nadir);
        let tilt_err = (got.tilt_deg - lean.tilt_deg()).abs();
        assert!(tilt_err < 0.3, "{}", got.tilt_deg);
        let sigma = p.sigma_px.unwrap();
        let covered = sigma < 2.0 && err < 3.0 * sigma.max(0.3);
        assert!(covered, "{err} px, sigma {sigma}");
    }

    /// An unrelated window holds no pose.
    #[test]
    fn an_unrelated_window_holds_no_pose() {
        let win = ground(600, 600, 3);
        let level = Look {
            forward_deg: 0.0,
            right_deg: 0.0,
        };
        let (photo, _) = shot(&win, level, 180.0);
        let other = ground(600, 600, 4);
        assert!(pose_over(&photo, &other, &shift(172.0, 172.0)).is_none());
    }
}
