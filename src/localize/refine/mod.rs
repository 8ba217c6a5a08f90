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
//! within 15 degrees of -90, or unknown), else a homography (`findHomography`). A photo
//! without a gimbal pitch whose camera may lean (`QueryOptions::max_tilt_deg` above 0) and
//! whose matches show perspective gets the camera's pose instead:
//! RANSAC PnP on the ground plane when the focal length is known (`solvePnPRansac`, the pose
//! as a homography, [`plane_pose`] reading the nadir back), else a homography, taken when it
//! holds 20% (and at least 6) more inliers than the similarity at a tilt within the maximum;
//! the position is then the camera's nadir rather than the photo centre's ground. A photo
//! turned to nadir by its told look gets the lean left in it fitted with the similarity, the
//! look's error the prior ([`attitude`]).
//! SIFT features keep 8 px away from the photo's no-data ([`crate::localize::nodata`]).
//!
//! The candidate with the most inliers wins when it has at least `min_inliers` and a
//! plausible scale (within 1.6x of the expected one when the footprint is known). Its fit
//! maps the photo's principal point (the centre) to the position, the photo's up direction
//! to `heading_deg` (clockwise from north), and its scale to the ground sample distance and
//! footprint. Uncertainty, 1-sigma per axis: `res * (0.5 + 2 * rms / sqrt(inliers))`, with
//! `rms` the inliers' reprojection residual in window pixels and `res` metres per pixel.
//!
//! Where guided SIFT finds no fit, the same window is matched by orientation correlation
//! ([`correlate`]: blocks of the photo's edge field correlated with the window's, the pairs
//! fitted and tested as above). A guide marked contested (two places an unaccepted patch fit
//! left open) is matched by orientation correlation alone, so that the places compare.
//!
//! When no candidate's fit is accepted, the best weak one (at least `RECENTRE_FLOOR`
//! inliers, a plausible scale, the photo's centre inside its window) gets one more window
//! centred where it puts the photo, matched as guided by it where the footprint is known:
//! a candidate tens of metres off cuts part of the photo off at its window's edge.
//!
//! Layout: the options, targets and outcomes (here); the [`Refiner`] and its loop over the
//! candidates (`refiner`); matching the photo against one window and judging the fit
//! (`window_fit`); the windows, cut, cached or taken from the stored features (`window`,
//! `stored`); SIFT features and their matching (`features`); the RANSAC fit (`fit`); the
//! told look corrected by the matches (`attitude`).

use serde::Serialize;

use crate::error::Error;

mod attitude;
mod correlate;
mod features;
mod fit;
mod pass;
pub mod plane_pose;
mod refiner;
mod stored;
mod tilt;
mod window;
mod window_fit;

pub use fit::{fit, Fit};
pub use refiner::{turns_to_nadir, Refiner};
pub use stored::{make_features, EpochFeatures, FeaturesReport, StoredFeatures};

/// Window width assumed for a candidate whose scale the gallery does not list, metres.
pub const UNKNOWN_WIDTH_M: f64 = 30.0;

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

/// A window placed by a patch fit of candidate `tile_id`: centred at (`lat`, `lon`) and
/// matched as `guide` says.
#[derive(Debug, Clone, Copy)]
pub struct Placed {
    pub tile_id: i64,
    pub lat: f64,
    pub lon: f64,
    pub guide: Guide,
}

/// A prior placement of the photo in a window: its centre at the window's centre, its top
/// edge facing `heading_deg`, each feature within `radius_m` of its predicted place.
#[derive(Debug, Clone, Copy)]
pub struct Guide {
    pub heading_deg: f64,
    pub radius_m: f64,
    /// The place is one of several a patch fit could not tell apart: only orientation
    /// correlation matches it (guided SIFT fits repeated texture anywhere near as well), so
    /// that the places' inliers compare.
    pub contested: bool,
}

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
    /// What paired the photo with the window: SIFT features, or blocks of orientation
    /// correlation (where guided SIFT found too few pairs).
    pub matcher: Matcher,
    /// Matched at each of the places an unaccepted patch fit left open (its first place and
    /// the rival's), and won: `rival_inliers` are then the other place's.
    pub contested: bool,
    /// What the matches corrected the told look by (`--look-deg`, `--looks`, a gimbal's or
    /// the autopilot's attitude), degrees forward and right; null without a told look or
    /// where too few matches fitted it.
    pub look_correction_deg: Option<[f64; 2]>,
    /// The camera's tilt from the vertical, degrees, where the fit is its pose (a told look
    /// corrected, or the pose found with the attitude unknown); null otherwise.
    pub tilt_deg: Option<f64>,
    /// Where the fit puts the photo's centre (latitude, longitude) when the fix is elsewhere
    /// (a camera's pose: its nadir): the point the patch verification measured, which the
    /// integrity gate compares with it.
    #[serde(skip)]
    pub centre: Option<(f64, f64)>,
}

/// What paired the photo's points with the window's in a refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Matcher {
    Sift,
    /// Orientation correlation of blocks ([`correlate`]).
    Correlation,
}

crate::named_enum!(Matcher {
    Sift => "sift",
    Correlation => "correlation",
});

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

pub(super) fn cv(e: opencv::Error) -> Error {
    Error::Failed(format!("opencv: {e}"))
}
