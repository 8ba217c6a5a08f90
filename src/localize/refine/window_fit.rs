//! Matching the photo against one window, unguided or guided, and judging the fit.

use super::correlate::{self, WindowField};
use super::features::{detect, guided_pairs};
use super::fit::{fit, Fit, RANSAC_PX};
use super::plane_pose::{plane_pose, PlanePose};
use super::refiner::{PhotoSide, Refiner};
use super::window::{CachedWindow, Win};
use super::{FitModel, Guide, Matcher, RefineOptions, Refinement, Target};
use crate::error::Result;
use crate::geo;
use crate::localize::query::Prepared;
use opencv::core::{Point2f, Vector};
use std::f64::consts::SQRT_2;

/// A fit's scale may differ from the footprint's prediction by this factor.
const SCALE_TOLERANCE: f64 = 1.6;
/// Scales accepted when the footprint is unknown (window px per photo px).
const SCALE_RANGE_UNKNOWN: std::ops::RangeInclusive<f64> = 0.05..=20.0;

/// Uncertainty of a fit, 1-sigma per axis: `res * (SIGMA_FLOOR_PX + SIGMA_RMS_GAIN * rms /
/// sqrt(inliers))`: half a pixel of quantisation plus the residual's standard error, with a
/// gain for the residual's correlation across neighbouring matches.
const SIGMA_FLOOR_PX: f64 = 0.5;
pub(super) const SIGMA_RMS_GAIN: f64 = 2.0;

/// A fit below `min_inliers` with at least this many inliers places the photo well enough
/// to centre one more window on when no candidate's window gave a good fit (chance fits
/// have 6-8).
const RECENTRE_FLOOR: usize = 10;
/// The guide of that window: its radius in standard errors of the weak fit.
const RECENTRE_SIGMAS: f64 = 3.0;

/// A homography replaces a nadir photo's similarity when it has this many more inliers:
/// the larger of `TILT_GAIN_MIN` and `TILT_GAIN` of the similarity's.
const TILT_GAIN: f64 = 0.2;
const TILT_GAIN_MIN: usize = 6;
/// Largest tilt a camera pose is taken from (beyond, the photo centre's position stays).
const MAX_POSE_TILT_DEG: f64 = 70.0;

/// Fewest inlier blocks of an orientation-correlation fit (a similarity's residuals say
/// little with fewer).
const CORRELATION_MIN_INLIERS: usize = 8;

/// A guided fit's inliers must exceed the chance level by this many standard deviations.
const GUIDED_SIGMAS: f64 = 3.0;

impl Refiner {
    /// Matches the photo against the window at the back of the cache (the one just put
    /// there), guided where `guided` gives the guide and the photo's ground sample distance,
    /// first making the set of photo features this window matches with if it is the first.
    pub(super) fn match_window(
        &mut self,
        q: &mut PhotoSide,
        t: &Target,
        guided: Option<(Guide, f64)>,
        p: &Prepared,
        o: &RefineOptions,
    ) -> Result<WindowFit> {
        // Each set of photo features is made for the first window that matches with it: a
        // guided window decides alone, so a guided refinement never needs the sparse set.
        let contested = guided.is_some_and(|(g, _)| g.contested);
        if guided.is_some() && !contested && q.dense.is_none() {
            let d = detect(&mut self.sift_dense, &q.gray, q.mask.as_ref())?;
            q.dense = Some(q.derotated(d)?);
        }
        if guided.is_none() && q.features.is_none() {
            let f = self.features(&q.gray, q.mask.as_ref())?;
            q.features = Some(q.derotated(f)?);
        }
        let c = &self.cache.back().expect("just used").1;
        let Some((g, gsd)) = guided else {
            return self.verify(q, c, t, p, o);
        };
        if g.contested {
            return self.verify_correlated(q, c, gsd, t, p, o, g);
        }
        let sift = self.verify_guided(q, c, gsd, t, p, o, g)?;
        // Where guided SIFT pairs too little (another season or sensor), the window's edges
        // may still match the photo's.
        if sift.refinement.is_some() || c.image.is_none() {
            return Ok(sift);
        }
        let dense = self.verify_correlated(q, c, gsd, t, p, o, g)?;
        Ok(
            if dense.refinement.is_some() || dense.inliers > sift.inliers {
                dense
            } else {
                sift
            },
        )
    }

