//! `skyfix eval`: every query of a set is located against the gallery exactly as `locate`
//! would, and its ranking and fused fix are scored.
//!
//! - Ranking: the gallery ranked for the query's winning heading (the whole gallery, or the
//!   circle around the truth for `neighbor`), so AP sees every true match as in the
//!   University-1652/DenseUAV code; rows keep the first `depth` results.
//! - A result is a hit when it has the query's class (both sides carry classes, as DenseUAV),
//!   else when its tile centre is within `hit_m` metres of the truth.
//! - `neighbor` simulates DenseUAV's Neighbor-Search: only tiles within `radius_m` of the true
//!   position are ranked (a prior as good as the radius).
//! - Aggregates are means over the located queries; MA@K and the error statistics use the
//!   top-1 tile centre and the fused estimate respectively (see [`super`]).

use std::collections::HashMap;
use std::time::Instant;

use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

use super::calibration::{calibration, Calibration, Checked, Sample, SigmaCheck};
use super::queries::Query;
use super::{average_precision, ma_at, recall_at, sdm_at, sdm_m_at, Ranked};
use crate::error::{Error, Result};
use crate::geo;
use crate::index::Hit;
use crate::localize::accuracy::Accuracy;
use crate::localize::{Fix, LocateOptions, Locator, Prior, PriorSource, Search, Strategy};
use crate::progress::Progress;
use crate::store::Store;
use crate::value;
use std::sync::atomic::Ordering::Relaxed;

/// K values reported for Recall@K, SDM@K and MA@K (metres).
pub const RECALL_K: [usize; 3] = [1, 5, 10];
pub const SDM_K: [usize; 4] = [1, 3, 5, 10];
pub const MA_M: [usize; 4] = [5, 10, 20, 50];

/// Largest `--truth-sigma-m`, metres.
pub const MAX_TRUTH_SIGMA_M: f64 = 1000.0;

/// Values at K, serialised as a JSON object `{"K": value}` in K order.
#[derive(Debug, Clone, PartialEq)]
pub struct AtK(pub Vec<(usize, f64)>);

impl AtK {
    pub fn get(&self, k: usize) -> Option<f64> {
        self.0.iter().find(|(kk, _)| *kk == k).map(|(_, v)| *v)
    }
}

impl Serialize for AtK {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(&k.to_string(), v)?;
        }
        m.end()
    }
}

/// What makes a ranked tile a true match.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HitBy {
    /// The query's class (DenseUAV).
    Class,
    /// A tile centre within the threshold of the truth.
    Distance,
}

crate::named_enum!(HitBy { Class => "class", Distance => "distance" });

/// How the hits of a ranking are decided.
#[derive(Debug, Clone, Serialize)]
pub struct HitRule {
    pub by: HitBy,
    /// The distance threshold, metres (distance rule only).
    pub threshold_m: Option<f64>,
}

/// Options of an evaluation.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// `Global` or `Neighbor`.
    pub strategy: Strategy,
    /// Results kept per query, and the longest SDM@K curve.
    pub depth: usize,
    /// Distance within which a tile counts as a hit (default: the gallery's grid spacing).
    pub hit_m: Option<f64>,
    /// Scale `s` of the metre SDM variant, per metre.
    pub sdm_m_scale: f64,
    /// Radius of the simulated Neighbor-Search prior, metres.
    pub radius_m: f64,
    pub locate: LocateOptions,
    /// True headings of the queries' top edges (by [`super::queries::path_key`]), for the
    /// heading error (in place of the photos' XMP yaw).
    pub headings: HashMap<std::path::PathBuf, f64>,
    /// Give those headings to the localizer (as `--heading-deg`), instead of letting it
    /// find them.
    pub headings_known: bool,
    /// The ground width each query's localizer is told (by path key, as `--footprint-m`
    /// for that query alone), from `cut-queries`' footprints.csv.
    pub footprints: HashMap<std::path::PathBuf, f64>,
    /// Each query's look (keyed as `footprints`), from `cut-queries`' looks.csv.
    pub looks: HashMap<std::path::PathBuf, crate::localize::look::Look>,
    /// Which sigma the calibration checks (see [`super::calibration`]).
    pub sigma: SigmaCheck,
    /// The truth's own per-axis sigma, metres (0 for queries cut from imagery).
    pub truth_sigma_m: f64,
}

