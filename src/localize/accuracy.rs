//! How far off a fix may be: its calibrated accuracy and its integrity.
//!
//! **The error model.** A fix's `sigma_m` is the per-axis standard deviation of a circular
//! normal error: the distance `r` from the fix to the truth then follows a Rayleigh law,
//! `P(r <= k sigma) = 1 - exp(-k^2 / 2)`, so 39.3%, 86.5% and 98.9% of fixes lie within 1, 2
//! and 3 sigma. Two terms make it: the fit's own (`fit_sigma_m`: how well the photo is
//! placed on the map) and the map's (`map_sigma_m`: how well the map is placed on the
//! Earth, from the epoch's stated accuracy), `sigma_m = sqrt(fit^2 + map^2)`. A query cut
//! from imagery has its truth in a map's frame and checks the fit's term; a photo's GNSS
//! truth checks the total.
//!
//! **Calibration.** The evidence of each kind of fix gives a raw sigma (refined: the window's
//! pixel size, the inliers' residual and count; verified: the patch fit's; retrieval: the
//! fused candidates' spread); the fit's sigma is `sqrt((a raw)^2 + (b res)^2)`, with `res`
//! the kind's ground resolution (the window's pixel, the patch, the grid spacing) and `a`,
//! `b` fitted per kind on cross-epoch sets cut from the shared data
//! (`scripts/calibrate.sh`; docs/accuracy.md states the fit/check split).
//!
//! **Integrity.** A fix is `suspect` when the evidence says it may be at the wrong place: a
//! rival place with comparable support, a refined position outside the gate of the verified
//! one, a fit with part of the photo outside its window, a patch verification that was not
//! accepted, or (in a track) an innovation beyond the gate. A suspect fix's sigma spans the
//! alternative it could not rule out, and it never leaves as a 3D fix. `protection_m` is the
//! radius the error exceeds with probability 1e-3 under the model when integrity is ok:
//! `K_PL` sigmas (Rayleigh: `sqrt(-2 ln 1e-3)` = 3.72) times the kind's tail factor.

use serde::Serialize;

use super::refine::Refinement;
use super::rerank::{RerankSummary, Verified};

/// Where a fix's position comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixKind {
    /// A geometric fit (SIFT + RANSAC) to a candidate's imagery.
    Refined,
    /// The best candidate's patch-descriptor fit (models with patches).
    Verified,
    /// The fused retrieval candidates alone.
    Retrieval,
}

crate::named_enum!(FixKind {
    Refined => "refined",
    Verified => "verified",
    Retrieval => "retrieval",
});

/// Whether the evidence supports the fix as stated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Integrity {
    Ok,
    Suspect,
}

crate::named_enum!(Integrity { Ok => "ok", Suspect => "suspect" });

/// Why a fix is suspect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Suspicion {
    /// Another place has comparable support.
    Rival,
    /// The refined position lies outside the gate of the verified (or retrieval) one.
    Disagreement,
    /// The fit maps part of the photo outside its window.
    Edge,
    /// No geometric test placed the photo: a retrieval alone, or a patch fit not beyond
    /// chance and apart from every rival.
    Unverified,
    /// The fit has few inliers beyond what chance gives.
    Weak,
    /// The place was chosen by orientation correlation between the two places an
    /// unaccepted patch fit left open: on the cross-epoch sets 2 of 84 such choices picked
    /// a wrong place (a street grid repeats at a block's pitch), far more than an ok fix may.
    Contested,
    /// The track's gate rejected the fix.
    Innovation,
}

crate::named_enum!(Suspicion {
    Rival => "rival",
    Disagreement => "disagreement",
    Edge => "edge",
    Unverified => "unverified",
    Weak => "weak",
    Contested => "contested",
    Innovation => "innovation",
});

/// What a fix's raw sigma was made from: each has its own calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// A refinement's fit.
    Refined,
    /// A patch fit accepted by the re-ranking.
    Verified,
    /// The shortlist's best patch fit, not accepted (its sigma spans the rival place).
    Unaccepted,
    /// The fused retrieval.
    Retrieval,
}

crate::named_enum!(Source {
    Refined => "refined",
    Verified => "verified",
    Unaccepted => "unaccepted",
    Retrieval => "retrieval",
});

