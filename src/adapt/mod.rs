//! `skyfix adapt`: an embedding adapted to the region, fitted on the gallery's own epochs.
//!
//! A later flight sees the region in another year or through another sensor: roofs, crops
//! and trees change while roads and field edges stay. The adapted model keeps the same
//! backbone (DINOv2 ViT-S/14) and fits, on the gallery alone:
//!
//! 1. a VLAD vocabulary of `clusters` centres (spherical k-means) on the per-token
//!    layer-normalised tokens of an intermediate block (`vlad_tensor`), the global vector
//!    being VLAD over the patches inside the inscribed circle (the ground that stays inside
//!    a tile under any rotation) — as AnyLoc aggregates DINOv2 tokens;
//! 2. PCA-whitening of those VLAD vectors to `dim`, then learned whitening (see
//!    [`linalg::learned_whitening`]) from positive pairs: the same grid cell in two fitting
//!    epochs, or, for a gallery of one epoch, a tile and an augmented view of it (colour,
//!    blur, scale, rotation, noise: what a later flight changes); negatives are the other
//!    cells, through the whitened data's principal axes;
//! 3. patch descriptors for geometric verification: the tokens of a later block
//!    (`patch_tensor`), layer-normalised, minus their gallery mean, projected on their
//!    first `patch_dim` principal axes, L2-normalised, int8.
//!
//! Everything is fitted on the tiles of the fitting epochs (`--epochs`, default every epoch
//! of the gallery) and recorded with the model (`fitted_on`): an evaluation must never fit
//! on the epoch its queries come from. The model gets its own id and dim, the transform is
//! stored with its first embeddings, every tile of the gallery is embedded with it, and it
//! becomes the default of `search`, `locate`, `track` and `eval`. A run that is killed or
//! interrupted resumes with the stored transform.

pub(crate) mod augment;
pub(crate) mod kmeans;
pub(crate) mod linalg;

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::Instant;

use image::RgbImage;
use rayon::prelude::*;
use serde::Serialize;

use crate::embed::fitted::{Fitted, FittedOn, Matrix, Whitening};
use crate::embed::gallery::{embed_fitted, EmbedReport, MAX_BATCH};
use crate::embed::tokens::{self, layer_norm};
use crate::embed::{Embedder, Manifest, Pooling};
use crate::error::{Error, Result};
use crate::progress::Progress;
use crate::store::embeddings::{NewModel, Patches, StoredTransform, VectorRow};
use crate::store::{Store, TileFilter};
use kmeans::Rng;

/// Tokens per fitting tile that go into k-means and the patch PCA.
const TOKENS_PER_TILE: usize = 64;
/// Most tokens k-means runs on.
const KMEANS_TOKENS: usize = 60_000;

/// What to fit.
#[derive(Debug, Clone)]
pub struct AdaptOptions {
    pub db: PathBuf,
    /// The backbone's manifest (the shipped default).
    pub base: Manifest,
    /// Id of the adapted model (default `<base>-adapted`).
    pub id: Option<String>,
    /// Fitting epochs (empty: every epoch of the gallery).
    pub epochs: Vec<String>,
    pub vlad_tensor: String,
    pub patch_tensor: String,
    pub clusters: usize,
    /// Dimension of the whitened global vector (with whitening).
    pub dim: usize,
    pub whiten: Whitening,
    /// Dimension of the patch descriptors (the tokens' own dim: no projection).
    pub patch_dim: usize,
    /// Number of fitting epochs (set by `adapt`).
    epochs_fitted: usize,
    /// Most fitting tiles (chosen by cell, so that pairs are kept whole).
    pub sample: usize,
    /// Augmented views per tile when there is a single fitting epoch.
    pub views: usize,
    pub seed: u64,
    pub batch: usize,
}

impl AdaptOptions {
    pub fn new(db: impl Into<PathBuf>, base: Manifest) -> AdaptOptions {
        AdaptOptions {
            db: db.into(),
            base,
            id: None,
            epochs: Vec::new(),
            vlad_tensor: "/backbone/encoder/layer.5/Add_1_output_0".into(),
            patch_tensor: "/backbone/encoder/layer.7/Add_1_output_0".into(),
            clusters: 32,
            dim: 256,
            whiten: Whitening::Auto,
            patch_dim: 384,
            epochs_fitted: 0,
            sample: 1200,
            views: 2,
            seed: 1,
            batch: 16,
        }
    }
}