/// One ranked result of a query.
#[derive(Debug, Clone, Serialize)]
pub struct RankedTile {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub score: f32,
    pub epoch: String,
    pub scale: f64,
    pub class: Option<String>,
    pub hit: bool,
    pub distance_m: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Truth {
    pub lat: f64,
    pub lon: f64,
    pub class: Option<String>,
}

/// The localizer's fused estimate for a query.
#[derive(Debug, Clone, Serialize)]
pub struct Estimate {
    pub lat: f64,
    pub lon: f64,
    /// The localizer's own 1-sigma uncertainty, metres.
    pub sigma_m: f64,
    pub strategy: Search,
    pub heading_deg: Option<f64>,
    pub score: f32,
}

/// One query's results.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub query: String,
    pub truth: Truth,
    /// The first `depth` results, best first.
    pub top: Vec<RankedTile>,
    /// True matches in the whole ranking.
    pub hits: usize,
    pub fused: Estimate,
    /// Distance from the truth to the estimate (refined when refinement succeeded), metres.
    pub error_m: f64,
    /// The estimate's accuracy and integrity as the localizer stated them.
    pub accuracy: Accuracy,
    /// Its sigma and protection level as checked against this truth.
    pub checked: Checked,
    /// The estimate came from geometric refinement.
    pub refined: bool,
    /// The refinement's fit (the evidence its sigma came from), when refined.
    pub refinement: Option<crate::localize::refine::Refinement>,
    /// What the re-ranking by patch verification found (models with patch descriptors).
    pub rerank: Option<crate::localize::rerank::RerankSummary>,
    /// Distance from the truth to the retrieval-only (fused) estimate, metres.
    pub retrieval_error_m: f64,
    /// Heading error against the photo's own XMP yaw, degrees (refined fixes with a yaw).
    pub heading_error_deg: Option<f64>,
    /// Time spent refining, milliseconds.
    pub refine_ms: f64,
    /// Distance from the truth to the top-1 tile centre, metres.
    pub top1_error_m: f64,
    pub recall: AtK,
    pub ap: f64,
    pub sdm: AtK,
    pub sdm_m: AtK,
    /// Time to prepare, embed, rank and fuse, milliseconds.
    pub ms: f64,
}

/// Absolute difference of two headings, degrees in 0..=180.
pub fn angle_between(a: f64, b: f64) -> f64 {
    (((a - b).rem_euclid(360.0) + 180.0).rem_euclid(360.0) - 180.0).abs()
}

/// Median, mean and 90th percentile (linear interpolation between order statistics).
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Stats {
    pub median: f64,
    pub mean: f64,
    pub p90: f64,
}

impl Stats {
    pub fn of(v: &[f64]) -> Option<Stats> {
        if v.is_empty() {
            return None;
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        Some(Stats {
            median: percentile(&s, 0.5),
            mean: s.iter().sum::<f64>() / s.len() as f64,
            p90: percentile(&s, 0.9),
        })
    }
}

/// The `q` quantile of sorted values, interpolating linearly (numpy's default).
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    let pos = (sorted.len() - 1) as f64 * q;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

#[derive(Debug, Clone, Serialize)]
pub struct FailedQuery {
    pub query: String,
    pub error: String,
}

/// What `skyfix eval --json` writes.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub db: String,
    pub model: String,
    /// What the model was fitted on, for an adapted model (`skyfix adapt`): queries from
    /// one of its epochs do not measure another year.
    pub fitted_on: Option<serde_json::Value>,
    pub strategy: Strategy,
    pub queries: usize,
    pub evaluated: usize,
    pub failed: Vec<FailedQuery>,
    pub gallery_tiles: usize,
    pub depth: usize,
    pub hit: HitRule,
    pub recall: AtK,
    /// Mean average precision.
    pub ap: f64,
    /// DenseUAV's SDM@K (degrees, s = 5000).
    pub sdm: AtK,
    /// SDM@K for K = 1..=depth.
    pub sdm_curve: Vec<f64>,
    /// The metre variant, with its scale.
    pub sdm_m_scale: f64,
    pub sdm_m: AtK,
    /// SDM-m@K for K = 1..=depth.
    pub sdm_m_curve: Vec<f64>,
    /// MA@K: share of top-1 tile centres within K metres.
    pub ma: AtK,
    /// The same for the fused estimate.
    pub ma_fused: AtK,
    pub top1_error_m: Option<Stats>,
    /// Error of the estimate (refined where refinement succeeded).
    pub error_m: Option<Stats>,
    /// Error of the retrieval-only estimate, for the gain of refinement.
    pub retrieval_error_m: Option<Stats>,
    /// Share of queries whose fix was refined.
    pub refined_share: f64,
    /// Absolute heading error of refined fixes against the photos' XMP yaw, degrees.
    pub heading_error_deg: Option<Stats>,
    /// MA@K of the retrieval-only estimate.
    pub ma_retrieval: AtK,
    /// Whether the stated sigmas and protection levels hold, per kind of fix.
    pub calibration: Calibration,
    pub refine_ms_per_query: f64,
    pub ms_per_query: f64,
    pub rows: Vec<Row>,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        0.0
    } else {
        s / n as f64
    }
}

