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

pub mod accuracy;
mod finish;
mod fix;
pub(crate) mod fuse;
pub mod look;
pub mod nodata;
pub mod photo;
pub mod query;
pub mod refine;
pub mod rerank;
pub mod track;
pub mod validate;
pub mod verify;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::embed::{query_embedder, Embedder};
use crate::error::{Error, Result};
use crate::geo;
use crate::index::{Filter, Hit, Region, VectorIndex};
use crate::store::{GalleryParams, Store};
pub use fix::*;
pub use fuse::{fuse, Fused};
use query::{GalleryScale, Prepared, QueryOptions};

/// A guided refinement looks for each feature within this many sigmas of the verified
/// fit's position (at least one patch).
const GUIDE_SIGMAS: f64 = 3.0;

/// Hits looked at per fused candidate when searching for rival places.
const RIVAL_POOL: usize = 5;

/// A gallery ready to answer queries: its model, vectors and geometry.
pub struct Locator {
    pub embedder: Embedder,
    pub index: VectorIndex,
    pub params: GalleryParams,
    pub scales: Vec<GalleryScale>,
    /// Each epoch's mosaic files.
    pub epoch_mosaics: HashMap<String, Vec<PathBuf>>,
    /// Each epoch's map sigma (per axis, metres; the default where none was stated).
    pub map_sigma_m: HashMap<String, f64>,
    refiner: Option<refine::Refiner>,
    /// The gallery (stored tiles are read from it when a mosaic is gone).
    gallery: Store,
    /// Patch descriptors of the gallery's tiles (models that keep them).
    patches: Option<rerank::PatchCache>,
    /// The area the gallery's tiles cover (for telling a prior out of reach).
    extent: Option<geo::BBox>,
    /// Photo values left out by [`Locator::locate`] (see `PhotoMeta::warnings`), with the
    /// photo's path, for the caller to show and clear.
    pub warnings: Vec<String>,
    /// The catalog this gallery was assembled from ([`crate::catalog::assemble`]): the
    /// tiles around the queries' priors, and with [`Assembly::global`] each global search's
    /// top tiles. A search it was not assembled for (a fallback to a global one, a global
    /// one without `global`) is an error rather than a search of part of the region.
    pub assembled_from: Option<Assembly>,
    /// The last [`Locator::locate`] was refused a fallback to a global search on an
    /// assembly without its tiles (the caller may assemble them and locate again).
    pub fallback_refused: std::cell::Cell<bool>,
}

/// Where an assembled gallery came from, and what it holds.
#[derive(Debug, Clone)]
pub struct Assembly {
    pub catalog: PathBuf,
    /// It holds the top tiles of every global search its queries run
    /// ([`Locator::global_searches`]).
    pub global: bool,
    /// It holds the top tiles of the global search its query's neighbour search falls
    /// back to.
    pub fallback: bool,
}

/// What locating a query found, before it becomes a [`Fix`].
struct Outcome {
    /// The winning variant (heading).
    vi: usize,
    fused: Fused,
    search: Search,
    prior: Option<Prior>,
    rerank: Option<rerank::RerankSummary>,
    attempt: Option<refine::Attempt>,
}

/// A query's variants embedded: their vectors and patch descriptors, and the time it took.
struct Embedded {
    vecs: Vec<Vec<f32>>,
    patches: Vec<Option<crate::embed::Patches>>,
    ms: f64,
}

/// The rankings of every variant (heading) of a query, and the search that made them.
struct Ranking {
    runs: Vec<Vec<Hit>>,
    search: Search,
    /// The region the runs were searched in (the prior's circle, or none: everything).
    region: Option<Region>,
}

/// Embeds the variants of a query [`validate::ROTATION_BATCH`] at a time: the model's
/// memory stays that of one small batch whatever `--rotations` is.
fn embed_in_batches(
    e: &mut Embedder,
    imgs: &[&image::RgbImage],
    valid: &[Option<&[bool]>],
) -> Result<Vec<crate::embed::Embedded>> {
    let mut out = Vec::with_capacity(imgs.len());
    for (chunk, v) in imgs
        .chunks(validate::ROTATION_BATCH)
        .zip(valid.chunks(validate::ROTATION_BATCH))
    {
        out.extend(e.embed_masked(chunk, v)?);
    }
    Ok(out)
}

