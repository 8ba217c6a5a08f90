//! What a caller asks of the localizer and what it answers: the strategies and searches,
//! priors, [`LocateOptions`], and the [`Fix`] with its candidates and stage times.

use serde::Serialize;

use super::query::{self, QueryOptions};
use super::{accuracy, refine, rerank};

/// Which search to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    Auto,
    Global,
    Neighbor,
}

crate::named_enum!(Strategy { Auto => "auto", Global => "global", Neighbor => "neighbor" });

/// The search that was actually run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Search {
    Global,
    Neighbor,
    /// A neighbour search found nothing good enough in range and searched everything.
    GlobalFallback,
}

crate::named_enum!(Search {
    Global => "global",
    Neighbor => "neighbor",
    GlobalFallback => "global-fallback",
});

/// Where a fix's heading came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadingSource {
    /// The photo's DJI XMP yaw.
    Xmp,
    /// The caller's `--heading-deg`.
    Given,
    /// The best of the headings tried.
    Rotations,
    /// The geometric fit of the refinement.
    Refined,
    /// The rotation of the patch-descriptor fit that verified the best candidate.
    Verified,
    /// The flight controller's heading (`serve` with a MAVLink link), for a photo without
    /// its own.
    Autopilot,
}

crate::named_enum!(HeadingSource {
    Xmp => "xmp",
    Given => "given",
    Rotations => "rotations",
    Refined => "refined",
    Verified => "verified",
    Autopilot => "autopilot",
});

/// Where a prior position came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PriorSource {
    /// `--near`.
    Near,
    /// The photo's EXIF GPS.
    Gps,
    /// A track's prediction.
    Track,
    /// The query's true position (evaluation of the neighbour search).
    Truth,
}

crate::named_enum!(PriorSource {
    Near => "near",
    Gps => "gps",
    Track => "track",
    Truth => "truth",
});

/// A prior position and the radius searched around it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Prior {
    pub lat: f64,
    pub lon: f64,
    pub radius_m: f64,
    pub source: PriorSource,
}

/// Options of `locate`.
#[derive(Debug, Clone)]
pub struct LocateOptions {
    pub strategy: Strategy,
    /// A prior given by the caller (`--near`), preferred over the EXIF GPS.
    pub near: Option<(f64, f64)>,
    pub radius_m: f64,
    /// Use the photo's EXIF GPS as a prior.
    pub gps_prior: bool,
    /// Candidates fused.
    pub k: usize,
    /// Below this best score a neighbour search falls back to a global one.
    pub min_score: f32,
    /// Temperature of the fusion weights.
    pub tau: f32,
    /// Restrict to these epochs (empty: all).
    pub epochs: Vec<String>,
    pub query: QueryOptions,
    /// Geometric verification of the top candidates.
    pub refine: refine::RefineOptions,
    /// Re-ranking of the shortlist by patch descriptors (models that keep them).
    pub rerank: rerank::RerankOptions,
}

impl Default for LocateOptions {
    fn default() -> Self {
        LocateOptions {
            strategy: Strategy::Auto,
            near: None,
            radius_m: 200.0,
            gps_prior: true,
            k: 10,
            min_score: 0.5,
            tau: 0.01,
            epochs: Vec::new(),
            query: QueryOptions::default(),
            refine: refine::RefineOptions::default(),
            rerank: rerank::RerankOptions::default(),
        }
    }
}

/// A gallery tile among a fix's candidates.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub epoch: String,
    pub scale: f64,
    pub score: f32,
}

/// A position estimate for one photo.
#[derive(Debug, Clone, Serialize)]
pub struct Fix {
    pub image: String,
    pub lat: f64,
    pub lon: f64,
    /// Estimated 1-sigma horizontal uncertainty per axis, metres: the fit's calibrated sigma
    /// and the map's own, in quadrature (see [`accuracy`]).
    pub error_m: f64,
    /// How far off the fix may be, and whether the evidence supports it.
    #[serde(flatten)]
    pub accuracy: accuracy::Accuracy,
    /// Best cosine similarity.
    pub score: f32,
    /// What was actually run: `global`, `neighbor` or `global-fallback`.
    pub strategy: Search,
    /// Heading of the photo's top edge (clockwise from north), when known or estimated.
    pub heading_deg: Option<f64>,
    /// `xmp`, `given`, `rotations` (best of the tried headings) or `refined`.
    pub heading_source: HeadingSource,
    /// Gallery scale matched.
    pub scale: Option<f64>,
    /// Ground side of the query square, metres, when the footprint is known.
    pub query_ground_m: Option<f64>,
    /// Candidates that agreed with the fused position.
    pub inliers: usize,
    pub prior: Option<Prior>,
    /// The candidates fused, best first.
    pub top: Vec<Candidate>,
    /// The position comes from a geometric fit to a candidate's imagery.
    pub refined: bool,
    /// The best candidate was verified by its patch descriptors (models that keep them).
    pub verified: bool,
    /// The retrieval-only fix (equal to lat/lon/error_m when not refined).
    pub retrieval: RetrievalFix,
    /// What the re-ranking verified (models with patch descriptors, unless --no-rerank).
    pub rerank: Option<rerank::RerankSummary>,
    /// What the refinement tried and found (absent with --no-refine).
    pub refinement: Option<refine::Attempt>,
    /// Milliseconds of each stage of this fix.
    pub stages_ms: Stages,
}

/// Milliseconds of each stage of a fix: the query's preparation, then embedding, scan,
/// fusion, re-ranking and refinement.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Stages {
    #[serde(flatten)]
    pub prep: query::PrepStages,
    pub embed: f64,
    pub scan: f64,
    pub fuse: f64,
    pub rerank: f64,
    pub refine: f64,
}

impl Stages {
    pub fn total(&self) -> f64 {
        let p = &self.prep;
        p.read + p.exif + p.decode + p.warp + self.located()
    }

    /// The stages after the photo was prepared: embedding to refinement.
    pub fn located(&self) -> f64 {
        self.embed + self.scan + self.fuse + self.rerank + self.refine
    }
}

/// The fused retrieval position, before refinement.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RetrievalFix {
    pub lat: f64,
    pub lon: f64,
    pub error_m: f64,
}
