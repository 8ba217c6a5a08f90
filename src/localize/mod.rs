//! Localization: a prepared UAV photo -> candidates from the gallery -> a fused position with
//! an uncertainty.
//!
//! Strategies (DenseUAV's two, plus a safe default):
//! - `global`: rank the whole gallery (Global-Search).
//! - `neighbor`: rank only tiles within `radius_m` of a prior (the previous fix, the EXIF GPS,
//!   or `--near`), as DenseUAV's Neighbor-Search; unlike it, when nothing is in range or the
//!   best score is below `min_score`, fall back to a global search (`global-fallback`).
//! - `auto`: `neighbor` when there is a prior, else `global`.
//!
//! Fusion ([`fuse`]): the top-`k` hits of the best-scoring heading vote for their tile
//! centres; the densest cluster of votes gives the position and its 1-sigma uncertainty.
//! The hits are reported in `top`.
//!
//! Refinement ([`refine`], on unless `--no-refine`): the top candidates' imagery is matched
//! against the photo (SIFT, RANSAC); a verified fit replaces the fused position, heading and
//! uncertainty (`refined: true`), the fused one stays in `retrieval`.

pub mod photo;
pub mod query;
pub mod refine;
pub mod track;

use std::path::Path;

use serde::Serialize;

use crate::embed::{query_embedder, Embedder};
use crate::error::{Error, Result};
use crate::geo;
use crate::index::{Filter, Hit, Region, VectorIndex};
use crate::store::{GalleryParams, Store};
use query::{GalleryScale, Prepared, QueryOptions};

/// Hits looked at per fused candidate when searching for rival places.
const RIVAL_POOL: usize = 5;

/// Which search to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Strategy {
    Auto,
    Global,
    Neighbor,
}

/// Where a prior position came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Prior {
    pub lat: f64,
    pub lon: f64,
    pub radius_m: f64,
    pub source: &'static str,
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
    /// Estimated 1-sigma horizontal uncertainty per axis, metres.
    pub error_m: f64,
    /// Best cosine similarity.
    pub score: f32,
    /// What was actually run: `global`, `neighbor` or `global-fallback`.
    pub strategy: String,
    /// Heading of the photo's top edge (clockwise from north), when known or estimated.
    pub heading_deg: Option<f64>,
    /// `xmp`, `given` or `rotations` (best of the tried headings).
    pub heading_source: &'static str,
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
    /// The retrieval-only fix (equal to lat/lon/error_m when not refined).
    pub retrieval: RetrievalFix,
    /// What the refinement tried and found (absent with --no-refine).
    pub refinement: Option<refine::Attempt>,
}

/// The fused retrieval position, before refinement.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RetrievalFix {
    pub lat: f64,
    pub lon: f64,
    pub error_m: f64,
}

/// A gallery ready to answer queries: its model, vectors and geometry.
pub struct Locator {
    pub embedder: Embedder,
    pub index: VectorIndex,
    pub params: GalleryParams,
    pub scales: Vec<GalleryScale>,
    /// The gallery file (stored tiles are read from it when a mosaic is gone).
    pub db: std::path::PathBuf,
    /// Each epoch's mosaic files.
    pub epoch_mosaics: std::collections::HashMap<String, Vec<std::path::PathBuf>>,
    refiner: Option<refine::Refiner>,
    tiles: Option<Store>,
}

