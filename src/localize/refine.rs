//! Metric refinement: geometric verification of the retrieval's best candidates.
//!
//! For each of the top `candidates` hits (skipping those already inside a window tried), a
//! north-up window around the tile is cut from its epoch's mosaics at the gallery zoom's
//! ground resolution or twice the mosaic's, whichever is coarser, `window_factor` tile widths
//! (and at least 1.3 photo footprints) wide, or the stored tile when the mosaic is gone. A
//! gallery with refinement features (`skyfix features`, [`stored`]) gives the window's
//! features from them instead: made once per gallery, at the windows' resolution.
//! OpenCV's SIFT detects and describes features in the photo (scaled to the same
//! ground resolution when its footprint is known) and in the window, a brute-force L2
//! matcher with Lowe's ratio test (0.85) pairs them, and a RANSAC fit maps photo pixels to
//! window pixels: a similarity (`estimateAffinePartial2D`) for a nadir photo (gimbal pitch
//! within 15 degrees of -90, or unknown), else a homography (`findHomography`).
//!
//! The candidate with the most inliers wins when it has at least `min_inliers` and a
//! plausible scale (within 1.6x of the expected one when the footprint is known). Its fit
//! maps the photo's principal point (the centre) to the position, the photo's up direction
//! to `heading_deg` (clockwise from north), and its scale to the ground sample distance and
//! footprint. Uncertainty, 1-sigma per axis: `res * (0.5 + 2 * rms / sqrt(inliers))`, with
//! `rms` the inliers' reprojection residual in window pixels and `res` metres per pixel.
//!
//! When no candidate's fit is accepted, the best weak one (at least `RECENTRE_FLOOR`
//! inliers, a plausible scale, the photo's centre inside its window) gets one more window
//! centred where it puts the photo, matched as guided by it where the footprint is known:
//! a candidate tens of metres off cuts part of the photo off at its window's edge.

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::time::Instant;

use image::{GrayImage, RgbImage};
use opencv::core::{self, DMatch, KeyPoint, Mat, Point2f, Ptr, Vector};
use opencv::prelude::*;
use rayon::prelude::*;
use serde::Serialize;

use super::query::Prepared;
use crate::error::{Error, Result};
use crate::geo;
use crate::mosaic::{self, Resampling};

mod stored;
pub use stored::{make_features, EpochFeatures, FeaturesReport, StoredFeatures};

/// Lowe's ratio: a match is kept when its distance is below this share of the second best.
const RATIO: f32 = 0.85;
/// Photo features matched per matrix product (their dot products with a window's 2,000
/// features fill 1 MB).
const MATCH_BLOCK: usize = 128;
/// Windows are sampled at twice the mosaic's resolution (or the gallery zoom's, if coarser):
/// SIFT's finest octave then sees the mosaic's own detail. On Brighton (0.5 m/px) this
/// refined 7 of 11 photos against 3 of 11 at the mosaic's resolution and 4 of 11 at 0.4x.
const SOURCE_OVERSAMPLE: f64 = 0.5;

/// Window width assumed for a candidate whose scale the gallery does not list, metres.
pub const UNKNOWN_WIDTH_M: f64 = 30.0;
/// A fit's scale may differ from the footprint's prediction by this factor.
const SCALE_TOLERANCE: f64 = 1.6;
/// Scales accepted when the footprint is unknown (window px per photo px).
const SCALE_RANGE_UNKNOWN: std::ops::RangeInclusive<f64> = 0.05..=20.0;
/// The window spans at least this many photo footprints, so the whole photo can match.
const FOOTPRINT_MARGIN: f64 = 1.3;
/// A candidate is skipped when its centre lies within this share of a tried window's side.
const TRIED_OVERLAP: f64 = 0.25;
/// Long side the photo is scaled to when its footprint is unknown, pixels.
const UNKNOWN_FOOTPRINT_PX: f64 = 800.0;
/// A photo is nadir (a similarity fits it) when its gimbal pitch is within this many
/// degrees of -90.
const NADIR_TOLERANCE_DEG: f64 = 15.0;
/// RANSAC: reprojection threshold (px), iterations, confidence, refinement iterations.
const RANSAC_PX: f64 = 3.0;
const RANSAC_ITERS: usize = 4000;
const RANSAC_CONFIDENCE: f64 = 0.995;
const RANSAC_REFINE: usize = 10;
/// SIFT: features kept, octave layers, contrast and edge thresholds, sigma (OpenCV's
/// defaults but for a lower contrast threshold, which finds features in flat aerial scenes).
const SIFT_FEATURES: i32 = 2000;
const SIFT_LAYERS: i32 = 3;
const SIFT_CONTRAST: f64 = 0.02;
const SIFT_EDGE: f64 = 10.0;
const SIFT_SIGMA: f64 = 1.6;
/// Uncertainty of a fit, 1-sigma per axis: `res * (SIGMA_FLOOR_PX + SIGMA_RMS_GAIN * rms /
/// sqrt(inliers))`: half a pixel of quantisation plus the residual's standard error, with a
/// gain for the residual's correlation across neighbouring matches.
const SIGMA_FLOOR_PX: f64 = 0.5;
const SIGMA_RMS_GAIN: f64 = 2.0;

/// A fit below `min_inliers` with at least this many inliers places the photo well enough
/// to centre one more window on when no candidate's window gave a good fit (chance fits
/// have 6-8).
const RECENTRE_FLOOR: usize = 10;
/// The guide of that window: its radius in standard errors of the weak fit.
const RECENTRE_SIGMAS: f64 = 3.0;
/// A fit with this many times `min_inliers` is clearly beyond chance (chance fits have 6-8
/// inliers on every set measured): the candidates after it are not tried.
const CLEAR_FIT_FACTOR: usize = 2;
/// Candidate windows (with their features) kept between photos: a track sees the same
/// candidates frame after frame.
const WINDOW_CACHE: usize = 24;
/// Window sides are rounded up to a power of this factor.
const WINDOW_STEP: f64 = 1.1;
/// Another window's fit is a rival place when it puts the photo farther than this many of
/// the winner's sigmas and this many window pixels from the winner's position.
const RIVAL_SIGMAS: f64 = 5.0;
const RIVAL_PX: f64 = 20.0;

