//! The [`Refiner`]: the photo's side of the matching and the loop over candidate windows.

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;

use image::{GrayImage, RgbImage};
use opencv::core::{self, Ptr};
use opencv::prelude::*;

use super::features::{
    Features, GUIDED_CONTRAST, GUIDED_FEATURES, SIFT_CONTRAST, SIFT_EDGE, SIFT_FEATURES,
    SIFT_LAYERS, SIFT_SIGMA,
};
use super::pass::Pass;
use super::window::{window_side, CachedWindow, Sources, WindowKey, WindowUse};
use super::window_fit::Placement;
use super::{cv, Attempt, RefineOptions, Refinement, StoredFeatures, Target};
use crate::error::{Error, Result};
use crate::geo;
use crate::localize::look::{self, Homography, Look, MAX_DEROTATE_DEG};
use crate::localize::query::Prepared;

/// The window spans at least this many photo footprints, so the whole photo can match.
const FOOTPRINT_MARGIN: f64 = 1.3;
/// A candidate is skipped when its centre lies within this share of a tried window's side.
const TRIED_OVERLAP: f64 = 0.25;
/// Long side the photo is scaled to when its footprint is unknown, pixels.
const UNKNOWN_FOOTPRINT_PX: f64 = 800.0;
/// A photo whose look is known but cannot be turned to nadir (no intrinsics) is nadir (a
/// similarity fits it) when it leans at most this many degrees.
const NADIR_TOLERANCE_DEG: f64 = 15.0;

/// Features keep this many pixels (of the scaled photo) from its no-data: a SIFT
/// descriptor's support reaches about that far at the finest scales detected.
const MASK_MARGIN_PX: u32 = 8;

/// Another window's fit is a rival place when it puts the photo farther than this many of
/// the winner's sigmas and this many window pixels from the winner's position.
const RIVAL_SIGMAS: f64 = 5.0;
const RIVAL_PX: f64 = 20.0;

/// SIFT and a matcher, plus the mosaics of each epoch (opened lazily).
pub struct Refiner {
    pub(super) sift: Ptr<opencv::features2d::SIFT>,
    /// More, weaker features for guided matching, where the guide resolves ambiguity.
    pub(super) sift_dense: Ptr<opencv::features2d::SIFT>,
    pub(super) matcher: Ptr<opencv::features2d::BFMatcher>,
    /// Epoch -> its mosaic paths and colour bands; None when a mosaic is missing.
    pub(super) mosaics: HashMap<String, Option<Sources>>,
    pub(super) epoch_paths: HashMap<String, Vec<PathBuf>>,
    /// The last windows used, most recent at the back.
    pub(super) cache: VecDeque<(WindowKey, CachedWindow)>,
    /// The gallery's stored features, whose epochs' windows come from them.
    pub(super) stored: Option<StoredFeatures>,
}

impl Refiner {
    /// `epoch_paths`: each epoch's mosaic files as recorded in the gallery; `stored`: the
    /// gallery's stored features, used instead of the mosaics for the epochs they cover.
    pub fn new(
        epoch_paths: HashMap<String, Vec<PathBuf>>,
        stored: Option<StoredFeatures>,
    ) -> Result<Refiner> {
        Ok(Refiner {
            sift: opencv::features2d::SIFT::create(
                SIFT_FEATURES,
                SIFT_LAYERS,
                SIFT_CONTRAST,
                SIFT_EDGE,
                SIFT_SIGMA,
            )
            .map_err(cv)?,
            sift_dense: opencv::features2d::SIFT::create(
                GUIDED_FEATURES,
                SIFT_LAYERS,
                GUIDED_CONTRAST,
                SIFT_EDGE,
                SIFT_SIGMA,
            )
            .map_err(cv)?,
            matcher: opencv::features2d::BFMatcher::create(core::NORM_L2, false).map_err(cv)?,
            mosaics: HashMap::new(),
            epoch_paths,
            cache: VecDeque::new(),
            stored,
        })
    }