    /// Matches the photo against one window; the fit and its refinement when the fit is
    /// good enough (inliers, plausible scale), and the inlier count of any fit.
    pub(super) fn verify(
        &self,
        q: &PhotoSide,
        c: &CachedWindow,
        t: &Target,
        p: &Prepared,
        o: &RefineOptions,
    ) -> Result<WindowFit> {
        let (win, w) = (&c.win, &c.features);
        let qf = q.features.as_ref().expect("made before unguided matching");
        if qf.kp.len() < 2 || w.kp.len() < 2 {
            return Ok(WindowFit::none());
        }
        let (src, dst) = self.pairs(qf, w)?;
        if src.len() < RECENTRE_FLOOR.min(o.min_inliers).max(4) {
            return Ok(WindowFit::none());
        }
        let Some(fit) = fit(&src, &dst, q.nadir)? else {
            return Ok(WindowFit::none());
        };
        // The blocks' pose only for a fit that may be accepted (each window's field costs).
        let blocks = if fit.inliers >= o.min_inliers {
            blocks(q, c, true)?
        } else {
            None
        };
        let fit = perspective(q, &src, &dst, fit, blocks)?;
        let (lat, lon, _) = pose(q, win, &fit);
        let at = Some((lat, lon));
        if fit.inliers < o.min_inliers {
            // Where this fit puts the photo, if it is a plausible placement: a window centred
            // there may hold what this one cut off.
            let placement = (fit.inliers >= RECENTRE_FLOOR)
                .then(|| self.placement(q, win, &fit))
                .flatten();
            return Ok(WindowFit {
                inliers: fit.inliers,
                refinement: None,
                placement,
                at,
            });
        }
        let n = src.len();
        let (inliers, refinement) = self.accept(q, win, t, p, o, fit, n, false);
        Ok(WindowFit {
            inliers,
            refinement,
            placement: None,
            at,
        })
    }

    /// Where a weak fit puts the photo, when its scale is plausible and the photo's centre
    /// falls inside the window; with the footprint known, a guide for matching there: the
    /// fit's heading, and a radius of `RECENTRE_SIGMAS` of its standard error plus what its
    /// scale's departure from the footprint's moves the photo's corners (guided matching
    /// predicts at the footprint's scale).
    fn placement(&self, q: &PhotoSide, win: &Win, fit: &Fit) -> Option<Placement> {
        let (u, v) = fit.map(q.centre_fit.0, q.centre_fit.1);
        let inside =
            (0.0..f64::from(win.px.0)).contains(&u) && (0.0..f64::from(win.px.1)).contains(&v);
        if !inside || !plausible_scale(q, win, fit.scale) {
            return None;
        }
        // The window goes where the photo's centre lies (not a pose's nadir), so that it
        // holds all of the photo.
        let (lat, lon, heading_deg) = centre_pose(q, win, fit);
        let guide = q.gsd.map(|g| {
            let expected = g / q.f / win.res_m;
            let corner_m =
                f64::from(q.gray.width()).hypot(f64::from(q.gray.height())) / 2.0 * g / q.f;
            Guide {
                contested: false,
                heading_deg,
                radius_m: RECENTRE_SIGMAS * fit_sigma_m(win, fit)
                    + (fit.scale / expected - 1.0).abs() * corner_m,
            }
        });
        Some(Placement { lat, lon, guide })
    }