/// One source's calibration: `fit_sigma = sqrt((scale raw)^2 + (floor res)^2 + reg_m^2)`,
/// and the protection level's tail factor. `reg_m` is the disagreement, in metres, between
/// two images of the same ground from other epochs or sensors (registration, relief and
/// building lean) that a fit to the gallery's imagery cannot see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub scale: f64,
    pub floor: f64,
    pub reg_m: f64,
    pub tail: f64,
}

/// Fitted by `scripts/calibrate.sh` on its fit sets (docs/accuracy.md) among the fits that
/// keep at least 97% within 3 sigma: 112 refined fixes with integrity ok and nothing
/// widened (0.45 m and 5 m imagery), 54 unaccepted patch fits, 120 retrieval fixes. The 5
/// accepted patch fits without refinement were too few to fit: theirs is a prior, half a
/// patch of quantisation with the refined fit's registration and the first fit's tail.
pub const REFINED: Calibration = Calibration {
    scale: 0.856,
    floor: 0.8,
    reg_m: 1.0,
    tail: 1.29,
};
pub const VERIFIED: Calibration = Calibration {
    scale: 1.0,
    floor: 0.5,
    reg_m: 1.0,
    tail: 1.4,
};
pub const UNACCEPTED: Calibration = Calibration {
    scale: 0.583,
    floor: 8.0,
    reg_m: 19.5,
    tail: 1.0,
};
pub const RETRIEVAL: Calibration = Calibration {
    scale: 0.68,
    floor: 3.6,
    reg_m: 11.5,
    tail: 1.0,
};

/// Rayleigh radius in sigmas exceeded with probability 1e-3: `sqrt(-2 ln 1e-3)`.
pub const K_PL: f64 = 3.716_922_188_849_838;
/// A rival place is comparable when its inliers reach this share of the winner's.
const RIVAL_SHARE: f64 = 0.5;
/// The refined position must lie within this many combined sigmas of the verified one.
const GATE_SIGMAS: f64 = 3.0;
/// Photo corners outside the window from which a fit counts as at the window's edge.
const EDGE_CORNERS: usize = 2;
/// A fit with fewer inliers is weak: within 3-4x the 6-8 inliers of chance fits, short of
/// the 30 of a clear fit (refine's `CLEAR_FIT_FACTOR` times the default `min_inliers`).
const WEAK_INLIERS: usize = 25;

impl Source {
    pub fn calibration(self) -> Calibration {
        match self {
            Source::Refined => REFINED,
            Source::Verified => VERIFIED,
            Source::Unaccepted => UNACCEPTED,
            Source::Retrieval => RETRIEVAL,
        }
    }

    /// The kind of fix a position from this source is.
    pub fn kind(self) -> FixKind {
        match self {
            Source::Refined => FixKind::Refined,
            Source::Verified => FixKind::Verified,
            Source::Unaccepted | Source::Retrieval => FixKind::Retrieval,
        }
    }
}

/// A fix's accuracy and integrity (in every fix).
#[derive(Debug, Clone, Serialize)]
pub struct Accuracy {
    #[serde(rename = "fix_kind")]
    pub kind: FixKind,
    /// What the raw sigma was made from (its calibration).
    #[serde(rename = "calibrated_as")]
    pub source: Source,
    /// The evidence's own sigma, before calibration, metres.
    pub raw_sigma_m: f64,
    /// The source's ground resolution the calibration's floor is in, metres.
    #[serde(rename = "calibration_res_m")]
    pub res_m: f64,
    /// The fit's calibrated sigma (per axis, in the map's frame), metres; a suspect fix's
    /// spans the alternative it could not rule out.
    pub fit_sigma_m: f64,
    /// The map's own georeferencing sigma (per axis), metres.
    pub map_sigma_m: f64,
    /// Radius the error (against the Earth) exceeds with probability 1e-3 when integrity is
    /// ok, metres.
    pub protection_m: f64,
    pub integrity: Integrity,
    /// Why it is suspect (empty when ok).
    pub suspect: Vec<Suspicion>,
    /// Checks that widened the sigma without making the fix suspect (`weak`: a fit too weak
    /// to vouch for its own precision, of a place a patch fit verified).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub widened: Vec<Suspicion>,
}