impl Locator {
    /// Loads the gallery's model and vectors.
    pub fn open(store: &Store, model: Option<&Path>) -> Result<Locator> {
        let summary = store.summary()?;
        let params = summary
            .params
            .ok_or_else(|| Error::gallery(&store.path, "has no tiles (build it first)"))?;
        let (row, embedder) = query_embedder(store, None, model)?;
        let index = VectorIndex::load(store, &row)?;
        if index.is_empty() {
            return Err(Error::gallery(
                &store.path,
                "has no embeddings (run skyfix embed)",
            ));
        }
        // Each scale's tile width in pixels of the zoom (the same for every tile of a built
        // gallery, and per height for an imported one), as ground metres at the gallery's
        // origin: a gallery and any part exported from it prepare queries identically.
        let mut st = store.conn.prepare(
            "SELECT scale, width_m, lat FROM tiles
             WHERE id IN (SELECT min(id) FROM tiles GROUP BY scale) ORDER BY scale",
        )?;
        let scales = st
            .query_map([], |r| {
                Ok((
                    r.get::<_, f64>(0)?,
                    r.get::<_, f64>(1)?,
                    r.get::<_, f64>(2)?,
                ))
            })?
            .collect::<rusqlite::Result<Vec<_>>>()?
            .into_iter()
            .map(|(scale, width_m, lat)| {
                let px = (width_m / geo::ground_res(lat, params.zoom) * 1e6).round() / 1e6;
                GalleryScale {
                    scale,
                    width_m: px * geo::ground_res(params.origin_lat, params.zoom),
                }
            })
            .collect();
        drop(st);
        let mut epoch_mosaics: std::collections::HashMap<String, Vec<std::path::PathBuf>> =
            Default::default();
        for e in &summary.epochs {
            // Pre-cut imports have no georeferenced mosaics: their stored tiles are used.
            let paths: Vec<std::path::PathBuf> = e
                .mosaics
                .iter()
                .filter(|m| !m.srs.is_empty())
                .map(|m| m.path.clone().into())
                .collect();
            epoch_mosaics.insert(e.epoch.clone(), paths);
        }
        Ok(Locator {
            embedder,
            index,
            params,
            scales,
            db: store.path.clone(),
            epoch_mosaics,
            refiner: None,
            tiles: None,
        })
    }

    /// Prepares the photo at `path` for this gallery.
    pub fn prepare(&self, path: &Path, opts: &QueryOptions) -> Result<Prepared> {
        query::prepare(path, &self.scales, self.params.out_px, opts)
    }

    /// Locates a photo. `prior` (the previous fix, for tracking) wins over `--near` and GPS.
    pub fn locate(&mut self, path: &Path, prior: Option<Prior>, o: &LocateOptions) -> Result<Fix> {
        let prepared = self.prepare(path, &o.query)?;
        let prior = prior
            .or(o.near.map(|(lat, lon)| Prior {
                lat,
                lon,
                radius_m: o.radius_m,
                source: "near",
            }))
            .or(if o.gps_prior {
                prepared.meta.gps.map(|(lat, lon)| Prior {
                    lat,
                    lon,
                    radius_m: o.radius_m,
                    source: "gps",
                })
            } else {
                None
            });
        self.locate_prepared(&path.display().to_string(), &prepared, prior, o)
    }

    /// Locates an already prepared query.
    pub fn locate_prepared(
        &mut self,
        name: &str,
        p: &Prepared,
        prior: Option<Prior>,
        o: &LocateOptions,
    ) -> Result<Fix> {
        Ok(self.locate_ranked(name, p, prior, o, 0)?.0)
    }