/// What `skyfix adapt --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct AdaptReport {
    pub db: String,
    pub model: String,
    pub dim: usize,
    pub fitted_on: FittedOn,
    /// The transform existed already (a resumed run): nothing was fitted.
    pub resumed: bool,
    pub fit_seconds: f64,
    pub embed: EmbedReport,
    pub seconds: f64,
}

/// Positive pairs: indices of two views of one place.
type Pairs = Vec<(usize, usize)>;

/// A fitting tile: its id and grid cell (scale bits, row, col).
#[derive(Debug, Clone)]
struct FitTile {
    id: i64,
    cell: (u64, i64, i64),
}

/// The adapted model's manifest: the base backbone, VLAD over `vlad_tensor`, patches of
/// `patch_tensor`, the transform `sha`.
fn derived_manifest(o: &AdaptOptions, id: &str, dim: usize, sha: &str) -> Manifest {
    Manifest {
        id: id.to_string(),
        output: o.vlad_tensor.clone(),
        pooling: Pooling::Vlad,
        dim,
        token_norm: true,
        circle: true,
        patch_output: Some(o.patch_tensor.clone()),
        transform: Some(sha.to_string()),
        ..o.base.clone()
    }
}

fn check(o: &AdaptOptions) -> Result<()> {
    let within = |what: &'static str, v: usize, lo: usize, hi: usize| {
        if (lo..=hi).contains(&v) {
            Ok(())
        } else {
            Err(Error::invalid(what, v, format!("must be {lo}..={hi}")))
        }
    };
    within("clusters", o.clusters, 2, 256)?;
    within("dim", o.dim, 8, 2048)?;
    within("patch-dim", o.patch_dim, 8, 4096)?;
    within("sample", o.sample, 16, 100_000)?;
    within("views", o.views, 1, 16)?;
    within("batch", o.batch, 1, MAX_BATCH)?;
    if let Some(id) = &o.id {
        if id.trim().is_empty() || id == &o.base.id {
            return Err(Error::invalid(
                "id",
                id,
                "must be a new, non-empty model id",
            ));
        }
    }
    Ok(())
}

/// The fitting tiles, by epoch, after checking the epochs exist.
fn fitting_tiles(store: &Store, o: &AdaptOptions) -> Result<(Vec<String>, Vec<FitTile>)> {
    let labels: Vec<String> = store.epochs()?.into_iter().map(|e| e.epoch).collect();
    if labels.is_empty() {
        return Err(Error::gallery(&store.path, "has no tiles (build it first)"));
    }
    let chosen: Vec<String> = if o.epochs.is_empty() {
        labels.clone()
    } else {
        for e in &o.epochs {
            if !labels.contains(e) {
                return Err(Error::invalid(
                    "epoch",
                    e,
                    format!("the gallery has {}", labels.join(", ")),
                ));
            }
        }
        o.epochs
            .iter()
            .cloned()
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect()
    };
    let mut tiles = Vec::new();
    store.for_each_tile(&TileFilter::default(), |t| {
        if chosen.contains(&t.epoch) {
            tiles.push(FitTile {
                id: t.id,
                cell: (t.scale.to_bits(), t.row, t.col),
            });
        }
        Ok(())
    })?;
    Ok((chosen, tiles))
}

/// Up to `o.sample` fitting tiles, whole cells at a time (seeded), with the positive pairs
/// among them (indices into the sample): tiles of one cell in different epochs.
fn choose_sample(
    store: &Store,
    o: &AdaptOptions,
    epochs: &[String],
    tiles: Vec<FitTile>,
) -> Result<(Vec<FitTile>, Pairs)> {
    let mut cells: BTreeMap<(u64, i64, i64), Vec<FitTile>> = BTreeMap::new();
    for t in tiles {
        cells.entry(t.cell).or_default().push(t);
    }
    let mut keys: Vec<_> = cells.keys().copied().collect();
    if epochs.len() > 1 {
        keys.retain(|k| cells[k].len() > 1);
        if keys.is_empty() {
            return Err(Error::gallery(
                &store.path,
                format!(
                    "has no epochs to pair: {} share no grid cell",
                    epochs.join(", ")
                ),
            ));
        }
    }
    let mut rng = Rng(o.seed);
    for i in (1..keys.len()).rev() {
        keys.swap(i, rng.below(i + 1));
    }
    let (mut sample, mut pairs) = (Vec::new(), Vec::new());
    for k in keys {
        let group = cells.remove(&k).expect("a cell");
        if !sample.is_empty() && sample.len() + group.len() > o.sample {
            break;
        }
        let base = sample.len();
        for a in 0..group.len() {
            for b in a + 1..group.len() {
                pairs.push((base + a, base + b));
            }
        }
        sample.extend(group);
    }
    Ok((sample, pairs))
}