/// The evidence of a fix that its accuracy is judged from.
pub struct Evidence<'a> {
    pub refined: Option<&'a Refinement>,
    pub rerank: Option<&'a RerankSummary>,
    /// The fused retrieval position and sigma.
    pub retrieval: (f64, f64, f64),
    /// Ground resolution of the retrieval (the grid spacing), metres.
    pub spacing_m: f64,
    /// The map's sigma at the fix's epoch, metres.
    pub map_sigma_m: f64,
}

/// `sqrt((c.scale raw)^2 + (c.floor res)^2 + c.reg_m^2)`.
fn calibrated(c: Calibration, raw: f64, res: f64) -> f64 {
    (c.scale * raw).hypot(c.floor * res).hypot(c.reg_m)
}

/// The calibrated sigma of a retrieval-only position of raw sigma `raw` on a grid of
/// `spacing_m`.
pub fn retrieval_sigma(raw: f64, spacing_m: f64) -> f64 {
    calibrated(RETRIEVAL, raw, spacing_m)
}

/// The accuracy a fix's evidence supports (see the module docs).
pub fn assess(e: &Evidence) -> Accuracy {
    let verified = e.rerank.and_then(|r| r.best.as_ref());
    let (source, raw, res) = match (e.refined, verified, e.rerank) {
        (Some(r), _, _) => (Source::Refined, r.sigma_m, r.res_m),
        (None, Some(v), _) => (Source::Verified, v.sigma_m, v.patch_m),
        (None, None, Some(RerankSummary { top: Some(v), .. })) => {
            (Source::Unaccepted, v.sigma_m, v.patch_m)
        }
        _ => (Source::Retrieval, e.retrieval.2, e.spacing_m),
    };
    let mut fit = calibrated(source.calibration(), raw, res);
    let (mut suspect, mut widened) = (Vec::new(), Vec::new());
    match (e.refined, verified) {
        (Some(r), v) => {
            let anchor = anchor(v, e.rerank, e.retrieval, e.spacing_m);
            let checks = refined_checks(r, anchor, v.is_some(), &mut fit);
            (suspect, widened) = checks;
        }
        (None, Some(v)) => {
            // A rival place with comparable support: the retrieval's spread is what is left.
            if e.rerank
                .is_some_and(|s| rivalled(s.rival_inliers, v.inliers))
            {
                suspect.push(Suspicion::Rival);
                fit = fit.hypot(retrieval_sigma(e.retrieval.2, e.spacing_m));
            }
        }
        // Nothing tested the place: retrieval alone, or a patch fit not beyond chance.
        (None, None) => suspect.push(Suspicion::Unverified),
    }
    finish(source, raw, res, fit, e.map_sigma_m, suspect, widened)
}

/// Whether a rival place's `rival` inliers are comparable to the winner's `inliers`.
fn rivalled(rival: usize, inliers: usize) -> bool {
    rival as f64 >= RIVAL_SHARE * inliers as f64
}

/// What a refined position is checked against: the patch fit it sharpened, else the
/// shortlist's best fit, else the fused retrieval: (lat, lon, calibrated sigma).
fn anchor(
    verified: Option<&Verified>,
    rerank: Option<&RerankSummary>,
    retrieval: (f64, f64, f64),
    spacing_m: f64,
) -> (f64, f64, f64) {
    match (verified, rerank.and_then(|s| s.top.as_ref())) {
        (Some(v), _) => (v.lat, v.lon, calibrated(VERIFIED, v.fit_sigma_m, v.patch_m)),
        (None, Some(v)) => (v.lat, v.lon, calibrated(UNACCEPTED, v.sigma_m, v.patch_m)),
        (None, None) => (
            retrieval.0,
            retrieval.1,
            retrieval_sigma(retrieval.2, spacing_m),
        ),
    }
}