    /// The refinement a fit gives, when its scale is plausible (window px per small-photo
    /// px, as the footprint predicts when known) and it has enough inliers.
    #[allow(clippy::too_many_arguments)]
    fn accept(
        &self,
        q: &PhotoSide,
        win: &Win,
        t: &Target,
        p: &Prepared,
        o: &RefineOptions,
        fit: Fit,
        matches: usize,
        guided: bool,
    ) -> (usize, Option<Refinement>) {
        if fit.inliers < o.min_inliers || !plausible_scale(q, win, fit.scale) {
            return (fit.inliers, None);
        }
        let (lat, lon, heading_deg) = pose(q, win, &fit);
        let gsd = fit.scale * win.res_m * q.sx;
        let r = Refinement {
            lat,
            lon,
            heading_deg,
            sigma_m: pose_sigma_m(q, win, &fit),
            tile_id: t.id,
            inliers: fit.inliers,
            matches,
            rms_px: fit.rms_px,
            gsd_m: gsd / p.photo_scale,
            footprint_m: gsd * f64::from(p.photo.width()),
            model: if fit.homography {
                FitModel::Homography
            } else {
                FitModel::Similarity
            },
            res_m: win.res_m,
            guided,
            corners_out: corners_out(q, win, &fit),
            rival_inliers: 0,
            matcher: Matcher::Sift,
            contested: false,
            look_correction_deg: fit.look_correction_deg,
            tilt_deg: tilt_deg(q, &fit),
            centre: camera_pose(q, &fit).map(|_| {
                let (lat, lon, _) = centre_pose(q, win, &fit);
                (lat, lon)
            }),
        };
        (fit.inliers, Some(r))
    }

    /// Guided matching (Hartley and Zisserman's guided matching): each photo feature is
    /// paired with the best window feature within the guide's radius of where the guide puts
    /// it (ratio test among those), a RANSAC fit runs on the pairs, and it counts when its
    /// inliers are beyond chance: with `n` pairs a wrong one falls within the RANSAC
    /// threshold `t` of the fit with probability `p = (t / r)^2`, so the inliers must exceed
    /// `n p + 3 sqrt(n p (1 - p))`. The fit cannot move the position further than the
    /// guide's radius: it sharpens a verified position, it does not find one.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn verify_guided(
        &self,
        q: &PhotoSide,
        cw: &CachedWindow,
        gsd: f64,
        t: &Target,
        p: &Prepared,
        o: &RefineOptions,
        g: Guide,
    ) -> Result<WindowFit> {
        let (win, w) = (&cw.win, &cw.features);
        let dense = q.dense.as_ref().expect("made before guided matching");
        let scale = gsd / q.f / win.res_m;
        let (s, c) = g.heading_deg.to_radians().sin_cos();
        let (wc, hc) = (f64::from(win.px.0) / 2.0, f64::from(win.px.1) / 2.0);
        let predict = |x: f64, y: f64| {
            // The window is centred where the photo's centre is (a turned photo's nadir
            // lies elsewhere).
            let (dx, dy) = ((x - q.centre_fit.0) * scale, (y - q.centre_fit.1) * scale);
            (wc + c * dx - s * dy, hc + s * dx + c * dy)
        };
        let radius = g.radius_m / win.res_m;
        let (src, dst) = guided_pairs(dense, w, &predict, radius)?;
        if src.len() < o.min_inliers.max(4) {
            return Ok(WindowFit::none());
        }
        let Some(fit) = fit(&src, &dst, q.nadir)? else {
            return Ok(WindowFit::none());
        };
        let fit = perspective(q, &src, &dst, fit, blocks(q, cw, true)?)?;
        let (lat, lon, _) = pose(q, win, &fit);
        let at = Some((lat, lon));
        // A wrong pair lies within the RANSAC threshold of the fit by chance with
        // probability (t / r)^2: the fit must hold GUIDED_SIGMAS standard deviations more.
        let n = src.len() as f64;
        let chance = (RANSAC_PX / radius).powi(2).min(1.0);
        let needed = n * chance + GUIDED_SIGMAS * (n * chance * (1.0 - chance)).sqrt();
        if (fit.inliers as f64) < needed {
            return Ok(WindowFit {
                inliers: fit.inliers,
                refinement: None,
                placement: None,
                at,
            });
        }
        let (inliers, refinement) = self.accept(q, win, t, p, o, fit, src.len(), true);
        Ok(WindowFit {
            inliers,
            refinement,
            placement: None,
            at,
        })
    }
}