    /// The photo's side of the matching: scaled to the windows' resolution `res_m` when its
    /// footprint is known, greyed; its features are made when a window first needs them.
    fn photo_side(&mut self, p: &Prepared, res_m: f64) -> Result<PhotoSide> {
        if p.photo.width() == 0 {
            return Err(Error::Failed(
                "the photo was prepared without its refinement copy (QueryOptions::refinement_photo)".into(),
            ));
        }
        let photo_gsd = p.gsd_m.map(|g| g / p.photo_scale);
        let long = f64::from(p.photo.width().max(p.photo.height()));
        let f = photo_gsd
            .map(|g| (g / res_m).min(1.0))
            .unwrap_or_else(|| UNKNOWN_FOOTPRINT_PX / long.max(UNKNOWN_FOOTPRINT_PX));
        let small = image::imageops::resize(
            &p.photo,
            ((f64::from(p.photo.width()) * f).round() as u32).max(8),
            ((f64::from(p.photo.height()) * f).round() as u32).max(8),
            image::imageops::FilterType::Triangle,
        );
        let sx = f64::from(small.width()) / f64::from(p.photo.width());
        let gray = image::DynamicImage::ImageRgb8(small).to_luma8();
        let mask = p.photo_valid.as_ref().map(|m| {
            crate::localize::nodata::shrink_to(m, gray.width(), gray.height(), MASK_MARGIN_PX)
        });
        let centre = (
            f64::from(gray.width()) / 2.0,
            f64::from(gray.height()) / 2.0,
        );
        let focal_px = p
            .hfov_deg
            .map(|h| super::plane_pose::focal_px(f64::from(gray.width()), h));
        // A known look within reach turns the photo to nadir (with the intrinsics known).
        let derotate = match (p.look, focal_px) {
            (Some(l), Some(fp)) if derotatable(l, fp, centre) => Some(l.derotation(fp, centre)),
            _ => None,
        };
        let tilt = p.look.map(|l| l.tilt_deg());
        let centre_fit = derotate
            .and_then(|h| look::apply(&h, centre.0, centre.1))
            .unwrap_or(centre);
        Ok(PhotoSide {
            features: None,
            dense: None,
            centre,
            centre_fit,
            focal_px,
            gray,
            mask,
            f,
            sx,
            gsd: photo_gsd,
            nadir: derotate.is_some() || tilt.is_none_or(|t| t <= NADIR_TOLERANCE_DEG),
            footprint_long: photo_gsd.map(|g| g * long),
            tilt_search: (tilt.is_none() && p.max_tilt_deg > 0.0).then_some(p.max_tilt_deg),
            look_sigma: derotate.map(|_| p.look_sigma_deg.to_radians().tan()),
            derotate,
        })
    }

    /// The target of one more window, centred where a weak fit put the photo (`pl`) and
    /// guided by it where it has a guide; None where an unguided one would repeat a tried
    /// window or no window can be centred there.
    fn recentred(
        &mut self,
        t: &Target,
        pl: Placement,
        side_m: f64,
        tried: &[(f64, f64, f64)],
    ) -> Option<Target> {
        // Unguided (the footprint unknown), only where no window was tried.
        let seen = pl.guide.is_none() && near_tried(tried, pl.lat, pl.lon, side_m);
        if seen || !self.can_centre(&t.epoch, pl.lat, pl.lon, side_m) {
            return None;
        }
        let mut r = t.clone();
        (r.lat, r.lon, r.guide) = (pl.lat, pl.lon, pl.guide);
        Some(r)
    }

    /// Verifies `targets` (best first) against the prepared photo; the candidate with the
    /// most inliers among the good fits wins.
    pub fn refine(
        &mut self,
        p: &Prepared,
        targets: &[Target],
        zoom: u8,
        tile_image: &mut dyn FnMut(i64) -> Result<RgbImage>,
        o: &RefineOptions,
    ) -> Result<Attempt> {
        let res_m = self.windows_res_m(targets, zoom);
        let mut q = self.photo_side(p, res_m)?;
        let mut pass = Pass::new(targets, o);
        let side_of = |t: &Target, q: &PhotoSide| {
            window_side(
                (t.width_m * o.window_factor)
                    .max(q.footprint_long.map_or(0.0, |l| FOOTPRINT_MARGIN * l)),
            )
        };
        while let Some(i) = pass.next_index().or_else(|| {
            // Nothing fitted well enough: one more window, centred where the best weak
            // fit put the photo, so that all of the photo can match (the window of a
            // candidate tile tens of metres off cuts part of it off), and matched as
            // guided by that fit where the footprint is known (denser features, each
            // paired only near where the fit puts it).
            let (pl, from) = pass.weak_placement()?;
            let t = &pass.list[from];
            let r = self.recentred(t, pl, side_of(t, &q), &pass.tried)?;
            pass.list.push(r);
            pass.next_index()
        }) {
            let t = pass.list[i].clone();
            let side_m = side_of(&t, &q);
            // A guided window matches differently from the unguided one it lies in.
            if t.guide.is_none() && near_tried(&pass.tried, t.lat, t.lon, side_m) {
                continue;
            }
            let started = pass.elapsed_ms();
            if pass.over_budget(started, o) {
                break;
            }
            pass.trying(i, t.lat, t.lon, side_m);
            // Guided matching needs the footprint (it predicts where features go).
            let guided = t.guide.zip(q.gsd);
            let purpose = match guided {
                None => WindowUse::Sparse,
                Some((g, _)) if g.contested => WindowUse::Correlation,
                Some(_) => WindowUse::Dense,
            };
            let source = self.window_features(&t, side_m, zoom, o, tile_image, purpose)?;
            let wf = self.match_window(&mut q, &t, guided, p, o)?;
            pass.record(i, source, wf, started);
            if pass.decided(&t, o) {
                break;
            }
        }
        Ok(pass.attempt(rival_inliers))
    }
}