/// A query's SDM@K and SDM-m@K for K = 1..=depth.
pub type Curves = (Vec<f64>, Vec<f64>);

/// Aggregates of `rows`: recall, AP, SDM, SDM-m, MA and the error statistics. Shared by the
/// evaluation and anyone recomputing a report's aggregates from its rows.
pub fn aggregate(rows: &[Row], depth: usize, curves: &[Curves]) -> Aggregates {
    let mean_curve = |of: fn(&Curves) -> &Vec<f64>| -> Vec<f64> {
        (0..depth)
            .map(|i| mean(curves.iter().map(|c| of(c).get(i).copied().unwrap_or(0.0))))
            .collect()
    };
    let at = |ks: &[usize], f: &dyn Fn(&Row, usize) -> f64| {
        AtK(ks
            .iter()
            .map(|&k| (k, mean(rows.iter().map(|r| f(r, k)))))
            .collect())
    };
    let top1: Vec<f64> = rows.iter().map(|r| r.top1_error_m).collect();
    let fused: Vec<f64> = rows.iter().map(|r| r.error_m).collect();
    let retrieval: Vec<f64> = rows.iter().map(|r| r.retrieval_error_m).collect();
    let heading: Vec<f64> = rows.iter().filter_map(|r| r.heading_error_deg).collect();
    Aggregates {
        retrieval_error_m: Stats::of(&retrieval),
        ma_retrieval: AtK(MA_M
            .iter()
            .map(|&m| (m, ma_at(&retrieval, m as f64)))
            .collect()),
        refined_share: mean(rows.iter().map(|r| if r.refined { 1.0 } else { 0.0 })),
        heading_error_deg: Stats::of(&heading),
        recall: at(&RECALL_K, &|r, k| r.recall.get(k).unwrap_or(0.0)),
        ap: mean(rows.iter().map(|r| r.ap)),
        sdm: at(&SDM_K, &|r, k| r.sdm.get(k).unwrap_or(0.0)),
        sdm_m: at(&SDM_K, &|r, k| r.sdm_m.get(k).unwrap_or(0.0)),
        sdm_curve: mean_curve(|c| &c.0),
        sdm_m_curve: mean_curve(|c| &c.1),
        ma: AtK(MA_M.iter().map(|&m| (m, ma_at(&top1, m as f64))).collect()),
        ma_fused: AtK(MA_M.iter().map(|&m| (m, ma_at(&fused, m as f64))).collect()),
        top1_error_m: Stats::of(&top1),
        error_m: Stats::of(&fused),
    }
}

/// The aggregate part of a report.
#[derive(Debug, Clone)]
pub struct Aggregates {
    pub recall: AtK,
    pub ap: f64,
    pub sdm: AtK,
    pub sdm_m: AtK,
    pub sdm_curve: Vec<f64>,
    pub sdm_m_curve: Vec<f64>,
    pub ma: AtK,
    pub ma_fused: AtK,
    pub top1_error_m: Option<Stats>,
    pub error_m: Option<Stats>,
    pub retrieval_error_m: Option<Stats>,
    pub ma_retrieval: AtK,
    pub refined_share: f64,
    pub heading_error_deg: Option<Stats>,
}

impl EvalOptions {
    /// Checks every option against its range (see [`crate::value`]).
    pub fn validate(&self) -> Result<()> {
        value::count("k", self.depth, 1, crate::localize::validate::MAX_K)?;
        if !matches!(self.strategy, Strategy::Global | Strategy::Neighbor) {
            return Err(Error::invalid(
                "strategy",
                "auto",
                "eval runs global or neighbor",
            ));
        }
        value::positive("sdm-m-scale", self.sdm_m_scale)?;
        value::positive("radius-m", self.radius_m)?;
        value::number(
            "truth-sigma-m",
            self.truth_sigma_m,
            value::Bound::Incl(0.0),
            value::Bound::Incl(MAX_TRUTH_SIGMA_M),
        )?;
        if let Some(h) = self.hit_m {
            value::positive("hit-m", h)?;
        }
        self.locate.validate()
    }
}

