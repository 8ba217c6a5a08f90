//! A query's ranking becomes a [`Fix`]: fusion, patch verification, refinement against the
//! candidates' imagery, and the fix's accuracy.

use super::*;

impl Locator {
    /// The fix from a query's ranking: fusion, verification, refinement; the winning
    /// variant's ranking, to `depth` tiles at least.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn finish(
        &mut self,
        name: &str,
        p: &Prepared,
        e: Embedded,
        ranking: Ranking,
        prior: Option<Prior>,
        o: &LocateOptions,
        depth: usize,
        scan: f64,
    ) -> Result<(Fix, Vec<Hit>)> {
        let mut stages = Stages {
            prep: p.stages,
            embed: e.ms,
            scan,
            ..Stages::default()
        };
        let mut t = std::time::Instant::now();
        let k = o.k.max(1);
        let pool = k * RIVAL_POOL;
        let reranking = self.reranking(&e, o);
        let n = self.shallow_depth(&e, o);
        // The heading whose square scores best wins, unless verification says otherwise.
        let (mut vi, mut best_hits) = ranking
            .runs
            .iter()
            .enumerate()
            .filter(|(_, h)| !h.is_empty())
            .max_by(|a, b| a.1[0].score.total_cmp(&b.1[0].score))
            .map(|(i, h)| (i, h.clone()))
            .ok_or_else(|| {
                Error::NotFound(format!("{name}: no gallery tile matches the filters"))
            })?;
        if depth > n && best_hits.len() == n {
            // Deeper, for the winner only: its first n hits are the same.
            let f = Self::variant_filter(p, vi, ranking.region, o);
            best_hits = self.index.search(&e.vecs[vi], depth, &f)?;
            stages.scan += query::lap(&mut t);
        }
        let fused = fuse(
            &self.index,
            &best_hits[..best_hits.len().min(pool)],
            k,
            self.variant_width(p.variants[vi].scale),
            self.params.spacing_m,
            o.tau,
        );
        stages.fuse = query::lap(&mut t);
        let (hits, summary) = if reranking {
            let (hits, summary, winner) =
                self.reranked(p, &ranking.runs, &e.patches, &best_hits, o)?;
            if let Some(w) = winner {
                vi = w;
            }
            (hits, Some(summary))
        } else {
            (best_hits, None)
        };
        stages.rerank = query::lap(&mut t);
        let attempt = self.attempt(p, &hits, summary.as_ref(), o)?;
        stages.refine = query::lap(&mut t);
        let outcome = Outcome {
            vi,
            fused,
            search: ranking.search,
            prior,
            rerank: summary,
            attempt,
        };
        let mut fix = self.make_fix(name, p, &hits, k, outcome, o);
        stages.fuse += query::lap(&mut t);
        fix.stages_ms = stages;
        Ok((fix, hits))
    }

    /// The refinement of the candidates `hits`, guided by the verified place when there is
    /// one, or contested between the unaccepted first fit and the rival place's; None with
    /// refinement off.
    fn attempt(
        &mut self,
        p: &Prepared,
        hits: &[Hit],
        summary: Option<&rerank::RerankSummary>,
        o: &LocateOptions,
    ) -> Result<Option<refine::Attempt>> {
        if !o.refine.enabled {
            return Ok(None);
        }
        let Some(s) = summary else {
            let top = &hits[..hits.len().min(o.refine.candidates)];
            return self.refine(p, top, &o.refine, &[]).map(Some);
        };
        if let Some(b) = &s.best {
            // The verified place's window first, matched where its fit puts the photo.
            let top = &hits[..hits.len().min(o.refine.candidates)];
            return self.refine(p, top, &o.refine, &[guide(b, false)]).map(Some);
        }
        // A model with patch descriptors refines only places it fitted: across years
        // unguided SIFT matching finds nothing, and costs a second a photo. Unaccepted, the
        // first fit's place and the rival's are each matched by orientation correlation,
        // and a refinement counts when it stands out from the other place as an accepted
        // patch fit must.
        let places: Vec<refine::Placed> = [&s.top, &s.rival]
            .into_iter()
            .flatten()
            .map(|v| guide(v, true))
            .collect();
        if places.is_empty() || p.gsd_m.is_none() {
            return Ok(Some(refine::Attempt::skipped()));
        }
        let placed: Vec<Hit> = places
            .iter()
            .filter_map(|g| hits.iter().find(|h| self.index.hit(h.row).id == g.tile_id))
            .copied()
            .collect();
        let mut a = self.refine(p, &placed, &o.refine, &places)?;
        let distinct = a.result.as_ref().is_some_and(|r| {
            r.inliers as f64 >= rerank::RIVAL_RATIO * r.rival_inliers.max(1) as f64
        });
        match a.result.as_mut() {
            Some(r) if distinct => r.contested = true,
            _ => a.result = None,
        }
        Ok(Some(a))
    }

    /// Re-ranks the shortlist of every variant's ranking by patch verification: the new
    /// order (shortlist first, then the rest of `best_hits`), what was verified, and the
    /// variant of the best verified candidate.
    fn reranked(
        &mut self,
        p: &Prepared,
        runs: &[Vec<Hit>],
        patches: &[Option<crate::embed::Patches>],
        best_hits: &[Hit],
        o: &LocateOptions,
    ) -> Result<(Vec<Hit>, rerank::RerankSummary, Option<usize>)> {
        let cands = rerank::shortlist(runs, o.rerank.shortlist);
        let headings: Vec<f64> = p.variants.iter().map(|v| v.heading_deg).collect();
        let scales = self.scales.clone();
        let width = move |s: f64| {
            scales
                .iter()
                .find(|g| g.scale == s)
                .map_or(refine::UNKNOWN_WIDTH_M, |g| g.width_m)
        };
        let cache = self.patches.as_mut().expect("a model with patches");
        // With a footprint the query square covers the tile's ground: scale about 1.
        let vo = match p.gsd_m {
            Some(_) => verify::VerifyOptions::default(),
            None => verify::VerifyOptions::unknown_scale(),
        };
        let r = rerank::rerank(cands, patches, &headings, cache, &self.index, &width, &vo)?;
        let winner = r.summary.best.as_ref().map(|_| r.order[0].variant);
        let mut hits: Vec<Hit> = r.order.iter().map(|c| c.hit).collect();
        let seen: std::collections::HashSet<i64> = hits.iter().map(|h| h.id).collect();
        hits.extend(best_hits.iter().filter(|h| !seen.contains(&h.id)).copied());
        Ok((hits, r.summary, winner))
    }

    /// The fix of a query from its ranking, fusion, verification and refinement.
    fn make_fix(
        &self,
        name: &str,
        p: &Prepared,
        hits: &[Hit],
        k: usize,
        out: Outcome,
        o: &LocateOptions,
    ) -> Fix {
        let v = &p.variants[out.vi];
        let refined = out.attempt.as_ref().and_then(|a| a.result.clone());
        let verified = out.rerank.as_ref().and_then(|r| r.best.clone());
        // An unaccepted fit still places the query better than the tile centres, with an
        // uncertainty that spans the rival place.
        let fitted = verified
            .clone()
            .or_else(|| out.rerank.as_ref().and_then(|r| r.top.clone()));
        let (heading_deg, heading_source) = heading(p, v, refined.as_ref(), verified.as_ref(), o);
        let fused = out.fused;
        let (lat, lon) = match (&refined, &fitted) {
            (Some(r), _) => (r.lat, r.lon),
            (None, Some(b)) => (b.lat, b.lon),
            _ => (fused.lat, fused.lon),
        };
        // A position of the photo's centre moves to the camera's nadir when the look says
        // where that is (a refinement that turned the photo to nadir is there already).
        let turned = refined.is_some() && refine::turns_to_nadir(p);
        let (lat, lon) = match heading_deg {
            Some(h) if !turned && heading_source != HeadingSource::Rotations => {
                centre_to_nadir(p, h, lat, lon)
            }
            _ => (lat, lon),
        };
        // The map term of the epoch whose imagery placed the fix.
        let tile = refined
            .as_ref()
            .map(|r| r.tile_id)
            .or(fitted.as_ref().map(|b| b.tile_id));
        let epoch = tile
            .and_then(|id| hits.iter().find(|h| h.id == id))
            .unwrap_or(&hits[0]);
        let map_sigma_m = self.map_sigma(self.index.hit(epoch.row).epoch);
        let mut accuracy = accuracy::assess(&accuracy::Evidence {
            refined: refined.as_ref(),
            rerank: out.rerank.as_ref(),
            retrieval: (fused.lat, fused.lon, fused.sigma_m),
            spacing_m: self.params.spacing_m,
            map_sigma_m,
        });
        if let Some(m) = unknown_lean_m(p, refined.as_ref()) {
            accuracy = accuracy.widened_by(m);
        }
        let retrieval_sigma = accuracy::retrieval_sigma(fused.sigma_m, self.params.spacing_m);
        Fix {
            image: name.to_string(),
            lat,
            lon,
            error_m: accuracy.sigma_m(),
            accuracy,
            score: hits[0].score,
            strategy: out.search,
            heading_deg,
            heading_source,
            scale: v.scale.or(Some(self.index.hit(hits[0].row).scale)),
            query_ground_m: v.ground_m,
            inliers: fused.inliers,
            prior: out.prior,
            top: hits.iter().take(k).map(|h| self.candidate(h)).collect(),
            refined: refined.is_some(),
            verified: verified.is_some(),
            retrieval: RetrievalFix {
                lat: fused.lat,
                lon: fused.lon,
                error_m: retrieval_sigma.hypot(map_sigma_m),
            },
            rerank: out.rerank,
            refinement: out.attempt,
            stages_ms: Stages::default(),
        }
    }

    /// The map's sigma of `epoch` (per axis, metres).
    fn map_sigma(&self, epoch: &str) -> f64 {
        self.map_sigma_m
            .get(epoch)
            .copied()
            .unwrap_or_else(|| crate::store::MapAccuracy::from_column(None).sigma_m())
    }

    /// A hit as a reported candidate.
    pub fn candidate(&self, h: &Hit) -> Candidate {
        let t = self.index.hit(h.row);
        Candidate {
            id: t.id,
            lat: t.lat,
            lon: t.lon,
            epoch: t.epoch.to_string(),
            scale: t.scale,
            score: h.score,
        }
    }

    /// Geometric verification of `hits` (see [`refine`]); each hit whose tile `placed`
    /// names is centred where that fit puts the photo and matched as guided by it.
    fn refine(
        &mut self,
        p: &Prepared,
        hits: &[Hit],
        o: &refine::RefineOptions,
        placed: &[refine::Placed],
    ) -> Result<refine::Attempt> {
        let targets: Vec<refine::Target> = hits
            .iter()
            .map(|h| {
                let t = self.index.hit(h.row);
                let g = placed.iter().find(|g| g.tile_id == t.id);
                refine::Target {
                    id: t.id,
                    lat: g.map_or(t.lat, |g| g.lat),
                    lon: g.map_or(t.lon, |g| g.lon),
                    width_m: self
                        .scales
                        .iter()
                        .find(|g| g.scale == t.scale)
                        .map_or(refine::UNKNOWN_WIDTH_M, |g| g.width_m),
                    epoch: t.epoch.to_string(),
                    guide: g.map(|g| g.guide),
                }
            })
            .collect();
        if self.refiner.is_none() {
            let stored = refine::StoredFeatures::open(self.gallery.reopen_read()?)?;
            self.refiner = Some(refine::Refiner::new(self.epoch_mosaics.clone(), stored)?);
        }
        let gallery = &self.gallery;
        let mut tile_image = |id: i64| -> Result<image::RgbImage> {
            let (bytes, _) = gallery.tile_image(id)?;
            Ok(crate::imagery::decode(&bytes)
                .map_err(|e| {
                    Error::corrupt(&gallery.path, format!("tile {id} cannot be decoded: {e}"))
                })?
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

/// [`look::nadir_from_centre`] for a photo whose look, field of view and footprint are
/// known (the height is the footprint's at that field of view); else (`lat`, `lon`).
fn centre_to_nadir(p: &Prepared, heading_deg: f64, lat: f64, lon: f64) -> (f64, f64) {
    match (p.look, p.hfov_deg, p.footprint_m) {
        (Some(l), Some(hfov), Some(footprint)) if l.tilt_deg() < 60.0 => {
            let height = footprint / 2.0 / (hfov.to_radians() / 2.0).tan();
            look::nadir_from_centre(l, height, heading_deg, lat, lon)
        }
        _ => (lat, lon),
    }
}

/// What a camera whose attitude is unknown (`--max-tilt-deg`, no look told) leaves open of
/// where it is when the fix is not its pose but its photo's centre (a similarity, a patch
/// fit, the retrieval): the nadir lies `height tan(lean)` away, and a lean anywhere in the
/// disc of the tilt searched is `max / 2` per axis at 1 sigma. None where the fix is the
/// camera's pose, no tilt is searched, or the height is unknown (no field of view or
/// footprint).
fn unknown_lean_m(p: &Prepared, refined: Option<&refine::Refinement>) -> Option<f64> {
    if p.max_tilt_deg <= 0.0 || p.look.is_some() || refined.is_some_and(|r| r.tilt_deg.is_some()) {
        return None;
    }
    let footprint = refined.map(|r| r.footprint_m).or(p.footprint_m)?;
    let height = footprint / 2.0 / (p.hfov_deg?.to_radians() / 2.0).tan();
    Some(height * (p.max_tilt_deg / 2.0).to_radians().tan())
}

/// The fix's heading and where it came from: the refined fit's, the one given or in the
/// XMP, the verified place's, or the best of the rotations tried.
fn heading(
    p: &Prepared,
    v: &query::Variant,
    refined: Option<&refine::Refinement>,
    verified: Option<&rerank::Verified>,
    o: &LocateOptions,
) -> (Option<f64>, HeadingSource) {
    let source = if refined.is_some() {
        HeadingSource::Refined
    } else if p.heading_known {
        if o.query.heading_deg.is_some() {
            HeadingSource::Given
        } else {
            HeadingSource::Xmp
        }
    } else if verified.is_some() {
        HeadingSource::Verified
    } else {
        HeadingSource::Rotations
    };
    let deg = match (refined, verified) {
        (Some(r), _) => Some(r.heading_deg),
        (None, Some(b)) if !p.heading_known => Some(b.heading_deg),
        _ if p.heading_known || p.variants.len() > 1 => Some(v.heading_deg),
        _ => None,
    };
    (deg, source)
}

/// A patch fit as the guide of a refinement window: centred where it puts the photo, each
/// feature within `GUIDE_SIGMAS` of its own sigma (at least a patch) of where it predicts.
fn guide(b: &rerank::Verified, contested: bool) -> refine::Placed {
    refine::Placed {
        tile_id: b.tile_id,
        lat: b.lat,
        lon: b.lon,
        guide: refine::Guide {
            contested,
            heading_deg: b.heading_deg,
            radius_m: (GUIDE_SIGMAS * b.fit_sigma_m).max(b.patch_m),
        },
    }
}