/// What one forward pass over the fitting views keeps: every view's VLAD tokens (for the
/// vectors once the vocabulary exists), a subsample of its tokens for k-means and (with
/// their grid positions) for the patch PCA, and the running sum of patch tokens at each
/// grid position (their per-position mean).
struct FitFeatures {
    d: usize,
    vlad_tokens: Vec<Vec<f32>>,
    kmeans_tokens: Vec<f32>,
    patch_tokens: Vec<f32>,
    patch_positions: Vec<usize>,
    /// positions x patch dim.
    patch_sum: Vec<f64>,
    patch_count: usize,
    /// Every token of the first `keep` views (the gallery tiles), so their embeddings need
    /// no second forward pass.
    patch_full: Vec<Vec<f32>>,
}

impl FitFeatures {
    /// Dimension of the patch tokens.
    fn d_patch(&self) -> usize {
        self.patch_tokens.len() / self.patch_positions.len().max(1)
    }
}

/// The layer-normalised patch tokens (class token dropped) of image `i` of `[B, T, D]`.
fn tokens_of(t: &crate::embed::Tensor3, i: usize) -> Result<(Vec<f32>, usize)> {
    let [_, n, d] = t.0[..] else {
        return Err(Error::Failed(format!("a token tensor of shape {:?}", t.0)));
    };
    let (n, d) = (n as usize, d as usize);
    let mut tok = t.1[(i * n + 1) * d..(i + 1) * n * d].to_vec();
    layer_norm(&mut tok, d);
    Ok((tok, d))
}

/// `TOKENS_PER_TILE` tokens of one view, drawn with `rng`; their positions.
fn some_tokens(tok: &[f32], d: usize, rng: &mut Rng, out: &mut Vec<f32>) -> Vec<usize> {
    let n = tok.len() / d;
    (0..TOKENS_PER_TILE.min(n))
        .map(|_| {
            let i = rng.below(n);
            out.extend_from_slice(&tok[i * d..(i + 1) * d]);
            i
        })
        .collect()
}

/// Runs the backbone over the fitting views in batches.
fn forward_views(
    o: &AdaptOptions,
    embedder: &mut Embedder,
    views: &[RgbImage],
    keep: usize,
    progress: &dyn Progress,
) -> Result<FitFeatures> {
    let names = [o.vlad_tensor.as_str(), o.patch_tensor.as_str()];
    let mut rng = Rng(o.seed ^ 0x5eed);
    let mut f = FitFeatures {
        d: 0,
        vlad_tokens: Vec::with_capacity(views.len()),
        kmeans_tokens: Vec::new(),
        patch_tokens: Vec::new(),
        patch_positions: Vec::new(),
        patch_sum: Vec::new(),
        patch_count: 0,
        patch_full: Vec::new(),
    };
    for chunk in views.chunks(o.batch) {
        crate::interrupt::check()?;
        let per = 3 * (embedder.manifest.input_size as usize).pow(2);
        let mut pixels = vec![0f32; per * chunk.len()];
        pixels
            .par_chunks_mut(per)
            .zip(chunk.par_iter())
            .for_each(|(out, img)| embedder.preprocess_into(img, out));
        let outs = embedder.forward(pixels, chunk.len(), &names)?;
        for i in 0..chunk.len() {
            let (vt, d) = tokens_of(&outs[0], i)?;
            let (pt, pd) = tokens_of(&outs[1], i)?;
            f.d = d;
            some_tokens(&vt, d, &mut rng, &mut f.kmeans_tokens);
            let at = some_tokens(&pt, pd, &mut rng, &mut f.patch_tokens);
            f.patch_positions.extend(at);
            if f.patch_sum.is_empty() {
                f.patch_sum = vec![0.0; pt.len()];
            }
            f.patch_sum
                .iter_mut()
                .zip(&pt)
                .for_each(|(s, v)| *s += f64::from(*v));
            f.patch_count += 1;
            if f.vlad_tokens.len() < keep {
                f.patch_full.push(pt);
            }
            f.vlad_tokens.push(vt);
        }
        progress.advance(chunk.len() as u64);
    }
    Ok(f)
}