    /// [`Self::locate_prepared`], also returning the ranking of the winning heading to at
    /// least `depth` tiles (for evaluation). The fix is the same whatever `depth` is.
    pub fn locate_ranked(
        &mut self,
        name: &str,
        p: &Prepared,
        prior: Option<Prior>,
        o: &LocateOptions,
        depth: usize,
    ) -> Result<(Fix, Vec<Hit>)> {
        let imgs: Vec<&image::RgbImage> = p.variants.iter().map(|v| &v.image).collect();
        let vecs = self.embedder.embed_images(&imgs)?;
        let k = o.k.max(1);
        // Beyond the k fused, more hits let the fusion see rival places.
        let pool = k * RIVAL_POOL;
        // Top-k of every variant (one per heading tried), optionally inside the prior's circle.
        let search = |region: Option<Region>| -> Result<Vec<Vec<Hit>>> {
            p.variants
                .iter()
                .zip(&vecs)
                .map(|(v, q)| {
                    let f = Filter {
                        region,
                        epochs: o.epochs.clone(),
                        scales: v.scale.into_iter().collect(),
                    };
                    self.index.search(q, pool.max(depth), &f)
                })
                .collect()
        };
        let top_score = |runs: &[Vec<Hit>]| {
            runs.iter()
                .filter_map(|h| h.first())
                .map(|h| h.score)
                .fold(f32::NEG_INFINITY, f32::max)
        };
        let want_neighbor = match o.strategy {
            Strategy::Global => false,
            Strategy::Neighbor => true,
            Strategy::Auto => prior.is_some(),
        };
        let (runs, strategy) = match (want_neighbor, prior.as_ref()) {
            (true, Some(pr)) => {
                let runs = search(Some(Region::Circle {
                    lat: pr.lat,
                    lon: pr.lon,
                    radius_m: pr.radius_m,
                }))?;
                if top_score(&runs) >= o.min_score {
                    (runs, "neighbor")
                } else {
                    (search(None)?, "global-fallback")
                }
            }
            (true, None) => (search(None)?, "global-fallback"),
            (false, _) => (search(None)?, "global"),
        };
        // The heading whose square scores best wins.
        let (vi, hits) = runs
            .iter()
            .enumerate()
            .filter(|(_, h)| !h.is_empty())
            .max_by(|a, b| a.1[0].score.total_cmp(&b.1[0].score))
            .ok_or_else(|| {
                Error::NotFound(format!("{name}: no gallery tile matches the filters"))
            })?;
        let v = &p.variants[vi];
        let width = v
            .scale
            .and_then(|s| self.scales.iter().find(|gs| gs.scale == s))
            .map(|gs| gs.width_m)
            .unwrap_or_else(|| {
                self.scales
                    .iter()
                    .map(|gs| gs.width_m)
                    .fold(f64::INFINITY, f64::min)
            });
        let fused = fuse(
            &self.index,
            &hits[..hits.len().min(pool)],
            k,
            width,
            self.params.spacing_m,
            o.tau,
        );
        let attempt = if o.refine.enabled {
            Some(self.refine(p, &hits[..hits.len().min(o.refine.candidates)], &o.refine)?)
        } else {
            None
        };
        let refined = attempt.as_ref().and_then(|a| a.result.clone());
        let retrieval = RetrievalFix {
            lat: fused.lat,
            lon: fused.lon,
            error_m: fused.sigma_m,
        };
        let fix = Fix {
            image: name.to_string(),
            lat: refined.as_ref().map_or(fused.lat, |r| r.lat),
            lon: refined.as_ref().map_or(fused.lon, |r| r.lon),
            error_m: refined.as_ref().map_or(fused.sigma_m, |r| r.sigma_m),
            score: hits[0].score,
            strategy: strategy.to_string(),
            heading_deg: if let Some(r) = &refined {
                Some(r.heading_deg)
            } else if p.heading_known || p.variants.len() > 1 {
                Some(v.heading_deg)
            } else {
                None
            },
            heading_source: if refined.is_some() {
                "refined"
            } else if p.heading_known {
                if o.query.heading_deg.is_some() {
                    "given"
                } else {
                    "xmp"
                }
            } else {
                "rotations"
            },
            scale: v.scale.or(Some(self.index.scale[hits[0].row])),
            query_ground_m: v.ground_m,
            inliers: fused.inliers,
            prior,
            top: hits
                .iter()
                .take(k)
                .map(|h| Candidate {
                    id: h.id,
                    lat: self.index.lat[h.row],
                    lon: self.index.lon[h.row],
                    epoch: self.index.epoch[h.row].clone(),
                    scale: self.index.scale[h.row],
                    score: h.score,
                })
                .collect(),
            refined: refined.is_some(),
            retrieval,
            refinement: attempt,
        };
        Ok((fix, hits.clone()))
    }

    /// Geometric verification of `hits` (see [`refine`]).
    fn refine(
        &mut self,
        p: &Prepared,
        hits: &[Hit],
        o: &refine::RefineOptions,
    ) -> Result<refine::Attempt> {
        let targets: Vec<refine::Target> = hits
            .iter()
            .map(|h| refine::Target {
                id: h.id,
                lat: self.index.lat[h.row],
                lon: self.index.lon[h.row],
                width_m: self
                    .scales
                    .iter()
                    .find(|g| g.scale == self.index.scale[h.row])
                    .map_or(30.0, |g| g.width_m),
                epoch: self.index.epoch[h.row].clone(),
            })
            .collect();
        if self.refiner.is_none() {
            self.refiner = Some(refine::Refiner::new(self.epoch_mosaics.clone())?);
        }
        let (db, tiles) = (&self.db, &mut self.tiles);
        let mut tile_image = |id: i64| -> Result<image::RgbImage> {
            if tiles.is_none() {
                *tiles = Some(Store::open_read(db)?);
            }
            let (bytes, _) = tiles.as_ref().expect("opened").tile_image(id)?;
            Ok(image::load_from_memory(&bytes)
                .map_err(|e| Error::gallery(db, format!("tile {id} cannot be decoded: {e}")))?
                .to_rgb8())
        };
        self.refiner.as_mut().expect("created").refine(
            p,
            &targets,
            self.params.zoom,
            &mut tile_image,
            o,
        )
    }
}