impl Refiner {
    /// Guided matching by orientation correlation ([`correlate`]): the photo placed as the
    /// guide says (at each of the footprint's scales), its blocks correlated with the window
    /// within the guide's radius, a RANSAC fit of the block pairs held to an a contrario test
    /// ([`beyond_chance`]), then sharpened by a second round placed by that fit over
    /// [`correlate::SHARPEN_PX`].
    #[allow(clippy::too_many_arguments)]
    pub(super) fn verify_correlated(
        &self,
        q: &PhotoSide,
        cw: &CachedWindow,
        gsd: f64,
        t: &Target,
        p: &Prepared,
        o: &RefineOptions,
        g: Guide,
    ) -> Result<WindowFit> {
        let Some(field) = cw.field()? else {
            return Ok(WindowFit::none());
        };
        let win = &cw.win;
        let Some((first, fit1)) = first_round(q, win, field, gsd, g)? else {
            return Ok(WindowFit::none());
        };
        let at = Some({
            let (lat, lon, _) = pose(q, win, &fit1.0);
            (lat, lon)
        });
        if !fit1.1 {
            return Ok(WindowFit {
                inliers: fit1.0.inliers,
                refinement: None,
                placement: None,
                at,
            });
        }
        let second = correlate::pairs(
            &q.gray,
            q.mask.as_ref(),
            q.derotate.as_ref(),
            &fit1.0.h,
            field,
            correlate::SHARPEN_PX,
        )?;
        let (fit, used) = match beyond_chance(&second, q.nadir, 1)? {
            Some((f, true)) => (f, &second),
            _ => (fit1.0, &first),
        };
        // A camera's lean, told or not: the pose the blocks show, as for SIFT pairs.
        let fit = perspective(q, &used.src, &used.dst, fit, blocks(q, cw, false)?)?;
        let n = used.src.len();
        // The blocks' own floor, not SIFT's (a photo holds a few dozen blocks).
        let blocks = RefineOptions {
            min_inliers: CORRELATION_MIN_INLIERS,
            ..o.clone()
        };
        let (inliers, mut refinement) = self.accept(q, win, t, p, &blocks, fit, n, true);
        if let Some(r) = refinement.as_mut() {
            r.matcher = Matcher::Correlation;
        }
        Ok(WindowFit {
            inliers,
            refinement,
            placement: None,
            at,
        })
    }
}

/// The first round of orientation correlation: the told footprint may be off (a barometric
/// altitude), so each of the scales it may be off by is tried and the one whose fit holds
/// the most inliers kept, with its pairs and whether it is beyond chance.
fn first_round(
    q: &PhotoSide,
    win: &Win,
    field: &WindowField,
    gsd: f64,
    g: Guide,
) -> Result<Option<(correlate::Pairs, (Fit, bool))>> {
    let mut first: Option<(correlate::Pairs, (Fit, bool))> = None;
    for f in correlate::FOOTPRINT_SCALES {
        let place = guide_placement(q, win, gsd * f, g);
        let pr = correlate::pairs(
            &q.gray,
            q.mask.as_ref(),
            q.derotate.as_ref(),
            &place,
            field,
            g.radius_m / win.res_m,
        )?;
        if let Some(fit) = beyond_chance(&pr, q.nadir, correlate::FOOTPRINT_SCALES.len())? {
            if first
                .as_ref()
                .is_none_or(|b| fit.0.inliers > b.1 .0.inliers)
            {
                first = Some((pr, fit));
            }
        }
    }
    Ok(first)
}

/// The RANSAC fit of block pairs and whether it is beyond chance: as for patch
/// verification ([`crate::localize::verify`]), a wrong pair lands within the RANSAC
/// threshold `t` of a prediction with probability `p = pi t^2 / (2 r + 1)^2` (its peak
/// anywhere in the searched square), and the number of false alarms over the two-pair
/// samples and the `tries` placements must stay below 1. None without a fit or with fewer
/// than [`CORRELATION_MIN_INLIERS`] pairs.
fn beyond_chance(
    pairs: &correlate::Pairs,
    nadir: bool,
    tries: usize,
) -> Result<Option<(Fit, bool)>> {
    let m = pairs.src.len();
    if m < CORRELATION_MIN_INLIERS {
        return Ok(None);
    }
    let Some(f) = fit(&pairs.src, &pairs.dst, nadir)? else {
        return Ok(None);
    };
    let samples = m * (m - 1) / 2 * tries;
    let p = pairs.chance(RANSAC_PX);
    let log_nfa = crate::localize::verify::log_nfa(samples, m, f.inliers, p);
    let ok = f.inliers >= CORRELATION_MIN_INLIERS && log_nfa < 0.0;
    Ok(Some((f, ok)))
}