/// Each scale's tile width in pixels of the zoom (the same for every tile of a built
/// gallery, and per height for an imported one), as ground metres at the gallery's origin:
/// a gallery and any part exported from it prepare queries identically.
pub fn gallery_scales(store: &Store, params: &GalleryParams) -> Result<Vec<GalleryScale>> {
    Ok(store
        .scale_widths()?
        .into_iter()
        .map(|s| {
            let px = (s.width_m / geo::ground_res(s.lat, params.zoom) * 1e6).round() / 1e6;
            GalleryScale {
                scale: s.scale,
                width_m: px * geo::ground_res(params.origin_lat, params.zoom),
            }
        })
        .collect())
}

impl Locator {
    /// The gallery's file.
    pub fn gallery_path(&self) -> &Path {
        &self.gallery.path
    }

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
        let patches = match embedder.manifest.patch_output {
            Some(_) => Some(rerank::PatchCache::new(store.reopen_read()?, &row.id)),
            None => None,
        };
        Ok(Locator {
            embedder,
            index,
            params,
            scales: gallery_scales(store, &params)?,
            epoch_mosaics: summary.epoch_mosaics(),
            map_sigma_m: store
                .map_accuracy()?
                .into_iter()
                .map(|(e, a)| (e, a.sigma_m()))
                .collect(),
            refiner: None,
            gallery: store.reopen_read()?,
            patches,
            extent: summary.footprint_bbox,
            warnings: Vec::new(),
            assembled_from: None,
            fallback_refused: Default::default(),
        })
    }

    /// Points this locator at `store`, another gallery of its model and region (an assembly
    /// from a catalog's shards, [`crate::catalog::assemble`]), keeping its embedder and its
    /// scales (the region's: an assembly may hold tiles of only some of them): the vectors,
    /// parameters, mosaics and patch descriptors are the new gallery's, the refinement's
    /// windows start afresh.
    pub fn switch_gallery(&mut self, store: &Store) -> Result<()> {
        let summary = store.summary()?;
        let params = summary
            .params
            .ok_or_else(|| Error::gallery(&store.path, "has no tiles (build it first)"))?;
        let row = store.query_model(Some(&self.index.model))?;
        let index = VectorIndex::load(store, &row)?;
        self.patches = match self.embedder.manifest.patch_output {
            Some(_) => Some(rerank::PatchCache::new(store.reopen_read()?, &row.id)),
            None => None,
        };
        self.map_sigma_m = store
            .map_accuracy()?
            .into_iter()
            .map(|(e, a)| (e, a.sigma_m()))
            .collect();
        (self.index, self.params) = (index, params);
        self.epoch_mosaics = summary.epoch_mosaics();
        self.extent = summary.footprint_bbox;
        self.gallery = store.reopen_read()?;
        self.refiner = None;
        Ok(())
    }

    /// Prepares the photo at `path` for this gallery (full squares for models that pool
    /// inside the inscribed circle).
    pub fn prepare(&self, path: &Path, opts: &QueryOptions) -> Result<Prepared> {
        let mut o = opts.clone();
        o.circle = self.embedder.manifest.circle;
        query::prepare(path, &self.scales, self.params.out_px, &o)
    }

    /// [`Self::prepare`] with `o`'s query options, without the refinement photo when `o`
    /// will not refine.
    pub fn prepare_for(&self, path: &Path, o: &LocateOptions) -> Result<Prepared> {
        let mut q = o.query.clone();
        q.refinement_photo &= o.refine.enabled;
        self.prepare(path, &q)
    }

    /// Locates a photo. `prior` (the previous fix, for tracking) wins over `--near` and GPS.
    pub fn locate(&mut self, path: &Path, prior: Option<Prior>, o: &LocateOptions) -> Result<Fix> {
        self.fallback_refused.set(false);
        let prepared = self.prepare_for(path, o)?;
        let at = path.display();
        let found = prepared.meta.warnings.iter().map(|w| format!("{at}: {w}"));
        self.warnings.extend(found);
        let prior = Self::prior_for(&prepared.meta, prior, o);
        if let Some(w) = prior.as_ref().and_then(|p| self.far_prior(p)) {
            self.warnings.push(format!("{at}: {w}"));
        }
        self.locate_prepared(&path.display().to_string(), &prepared, prior, o)
    }

    /// The prior a photo whose metadata says `meta` is searched around: `prior` (a
    /// track's), else `--near`, else its EXIF GPS (unless `o.gps_prior` is off).
    pub fn prior_for(
        meta: &photo::PhotoMeta,
        prior: Option<Prior>,
        o: &LocateOptions,
    ) -> Option<Prior> {
        let near = o.near.map(|(lat, lon)| (lat, lon, PriorSource::Near));
        let gps = || {
            let g = meta.gps.filter(|_| o.gps_prior);
            g.map(|(lat, lon)| (lat, lon, PriorSource::Gps))
        };
        prior.or(near.or_else(gps).map(|(lat, lon, source)| Prior {
            lat,
            lon,
            radius_m: o.radius_m,
            source,
        }))
    }

    /// Whether locating with `o` around `prior` starts with a global search.
    pub fn searches_globally(o: &LocateOptions, prior: Option<&Prior>) -> bool {
        Self::global_search(o, prior).is_some()
    }

    /// Why a `--near` or GPS prior cannot help: the gallery's area lies farther than its
    /// radius (plus one tile width), so the search that follows is the whole gallery's.
    /// None for a useful prior, and for a track's. O(1): the distance to the area's box.
    fn far_prior(&self, p: &Prior) -> Option<String> {
        if !matches!(p.source, PriorSource::Near | PriorSource::Gps) {
            return None;
        }
        let b = self.extent?;
        let reach = p.radius_m + self.scales.iter().map(|s| s.width_m).fold(0.0, f64::max);
        // (max/min, not clamp: a corrupt stored box must not panic)
        let (lat, lon) = (
            p.lat.max(b.min_lat).min(b.max_lat),
            p.lon.max(b.min_lon).min(b.max_lon),
        );
        let d = geo::distance_m(p.lat, p.lon, lat, lon);
        (d > reach).then(|| {
            format!(
                "the {} prior {:.6},{:.6} is {:.1} km from the gallery's area: searching the whole gallery",
                p.source,
                p.lat,
                p.lon,
                d / 1e3
            )
        })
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

    /// What variant `i` of `p` is matched against: `region`, the asked epochs, its scale.
    fn variant_filter(p: &Prepared, i: usize, region: Option<Region>, o: &LocateOptions) -> Filter {
        Filter {
            region,
            epochs: o.epochs.clone(),
            scales: p.variants[i].scale.into_iter().collect(),
        }
    }

    /// Top-`n` of every variant of `p` (one per heading tried), optionally in `region`.
    fn search_variants(
        &self,
        p: &Prepared,
        vecs: &[Vec<f32>],
        region: Option<Region>,
        n: usize,
        o: &LocateOptions,
    ) -> Result<Vec<Vec<Hit>>> {
        Ok(self.search_all(&[(p, vecs, o)], region, n)?.remove(0))
    }

    /// [`Self::search_variants`] of many queries: variants matched against the same tiles
    /// (scale and epochs) are ranked in one batched pass over the gallery, whichever query
    /// they belong to; the hits are those of one search each, bit for bit.
    fn search_all(
        &self,
        queries: &[(&Prepared, &[Vec<f32>], &LocateOptions)],
        region: Option<Region>,
        n: usize,
    ) -> Result<Vec<Vec<Vec<Hit>>>> {
        let mut runs: Vec<Vec<Vec<Hit>>> = queries
            .iter()
            .map(|(_, vecs, _)| vec![Vec::new(); vecs.len()])
            .collect();
        // Every (query, variant) with the filter it is searched with.
        let mut todo: Vec<(usize, usize, Filter)> = queries
            .iter()
            .enumerate()
            .flat_map(|(qi, (p, vecs, o))| {
                (0..vecs.len()).map(move |vi| (qi, vi, Self::variant_filter(p, vi, region, o)))
            })
            .collect();
        while let Some((_, _, f)) = todo.first().cloned() {
            let (group, rest): (Vec<_>, Vec<_>) = todo.into_iter().partition(|t| t.2 == f);
            todo = rest;
            let qs: Vec<&[f32]> = group
                .iter()
                .map(|&(qi, vi, _)| queries[qi].1[vi].as_slice())
                .collect();
            for ((qi, vi, _), hits) in group.into_iter().zip(self.index.search_many(&qs, n, &f)?) {
                runs[qi][vi] = hits;
            }
        }
        Ok(runs)
    }

    /// Runs the strategy: a neighbour search around the prior when asked for (falling back
    /// to a global one when its best score is below `min_score`), else a global search.
    fn rank(
        &self,
        p: &Prepared,
        vecs: &[Vec<f32>],
        prior: Option<&Prior>,
        o: &LocateOptions,
        n: usize,
    ) -> Result<Ranking> {
        let top_score = |runs: &[Vec<Hit>]| {
            runs.iter()
                .filter_map(|h| h.first())
                .map(|h| h.score)
                .fold(f32::NEG_INFINITY, f32::max)
        };
        let global = |search| -> Result<Ranking> {
            Ok(Ranking {
                runs: self.search_variants(p, vecs, None, n, o)?,
                search,
                region: None,
            })
        };
        if let Some(search) = Self::global_search(o, prior) {
            if !self.assembled_from.as_ref().is_none_or(|a| a.global) {
                self.refuse_global(None)?;
            }
            return global(search);
        }
        let pr = prior.expect("only a prior is searched around");
        let circle = Region::Circle {
            lat: pr.lat,
            lon: pr.lon,
            radius_m: pr.radius_m,
        };
        let runs = self.search_variants(p, vecs, Some(circle), n, o)?;
        if top_score(&runs) >= o.min_score {
            Ok(Ranking {
                runs,
                search: Search::Neighbor,
                region: Some(circle),
            })
        } else {
            if !self.assembled_from.as_ref().is_none_or(|a| a.fallback) {
                self.fallback_refused.set(true);
                self.refuse_global(Some((top_score(&runs), o.min_score, pr.radius_m)))?;
            }
            global(Search::GlobalFallback)
        }
    }

    /// Refuses a global search on a gallery assembled around priors from a catalog
    /// (`fallback`: the best score, the floor and the radius of the neighbour search that
    /// found too little).
    fn refuse_global(&self, fallback: Option<(f32, f32, f64)>) -> Result<()> {
        let Some(cat) = self.assembled_from.as_ref().map(|a| a.catalog.display()) else {
            return Ok(());
        };
        Err(Error::NotFound(match fallback {
            Some((best, floor, r)) => format!(
                "no tile within {r:.0} m of the prior scores above --min-score {floor} (best {best:.3}); a fallback to a global search through a catalog ({cat}) is not run: give a larger --radius-m or --strategy global"
            ),
            None => format!(
                "the gallery assembled from the catalog {cat} holds the tiles around the priors only: a global search is not run on it"
            ),
        }))
    }

    /// Ground width of the tiles variant `v` was matched against (the smallest scale's when
    /// it was matched against all).
    fn variant_width(&self, scale: Option<f64>) -> f64 {
        scale
            .and_then(|s| self.scales.iter().find(|gs| gs.scale == s))
            .map(|gs| gs.width_m)
            .unwrap_or_else(|| {
                self.scales
                    .iter()
                    .map(|gs| gs.width_m)
                    .fold(f64::INFINITY, f64::min)
            })
    }

    /// The global searches locating `p` runs: each variant's vector, filter and the depth
    /// it is ranked to (at least `depth`). A gallery holding each one's top tiles gives the
    /// fix the whole region gives (a catalog's shards, [`crate::catalog::assemble`]).
    pub fn global_searches(
        &mut self,
        p: &Prepared,
        o: &LocateOptions,
        depth: usize,
    ) -> Result<Vec<(Vec<f32>, Filter, usize)>> {
        o.validate()?;
        let e = self.embed_query(p)?;
        let n = self.shallow_depth(&e, o).max(depth);
        Ok((0..e.vecs.len())
            .map(|vi| (e.vecs[vi].clone(), Self::variant_filter(p, vi, None, o), n))
            .collect())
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
        o.validate()?;
        let e = self.embed_query(p)?;
        let mut t = std::time::Instant::now();
        let ranking = self.rank(p, &e.vecs, prior.as_ref(), o, self.shallow_depth(&e, o))?;
        let scan = query::lap(&mut t);
        self.finish(name, p, e, ranking, prior, o, depth, scan)
    }

    /// [`Self::locate_ranked`] of many queries, each with its name, prepared photo, prior
    /// and options, in that order; one result each. Each query is embedded alone, as
    /// `locate` embeds it (the int8 model's activation scales are its batch's, so a
    /// query's vector must not depend on the queries beside it); those without a prior
    /// (a global search) are then ranked together, their variants in batched passes over
    /// the gallery. Each fix and ranking is the one `locate_ranked` gives; a query's
    /// `stages_ms.scan` is its share of the batched scan.
    pub fn locate_many_ranked(
        &mut self,
        jobs: &[(String, &Prepared, Option<Prior>, &LocateOptions)],
        depth: usize,
    ) -> Vec<Result<(Fix, Vec<Hit>)>> {
        self.locate_many_ranked_with(jobs, depth, &crate::progress::Quiet)
    }

    /// [`Self::locate_many_ranked`], advancing `progress` twice per query: once embedded,
    /// once located.
    pub fn locate_many_ranked_with(
        &mut self,
        jobs: &[(String, &Prepared, Option<Prior>, &LocateOptions)],
        depth: usize,
        progress: &dyn crate::progress::Progress,
    ) -> Vec<Result<(Fix, Vec<Hit>)>> {
        let embedded: Vec<Result<Embedded>> = jobs
            .iter()
            .map(|(_, p, _, o)| {
                let e = o.validate().and_then(|()| self.embed_query(p));
                progress.advance(1);
                e
            })
            .collect();
        // The global searches, batched: embedded jobs whose strategy searches everything
        // at once, with the kind of search each reports.
        // (A gallery assembled without the global searches' tiles leaves them to `rank`,
        // which refuses them.)
        let batch = self.assembled_from.as_ref().is_none_or(|a| a.global);
        let global: Vec<(usize, &Embedded, Search)> = jobs
            .iter()
            .zip(&embedded)
            .enumerate()
            .filter(|_| batch)
            .filter_map(|(i, ((_, _, prior, o), e))| {
                Some((i, e.as_ref().ok()?, Self::global_search(o, prior.as_ref())?))
            })
            .collect();
        let mut ranked: Vec<Option<Ranking>> = jobs.iter().map(|_| None).collect();
        let t = std::time::Instant::now();
        // One depth for all (the deepest any of them needs): a top-n is a prefix of a
        // deeper top-n, so each query sees what its own search would give.
        let depths: Vec<usize> = global
            .iter()
            .map(|&(i, e, _)| self.shallow_depth(e, jobs[i].3))
            .collect();
        let queries: Vec<(&Prepared, &[Vec<f32>], &LocateOptions)> = global
            .iter()
            .map(|&(i, e, _)| (jobs[i].1, e.vecs.as_slice(), jobs[i].3))
            .collect();
        let n = depths.iter().copied().max().unwrap_or(0);
        // A batch that fails leaves each query to its own search (and its own error); no
        // queries, no search.
        if let Ok(all) = self.search_all(&queries, None, n) {
            for ((&(i, _, search), own), mut runs) in global.iter().zip(depths).zip(all) {
                for r in &mut runs {
                    r.truncate(own);
                }
                ranked[i] = Some(Ranking {
                    runs,
                    search,
                    region: None,
                });
            }
        }
        let shared_scan = t.elapsed().as_secs_f64() * 1e3 / global.len().max(1) as f64;
        let mut out = Vec::with_capacity(jobs.len());
        for ((i, (name, p, prior, o)), e) in jobs.iter().enumerate().zip(embedded) {
            progress.advance(1);
            let e = match e {
                Ok(e) => e,
                Err(err) => {
                    out.push(Err(err));
                    continue;
                }
            };
            let mut t = std::time::Instant::now();
            let (ranking, scan) = match ranked[i].take() {
                Some(r) => (Ok(r), shared_scan),
                None => {
                    let r = self.rank(p, &e.vecs, prior.as_ref(), o, self.shallow_depth(&e, o));
                    (r, query::lap(&mut t))
                }
            };
            out.push(ranking.and_then(|r| self.finish(name, p, e, r, *prior, o, depth, scan)));
        }
        out
    }

    /// Runs the model once on a blank image for each batch size a query makes: one image (a
    /// known heading), and the batches of `rotations` headings (up to
    /// [`validate::ROTATION_BATCH`] at a time). A runtime that compiles a shape when it
    /// first meets it (OpenVINO: about 100 ms more on the first photo for the static int8
    /// model, `cargo bench --bench locate`) then does it before the first real photo, as
    /// `serve` wants. Returns the time taken, ms.
    pub fn warm_up(&mut self, rotations: usize) -> Result<f64> {
        let t = std::time::Instant::now();
        let s = self.embedder.manifest.input_size;
        let img = image::RgbImage::from_pixel(s, s, image::Rgb([128, 128, 128]));
        let batch = validate::ROTATION_BATCH;
        let mut sizes = vec![1, rotations.clamp(1, batch)];
        if rotations > batch && !rotations.is_multiple_of(batch) {
            sizes.push(rotations % batch);
        }
        sizes.sort_unstable();
        sizes.dedup();
        for n in sizes {
            self.embedder.embed_masked(&vec![&img; n], &[])?;
        }
        Ok(t.elapsed().as_secs_f64() * 1e3)
    }

    /// Embeds every variant of `p` (one batch of up to [`validate::ROTATION_BATCH`]).
    fn embed_query(&mut self, p: &Prepared) -> Result<Embedded> {
        let t = std::time::Instant::now();
        let imgs: Vec<&image::RgbImage> = p.variants.iter().map(|v| &v.image).collect();
        let valid: Vec<Option<&[bool]>> = p.variants.iter().map(|v| v.valid.as_deref()).collect();
        let embedded = embed_in_batches(&mut self.embedder, &imgs, &valid)?;
        let (vecs, patches) = embedded.into_iter().map(|e| (e.global, e.patches)).unzip();
        Ok(Embedded {
            vecs,
            patches,
            ms: t.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Whether this query's patches are verified.
    fn reranking(&self, e: &Embedded, o: &LocateOptions) -> bool {
        o.rerank.enabled && self.patches.is_some() && e.patches.iter().all(Option::is_some)
    }

    /// How deep each variant is ranked: the fused pool, and the verified shortlist. Only
    /// the winning variant is ranked deeper, when a caller asks for it.
    fn shallow_depth(&self, e: &Embedded, o: &LocateOptions) -> usize {
        // Beyond the k fused, more hits let the fusion see rival places.
        let pool = o.k.max(1) * RIVAL_POOL;
        pool.max(if self.reranking(e, o) {
            o.rerank.shortlist
        } else {
            0
        })
    }

    /// The kind of a search that goes straight to the whole gallery (no prior to search
    /// around first), or `None` when a neighbour search comes first.
    fn global_search(o: &LocateOptions, prior: Option<&Prior>) -> Option<Search> {
        match (o.strategy, prior) {
            (Strategy::Global, _) => Some(Search::Global),
            (Strategy::Auto, None) => Some(Search::Global),
            (Strategy::Neighbor, None) => Some(Search::GlobalFallback),
            (_, Some(_)) => None,
        }
    }
}