/// Decodes the fitting tiles and, with one epoch, adds `views` augmented views of each
/// (pairs: tile and view). Returns the views and the pairs among them.
fn fitting_views(
    store: &Store,
    o: &AdaptOptions,
    sample: &[FitTile],
    mut pairs: Pairs,
    single_epoch: bool,
    progress: &dyn Progress,
) -> Result<(Vec<RgbImage>, Pairs)> {
    let mut views = Vec::with_capacity(sample.len() * (1 + o.views * usize::from(single_epoch)));
    progress.phase("sample", sample.len() as u64);
    for t in sample {
        let (bytes, _) = store.tile_image(t.id)?;
        let img = image::load_from_memory(&bytes)
            .map_err(|e| {
                Error::corrupt(&store.path, format!("tile {} image is corrupt: {e}", t.id))
            })?
            .to_rgb8();
        views.push(img);
        progress.advance(1);
    }
    if single_epoch {
        let n = views.len();
        let mut rng = Rng(o.seed ^ 0xa06);
        for i in 0..n {
            for _ in 0..o.views {
                let seed = rng.next_u64();
                views.push(augment::view(&views[i], seed));
                pairs.push((i, views.len() - 1));
            }
        }
    }
    Ok((views, pairs))
}

/// Fits the transform (see the module docs) on the fitting views.
fn fit_transform(
    o: &AdaptOptions,
    f: &FitFeatures,
    pairs: &[(usize, usize)],
    progress: &dyn Progress,
) -> Result<(Fitted, usize)> {
    let d = f.d;
    progress.phase("cluster", 0);
    let mut km = f.kmeans_tokens.clone();
    for t in km.chunks_exact_mut(d) {
        tokens::normalise(t);
    }
    let n_km = (km.len() / d).min(KMEANS_TOKENS);
    km.truncate(n_km * d);
    let centres = kmeans::spherical_kmeans(&km, d, o.clusters, o.seed);
    let centres = Matrix::new(o.clusters, d, centres);
    let g = tokens::grid_side(f.vlad_tokens[0].len() / d)
        .ok_or_else(|| Error::Failed("the VLAD tensor has no square patch grid".into()))?;
    let mask = tokens::circle_mask(g);
    let vlad: Vec<f32> = f
        .vlad_tokens
        .par_iter()
        .flat_map_iter(|t| tokens::vlad(t, d, &centres, Some(&mask)))
        .collect();
    let (n, dv) = (f.vlad_tokens.len(), o.clusters * d);
    progress.phase("whiten", 0);
    let proj = global_projection(o, &vlad, n, dv, pairs)?;
    let pd = f.d_patch();
    let patch_mean: Vec<f32> = f
        .patch_sum
        .iter()
        .map(|s| (s / f.patch_count.max(1) as f64) as f32)
        .collect();
    let mut centred = f.patch_tokens.clone();
    for (t, &at) in centred.chunks_exact_mut(pd).zip(&f.patch_positions) {
        let mu = &patch_mean[at * pd..(at + 1) * pd];
        t.iter_mut().zip(mu).for_each(|(v, m)| *v -= m);
    }
    let patch = (o.patch_dim < pd)
        .then(|| linalg::pca(&centred, centred.len() / pd, pd, o.patch_dim, false))
        .transpose()?;
    let mut fitted = Fitted::default();
    fitted.insert(tokens::VLAD_CENTRES, centres);
    let dim = match &proj {
        Some(p) => {
            fitted.insert(tokens::GLOBAL_MEAN, Matrix::new(1, dv, p.mean.clone()));
            fitted.insert(tokens::GLOBAL_PROJ, Matrix::new(p.dim(), dv, p.matrix()));
            p.dim()
        }
        None => dv,
    };
    let positions = patch_mean.len() / pd;
    fitted.insert(tokens::PATCH_MEAN, Matrix::new(positions, pd, patch_mean));
    if let Some(p) = patch {
        fitted.insert(tokens::PATCH_PROJ, Matrix::new(p.dim(), pd, p.matrix()));
    }
    Ok((fitted, dim))
}