/// The guide's placement of the photo in a window centred on it: photo fit coordinates to
/// window pixels (3x3), the photo's centre at the window's, its top edge towards the guide's
/// heading, at the footprint's scale.
fn guide_placement(
    q: &PhotoSide,
    win: &Win,
    gsd: f64,
    g: Guide,
) -> crate::localize::look::Homography {
    let scale = gsd / q.f / win.res_m;
    let (s, c) = g.heading_deg.to_radians().sin_cos();
    let (wc, hc) = (f64::from(win.px.0) / 2.0, f64::from(win.px.1) / 2.0);
    let (cx, cy) = q.centre_fit;
    let (a, b) = (c * scale, s * scale);
    [
        a,
        -b,
        wc - a * cx + b * cy,
        b,
        a,
        hc - b * cx - a * cy,
        0.0,
        0.0,
        1.0,
    ]
}

/// What matching the photo against one window found: the fit's inliers (0 without one),
/// its refinement when accepted, a placement for a re-centred window (weak fits), and where
/// the fit puts the photo.
pub(super) struct WindowFit {
    pub(super) inliers: usize,
    pub(super) refinement: Option<Refinement>,
    pub(super) placement: Option<Placement>,
    pub(super) at: Option<(f64, f64)>,
}

impl WindowFit {
    fn none() -> WindowFit {
        WindowFit {
            inliers: 0,
            refinement: None,
            placement: None,
            at: None,
        }
    }
}

/// Where a weak fit puts the photo, and how to match it there.
pub(super) struct Placement {
    pub(super) lat: f64,
    pub(super) lon: f64,
    pub(super) guide: Option<Guide>,
}

/// Where a fit puts the photo: the camera's nadir when the fit is a homography and the
/// intrinsics are known ([`plane_pose`]: where the aircraft is), else the photo centre's
/// latitude and longitude; and the heading of its up direction (degrees clockwise from
/// north).
fn pose(q: &PhotoSide, win: &Win, fit: &Fit) -> (f64, f64, f64) {
    place(q, win, fit, position_px(q, fit))
}

/// [`pose`] at the photo centre's ground point, whatever the fit.
fn centre_pose(q: &PhotoSide, win: &Win, fit: &Fit) -> (f64, f64, f64) {
    place(q, win, fit, fit.map(q.centre_fit.0, q.centre_fit.1))
}

/// The latitude and longitude of window pixel `at`, and the heading of the photo's up
/// direction under `fit`.
fn place(q: &PhotoSide, win: &Win, fit: &Fit, (u, v): (f64, f64)) -> (f64, f64, f64) {
    let (cx, cy) = q.centre;
    let (uc, vc) = fit.map(cx, cy);
    let (u_up, v_up) = fit.map(cx, cy - 10.0);
    let (mx, my) = (win.merc[0] + u * win.merc_px, win.merc[3] - v * win.merc_px);
    let (lat, lon) = geo::from_mercator(mx, my);
    let heading = crate::geo::wrap_deg((u_up - uc).atan2(-(v_up - vc)).to_degrees());
    (lat, lon, heading)
}

/// The camera's pose over the window from a homography fit, with the focal length known
/// and a tilt below [`MAX_POSE_TILT_DEG`].
fn camera_pose(q: &PhotoSide, fit: &Fit) -> Option<PlanePose> {
    if !fit.homography {
        return None;
    }
    plane_pose(&fit.h, q.focal_px?, q.centre).filter(|p| p.tilt_deg <= MAX_POSE_TILT_DEG)
}

/// The camera's tilt from the vertical, degrees, where the fit is its pose: that of the fit
/// after the told look's turn (the fit maps turned pixels), so the look and its correction.
fn tilt_deg(q: &PhotoSide, fit: &Fit) -> Option<f64> {
    camera_pose(q, fit)?;
    let h = match q.derotate.as_ref() {
        Some(d) => correlate::mul(&fit.h, d),
        None => fit.h,
    };
    plane_pose(&h, q.focal_px?, q.centre).map(|p| p.tilt_deg)
}