/// Queries prepared and ranked together: enough for the batched scans to pay, few
/// enough that their photos stay small in memory.
const EVAL_BATCH: usize = 32;

/// Counts queries from half steps (embedded, located), so the bar moves as each query of
/// a batch advances; a batch's end shows all of it done (those that failed early too).
struct Halves<'a> {
    outer: &'a dyn Progress,
    /// Half steps since the batch began, and queries of the batches before it.
    halves: std::sync::atomic::AtomicU64,
    before: std::sync::atomic::AtomicU64,
    shown: std::sync::atomic::AtomicU64,
}

impl<'a> Halves<'a> {
    fn new(outer: &'a dyn Progress) -> Self {
        Halves {
            outer,
            halves: 0.into(),
            before: 0.into(),
            shown: 0.into(),
        }
    }

    fn show(&self, whole: u64) {
        let before = self.shown.fetch_max(whole, Relaxed);
        if whole > before {
            self.outer.advance(whole - before);
        }
    }

    /// The batch of `n` queries is over.
    fn batch_done(&self, n: u64) {
        self.halves.store(0, Relaxed);
        self.show(self.before.fetch_add(n, Relaxed) + n);
    }
}

impl Progress for Halves<'_> {
    fn advance(&self, n: u64) {
        let h = self.halves.fetch_add(n, Relaxed) + n;
        self.show(self.before.load(Relaxed) + h / 2);
    }
}

/// A query read and prepared, waiting for its batch to be located.
struct Job<'a> {
    name: String,
    p: crate::localize::query::Prepared,
    prior: Option<Prior>,
    lo: std::borrow::Cow<'a, LocateOptions>,
    yaw: Option<f64>,
    prepare_ms: f64,
}

/// How one evaluation judges and ranks: the hit rule, the gallery's classes, the options
/// every query is located with.
struct Judge<'a> {
    o: &'a EvalOptions,
    classes: HashMap<i64, String>,
    by_class: bool,
    hit_m: f64,
    locate: LocateOptions,
}