/// The projection of the VLAD vectors (`n` rows of `dv`), as `o.whiten` asks: none (the
/// vectors as they are), PCA-whitening to `o.dim`, or PCA-whitening then learned whitening
/// from the positive pairs (see the module docs). `Auto` takes the pairs when they are
/// other epochs of the same cells (augmented views alone do not justify whitening: fitted
/// on few samples of one epoch it amplifies noise) and there are more pairs than dims.
fn global_projection(
    o: &AdaptOptions,
    vlad: &[f32],
    n: usize,
    dv: usize,
    pairs: &[(usize, usize)],
) -> Result<Option<linalg::Projection>> {
    let whiten = match o.whiten {
        Whitening::Auto if o.epochs_fitted > 1 && pairs.len() > o.dim => Whitening::Pairs,
        Whitening::Auto => Whitening::None,
        w => w,
    };
    if whiten == Whitening::None {
        return Ok(None);
    }
    let pca = linalg::pca(vlad, n, dv, o.dim, whiten != Whitening::Reduce)?;
    if whiten == Whitening::Reduce {
        return Ok(Some(pca));
    }
    if whiten == Whitening::Pca || pairs.len() <= pca.dim() {
        return Ok(Some(pca));
    }
    let reduced: Vec<f32> = vlad.chunks_exact(dv).flat_map(|v| pca.apply(v)).collect();
    let k = pca.dim();
    let lw = linalg::learned_whitening(&reduced, n, k, pairs, k)?;
    Ok(Some(compose(&lw, &pca)))
}

/// `second ∘ first` as one projection: `B (A (x - m1) - m2)` with `m2` the mean of the
/// first's outputs on the fitting data, which is zero for a PCA fitted on the same data.
fn compose(second: &linalg::Projection, first: &linalg::Projection) -> linalg::Projection {
    let rows = second
        .rows
        .iter()
        .map(|b| {
            let mut r = vec![0f32; first.mean.len()];
            for (w, a) in b.iter().zip(&first.rows) {
                r.iter_mut().zip(a).for_each(|(x, y)| *x += w * y);
            }
            r
        })
        .collect();
    linalg::Projection {
        mean: first.mean.clone(),
        rows,
    }
}

/// The transform of an earlier run of the same model, when there is one.
fn earlier(
    store: &Store,
    id: &str,
    epochs: &[String],
) -> Result<Option<(Manifest, StoredTransform, FittedOn)>> {
    let (Some(row), Some(t)) = (store.model(id)?, store.transform(id)?) else {
        return Ok(None);
    };
    let on: FittedOn = serde_json::from_str(&t.fitted_on)
        .map_err(|_| Error::corrupt(&store.path, format!("transform of model {id} is corrupt")))?;
    if on.epochs != epochs {
        return Err(Error::gallery(
            &store.path,
            format!(
                "already holds model {id} fitted on epochs {}: give another --id to fit on {}",
                on.epochs.join(", "),
                epochs.join(", ")
            ),
        ));
    }
    let m = Manifest::parse(&row.manifest, std::path::Path::new("/"), &store.path)?;
    Ok(Some((m, t, on)))
}

/// Fits the adapted model on the gallery and embeds every tile with it.
pub fn adapt(o: &AdaptOptions, progress: &dyn Progress) -> Result<AdaptReport> {
    let t0 = Instant::now();
    check(o)?;
    o.base.check_file()?;
    let store = Store::open_read(&o.db)?;
    let (epochs, tiles) = fitting_tiles(&store, o)?;
    let id =
        o.id.clone()
            .unwrap_or_else(|| format!("{}-adapted", o.base.id));
    if let Some((manifest, stored, on)) = earlier(&store, &id, &epochs)? {
        drop(store);
        let fitted = Fitted::decode(&stored.data)
            .ok_or_else(|| Error::corrupt(&o.db, format!("transform of model {id} is corrupt")))?;
        let embed = embed_fitted(&o.db, manifest, Some((fitted, stored)), o.batch, progress)?;
        return Ok(report(o, id, on, true, 0.0, embed, t0));
    }
    let mut o = o.clone();
    o.epochs_fitted = epochs.len();
    let o = &o;
    let (sample, pairs) = choose_sample(&store, o, &epochs, tiles)?;
    // Augmented views are the positives of a single epoch, for the pair whitening.
    let augment = epochs.len() == 1 && o.whiten == Whitening::Pairs;
    let (views, pairs) = fitting_views(&store, o, &sample, pairs, augment, progress)?;
    drop(store);
    let tf = Instant::now();
    // The backbone with the two token tensors as its outputs.
    let tensors = Manifest {
        output: o.vlad_tensor.clone(),
        patch_output: Some(o.patch_tensor.clone()),
        transform: None,
        ..o.base.clone()
    };
    let mut backbone = Embedder::new(tensors, 0)?;
    let file_sha256 = backbone.file_sha256.clone();
    progress.phase("describe", views.len() as u64);
    // The tiles' own tokens are kept while they fit in memory, so they are embedded from
    // this pass.
    let keep = if sample.len() <= MAX_KEPT_TILES {
        sample.len()
    } else {
        0
    };
    let feats = forward_views(o, &mut backbone, &views, keep, progress)?;
    drop(backbone);
    let (fitted, dim) = fit_transform(o, &feats, &pairs, progress)?;
    let fit_seconds = tf.elapsed().as_secs_f64();
    let on = FittedOn {
        base: o.base.id.clone(),
        epochs,
        tiles: views.len(),
        pairs: pairs.len(),
        augmented: views.len() > sample.len(),
        clusters: o.clusters,
        dim,
        whiten: o.whiten,
        patch_dim: o.patch_dim,
        seed: o.seed,
    };
    let sha = fitted.sha256();
    let stored = StoredTransform {
        sha256: sha.clone(),
        data: fitted.encode(),
        fitted_on: serde_json::to_string(&on).map_err(std::io::Error::other)?,
    };
    let manifest = derived_manifest(o, &id, dim, &sha);
    let model = NewModel {
        id: id.clone(),
        dim,
        file_sha256,
        manifest: manifest.to_toml(),
        transform: Some(stored.clone()),
    };
    let kept = write_kept(&o.db, &model, &manifest, &fitted, &feats, &sample)?;
    drop(feats);
    let mut embed = embed_fitted(&o.db, manifest, Some((fitted, stored)), o.batch, progress)?;
    embed.embedded += kept;
    embed.existing -= kept.min(embed.existing);
    Ok(report(o, id, on, false, fit_seconds, embed, t0))
}