/// The window's blocks a camera's pose may be found by ([`super::tilt`]), and whether the
/// pairs the similarity was fitted to are SIFT's (they then join the pose's fit; block
/// pairs would count twice).
struct Blocks<'a> {
    field: &'a WindowField,
    sift: bool,
}

/// [`Blocks`] of the window where a camera's lean is to be fitted ([`lean`]) and its
/// intrinsics are known.
fn blocks<'a>(q: &PhotoSide, cw: &'a CachedWindow, sift: bool) -> Result<Option<Blocks<'a>>> {
    if lean(q).is_none() || q.focal_px.is_none() {
        return Ok(None);
    }
    Ok(cw.field()?.map(|field| Blocks { field, sift }))
}

/// What is known of the camera's lean where one is to be fitted: a told look's error, or
/// the tilt searched with the attitude unknown.
fn lean(q: &PhotoSide) -> Option<super::tilt::Lean> {
    match (q.look_sigma, q.tilt_search) {
        (Some(t), _) => Some(super::tilt::Lean::told(t)),
        (None, Some(max)) => Some(super::tilt::Lean::unknown(max)),
        (None, None) => None,
    }
}

/// A similarity fit of a photo turned to nadir by its told look gets the lean left in it
/// fitted, and one of a photo whose camera may lean unknown to it (`tilt_search`) gets the
/// camera's pose: first the pose the window's blocks of orientation correlation hold
/// ([`super::tilt`], with `blocks` and the intrinsics; the inliers that accept the fit stay
/// the similarity's). Where they hold none, a told look is corrected by the similarity's
/// inliers ([`super::attitude`]), and an unknown attitude's pose is fitted to the same
/// matches (or, without intrinsics, a homography) and taken when it explains clearly more
/// of them (`TILT_GAIN`: the residuals show perspective) and, with the intrinsics known,
/// puts the camera within the tilt searched.
fn perspective(
    q: &PhotoSide,
    src: &Vector<Point2f>,
    dst: &Vector<Point2f>,
    sim: Fit,
    blocks: Option<Blocks>,
) -> Result<Fit> {
    // The blocks of the window's orientation field, where it was cut: a lean told or not.
    if let (Some(lean), Some(f), Some(blocks), false) =
        (lean(q), q.focal_px, blocks, sim.homography)
    {
        let none = Vector::new();
        let matches = if blocks.sift {
            (src, dst)
        } else {
            (&none, &none)
        };
        let cam = super::tilt::Camera {
            gray: &q.gray,
            mask: q.mask.as_ref(),
            derotate: q.derotate.as_ref(),
            f,
            c: q.centre,
        };
        if let Some(mut p) = super::tilt::pose(&cam, blocks.field, &sim, lean, matches)? {
            p.inliers = sim.inliers;
            return Ok(p);
        }
    }
    // A photo turned to nadir by its told look: its matches sharpen the look.
    if let (Some(t), Some(f)) = (q.look_sigma, q.focal_px) {
        if !sim.homography {
            return super::attitude::refine((f, q.centre), src, dst, sim, t);
        }
    }
    // A photo whose gimbal says nadir, or whose camera is level, is nadir: its attitude is
    // known better than a fit on a few dozen matches can tell.
    let Some(max_tilt) = q.tilt_search.filter(|_| !sim.homography && src.len() >= 12) else {
        return Ok(sim);
    };
    let h = match q.focal_px {
        Some(f) => super::fit::fit_pose(src, dst, f, q.centre, RANSAC_PX / sim.scale.max(1e-9))?,
        None => fit(src, dst, false)?,
    };
    let Some(h) = h else {
        return Ok(sim);
    };
    let gain = TILT_GAIN_MIN.max((TILT_GAIN * sim.inliers as f64).ceil() as usize);
    let tilt_ok = match q.focal_px {
        Some(f) => plane_pose(&h.h, f, q.centre).is_some_and(|p| p.tilt_deg <= max_tilt),
        None => near_affine(q, &h),
    };
    let pose = q.focal_px.is_some() && tilt_ok;
    let (mut taken, other) = if h.inliers >= sim.inliers + gain && tilt_ok {
        (h, sim)
    } else {
        (sim, h)
    };
    // With the attitude unknown, a pose that the matches do not rule out is where the
    // camera may be as well.
    if pose {
        taken.attitude_spread_px = distance(position_px(q, &taken), position_px(q, &other));
    }
    Ok(taken)
}