/// The integrity checks of a refined fix of calibrated sigma `fit`: (why it is suspect, why
/// its sigma was widened). A suspect one (a rival, a fit at its window's edge, or a weak one
/// that nothing else verified may be a local misfit; one outside the anchor's gate
/// contradicts it) has its sigma widened to span the anchor: the anchor's own sigma and the
/// distance to it. A weak fit of a place an accepted patch fit (`verified`) already vouches
/// for is widened the same way but stays ok: the fit cannot vouch for its own precision, the
/// patch fit vouches for the place, and the widened sigma is that of the patch fit (on the
/// calibration sets, 0 of 54 such fixes beyond their protection level).
fn refined_checks(
    r: &Refinement,
    (lat, lon, anchor_sigma): (f64, f64, f64),
    verified: bool,
    fit: &mut f64,
) -> (Vec<Suspicion>, Vec<Suspicion>) {
    let (mut suspect, mut widened) = (Vec::new(), Vec::new());
    if rivalled(r.rival_inliers, r.inliers) {
        suspect.push(Suspicion::Rival);
    }
    if r.corners_out >= EDGE_CORNERS {
        suspect.push(Suspicion::Edge);
    }
    if r.contested {
        suspect.push(Suspicion::Contested);
    }
    // The verification measured the photo's centre: a camera pose's nadir is elsewhere.
    let (clat, clon) = r.centre.unwrap_or((r.lat, r.lon));
    let d = crate::geo::distance_m(clat, clon, lat, lon);
    if d > GATE_SIGMAS * fit.hypot(anchor_sigma) {
        suspect.push(Suspicion::Disagreement);
    }
    if r.inliers < WEAK_INLIERS {
        if verified && suspect.is_empty() {
            widened.push(Suspicion::Weak);
        } else {
            suspect.push(Suspicion::Weak);
        }
    }
    if !suspect.is_empty() || !widened.is_empty() {
        *fit = fit.hypot(anchor_sigma).hypot(d);
    }
    (suspect, widened)
}

/// The accuracy of a fix from `source` with the fit's sigma `fit` and the checks' findings.
fn finish(
    source: Source,
    raw: f64,
    res: f64,
    fit: f64,
    map: f64,
    suspect: Vec<Suspicion>,
    widened: Vec<Suspicion>,
) -> Accuracy {
    let sigma = fit.hypot(map);
    Accuracy {
        kind: source.kind(),
        source,
        raw_sigma_m: raw,
        res_m: res,
        fit_sigma_m: fit,
        map_sigma_m: map,
        protection_m: K_PL * source.calibration().tail * sigma,
        integrity: if suspect.is_empty() {
            Integrity::Ok
        } else {
            Integrity::Suspect
        },
        suspect,
        widened,
    }
}

impl Accuracy {
    /// An integrity-ok accuracy from `source` with the fit's sigma already known (a fix made
    /// elsewhere: a test's, a replayed one's).
    pub fn stated(source: Source, fit_sigma_m: f64, map_sigma_m: f64) -> Accuracy {
        finish(
            source,
            fit_sigma_m,
            0.0,
            fit_sigma_m,
            map_sigma_m,
            Vec::new(),
            Vec::new(),
        )
    }

    /// The same fix as a track sees it: its position and fit sigma replaced by the filter's
    /// (`fit_sigma_m`), suspect for an innovation beyond the gate when `rejected`.
    pub fn tracked(&self, fit_sigma_m: f64, rejected: bool) -> Accuracy {
        let mut suspect = self.suspect.clone();
        if rejected && !suspect.contains(&Suspicion::Innovation) {
            suspect.push(Suspicion::Innovation);
        }
        finish(
            self.source,
            self.raw_sigma_m,
            self.res_m,
            fit_sigma_m,
            self.map_sigma_m,
            suspect,
            self.widened.clone(),
        )
    }

    /// The same fix with `m` metres (per axis) more uncertainty in its fit, in quadrature.
    pub fn widened_by(&self, m: f64) -> Accuracy {
        finish(
            self.source,
            self.raw_sigma_m,
            self.res_m,
            self.fit_sigma_m.hypot(m),
            self.map_sigma_m,
            self.suspect.clone(),
            self.widened.clone(),
        )
    }

    /// `sqrt(fit^2 + map^2)`: the fix's `error_m`.
    pub fn sigma_m(&self) -> f64 {
        self.fit_sigma_m.hypot(self.map_sigma_m)
    }

    /// Whether the fix may be fused as a 3D fix: refined, integrity ok.
    pub fn trusted(&self) -> bool {
        self.kind == FixKind::Refined && self.integrity == Integrity::Ok
    }
}