/// A fused position.
#[derive(Debug, Clone, Copy)]
pub struct Fused {
    pub lat: f64,
    pub lon: f64,
    /// 1-sigma per axis, metres.
    pub sigma_m: f64,
    /// Votes that agreed with the chosen position.
    pub inliers: usize,
}

/// Fuses ranked hits into one position.
///
/// Each of the first `k` hits votes for its tile centre with weight `exp((s - s_top) / tau)`.
/// The position is the weighted mean of the votes within `r = clamp(2 * spacing, 6 m, tile
/// width)` of the densest vote (Gaussian kernel density, bandwidth `r / 2`). Per-axis
/// variance: the inliers' weighted spread, plus the grid's quantisation `spacing^2 / 12`,
/// plus, for the best-scoring hit among all `hits` that lies more than `2r` from the
/// position (a rival place), `exp(-lead / tau) * d^2 / 2`, where `lead` is how much the
/// top score beats it and `d` its distance: a near tie with a distant place is an
/// uncertain fix.
pub fn fuse(
    index: &VectorIndex,
    hits: &[Hit],
    k: usize,
    tile_width_m: f64,
    spacing_m: f64,
    tau: f32,
) -> Fused {
    let ref_row = hits[0].row;
    let (lat0, lon0) = (index.lat[ref_row], index.lon[ref_row]);
    let (my, mx) = (geo::metres_per_deg_lat(lat0), geo::metres_per_deg_lon(lat0));
    let top = hits[0].score;
    let local = |h: &Hit| {
        (
            (index.lon[h.row] - lon0) * mx,
            (index.lat[h.row] - lat0) * my,
        )
    };
    // (x, y, weight) in local metres around the top-1 centre.
    let votes: Vec<(f64, f64, f64)> = hits
        .iter()
        .take(k)
        .map(|h| {
            let (x, y) = local(h);
            (x, y, f64::from(((h.score - top) / tau).exp()))
        })
        .collect();
    let d2 = |a: (f64, f64), x: f64, y: f64| (a.0 - x).powi(2) + (a.1 - y).powi(2);
    let r = (2.0 * spacing_m).max(6.0).min(tile_width_m.max(6.0));
    let bw2 = 2.0 * (r / 2.0).powi(2);
    let density: Vec<f64> = votes
        .iter()
        .map(|a| {
            votes
                .iter()
                .map(|b| b.2 * (-d2((b.0, b.1), a.0, a.1) / bw2).exp())
                .sum()
        })
        .collect();
    let best = (0..votes.len())
        .max_by(|&a, &b| density[a].total_cmp(&density[b]))
        .expect("at least one vote");
    let (bx, by) = (votes[best].0, votes[best].1);
    let inl: Vec<&(f64, f64, f64)> = votes
        .iter()
        .filter(|v| d2((v.0, v.1), bx, by) <= r * r)
        .collect();
    let sw: f64 = inl.iter().map(|v| v.2).sum();
    let cx = inl.iter().map(|v| v.0 * v.2).sum::<f64>() / sw;
    let cy = inl.iter().map(|v| v.1 * v.2).sum::<f64>() / sw;
    let spread = inl
        .iter()
        .map(|v| v.2 * d2((v.0, v.1), cx, cy))
        .sum::<f64>()
        / sw
        / 2.0;
    let quant = spacing_m * spacing_m / 12.0;
    let ambiguity = hits
        .iter()
        .map(|h| (h, local(h)))
        .find(|(_, p)| d2(*p, cx, cy) > 4.0 * r * r)
        .map(|(h, p)| f64::from((-(top - h.score).max(0.0) / tau).exp()) * d2(p, cx, cy) / 2.0)
        .unwrap_or(0.0);
    Fused {
        lat: lat0 + cy / my,
        lon: lon0 + cx / mx,
        sigma_m: (spread + quant + ambiguity).sqrt(),
        inliers: inl.len(),
    }
}