/// Where a fit puts the camera on the window, pixels: the pose's nadir or the photo centre.
fn position_px(q: &PhotoSide, fit: &Fit) -> (f64, f64) {
    camera_pose(q, fit).map_or_else(|| fit.map(q.centre.0, q.centre.1), |p| p.nadir)
}

fn distance(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Whether a homography's perspective terms stay small over the photo (its projective
/// denominator within 0.5..2 at every corner): what a nadir camera's tilt can give.
fn near_affine(q: &PhotoSide, fit: &Fit) -> bool {
    let (w, h) = (f64::from(q.gray.width()), f64::from(q.gray.height()));
    let d = |x: f64, y: f64| (fit.h[6] * x + fit.h[7] * y + fit.h[8]) / fit.h[8];
    [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
        .iter()
        .all(|&(x, y)| (0.5..2.0).contains(&d(x, y)))
}

/// The position's uncertainty, 1-sigma per axis, metres: a fit with its lean fitted gives
/// its posterior's (plus the quantisation floor); else the fit's; for a photo turned to
/// nadir by its known look, what the look's error moves the nadir at the camera's height;
/// for a camera pose what the tilt's standard error (the residual over the focal length and
/// the inliers) moves the nadir at the camera's height; and with the attitude unknown, the
/// distance to where the model not taken puts the camera (per axis: over sqrt 2).
fn pose_sigma_m(q: &PhotoSide, win: &Win, fit: &Fit) -> f64 {
    if let Some(s) = fit.sigma_px {
        return win.res_m * (SIGMA_FLOOR_PX + s);
    }
    let mut base = fit_sigma_m(win, fit).hypot(fit.attitude_spread_px * win.res_m / SQRT_2);
    if let (Some(t), Some(f)) = (q.look_sigma, q.focal_px) {
        // The nadir camera's height, window pixels: its focal length at the fit's scale.
        base = base.hypot(f * fit.scale * win.res_m * t);
    }
    match (camera_pose(q, fit), q.focal_px) {
        (Some(p), Some(f)) => {
            let rms_photo = fit.rms_px / fit.scale.max(1e-9);
            let tilt_se = SIGMA_RMS_GAIN * rms_photo / (f * (fit.inliers as f64).sqrt());
            base.hypot(p.height * win.res_m * tilt_se)
        }
        _ => base,
    }
}

/// A fit's position uncertainty, 1-sigma per axis, metres.
fn fit_sigma_m(win: &Win, fit: &Fit) -> f64 {
    win.res_m * (SIGMA_FLOOR_PX + SIGMA_RMS_GAIN * fit.rms_px / (fit.inliers as f64).sqrt())
}

/// Whether a fit's scale (window px per small-photo px) is the one the footprint predicts,
/// within the tolerance, or within the broad range when the footprint is unknown.
fn plausible_scale(q: &PhotoSide, win: &Win, scale: f64) -> bool {
    match q.gsd {
        Some(g) => {
            let expected = g / q.f / win.res_m;
            (expected / SCALE_TOLERANCE..=expected * SCALE_TOLERANCE).contains(&scale)
        }
        None => SCALE_RANGE_UNKNOWN.contains(&scale),
    }
}

/// How many of the photo's corners a fit maps outside its window.
fn corners_out(q: &PhotoSide, win: &Win, fit: &Fit) -> usize {
    let (w, h) = (f64::from(q.gray.width()), f64::from(q.gray.height()));
    let (ww, wh) = (f64::from(win.px.0), f64::from(win.px.1));
    [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
        .iter()
        .filter(|&&(x, y)| {
            let (x, y) = q.to_nadir(x, y);
            let (u, v) = fit.map(x, y);
            !((0.0..=ww).contains(&u) && (0.0..=wh).contains(&v))
        })
        .count()
}