/// Share of a circular normal error within `k` per-axis sigmas: `1 - exp(-k^2 / 2)`.
pub fn rayleigh_within(k: f64) -> f64 {
    1.0 - (-k * k / 2.0).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rayleigh_shares_are_the_stated_ones() {
        assert!((rayleigh_within(1.0) - 0.3935).abs() < 1e-4);
        assert!((rayleigh_within(2.0) - 0.8647).abs() < 1e-4);
        assert!((rayleigh_within(3.0) - 0.9889).abs() < 1e-4);
        assert!((rayleigh_within(K_PL) - 0.999).abs() < 1e-9);
    }

    fn retrieval(sigma: f64, map: f64) -> Accuracy {
        assess(&Evidence {
            refined: None,
            rerank: None,
            retrieval: (0.0, 0.0, sigma),
            spacing_m: 20.0,
            map_sigma_m: map,
        })
    }

    #[test]
    fn the_map_term_adds_in_quadrature() {
        let a = retrieval(3.0, 4.0);
        assert_eq!((a.kind, a.source), (FixKind::Retrieval, Source::Retrieval));
        let fit = calibrated(RETRIEVAL, 3.0, 20.0);
        assert!((a.fit_sigma_m - fit).abs() < 1e-12);
        assert!((a.sigma_m() - fit.hypot(4.0)).abs() < 1e-12);
        assert!((a.protection_m - K_PL * RETRIEVAL.tail * a.sigma_m()).abs() < 1e-9);
    }

    #[test]
    fn a_rejected_track_fix_is_suspect() {
        let fine = Accuracy::stated(Source::Refined, 3.0, 1.0);
        assert!(fine.trusted());
        let a = fine.tracked(2.0, true);
        assert_eq!(a.integrity, Integrity::Suspect);
        assert_eq!(a.suspect, vec![Suspicion::Innovation]);
        assert!((a.sigma_m() - 5f64.sqrt()).abs() < 1e-12);
        assert!(!a.trusted());
        assert!(fine.tracked(2.0, false).trusted());
    }

    fn verified(inliers: usize, rival_inliers: usize) -> RerankSummary {
        let v = Verified {
            tile_id: 1,
            lat: 0.0,
            lon: 0.0,
            sigma_m: 2.0,
            fit_sigma_m: 2.0,
            heading_deg: 0.0,
            inliers,
            matches: 50,
            log_nfa: -10.0,
            scale: 1.0,
            patch_m: 6.0,
        };
        RerankSummary {
            candidates: 100,
            verified: 3,
            top_inliers: inliers,
            rival_inliers,
            ms: 1.0,
            top: Some(v.clone()),
            best: Some(v),
            rival: None,
        }
    }

    /// An accepted patch fit is ok unless a rival place has half its inliers; then its
    /// sigma spans the retrieval's.
    #[test]
    fn a_verified_fix_with_a_strong_rival_is_suspect() {
        let assess_with = |s: &RerankSummary| {
            assess(&Evidence {
                refined: None,
                rerank: Some(s),
                retrieval: (0.0, 0.0, 40.0),
                spacing_m: 20.0,
                map_sigma_m: 0.0,
            })
        };
        let clear = assess_with(&verified(40, 12));
        assert_eq!(
            (clear.kind, clear.integrity),
            (FixKind::Verified, Integrity::Ok)
        );
        assert!((clear.fit_sigma_m - calibrated(VERIFIED, 2.0, 6.0)).abs() < 1e-12);
        let rival = assess_with(&verified(17, 10));
        assert_eq!(rival.suspect, vec![Suspicion::Rival]);
        assert!(rival.fit_sigma_m >= retrieval_sigma(40.0, 20.0));
    }

    /// A retrieval alone never passes integrity: nothing tested the place.
    #[test]
    fn a_retrieval_alone_is_suspect() {
        let a = retrieval(3.0, 1.0);
        assert_eq!(a.suspect, vec![Suspicion::Unverified]);
        assert!(!a.trusted());
    }

    fn refinement(inliers: usize) -> Refinement {
        Refinement {
            lat: 0.0,
            lon: 0.0,
            heading_deg: 0.0,
            sigma_m: 0.5,
            tile_id: 1,
            inliers,
            matches: 200,
            rms_px: 1.5,
            gsd_m: 0.3,
            footprint_m: 100.0,
            model: super::super::refine::FitModel::Similarity,
            res_m: 0.3,
            guided: true,
            corners_out: 0,
            rival_inliers: 0,
            matcher: crate::localize::refine::Matcher::Sift,
            contested: false,
            look_correction_deg: None,
            tilt_deg: None,
            centre: None,
        }
    }

    /// A weak fit (fewer than 25 inliers) of a place a patch fit verified stays ok with its
    /// sigma widened to the patch fit's; with nothing verifying the place it is suspect.
    #[test]
    fn a_weak_fit_is_widened_when_verified_and_suspect_when_not() {
        let assess_with = |r: &Refinement, s: Option<&RerankSummary>| {
            assess(&Evidence {
                refined: Some(r),
                rerank: s,
                retrieval: (0.0, 0.0, 40.0),
                spacing_m: 20.0,
                map_sigma_m: 0.0,
            })
        };
        let summary = verified(40, 5);
        let strong = assess_with(&refinement(40), Some(&summary));
        assert!(strong.trusted() && strong.widened.is_empty());
        let weak = assess_with(&refinement(18), Some(&summary));
        assert!(weak.trusted(), "{weak:?}");
        assert_eq!(weak.widened, vec![Suspicion::Weak]);
        let patch = calibrated(VERIFIED, 2.0, 6.0);
        assert!(weak.fit_sigma_m >= patch && weak.fit_sigma_m > strong.fit_sigma_m);
        let alone = assess_with(&refinement(18), None);
        assert_eq!(alone.suspect, vec![Suspicion::Weak]);
        assert!(!alone.trusted() && alone.widened.is_empty());
        // Widened, then rejected by a track: suspect, still widened.
        let tracked = weak.tracked(weak.fit_sigma_m, true);
        assert_eq!(
            (tracked.suspect.clone(), tracked.widened.clone()),
            (vec![Suspicion::Innovation], vec![Suspicion::Weak])
        );
    }

    /// A refinement that won the contest between an unaccepted patch fit's place and the
    /// rival's is suspect, its sigma spanning both places as the unaccepted fit's does.
    #[test]
    fn a_won_contest_is_suspect_and_spans_both_places() {
        let mut s = verified(12, 10);
        s.best = None;
        let mut top = s.top.clone().unwrap();
        top.sigma_m = 80.0; // widened to span the rival place
        s.top = Some(top);
        let mut won = refinement(40);
        won.contested = true;
        won.rival_inliers = 5;
        let a = assess(&Evidence {
            refined: Some(&won),
            rerank: Some(&s),
            retrieval: (0.0, 0.0, 40.0),
            spacing_m: 20.0,
            map_sigma_m: 0.0,
        });
        assert_eq!(a.suspect, vec![Suspicion::Contested]);
        assert!(a.fit_sigma_m >= calibrated(UNACCEPTED, 80.0, 6.0), "{a:?}");
    }

    /// A camera pose's fix is its nadir, 100 m from the photo's centre that the patch fit
    /// measured: the gate compares the fit's photo centre with it, so the pose is not a
    /// disagreement; the same nadir without its centre is one.
    #[test]
    fn a_poses_nadir_is_gated_by_its_photo_centre() {
        let summary = verified(40, 5);
        let mut pose = refinement(40);
        pose.lat = 0.0009; // about 100 m north of the patch fit at (0, 0)
        pose.centre = Some((0.00001, 0.0));
        let assess_with = |r: &Refinement| {
            assess(&Evidence {
                refined: Some(r),
                rerank: Some(&summary),
                retrieval: (0.0, 0.0, 40.0),
                spacing_m: 20.0,
                map_sigma_m: 0.0,
            })
        };
        let a = assess_with(&pose);
        assert!(a.trusted() && a.suspect.is_empty(), "{a:?}");
        assert!(a.fit_sigma_m < 5.0, "{}", a.fit_sigma_m);
        pose.centre = None;
        let b = assess_with(&pose);
        assert_eq!(b.suspect, vec![Suspicion::Disagreement]);
        assert!(b.fit_sigma_m > 90.0);
    }
}