/// Most fitting tiles whose every token is kept for embedding them from the fitting pass
/// (about 0.4 MB each).
const MAX_KEPT_TILES: usize = 2500;
/// Tiles per transaction when writing the kept tiles' vectors.
const WRITE_BATCH: usize = 64;

/// Embeds the fitting tiles whose tokens were kept, with exactly the pooling and
/// projections a query gets, and writes them (the first batch registers the model and its
/// transform); returns how many.
fn write_kept(
    db: &std::path::Path,
    model: &NewModel,
    m: &Manifest,
    fitted: &Fitted,
    f: &FitFeatures,
    sample: &[FitTile],
) -> Result<u64> {
    let g = tokens::grid_side(f.vlad_tokens.first().map_or(0, |t| t.len() / f.d))
        .ok_or_else(|| Error::Failed("the VLAD tensor has no square patch grid".into()))?;
    let mask = m.circle.then(|| tokens::circle_mask(g));
    let mean = fitted.get(tokens::PATCH_MEAN).expect("fitted patch mean");
    let proj = fitted.get(tokens::PATCH_PROJ);
    let pd = f.d_patch();
    let pgrid = tokens::grid_side(f.patch_full.first().map_or(0, |t| t.len() / pd)).unwrap_or(g);
    let rows: Vec<VectorRow> = f
        .patch_full
        .par_iter()
        .zip(f.vlad_tokens.par_iter())
        .zip(sample.par_iter())
        .map(|((pt, vt), tile)| -> Result<VectorRow> {
            let bad = |why: String| Error::Failed(format!("tile {}: {why}", tile.id));
            let pooled = crate::embed::pool_tokens(m, vt, f.d, mask.as_deref(), Some(fitted))
                .map_err(bad)?;
            let vector = crate::embed::finish_vector(m, pooled, Some(fitted)).map_err(bad)?;
            let data = tokens::patch_descriptors(pt, pd, mean, proj);
            Ok(VectorRow {
                tile_id: tile.id,
                vector,
                patches: Some(Patches {
                    grid: pgrid,
                    dim: proj.map_or(pd, |p| p.rows),
                    data,
                }),
            })
        })
        .collect::<Result<_>>()?;
    let mut store = Store::open_write(db)?;
    for chunk in rows.chunks(WRITE_BATCH) {
        crate::interrupt::check()?;
        store.write_embeddings(model, chunk)?;
    }
    Ok(rows.len() as u64)
}

fn report(
    o: &AdaptOptions,
    model: String,
    fitted_on: FittedOn,
    resumed: bool,
    fit_seconds: f64,
    embed: EmbedReport,
    t0: Instant,
) -> AdaptReport {
    AdaptReport {
        db: o.db.display().to_string(),
        dim: embed.dim,
        model,
        fitted_on,
        resumed,
        fit_seconds,
        embed,
        seconds: t0.elapsed().as_secs_f64(),
    }
}