/// Options of the refinement.
#[derive(Debug, Clone)]
pub struct RefineOptions {
    pub enabled: bool,
    /// Retrieval candidates verified.
    pub candidates: usize,
    /// Fewer RANSAC inliers than this: the retrieval fix stands.
    pub min_inliers: usize,
    /// No further window is tried when it would end after this many ms (the first always
    /// is); None: no limit.
    pub budget_ms: Option<f64>,
    /// Window side in candidate tile widths.
    pub window_factor: f64,
    /// Largest window side in pixels.
    pub max_window_px: u32,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            enabled: true,
            candidates: 10,
            min_inliers: 15,
            // A budget makes the fix depend on the machine's load (README: refinement), so
            // it is the caller's choice.
            budget_ms: None,
            window_factor: 2.5,
            max_window_px: 1024,
        }
    }
}

/// A candidate to verify: a gallery tile.
#[derive(Debug, Clone)]
pub struct Target {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub width_m: f64,
    pub epoch: String,
    /// Where the photo already lies in this window (a verified patch fit): features are
    /// matched only near their predicted place.
    pub guide: Option<Guide>,
}

/// A prior placement of the photo in a window: its centre at the window's centre, its top
/// edge facing `heading_deg`, each feature within `radius_m` of its predicted place.
#[derive(Debug, Clone, Copy)]
pub struct Guide {
    pub heading_deg: f64,
    pub radius_m: f64,
}

/// Features and contrast threshold of the guided matching's SIFT.
const GUIDED_FEATURES: i32 = 4000;
const GUIDED_CONTRAST: f64 = 0.01;
/// A guided fit's inliers must exceed the chance level by this many standard deviations.
const GUIDED_SIGMAS: f64 = 3.0;

/// Lowe's ratio among the window features near a predicted place (fewer rivals than in
/// the whole window, so a looser ratio keeps the same reliability).
const GUIDED_RATIO: f32 = 0.9;

/// The outcome of a successful refinement.
#[derive(Debug, Clone, Serialize)]
pub struct Refinement {
    pub lat: f64,
    pub lon: f64,
    pub heading_deg: f64,
    /// 1-sigma per axis, metres.
    pub sigma_m: f64,
    /// The candidate whose imagery matched.
    pub tile_id: i64,
    pub inliers: usize,
    pub matches: usize,
    pub rms_px: f64,
    /// Estimated ground sample distance of the photo, metres per (original) pixel.
    pub gsd_m: f64,
    /// Estimated ground width of the photo, metres.
    pub footprint_m: f64,
    /// The transform fitted.
    pub model: FitModel,
    /// Ground metres per window pixel (the scale of `rms_px`).
    pub res_m: f64,
    /// Matched as guided by a prior placement (a verified patch fit or a weak fit).
    pub guided: bool,
    /// Photo corners the fit maps outside its window (0-4): a fit at the window's edge.
    pub corners_out: usize,
    /// Most inliers of a fit in another window that puts the photo elsewhere (farther than
    /// `RIVAL_SIGMAS` of this fit's sigma and `RIVAL_PX` window pixels): a rival place.
    pub rival_inliers: usize,
}

/// The transform a refinement fits from photo to window pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitModel {
    /// Rotation, uniform scale and shift: a nadir photo.
    Similarity,
    /// A plane seen obliquely.
    Homography,
}

crate::named_enum!(FitModel {
    Similarity => "similarity",
    Homography => "homography",
});

/// Why refinement stopped before its last candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// A fit clearly beyond chance was found.
    ClearFit,
    /// The next window would have overrun the time budget.
    Budget,
}

crate::named_enum!(Stop {
    ClearFit => "clear-fit",
    Budget => "budget",
});

/// What refinement did for one photo (also when it fell back).
#[derive(Debug, Clone, Serialize)]
pub struct Attempt {
    pub windows: usize,
    /// Windows whose features came from the cache (an earlier photo's).
    pub cached_windows: usize,
    /// Windows whose features came from the gallery's stored ones (`skyfix features`).
    pub stored_windows: usize,
    /// Best inlier count seen.
    pub best_inliers: usize,
    pub ms: f64,
    /// Why it stopped early; null when every candidate was tried.
    pub stopped: Option<Stop>,
    /// Whether a window was centred where the best sub-threshold fit put the photo (tried
    /// when no candidate's own window gave an accepted fit).
    pub recentred: bool,
    pub result: Option<Refinement>,
}

impl Attempt {
    /// No window was tried.
    pub fn skipped() -> Attempt {
        Attempt {
            windows: 0,
            cached_windows: 0,
            stored_windows: 0,
            best_inliers: 0,
            ms: 0.0,
            stopped: None,
            recentred: false,
            result: None,
        }
    }
}

/// A candidate window's geometry and features, as cached.
struct CachedWindow {
    win: Win,
    features: Features,
}

/// Key of a cached window: tile, centre (latitude and longitude in 1e-7 degrees, about a
/// centimetre), side in centimetres, dense features. A guided window is centred on its
/// guide's position, not the tile's, and guided matching predicts where features lie from
/// the window's centre: a window cut for one guide is no window for another on the same tile.
type WindowKey = (i64, i64, i64, i64, bool);

/// SIFT and a matcher, plus the mosaics of each epoch (opened lazily).
pub struct Refiner {
    sift: Ptr<opencv::features2d::SIFT>,
    /// More, weaker features for guided matching, where the guide resolves ambiguity.
    sift_dense: Ptr<opencv::features2d::SIFT>,
    matcher: Ptr<opencv::features2d::BFMatcher>,
    /// Epoch -> its mosaic paths and colour bands; None when a mosaic is missing.
    mosaics: HashMap<String, Option<Sources>>,
    epoch_paths: HashMap<String, Vec<PathBuf>>,
    /// The last windows used, most recent at the back.
    cache: VecDeque<(WindowKey, CachedWindow)>,
    /// The gallery's stored features, whose epochs' windows come from them.
    stored: Option<StoredFeatures>,
}

fn cv(e: opencv::Error) -> Error {
    Error::Failed(format!("opencv: {e}"))
}

fn gray_mat(g: &GrayImage) -> Result<Mat> {
    let m = Mat::new_rows_cols_with_data(g.height() as i32, g.width() as i32, g.as_raw())
        .map_err(cv)?;
    m.try_clone().map_err(cv)
}

/// An epoch's mosaics, their colour bands and (coarsest) ground resolution, m/px.
type Sources = (Vec<PathBuf>, [usize; 3], f64);

struct Features {
    kp: Vector<KeyPoint>,
    desc: Mat,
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

    fn features(&mut self, g: &GrayImage, mask: Option<&GrayImage>) -> Result<Features> {
        detect(&mut self.sift, g, mask)
    }