impl Judge<'_> {
    /// The ranking of a query as reported tiles, each marked hit or not.
    fn ranked(&self, loc: &Locator, q: &Query, hits: &[Hit]) -> Vec<RankedTile> {
        hits.iter()
            .map(|h| {
                let t = loc.index.hit(h.row);
                let class = self.classes.get(&h.id).cloned();
                let distance_m = geo::distance_m(q.lat, q.lon, t.lat, t.lon);
                RankedTile {
                    id: h.id,
                    lat: t.lat,
                    lon: t.lon,
                    score: h.score,
                    epoch: t.epoch.to_string(),
                    scale: t.scale,
                    hit: if self.by_class {
                        class.is_some() && class == q.class
                    } else {
                        distance_m <= self.hit_m
                    },
                    class,
                    distance_m,
                }
            })
            .collect()
    }

    /// Reads and prepares one query as `locate` would, with the prior and options it is
    /// located with.
    fn prepare(&self, loc: &Locator, q: &Query) -> Result<Job<'_>> {
        let t = Instant::now();
        let prior = (self.o.strategy == Strategy::Neighbor).then_some(Prior {
            lat: q.lat,
            lon: q.lon,
            radius_m: self.o.radius_m,
            source: PriorSource::Truth,
        });
        let given = self.o.headings.get(&super::queries::path_key(&q.path));
        let mut lo = std::borrow::Cow::Borrowed(&self.locate);
        if let (Some(&h), true) = (given, self.o.headings_known) {
            lo.to_mut().query.heading_deg = Some(h);
        }
        if let Some(&f) = self.o.footprints.get(&super::queries::path_key(&q.path)) {
            lo.to_mut().query.footprint_m = Some(f);
        }
        if let Some(&l) = self.o.looks.get(&super::queries::path_key(&q.path)) {
            lo.to_mut().query.look = Some(l);
        }
        let p = loc.prepare_for(&q.path, &lo)?;
        let yaw = given.copied().or(p.meta.yaw_deg);
        Ok(Job {
            name: q.path.display().to_string(),
            p,
            prior,
            lo,
            yaw,
            prepare_ms: t.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Scores a located query's ranking; also returns its SDM@K and SDM-m@K curves.
    fn row(&self, loc: &Locator, q: &Query, job: Job, fix: Fix, hits: &[Hit]) -> (Row, Curves) {
        let ms = job.prepare_ms + fix.stages_ms.located();
        let ranked = self.ranked(loc, q, hits);
        let at = positions(&ranked);
        let s = self.o.sdm_m_scale;
        let curves = (1..=self.o.depth)
            .map(|k| {
                (
                    sdm_at(&at, q.lat, q.lon, k),
                    sdm_m_at(&at, q.lat, q.lon, k, s),
                )
            })
            .unzip();
        (self.score(job.name, q, fix, job.yaw, ranked, ms), curves)
    }

    /// The row of a located query.
    fn score(
        &self,
        name: String,
        q: &Query,
        fix: Fix,
        yaw: Option<f64>,
        ranked: Vec<RankedTile>,
        ms: f64,
    ) -> Row {
        let list = positions(&ranked);
        let at =
            |ks: &[usize], f: &dyn Fn(usize) -> f64| AtK(ks.iter().map(|&k| (k, f(k))).collect());
        let error_m = geo::distance_m(q.lat, q.lon, fix.lat, fix.lon);
        Row {
            query: name,
            truth: Truth {
                lat: q.lat,
                lon: q.lon,
                class: q.class.clone(),
            },
            hits: ranked.iter().filter(|r| r.hit).count(),
            top1_error_m: ranked[0].distance_m,
            error_m,
            checked: self
                .o
                .sigma
                .check(&fix.accuracy, self.o.truth_sigma_m, error_m),
            accuracy: fix.accuracy.clone(),
            refined: fix.refined,
            refinement: fix.refinement.as_ref().and_then(|a| a.result.clone()),
            rerank: fix.rerank.clone(),
            retrieval_error_m: geo::distance_m(q.lat, q.lon, fix.retrieval.lat, fix.retrieval.lon),
            heading_error_deg: match (fix.refined, fix.heading_deg, yaw) {
                (true, Some(h), Some(y)) => Some(angle_between(h, y)),
                _ => None,
            },
            refine_ms: fix.refinement.as_ref().map_or(0.0, |a| a.ms),
            fused: Estimate {
                lat: fix.lat,
                lon: fix.lon,
                sigma_m: fix.error_m,
                strategy: fix.strategy,
                heading_deg: fix.heading_deg,
                score: fix.score,
            },
            recall: at(&RECALL_K, &|k| recall_at(&list, k)),
            ap: average_precision(&list),
            sdm: at(&SDM_K, &|k| sdm_at(&list, q.lat, q.lon, k)),
            sdm_m: at(&SDM_K, &|k| {
                sdm_m_at(&list, q.lat, q.lon, k, self.o.sdm_m_scale)
            }),
            ms,
            top: ranked.into_iter().take(self.o.depth).collect(),
        }
    }
}

/// The ranking as the metrics see it.
fn positions(ranked: &[RankedTile]) -> Vec<Ranked> {
    ranked
        .iter()
        .map(|r| Ranked {
            hit: r.hit,
            lat: r.lat,
            lon: r.lon,
        })
        .collect()
}

/// Rows, curves and failures of a set of queries.
type Judged = (Vec<Row>, Vec<Curves>, Vec<FailedQuery>);

impl Judge<'_> {
    /// Locates `queries` in batches and scores each; failures are reported in query order,
    /// whichever step they come from.
    fn locate_all(&self, loc: &mut Locator, queries: &[Query], progress: &dyn Progress) -> Judged {
        let (mut rows, mut curves, mut failed) = (Vec::new(), Vec::new(), Vec::new());
        progress.start(queries.len() as u64);
        let halves = Halves::new(progress);
        let full = loc.index.len();
        let failure = |q: &Query, e: Error| FailedQuery {
            query: q.path.display().to_string(),
            error: e.to_string(),
        };
        for batch in queries.chunks(EVAL_BATCH) {
            let (mut ready, mut lost) = (Vec::new(), Vec::new());
            for (i, q) in batch.iter().enumerate() {
                match self.prepare(loc, q) {
                    Ok(job) => ready.push((i, q, job)),
                    Err(e) => lost.push((i, failure(q, e))),
                }
            }
            let jobs: Vec<_> = ready
                .iter()
                .map(|(_, _, j)| (j.name.clone(), &j.p, j.prior, j.lo.as_ref()))
                .collect();
            let located = loc.locate_many_ranked_with(&jobs, full, &halves);
            for ((i, q, job), r) in ready.into_iter().zip(located) {
                match r {
                    Ok((fix, hits)) => {
                        let (row, curve) = self.row(loc, q, job, fix, &hits);
                        rows.push(row);
                        curves.push(curve);
                    }
                    Err(e) => lost.push((i, failure(q, e))),
                }
            }
            lost.sort_by_key(|(i, _)| *i);
            failed.extend(lost.into_iter().map(|(_, f)| f));
            halves.batch_done(batch.len() as u64);
        }
        (rows, curves, failed)
    }
}