/// The photo's side of the matching (see [`Refiner::photo_side`]).
pub(super) struct PhotoSide {
    /// The features of unguided matching, made for the first unguided window.
    pub(super) features: Option<Features>,
    /// The denser features for guided matching, made for the first guided window (only
    /// when a guide asks for them).
    pub(super) dense: Option<Features>,
    /// The scaled photo, grey, that both sets of features come from.
    pub(super) gray: GrayImage,
    /// Where features may be detected (255): the photo's data, shrunk by `MASK_MARGIN_PX`;
    /// None when the photo is all data.
    pub(super) mask: Option<GrayImage>,
    /// Focal length of the scaled photo, pixels, when the field of view is known.
    pub(super) focal_px: Option<f64>,
    /// Centre of the scaled photo, pixels: the principal point, which a photo turned to
    /// nadir ([`PhotoSide::derotate`]) keeps at its nadir.
    pub(super) centre: (f64, f64),
    /// Where the photo's centre lies in the pixels its features are fitted in (turned to
    /// nadir, it is elsewhere than [`PhotoSide::centre`]): where a window centred on the
    /// photo's ground puts its centre.
    pub(super) centre_fit: (f64, f64),
    /// Scale from the prepared photo to the scaled one.
    pub(super) f: f64,
    /// Scaled width per prepared width.
    pub(super) sx: f64,
    /// Ground sample distance of the prepared photo, when the footprint is known.
    pub(super) gsd: Option<f64>,
    pub(super) nadir: bool,
    /// Long side of the photo's footprint, metres.
    pub(super) footprint_long: Option<f64>,
    /// The largest tilt searched for, degrees, when the camera may lean without knowing it
    /// (its attitude unknown: no gimbal pitch; `QueryOptions::max_tilt_deg` above 0).
    pub(super) tilt_search: Option<f64>,
    /// The homography turning the scaled photo's pixels into those of the same camera
    /// looking straight down ([`crate::localize::look`]), when its look and intrinsics are
    /// known: its features are moved by it before any fit, so that the principal point
    /// maps to the camera's nadir.
    pub(super) derotate: Option<Homography>,
    /// With `derotate`, the tangent of the look's 1-sigma error.
    pub(super) look_sigma: Option<f64>,
}

/// Whether a photo of focal length `f` and centre `c` (pixels) looking `look` can be turned
/// to nadir: a lean within [`MAX_DEROTATE_DEG`] and every corner's ray 10 degrees short of
/// the horizon once turned.
fn derotatable(look: Look, f: f64, c: (f64, f64)) -> bool {
    let corner_deg = (c.0.hypot(c.1) / f).atan().to_degrees();
    look.tilt_deg() <= MAX_DEROTATE_DEG && look.tilt_deg() + corner_deg < 80.0
}

/// Whether a refinement of `p` turns it to nadir (its look and intrinsics known, and
/// [`derotatable`]): its fix is then the camera's nadir.
pub fn turns_to_nadir(p: &Prepared) -> bool {
    match (p.look, p.hfov_deg) {
        (Some(l), Some(h)) => {
            let (w, ht) = (f64::from(p.photo.width()), f64::from(p.photo.height()));
            derotatable(l, super::plane_pose::focal_px(w, h), (w / 2.0, ht / 2.0))
        }
        _ => false,
    }
}

impl PhotoSide {
    /// `feats` with their points moved by [`PhotoSide::derotate`] when there is one.
    pub(super) fn derotated(&self, mut feats: Features) -> Result<Features> {
        if self.derotate.is_none() {
            return Ok(feats);
        }
        for i in 0..feats.kp.len() {
            let mut k = feats.kp.get(i).map_err(super::cv)?;
            let pt = k.pt();
            let (x, y) = self.to_nadir(f64::from(pt.x), f64::from(pt.y));
            k.set_pt(core::Point2f::new(x as f32, y as f32));
            feats.kp.set(i, k).map_err(super::cv)?;
        }
        Ok(feats)
    }

    /// A scaled photo's pixel position in the nadir camera's pixels (itself without
    /// [`PhotoSide::derotate`]).
    pub(super) fn to_nadir(&self, x: f64, y: f64) -> (f64, f64) {
        match self.derotate {
            // `derotatable` keeps every pixel of the photo short of the horizon.
            Some(h) => look::apply(&h, x, y).unwrap_or((x, y)),
            None => (x, y),
        }
    }
}

/// Whether a window of side `side_m` centred at (`lat`, `lon`) would repeat a tried one
/// (centre, side): its centre within `TRIED_OVERLAP` of the smaller side of the other's.
fn near_tried(tried: &[(f64, f64, f64)], lat: f64, lon: f64, side_m: f64) -> bool {
    tried
        .iter()
        .any(|&(la, lo, s)| geo::distance_m(la, lo, lat, lon) < TRIED_OVERLAP * s.min(side_m))
}

/// Most inliers among the fits of `seen` that put the photo at a rival place: farther from
/// `best` than `RIVAL_SIGMAS` of its sigma and `RIVAL_PX` window pixels.
fn rival_inliers(best: &Refinement, seen: &[(usize, (f64, f64))]) -> usize {
    let far = (RIVAL_SIGMAS * best.sigma_m).max(RIVAL_PX * best.res_m);
    seen.iter()
        .filter(|(_, (la, lo))| geo::distance_m(best.lat, best.lon, *la, *lo) > far)
        .map(|(n, _)| *n)
        .max()
        .unwrap_or(0)
}