    /// Photo-to-window point pairs that pass Lowe's ratio test: through matrix products
    /// ([`ratio_matches`]) when the descriptors allow it exactly, else OpenCV's matcher.
    fn pairs(&self, q: &Features, w: &Features) -> Result<(Vector<Point2f>, Vector<Point2f>)> {
        let d = q.desc.cols().max(0) as usize;
        let exact = match (q.desc.data_typed::<f32>(), w.desc.data_typed::<f32>()) {
            (Ok(a), Ok(b)) if d > 0 && w.desc.cols() == q.desc.cols() => ratio_matches(a, b, d),
            _ => None,
        };
        let m = match exact {
            Some(m) => m,
            None => self.knn_pairs(q, w)?,
        };
        let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
        for (i, j) in m {
            src.push(q.kp.get(i).map_err(cv)?.pt());
            dst.push(w.kp.get(j).map_err(cv)?.pt());
        }
        Ok((src, dst))
    }

    /// (photo, window) feature indices that pass Lowe's ratio test among the two nearest
    /// (OpenCV's brute-force L2 matcher).
    fn knn_pairs(&self, q: &Features, w: &Features) -> Result<Vec<(usize, usize)>> {
        let mut knn = Vector::<Vector<DMatch>>::new();
        self.matcher
            .knn_train_match(&q.desc, &w.desc, &mut knn, 2, &Mat::default(), false)
            .map_err(cv)?;
        let mut out = Vec::new();
        for m in knn.iter() {
            if m.len() < 2 {
                continue;
            }
            let (a, b) = (m.get(0).map_err(cv)?, m.get(1).map_err(cv)?);
            if a.distance < RATIO * b.distance {
                out.push((a.query_idx as usize, a.train_idx as usize));
            }
        }
        Ok(out)
    }

    /// Detects, describes and matches features of `a` in `b` and fits the transform from
    /// `a`'s pixels to `b`'s (the steps `refine` runs for each window).
    pub fn match_images(
        &mut self,
        a: &GrayImage,
        b: &GrayImage,
        similarity: bool,
    ) -> Result<Option<Fit>> {
        let (fa, fb) = (self.features(a, None)?, self.features(b, None)?);
        if fa.kp.len() < 4 || fb.kp.len() < 4 {
            return Ok(None);
        }
        let (src, dst) = self.pairs(&fa, &fb)?;
        if src.len() < 4 {
            return Ok(None);
        }
        fit(&src, &dst, similarity)
    }

    /// The epoch's mosaics if all are still at their paths.
    fn sources(&mut self, epoch: &str) -> Option<Sources> {
        if !self.mosaics.contains_key(epoch) {
            let paths = self.epoch_paths.get(epoch).cloned().unwrap_or_default();
            let ok = !paths.is_empty() && paths.iter().all(|p| p.exists());
            let v = if ok {
                let infos: Option<Vec<mosaic::MosaicInfo>> = paths
                    .iter()
                    .map(|p| mosaic::inspect(p, None).ok())
                    .collect();
                infos.map(|infos| {
                    // Ground metres per source pixel across the middle of each footprint.
                    let res = infos
                        .iter()
                        .map(|i| {
                            let lat = (i.bbox.min_lat + i.bbox.max_lat) / 2.0;
                            geo::distance_m(lat, i.bbox.min_lon, lat, i.bbox.max_lon)
                                / i.width as f64
                        })
                        .fold(0.0, f64::max);
                    (paths.clone(), infos[0].rgb_bands, res)
                })
            } else {
                None
            };
            self.mosaics.insert(epoch.to_string(), v);
        }
        self.mosaics[epoch].clone()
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
        Ok(PhotoSide {
            features: None,
            dense: None,
            centre: (
                f64::from(gray.width()) / 2.0,
                f64::from(gray.height()) / 2.0,
            ),
            gray,
            f,
            sx,
            gsd: photo_gsd,
            nadir: p
                .meta
                .pitch_deg
                .is_none_or(|pt| (pt + 90.0).abs() <= NADIR_TOLERANCE_DEG),
            footprint_long: photo_gsd.map(|g| g * long),
        })
    }