/// Evaluates `queries` against the gallery behind `loc`.
pub fn evaluate(
    loc: &mut Locator,
    store: &Store,
    queries: &[Query],
    o: &EvalOptions,
    progress: &dyn Progress,
) -> Result<EvalReport> {
    o.validate()?;
    let classes = store.tile_classes()?;
    let by_class = !classes.is_empty() && queries.iter().all(|q| q.class.is_some());
    let hit_m = o.hit_m.unwrap_or(loc.params.spacing_m);
    if !(hit_m.is_finite() && hit_m > 0.0) {
        return Err(Error::invalid("hit-m", hit_m, "must be > 0"));
    }
    let mut locate = o.locate.clone();
    locate.strategy = o.strategy;
    locate.gps_prior = false;
    locate.near = None;
    let judge = Judge {
        o,
        classes,
        by_class,
        hit_m,
        locate,
    };
    let (rows, curves, failed) = judge.locate_all(loc, queries, progress);
    progress.finish();
    let a = aggregate(&rows, o.depth, &curves);
    let samples: Vec<Sample> = rows
        .iter()
        .map(|r| Sample::of(&r.accuracy, r.checked, r.error_m))
        .collect();
    Ok(EvalReport {
        db: store.path.display().to_string(),
        model: loc.index.model.clone(),
        fitted_on: store
            .models()?
            .into_iter()
            .find(|m| m.id == loc.index.model)
            .and_then(|m| m.fitted_on),
        strategy: o.strategy,
        queries: queries.len(),
        evaluated: rows.len(),
        failed,
        gallery_tiles: loc.index.len(),
        depth: o.depth,
        hit: HitRule {
            by: if by_class {
                HitBy::Class
            } else {
                HitBy::Distance
            },
            threshold_m: (!by_class).then_some(hit_m),
        },
        recall: a.recall,
        ap: a.ap,
        sdm: a.sdm,
        sdm_curve: a.sdm_curve,
        sdm_m_curve: a.sdm_m_curve,
        sdm_m_scale: o.sdm_m_scale,
        sdm_m: a.sdm_m,
        ma: a.ma,
        ma_fused: a.ma_fused,
        top1_error_m: a.top1_error_m,
        error_m: a.error_m,
        retrieval_error_m: a.retrieval_error_m,
        refined_share: a.refined_share,
        heading_error_deg: a.heading_error_deg,
        ma_retrieval: a.ma_retrieval,
        calibration: calibration(&samples, o.sigma, o.truth_sigma_m),
        refine_ms_per_query: mean(rows.iter().map(|r| r.refine_ms)),
        ms_per_query: mean(rows.iter().map(|r| r.ms)),
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate() {
        let s = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(percentile(&s, 0.5), 2.5);
        assert!((percentile(&s, 0.9) - 3.7).abs() < 1e-12);
        assert_eq!(percentile(&[5.0], 0.9), 5.0);
        let st = Stats::of(&[4.0, 1.0, 3.0, 2.0, 10.0]).unwrap();
        assert_eq!((st.median, st.mean), (3.0, 4.0));
        assert!((st.p90 - 7.6).abs() < 1e-12);
        assert!(Stats::of(&[]).is_none());
    }

    #[test]
    fn heading_differences_wrap() {
        assert_eq!(angle_between(10.0, 350.0), 20.0);
        assert_eq!(angle_between(220.0, 40.0), 180.0);
        assert_eq!(angle_between(-140.0, 42.0), 178.0);
    }

    #[test]
    fn at_k_serialises_in_k_order() {
        let a = AtK(vec![(1, 0.5), (5, 0.75), (10, 1.0)]);
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            r#"{"1":0.5,"5":0.75,"10":1.0}"#
        );
    }
}