    /// Matches the photo against one window; the fit and its refinement when the fit is
    /// good enough (inliers, plausible scale), and the inlier count of any fit.
    fn verify(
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
        let (u, v) = fit.map(q.centre.0, q.centre.1);
        let inside =
            (0.0..f64::from(win.px.0)).contains(&u) && (0.0..f64::from(win.px.1)).contains(&v);
        if !inside || !plausible_scale(q, win, fit.scale) {
            return None;
        }
        let (lat, lon, heading_deg) = pose(q, win, fit);
        let guide = q.gsd.map(|g| {
            let expected = g / q.f / win.res_m;
            let corner_m =
                f64::from(q.gray.width()).hypot(f64::from(q.gray.height())) / 2.0 * g / q.f;
            Guide {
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
            sigma_m: fit_sigma_m(win, &fit),
            tile_id: t.id,
            inliers: fit.inliers,
            matches,
            rms_px: fit.rms_px,
            gsd_m: gsd / p.photo_scale,
            footprint_m: gsd * f64::from(p.photo.width()),
            model: if q.nadir {
                FitModel::Similarity
            } else {
                FitModel::Homography
            },
            res_m: win.res_m,
            guided,
            corners_out: corners_out(q, win, &fit),
            rival_inliers: 0,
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
    fn verify_guided(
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
            let (dx, dy) = ((x - q.centre.0) * scale, (y - q.centre.1) * scale);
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
        let t0 = Instant::now();
        let lat0 = targets.first().map(|t| t.lat).unwrap_or(0.0);
        // The windows' resolution: the stored features' (where the mosaic may be gone), else
        // the zoom's or twice the mosaic's.
        let stored_res = targets
            .first()
            .and_then(|t| self.stored.as_ref().and_then(|s| s.res_m(&t.epoch, lat0)));
        let res_m = match stored_res {
            Some(r) => r,
            None => {
                let src_res = targets
                    .first()
                    .and_then(|t| self.sources(&t.epoch))
                    .map_or(0.0, |s| s.2);
                geo::ground_res(lat0, zoom).max(src_res * SOURCE_OVERSAMPLE)
            }
        };
        let mut q = self.photo_side(p, res_m)?;
        let mut tried: Vec<(f64, f64, f64)> = Vec::new();
        let mut best: Option<Refinement> = None;
        let (mut best_inliers, mut cached, mut from_store, mut stopped) = (0, 0, 0, None);
        // The slowest window so far predicts the next one's cost.
        let mut window_ms: f64 = 0.0;
        let mut list: Vec<Target> = targets.iter().take(o.candidates).cloned().collect();
        // The candidates; a target after them is the re-centred one.
        let candidates = list.len();
        // The best sub-threshold placement: (inliers, where, the candidate it came from).
        let mut near: Option<(usize, Placement, usize)> = None;
        let mut recentred = false;
        // Every window's fit: (inliers, where it puts the photo), for the rival place.
        let mut seen: Vec<(usize, (f64, f64))> = Vec::new();
        let mut i = 0;
        let side_of = |t: &Target, q: &PhotoSide| {
            window_side(
                (t.width_m * o.window_factor)
                    .max(q.footprint_long.map_or(0.0, |l| FOOTPRINT_MARGIN * l)),
            )
        };
        loop {
            if i == list.len() {
                // Nothing fitted well enough: one more window, centred where the best weak
                // fit put the photo, so that all of the photo can match (the window of a
                // candidate tile tens of metres off cuts part of it off), and matched as
                // guided by that fit where the footprint is known (denser features, each
                // paired only near where the fit puts it).
                let Some((_, pl, from)) = near.take().filter(|_| best.is_none()) else {
                    break;
                };
                let t = &list[from];
                let side_m = side_of(t, &q);
                // Unguided (the footprint unknown), only where no window was tried.
                let seen = pl.guide.is_none() && near_tried(&tried, pl.lat, pl.lon, side_m);
                if seen || !self.can_centre(&t.epoch, pl.lat, pl.lon, side_m) {
                    break;
                }
                let mut r = t.clone();
                (r.lat, r.lon, r.guide) = (pl.lat, pl.lon, pl.guide);
                list.push(r);
            }
            let t = &list[i];
            i += 1;
            let side_m = side_of(t, &q);
            // A guided window matches differently from the unguided one it lies in.
            if t.guide.is_none() && near_tried(&tried, t.lat, t.lon, side_m) {
                continue;
            }
            let elapsed = t0.elapsed().as_secs_f64() * 1e3;
            if !tried.is_empty() && o.budget_ms.is_some_and(|b| elapsed + window_ms > b) {
                stopped = Some(Stop::Budget);
                break;
            }
            tried.push((t.lat, t.lon, side_m));
            recentred = i > candidates;
            // Guided matching needs the footprint (it predicts where features go).
            let guided = t.guide.zip(q.gsd);
            let source = self.window_features(t, side_m, zoom, o, tile_image, guided.is_some())?;
            cached += usize::from(source == WindowSource::Cache);
            from_store += usize::from(source == WindowSource::Stored);
            // Each set of photo features is made for the first window that matches with it: a
            // guided window decides alone, so a guided refinement never needs the sparse set.
            if guided.is_some() && q.dense.is_none() {
                q.dense = Some(detect(&mut self.sift_dense, &q.gray, None)?);
            }
            if guided.is_none() && q.features.is_none() {
                q.features = Some(self.features(&q.gray, None)?);
            }
            let c = &self.cache.back().expect("just used").1;
            let wf = match guided {
                Some((g, gsd)) => self.verify_guided(&q, c, gsd, t, p, o, g)?,
                None => self.verify(&q, c, t, p, o)?,
            };
            let (inliers, r, placed) = (wf.inliers, wf.refinement, wf.placement);
            if let Some(at) = wf.at {
                seen.push((inliers, at));
            }
            if let Some(at) = placed {
                if near.as_ref().is_none_or(|(n, _, _)| inliers > *n) {
                    near = Some((inliers, at, i - 1));
                }
            }
            window_ms = window_ms.max(t0.elapsed().as_secs_f64() * 1e3 - elapsed);
            best_inliers = best_inliers.max(inliers);
            if let Some(r) = r {
                if best.as_ref().is_none_or(|b| r.inliers > b.inliers) {
                    best = Some(r);
                }
            }
            if t.guide.is_some() {
                // A guided window decides: the unguided ones find nothing the guide missed.
                break;
            }
            if best
                .as_ref()
                .is_some_and(|b| b.inliers >= CLEAR_FIT_FACTOR * o.min_inliers)
            {
                stopped = Some(Stop::ClearFit);
                break;
            }
        }
        if let Some(b) = best.as_mut() {
            b.rival_inliers = rival_inliers(b, &seen);
        }
        Ok(Attempt {
            windows: tried.len(),
            cached_windows: cached,
            stored_windows: from_store,
            best_inliers,
            ms: t0.elapsed().as_secs_f64() * 1e3,
            stopped,
            recentred,
            result: best,
        })
    }

    /// Puts a candidate's window with its features (sparse SIFT, or the dense one of guided
    /// matching) at the back of the cache: from the cache itself when an earlier photo used
    /// it, else from the stored features when the gallery has its epoch's, else cut from the
    /// mosaic (or the stored tile) and described.
    fn window_features(
        &mut self,
        t: &Target,
        side_m: f64,
        zoom: u8,
        o: &RefineOptions,
        tile_image: &mut dyn FnMut(i64) -> Result<RgbImage>,
        dense: bool,
    ) -> Result<WindowSource> {
        let key = (
            t.id,
            (t.lat * 1e7).round() as i64,
            (t.lon * 1e7).round() as i64,
            (side_m * 100.0).round() as i64,
            dense,
        );
        if let Some(i) = self.cache.iter().position(|(k, _)| *k == key) {
            let e = self.cache.remove(i).expect("found");
            self.cache.push_back(e);
            return Ok(WindowSource::Cache);
        }
        // Stored features where they cover the window, or where there is no mosaic to cut
        // it from (then what they cover of it).
        let use_stored = match &self.stored {
            Some(s) if s.has(&t.epoch) => {
                s.covers(&t.epoch, t.lat, t.lon, side_m) || self.sources(&t.epoch).is_none()
            }
            _ => false,
        };
        let (win, features, source) = match self.stored.as_mut().filter(|_| use_stored) {
            Some(s) => {
                let (win, f) = s.window(&t.epoch, t.lat, t.lon, side_m, dense)?;
                (win, f, WindowSource::Stored)
            }
            None => {
                let (win, gray, mask) = self.window(t, side_m, zoom, o, tile_image)?;
                let sift = if dense {
                    &mut self.sift_dense
                } else {
                    &mut self.sift
                };
                (win, detect(sift, &gray, Some(&mask))?, WindowSource::Cut)
            }
        };
        if self.cache.len() == WINDOW_CACHE {
            self.cache.pop_front();
        }
        self.cache.push_back((key, CachedWindow { win, features }));
        Ok(source)
    }

    /// Whether a window can be centred anywhere near a candidate of `epoch`: its mosaic is
    /// there, or stored features cover the window (an onboard gallery's stored tile is fixed).
    fn can_centre(&mut self, epoch: &str, lat: f64, lon: f64, side_m: f64) -> bool {
        self.sources(epoch).is_some()
            || self
                .stored
                .as_ref()
                .is_some_and(|s| s.has(epoch) && s.covers(epoch, lat, lon, side_m))
    }

    /// The north-up window around a candidate, grey with its validity mask.
    fn window(
        &mut self,
        t: &Target,
        side_m: f64,
        zoom: u8,
        o: &RefineOptions,
        tile_image: &mut dyn FnMut(i64) -> Result<RgbImage>,
    ) -> Result<(Win, GrayImage, GrayImage)> {
        let scale = 1.0 / t.lat.to_radians().cos();
        let (x, y) = geo::to_mercator(t.lat, t.lon);
        match self.sources(&t.epoch) {
            Some((paths, bands, src_res)) => {
                // The gallery's resolution, or the mosaic's when it is coarser.
                let res = geo::ground_res(t.lat, zoom).max(src_res * SOURCE_OVERSAMPLE);
                let px = ((side_m / res).round() as u32).clamp(64, o.max_window_px);
                let half = side_m / 2.0 * scale;
                let merc = [x - half, y - half, x + half, y + half];
                // One window, wanted now: on all the threads (GDAL's warper where it is cut
                // by GDAL).
                let w = mosaic::cut_window(
                    &paths,
                    merc,
                    px as usize,
                    Resampling::Cubic,
                    bands,
                    None,
                    rayon::current_num_threads(),
                )?;
                let (gray, mask) = gray_and_mask(w);
                let win = Win {
                    px: (px, px),
                    merc,
                    merc_px: 2.0 * half / f64::from(px),
                    res_m: side_m / f64::from(px),
                };
                Ok((win, gray, mask))
            }
            None => {
                // The mosaic is gone (an onboard gallery): the stored tile, no margin.
                let img = tile_image(t.id)?;
                let px = img.width();
                let half = t.width_m / 2.0 * scale;
                let win = Win {
                    px: (px, img.height()),
                    merc: [x - half, y - half, x + half, y + half],
                    merc_px: 2.0 * half / f64::from(px),
                    res_m: t.width_m / f64::from(px),
                };
                let mask = GrayImage::from_pixel(px, img.height(), image::Luma([255]));
                Ok((win, image::DynamicImage::ImageRgb8(img).to_luma8(), mask))
            }
        }
    }
}

/// What matching the photo against one window found: the fit's inliers (0 without one),
/// its refinement when accepted, a placement for a re-centred window (weak fits), and where
/// the fit puts the photo.
struct WindowFit {
    inliers: usize,
    refinement: Option<Refinement>,
    placement: Option<Placement>,
    at: Option<(f64, f64)>,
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

/// How many of the photo's corners a fit maps outside its window.
fn corners_out(q: &PhotoSide, win: &Win, fit: &Fit) -> usize {
    let (w, h) = (f64::from(q.gray.width()), f64::from(q.gray.height()));
    let (ww, wh) = (f64::from(win.px.0), f64::from(win.px.1));
    [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
        .iter()
        .filter(|&&(x, y)| {
            let (u, v) = fit.map(x, y);
            !((0.0..=ww).contains(&u) && (0.0..=wh).contains(&v))
        })
        .count()
}

/// Where a weak fit puts the photo, and how to match it there.
struct Placement {
    lat: f64,
    lon: f64,
    guide: Option<Guide>,
}

/// Whether a window of side `side_m` centred at (`lat`, `lon`) would repeat a tried one
/// (centre, side): its centre within `TRIED_OVERLAP` of the smaller side of the other's.
fn near_tried(tried: &[(f64, f64, f64)], lat: f64, lon: f64, side_m: f64) -> bool {
    tried
        .iter()
        .any(|&(la, lo, s)| geo::distance_m(la, lo, lat, lon) < TRIED_OVERLAP * s.min(side_m))
}

/// Where a fit puts the photo: its centre's latitude and longitude, and the heading of its
/// up direction (degrees clockwise from north).
fn pose(q: &PhotoSide, win: &Win, fit: &Fit) -> (f64, f64, f64) {
    let (cx, cy) = q.centre;
    let (u, v) = fit.map(cx, cy);
    let (u_up, v_up) = fit.map(cx, cy - 10.0);
    let (mx, my) = (win.merc[0] + u * win.merc_px, win.merc[3] - v * win.merc_px);
    let (lat, lon) = geo::from_mercator(mx, my);
    let heading = (u_up - u).atan2(-(v_up - v)).to_degrees().rem_euclid(360.0);
    (lat, lon, heading)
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

/// A cut window grey, with its validity mask (255 where the pixel came from valid source
/// data), the two images SIFT detects in.
fn gray_and_mask(w: mosaic::Window) -> (GrayImage, GrayImage) {
    let side = w.size as u32;
    let mask = GrayImage::from_fn(side, side, |i, j| {
        image::Luma([if w.valid[(j * side + i) as usize] {
            255
        } else {
            0
        }])
    });
    let rgb = RgbImage::from_raw(side, side, w.rgb).expect("window size");
    (image::DynamicImage::ImageRgb8(rgb).to_luma8(), mask)
}

/// Where a window's features came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WindowSource {
    /// The cache: an earlier photo used the window.
    Cache,
    /// The gallery's stored features.
    Stored,
    /// Cut from the mosaic (or the stored tile) and described now.
    Cut,
}

/// A window side rounded up to the next step of [`WINDOW_STEP`]: photos of a flight whose
/// footprints differ a little share their candidates' windows (and the cache).
fn window_side(side_m: f64) -> f64 {
    // (A side already on a step stays there despite rounding in the logarithm.)
    WINDOW_STEP.powf((side_m.ln() / WINDOW_STEP.ln() - 1e-9).ceil())
}

/// SIFT features of `g` (inside `mask`).
fn detect(
    sift: &mut Ptr<opencv::features2d::SIFT>,
    g: &GrayImage,
    mask: Option<&GrayImage>,
) -> Result<Features> {
    let img = gray_mat(g)?;
    let mask = match mask {
        Some(m) => gray_mat(m)?,
        None => Mat::default(),
    };
    let mut kp = Vector::<KeyPoint>::new();
    let mut desc = Mat::default();
    sift.detect_and_compute(&img, &mask, &mut kp, &mut desc, false)
        .map_err(cv)?;
    Ok(Features { kp, desc })
}

/// Lowe's ratio-test matches (query row, window row) of the descriptors `q` in `w` (rows
/// of `d` values): the pairs OpenCV's brute-force L2 matcher with k = 2 and [`RATIO`]
/// gives, in the same order, from matrix products `w qᵀ` over blocks of [`MATCH_BLOCK`]
/// rows of `q` (`|q - w|² = |q|² + |w|² - 2 q·w`) instead of a distance loop per pair. OpenCV's SIFT descriptors are whole
/// numbers in 0..=255 stored as floats, so while `2 d max²` stays below 2²⁴ every product,
/// sum and difference is a whole number that f32 holds exactly, in any order of summation:
/// the squared distances, their square roots and so the ratio test are OpenCV's bit for
/// bit. None when the values do not allow that (another descriptor): the caller then
/// runs OpenCV's matcher.
fn ratio_matches(q: &[f32], w: &[f32], d: usize) -> Option<Vec<(usize, usize)>> {
    let whole = |v: &[f32]| {
        v.iter().try_fold(0f32, |m, &x| {
            (x >= 0.0 && x.fract() == 0.0).then(|| m.max(x))
        })
    };
    let max = whole(q)?.max(whole(w)?);
    if !q.len().is_multiple_of(d)
        || !w.len().is_multiple_of(d)
        || 2.0 * d as f64 * f64::from(max).powi(2) >= f64::from(1u32 << 24)
    {
        return None;
    }
    let nw = w.len() / d;
    if nw < 2 {
        return Some(Vec::new());
    }
    let norms = |v: &[f32]| -> Vec<f32> {
        v.chunks_exact(d)
            .map(|r| r.iter().map(|x| x * x).sum())
            .collect()
    };
    let (qn, wn) = (norms(q), norms(w));
    let wm = faer::MatRef::from_column_major_slice(w, d, nw);
    // Blocks of queries, in parallel: a block's dot products (column i: query i with every
    // window row) stay in cache while they are scanned.
    let out: Vec<Vec<(usize, usize)>> = q
        .par_chunks(MATCH_BLOCK * d)
        .enumerate()
        .map(|(bi, block)| {
            let nb = block.len() / d;
            let mut dots = faer::Mat::<f32>::zeros(nw, nb);
            faer::linalg::matmul::matmul(
                dots.as_mut(),
                faer::Accum::Replace,
                wm.transpose(),
                faer::MatRef::from_column_major_slice(block, d, nb),
                1.0,
                faer::Par::Seq,
            );
            let mut out = Vec::new();
            for k in 0..nb {
                let i = bi * MATCH_BLOCK + k;
                // The two smallest of |w|² - 2 q·w; an equal second makes the ratio test
                // fail, whichever of the two OpenCV would have listed first.
                let (mut best, mut second) = ((f32::INFINITY, 0usize), f32::INFINITY);
                for (j, (&dot, &wj)) in dots.col(k).iter().zip(&wn).enumerate() {
                    let e = wj - 2.0 * dot;
                    if e < second {
                        if e < best.0 {
                            second = best.0;
                            best = (e, j);
                        } else {
                            second = e;
                        }
                    }
                }
                if (best.0 + qn[i]).sqrt() < RATIO * (second + qn[i]).sqrt() {
                    out.push((i, best.1));
                }
            }
            out
        })
        .collect();
    Some(out.concat())
}

/// Photo-to-window point pairs for guided matching: each photo feature's best window
/// feature among those within `radius` px of `predict(photo point)`, kept when it passes
/// the ratio test among them (or is alone there).
fn guided_pairs(
    q: &Features,
    w: &Features,
    predict: &dyn Fn(f64, f64) -> (f64, f64),
    radius: f64,
) -> Result<(Vector<Point2f>, Vector<Point2f>)> {
    let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    if q.kp.is_empty() || w.kp.is_empty() {
        return Ok((src, dst));
    }
    // Window features in cells of `radius`, so each lookup sees a 3 x 3 block.
    let cell = radius.max(1.0);
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    let wpts: Vec<Point2f> = w.kp.iter().map(|k| k.pt()).collect();
    for (i, p) in wpts.iter().enumerate() {
        let key = (
            (f64::from(p.x) / cell) as i64,
            (f64::from(p.y) / cell) as i64,
        );
        grid.entry(key).or_default().push(i);
    }
    for (i, k) in q.kp.iter().enumerate() {
        let pt = k.pt();
        let (px, py) = predict(f64::from(pt.x), f64::from(pt.y));
        let (cx, cy) = ((px / cell) as i64, (py / cell) as i64);
        let qd = q.desc.at_row::<f32>(i as i32).map_err(cv)?;
        let (mut best, mut second) = ((f32::INFINITY, usize::MAX), f32::INFINITY);
        for gx in cx - 1..=cx + 1 {
            for gy in cy - 1..=cy + 1 {
                for &j in grid.get(&(gx, gy)).map_or(&[][..], |v| v.as_slice()) {
                    let p = wpts[j];
                    if !geo::within(f64::from(p.x) - px, f64::from(p.y) - py, radius) {
                        continue;
                    }
                    let wd = w.desc.at_row::<f32>(j as i32).map_err(cv)?;
                    let d: f32 = qd.iter().zip(wd).map(|(a, b)| (a - b) * (a - b)).sum();
                    if d < best.0 {
                        second = best.0;
                        best = (d, j);
                    } else if d < second {
                        second = d;
                    }
                }
            }
        }
        // Squared distances: the ratio test on distances squares too.
        if best.1 != usize::MAX && best.0 < GUIDED_RATIO * GUIDED_RATIO * second {
            src.push(pt);
            dst.push(wpts[best.1]);
        }
    }
    Ok((src, dst))
}

/// The photo's side of the matching (see [`Refiner::photo_side`]).
struct PhotoSide {
    /// The features of unguided matching, made for the first unguided window.
    features: Option<Features>,
    /// The denser features for guided matching, made for the first guided window (only
    /// when a guide asks for them).
    dense: Option<Features>,
    /// The scaled photo, grey, that both sets of features come from.
    gray: GrayImage,
    /// Centre of the scaled photo, pixels.
    centre: (f64, f64),
    /// Scale from the prepared photo to the scaled one.
    f: f64,
    /// Scaled width per prepared width.
    sx: f64,
    /// Ground sample distance of the prepared photo, when the footprint is known.
    gsd: Option<f64>,
    nadir: bool,
    /// Long side of the photo's footprint, metres.
    footprint_long: Option<f64>,
}

struct Win {
    /// Width and height, pixels.
    px: (u32, u32),
    /// min_x, min_y, max_x, max_y (EPSG:3857).
    merc: [f64; 4],
    /// Mercator metres per window pixel.
    merc_px: f64,
    /// Ground metres per window pixel.
    res_m: f64,
}

/// A robust fit from photo pixels to window pixels.
pub struct Fit {
    /// Row-major 3x3 (the last row 0 0 1 for a similarity).
    pub h: [f64; 9],
    pub inliers: usize,
    pub rms_px: f64,
    /// Mean scale (window px per photo px).
    pub scale: f64,
}

impl Fit {
    pub fn map(&self, x: f64, y: f64) -> (f64, f64) {
        let h = &self.h;
        let w = h[6] * x + h[7] * y + h[8];
        (
            (h[0] * x + h[1] * y + h[2]) / w,
            (h[3] * x + h[4] * y + h[5]) / w,
        )
    }
}

/// RANSAC similarity (nadir) or homography between matched points; None when it fails.
pub fn fit(src: &Vector<Point2f>, dst: &Vector<Point2f>, similarity: bool) -> Result<Option<Fit>> {
    let mut mask = Mat::default();
    let m = if similarity {
        opencv::calib3d::estimate_affine_partial_2d(
            src,
            dst,
            &mut mask,
            opencv::calib3d::RANSAC,
            RANSAC_PX,
            RANSAC_ITERS,
            RANSAC_CONFIDENCE,
            RANSAC_REFINE,
        )
    } else {
        opencv::calib3d::find_homography_ext(
            src,
            dst,
            opencv::calib3d::RANSAC,
            RANSAC_PX,
            &mut mask,
            RANSAC_ITERS as i32,
            RANSAC_CONFIDENCE,
        )
    }
    .map_err(cv)?;
    if m.empty() {
        return Ok(None);
    }
    let at = |r: i32, c: i32| -> Result<f64> { Ok(*m.at_2d::<f64>(r, c).map_err(cv)?) };
    let h = if similarity {
        [
            at(0, 0)?,
            at(0, 1)?,
            at(0, 2)?,
            at(1, 0)?,
            at(1, 1)?,
            at(1, 2)?,
            0.0,
            0.0,
            1.0,
        ]
    } else {
        [
            at(0, 0)?,
            at(0, 1)?,
            at(0, 2)?,
            at(1, 0)?,
            at(1, 1)?,
            at(1, 2)?,
            at(2, 0)?,
            at(2, 1)?,
            at(2, 2)?,
        ]
    };
    let mut f = Fit {
        h,
        inliers: 0,
        rms_px: 0.0,
        scale: ((h[0] * h[4] - h[1] * h[3]).abs()).sqrt(),
    };
    let mut sq = 0.0;
    for i in 0..src.len() {
        if *mask.at::<u8>(i as i32).map_err(cv)? == 0 {
            continue;
        }
        let (s, d) = (src.get(i).map_err(cv)?, dst.get(i).map_err(cv)?);
        let (u, v) = f.map(f64::from(s.x), f64::from(s.y));
        sq += (u - f64::from(d.x)).powi(2) + (v - f64::from(d.y)).powi(2);
        f.inliers += 1;
    }
    if f.inliers == 0 || !f.h.iter().all(|v| v.is_finite()) {
        return Ok(None);
    }
    f.rms_px = (sq / f.inliers as f64).sqrt();
    Ok(Some(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The matrix-product matcher gives OpenCV's brute-force ratio-test pairs exactly, on
    /// SIFT features of two overlapping real drone photos (and of a photo with itself, where
    /// every distance ties at zero somewhere); descriptors that are not whole numbers are
    /// left to OpenCV.
    #[test]
    fn ratio_matches_are_opencvs() {
        let grey = |name: &str| {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../shared/data/brighton_beach/drone")
                .join(name);
            let img = image::open(path).unwrap().to_luma8();
            image::imageops::resize(&img, 500, 281, image::imageops::FilterType::Triangle)
        };
        let mut r = Refiner::new(HashMap::new(), None).unwrap();
        let (a, b) = (grey("DJI_0019.JPG"), grey("DJI_0020.JPG"));
        let (fa, fb) = (r.features(&a, None).unwrap(), r.features(&b, None).unwrap());
        let fd = detect(&mut r.sift_dense, &b, None).unwrap();
        let mut seen = 0;
        for (q, w) in [(&fa, &fb), (&fb, &fa), (&fa, &fa), (&fa, &fd)] {
            let (dq, dw) = (
                q.desc.data_typed::<f32>().unwrap(),
                w.desc.data_typed::<f32>().unwrap(),
            );
            let fast = ratio_matches(dq, dw, 128).expect("SIFT descriptors are whole numbers");
            assert_eq!(fast, r.knn_pairs(q, w).unwrap());
            seen += fast.len();
        }
        assert!(seen > 500, "{seen} matches");
        let halved: Vec<f32> = fa
            .desc
            .data_typed::<f32>()
            .unwrap()
            .iter()
            .map(|v| v * 0.5 + 0.25)
            .collect();
        assert!(ratio_matches(&halved, fb.desc.data_typed::<f32>().unwrap(), 128).is_none());
        let big = vec![300f32; 256];
        assert!(ratio_matches(&big, &big, 128).is_none());
    }

    /// A guided window is cut around its guide's position: a second guide on the same tile
    /// at another place gets a window of its own (not the first one's, from the cache), and
    /// the same place again is a cache hit.
    #[test]
    fn guided_windows_are_cached_by_their_centre() {
        let ortho = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/brighton_beach/ortho/webodm_fixture_orthophoto.tif");
        let mut r = Refiner::new(HashMap::from([("2016".to_string(), vec![ortho])]), None).unwrap();
        let target = |lat: f64| Target {
            id: 7,
            lat,
            lon: -91.99381,
            width_m: 26.1,
            epoch: "2016".into(),
            guide: Some(Guide {
                heading_deg: 0.0,
                radius_m: 5.0,
            }),
        };
        // The orthophoto's centre, and 11 m north of it.
        let (a, b) = (target(46.84265), target(46.84275));
        let o = RefineOptions::default();
        let mut no_tiles =
            |id: i64| -> Result<RgbImage> { panic!("tile {id} read: the mosaic is there") };
        let mut cut = |r: &mut Refiner, t: &Target| {
            let hit = r
                .window_features(t, 60.0, 20, &o, &mut no_tiles, true)
                .unwrap()
                == WindowSource::Cache;
            let m = r.cache.back().unwrap().1.win.merc;
            let (x, y) = geo::to_mercator(t.lat, t.lon);
            assert!(
                ((m[0] + m[2]) / 2.0 - x).abs() < 1e-6 && ((m[1] + m[3]) / 2.0 - y).abs() < 1e-6
            );
            hit
        };
        assert!(!cut(&mut r, &a));
        assert!(
            !cut(&mut r, &b),
            "another guided position on the same tile is another window"
        );
        assert!(
            cut(&mut r, &b),
            "the same position again comes from the cache"
        );
        assert!(cut(&mut r, &a));
    }

    /// A real aerial image warped by a known rotation, scale and shift: SIFT + matching +
    /// RANSAC recover the transform to within a pixel and a degree.
    #[test]
    fn known_warp_of_a_real_image_is_recovered() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/colorado_hro/201404_13SED190110_201404_0x1500m_CL_1.tif");
        let ds = gdal::Dataset::open(&path).unwrap();
        let (w, h) = ds.raster_size();
        let mut grey = vec![0f64; w * h];
        for b in 1..=3 {
            let band = ds
                .rasterband(b)
                .unwrap()
                .read_as::<u8>((0, 0), (w, h), (w, h), None)
                .unwrap();
            for (g, v) in grey.iter_mut().zip(band.data()) {
                *g += f64::from(*v) / 3.0;
            }
        }
        let a = GrayImage::from_raw(w as u32, h as u32, grey.iter().map(|v| *v as u8).collect())
            .unwrap();
        // 23 degrees counter-clockwise on screen (OpenCV's sense), scale 0.9, shifted.
        let (angle, scale, shift) = (23.0f64, 0.9, (14.5, -9.25));
        let centre = Point2f::new(w as f32 / 2.0, h as f32 / 2.0);
        let mut m = opencv::imgproc::get_rotation_matrix_2d(centre, angle, scale).unwrap();
        *m.at_2d_mut::<f64>(0, 2).unwrap() += shift.0;
        *m.at_2d_mut::<f64>(1, 2).unwrap() += shift.1;
        let src = gray_mat(&a).unwrap();
        let mut dst = Mat::default();
        opencv::imgproc::warp_affine(
            &src,
            &mut dst,
            &m,
            core::Size::new(w as i32, h as i32),
            opencv::imgproc::INTER_CUBIC,
            core::BORDER_CONSTANT,
            core::Scalar::default(),
        )
        .unwrap();
        let b =
            GrayImage::from_raw(w as u32, h as u32, dst.data_bytes().unwrap().to_vec()).unwrap();
        let mut r = Refiner::new(HashMap::new(), None).unwrap();
        let f = r.match_images(&a, &b, true).unwrap().expect("a fit");
        assert!(f.inliers >= 50, "{} inliers", f.inliers);
        let m = |r: i32, c: i32| *m.at_2d::<f64>(r, c).unwrap();
        for (x, y) in [
            (50.0, 40.0),
            (w as f64 / 2.0, h as f64 / 2.0),
            (300.0, 200.0),
        ] {
            let (u, v) = f.map(x, y);
            let (wu, wv) = (
                m(0, 0) * x + m(0, 1) * y + m(0, 2),
                m(1, 0) * x + m(1, 1) * y + m(1, 2),
            );
            assert!(
                (u - wu).hypot(v - wv) < 1.0,
                "({x},{y}) -> ({u},{v}) vs ({wu},{wv})"
            );
        }
        let got = f.h[1].atan2(f.h[0]).to_degrees();
        assert!((got - angle).abs() < 1.0, "angle {got}");
        assert!((f.scale - scale).abs() < 0.01, "scale {}", f.scale);
    }

    /// Window sides round up by less than one step, and nearby sides share a window.
    #[test]
    fn window_sides_round_up_to_shared_steps() {
        for side in [20.0, 49.0, 63.7, 100.0, 835.0] {
            let w = window_side(side);
            assert!(
                w >= side - 1e-9 && w < side * WINDOW_STEP + 1e-9,
                "{side} -> {w}"
            );
            assert_eq!(window_side(w), w);
        }
        assert_eq!(window_side(61.0), window_side(62.0));
    }

    /// Points moved by a known similarity are recovered to well within a pixel and a degree.
    #[test]
    fn fit_recovers_a_known_similarity() {
        let (theta, s, tx, ty) = (37f64.to_radians(), 1.3, 40.0, -12.0);
        let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
        let mut r = crate::testutil::XorShift(11);
        let mut rnd = || r.unit();
        for i in 0..200 {
            let (x, y) = (rnd() * 400.0, rnd() * 300.0);
            let (mut u, mut v) = (
                s * (theta.cos() * x - theta.sin() * y) + tx,
                s * (theta.sin() * x + theta.cos() * y) + ty,
            );
            if i % 5 == 0 {
                u = rnd() * 500.0; // 20% outliers
                v = rnd() * 500.0;
            }
            src.push(Point2f::new(x as f32, y as f32));
            dst.push(Point2f::new(u as f32, v as f32));
        }
        let f = fit(&src, &dst, true).unwrap().unwrap();
        assert!(f.inliers >= 155 && f.inliers <= 165, "{}", f.inliers);
        assert!((f.scale - s).abs() < 1e-3);
        let angle = f.h[3].atan2(f.h[0]);
        assert!((angle - theta).abs().to_degrees() < 0.05);
        let (u, v) = f.map(100.0, 100.0);
        let (wu, wv) = (
            s * (theta.cos() * 100.0 - theta.sin() * 100.0) + tx,
            s * (theta.sin() * 100.0 + theta.cos() * 100.0) + ty,
        );
        assert!((u - wu).abs() < 0.05 && (v - wv).abs() < 0.05);
        // And a homography fit of the same points agrees.
        let h = fit(&src, &dst, false).unwrap().unwrap();
        let (hu, hv) = h.map(100.0, 100.0);
        assert!((hu - wu).abs() < 0.1 && (hv - wv).abs() < 0.1);
    }
}
