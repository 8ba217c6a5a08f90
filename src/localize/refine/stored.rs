//! Stored refinement features (`skyfix features`): the SIFT features of each epoch's mosaic,
//! made once on a north-up Web Mercator pixel grid at the resolution refinement windows are
//! cut at, in square blocks of [`BLOCK_PX`] (each detected with [`MARGIN_PX`] of context
//! around it, keeping the features of its core).
//!
//! A refinement then takes a candidate's window from the blocks it covers: the features
//! inside the window, the strongest first, as many as detecting in the window itself keeps
//! (the sparse set: those the sparse detector's contrast threshold passes). That replaces
//! cutting the window from the mosaic and describing it, most of a cold refinement's time,
//! and works in a gallery copied without its mosaics. The features are those of one detector
//! (the guided one: contrast 0.01, no count limit), whose set holds the sparse detector's: in
//! OpenCV's SIFT a point's response is its contrast, and the sparse detector keeps the points
//! of contrast at least its threshold over the layers.

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use opencv::core::{KeyPoint, Mat, Vector, CV_32F};
use opencv::prelude::*;
use serde::Serialize;

use super::cv;
use super::features::{
    detect, Features, GUIDED_CONTRAST, GUIDED_FEATURES, SIFT_CONTRAST, SIFT_EDGE, SIFT_FEATURES,
    SIFT_LAYERS, SIFT_SIGMA,
};
use super::window::{gray_and_mask, window_side, Win, SOURCE_OVERSAMPLE};
use crate::error::{Error, Result};
use crate::geo;
use crate::interrupt;
use crate::mosaic::{self, Resampling};
use crate::progress::Progress;
use crate::store::features::{BlockRow, FeatureGrid};
use crate::store::Store;

/// Side of a block's core, grid pixels.
pub const BLOCK_PX: u32 = 512;
/// Context cut around a block's core for the detector, pixels: the blur of SIFT's first
/// octaves and most descriptors' support (a window cut for one candidate has none beyond its
/// edge).
pub const MARGIN_PX: u32 = 64;
/// Bytes of one stored feature: x, y, response (f32) and 128 descriptor bytes.
const RECORD: usize = 12 + 128;
/// Decoded blocks a refiner keeps.
const BLOCK_CACHE: usize = 16;

/// The detector settings a grid records: features made by other settings are not reused.
pub fn detector() -> String {
    format!(
        "opencv-sift layers={SIFT_LAYERS} contrast={GUIDED_CONTRAST} edge={SIFT_EDGE} \
         sigma={SIFT_SIGMA} cubic"
    )
}

/// One stored feature: position in block-core pixels (0 at the core's north-west corner,
/// pixel edges), response, descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stored {
    x: f32,
    y: f32,
    response: f32,
    desc: [u8; 128],
}

fn encode(v: &[Stored]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * RECORD);
    for f in v {
        out.extend_from_slice(&f.x.to_le_bytes());
        out.extend_from_slice(&f.y.to_le_bytes());
        out.extend_from_slice(&f.response.to_le_bytes());
        out.extend_from_slice(&f.desc);
    }
    out
}

fn decode(count: u32, data: &[u8]) -> Option<Vec<Stored>> {
    if data.len() != count as usize * RECORD {
        return None;
    }
    let f = |b: &[u8]| f32::from_le_bytes(b.try_into().expect("4 bytes"));
    Some(
        data.chunks_exact(RECORD)
            .map(|r| Stored {
                x: f(&r[0..4]),
                y: f(&r[4..8]),
                response: f(&r[8..12]),
                desc: r[12..].try_into().expect("128 bytes"),
            })
            .collect(),
    )
}

/// Grid pixels of a Web Mercator point: x east of x = 0, y south of y = 0.
fn grid_px(g: &FeatureGrid, mx: f64, my: f64) -> (f64, f64) {
    (mx / g.merc_px, -my / g.merc_px)
}

/// The Web Mercator box of the window of side `side_m` ground metres centred on (lat, lon),
/// and its corners in grid pixels: x0, y0 (north-west), x1, y1 (south-east).
fn window_box(g: &FeatureGrid, lat: f64, lon: f64, side_m: f64) -> ([f64; 4], [f64; 4]) {
    let half = side_m / 2.0 / lat.to_radians().cos();
    let (x, y) = geo::to_mercator(lat, lon);
    let merc = [x - half, y - half, x + half, y + half];
    let (gx0, gy0) = grid_px(g, merc[0], merc[3]);
    let (gx1, gy1) = grid_px(g, merc[2], merc[1]);
    (merc, [gx0, gy0, gx1, gy1])
}

/// Mercator bbox (min_x, min_y, max_x, max_y) of block (bx, by) with `margin` pixels.
fn block_merc(g: &FeatureGrid, bx: i64, by: i64, margin: f64) -> [f64; 4] {
    let b = f64::from(g.block_px);
    let (x0, y0) = (bx as f64 * b - margin, by as f64 * b - margin);
    let (x1, y1) = ((bx + 1) as f64 * b + margin, (by + 1) as f64 * b + margin);
    [
        x0 * g.merc_px,
        -y1 * g.merc_px,
        x1 * g.merc_px,
        -y0 * g.merc_px,
    ]
}

/// The features of one block's core, from its mosaics.
fn make_block(
    g: &FeatureGrid,
    sources: &[PathBuf],
    bands: [usize; 3],
    sift: &mut opencv::core::Ptr<opencv::features2d::SIFT>,
    bx: i64,
    by: i64,
) -> Result<Vec<Stored>> {
    let m = f64::from(g.margin_px);
    let size = (g.block_px + 2 * g.margin_px) as usize;
    let w = mosaic::cut_window(
        sources,
        block_merc(g, bx, by, m),
        size,
        Resampling::Cubic,
        bands,
        None,
        rayon::current_num_threads(),
    )?;
    if !w.valid.iter().any(|v| *v) {
        return Ok(Vec::new());
    }
    let (gray, mask) = gray_and_mask(w);
    let f = detect(sift, &gray, Some(&mask))?;
    let b = g.block_px as f32;
    let mut out = Vec::new();
    for (i, k) in f.kp.iter().enumerate() {
        // OpenCV puts pixel centres on whole numbers; stored positions are edge-based.
        let (x, y) = (k.pt().x + 0.5 - m as f32, k.pt().y + 0.5 - m as f32);
        if !(0.0..b).contains(&x) || !(0.0..b).contains(&y) {
            continue;
        }
        let row = f.desc.at_row::<f32>(i as i32).map_err(cv)?;
        let mut desc = [0u8; 128];
        for (d, v) in desc.iter_mut().zip(row) {
            *d = v.clamp(0.0, 255.0).round() as u8;
        }
        out.push(Stored {
            x,
            y,
            response: k.response(),
            desc,
        });
    }
    Ok(out)
}

/// The detector of stored features: the guided one without a count limit.
fn block_detector() -> Result<opencv::core::Ptr<opencv::features2d::SIFT>> {
    opencv::features2d::SIFT::create(0, SIFT_LAYERS, GUIDED_CONTRAST, SIFT_EDGE, SIFT_SIGMA)
        .map_err(cv)
}

/// What `skyfix features --json` prints for one epoch.
#[derive(Debug, Clone, Serialize)]
pub struct EpochFeatures {
    pub epoch: String,
    /// Ground metres per grid pixel at the epoch's tiles.
    pub res_m: f64,
    /// Blocks of the grid.
    pub blocks: u64,
    /// Blocks this run made.
    pub made: u64,
    /// Blocks that were already stored.
    pub existing: u64,
    /// Features stored for the epoch, and their bytes.
    pub features: u64,
    pub bytes: u64,
}

/// What `skyfix features --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct FeaturesReport {
    pub db: String,
    pub epochs: Vec<EpochFeatures>,
    pub seconds: f64,
    /// Blocks made per second by this run.
    pub blocks_per_s: f64,
}

/// One epoch's plan: its grid, mosaics and colour bands.
struct Plan {
    grid: FeatureGrid,
    sources: Vec<PathBuf>,
    bands: [usize; 3],
    res_m: f64,
    /// Web Mercator box of the mosaics: blocks outside it are empty without a cut.
    cover: [f64; 4],
}

/// The grid of an epoch: the windows' resolution (the gallery zoom's, or twice the mosaic's
/// where that is coarser), blocks over the epoch's tiles widened by half the window of its
/// widest tile (`window_factor` widths) or of `max_window_px` pixels, whichever is wider.
/// (Long: the resolution, reach and block grid are one derivation from the epoch's rows.)
fn plan_epoch(store: &Store, label: &str, zoom: u8, paths: &[PathBuf]) -> Result<Plan> {
    let db = &store.path;
    let id = store.epoch_id(label)?.ok_or_else(|| {
        let labels: Vec<String> = store
            .epochs()
            .map(|v| v.into_iter().map(|e| e.epoch).collect())
            .unwrap_or_default();
        Error::invalid(
            "--epoch",
            label,
            format!(
                "no such epoch in the gallery (it has {})",
                labels.join(", ")
            ),
        )
    })?;
    if paths.is_empty() {
        return Err(Error::gallery(
            db,
            format!("epoch {label} has no georeferenced mosaic to make features from"),
        ));
    }
    let infos: Vec<mosaic::MosaicInfo> = paths
        .iter()
        .map(|p| mosaic::inspect(p, None))
        .collect::<Result<_>>()?;
    let (tiles, widest) = store
        .epoch_tile_extent(id)?
        .ok_or_else(|| Error::gallery(db, format!("epoch {label} has no tiles")))?;
    let lat = (tiles.min_lat + tiles.max_lat) / 2.0;
    // Ground metres per source pixel across the middle of each footprint, as refinement
    // measures it.
    let src_res = infos
        .iter()
        .map(|i| {
            let la = (i.bbox.min_lat + i.bbox.max_lat) / 2.0;
            geo::distance_m(la, i.bbox.min_lon, la, i.bbox.max_lon) / i.width as f64
        })
        .fold(0.0, f64::max);
    // Where some mosaic is.
    let mut cover = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for i in &infos {
        let (x0, y0) = geo::to_mercator(i.bbox.min_lat, i.bbox.min_lon);
        let (x1, y1) = geo::to_mercator(i.bbox.max_lat, i.bbox.max_lon);
        cover = [
            cover[0].min(x0),
            cover[1].min(y0),
            cover[2].max(x1),
            cover[3].max(y1),
        ];
    }
    // The zoom's Web Mercator resolution, or twice the mosaics' at their middle: a grid
    // that does not move when the epoch's tiles grow.
    let mosaic_lat = geo::from_mercator(0.0, (cover[1] + cover[3]) / 2.0).0;
    let merc_px =
        geo::mercator_res(zoom).max(src_res * SOURCE_OVERSAMPLE / mosaic_lat.to_radians().cos());
    let res_m = merc_px * lat.to_radians().cos();
    let o = super::RefineOptions::default();
    // Half the window of the widest tile, or of the most pixels a cut window has; a larger
    // window (a larger photo footprint) beyond the range is cut from the mosaic.
    let margin_m =
        (window_side(o.window_factor * widest) / 2.0).max(f64::from(o.max_window_px) / 2.0 * res_m);
    let mut grid = FeatureGrid {
        epoch_id: id,
        epoch: label.to_string(),
        merc_px,
        block_px: BLOCK_PX,
        margin_px: MARGIN_PX,
        margin_m,
        detector: detector(),
        blocks: [0, 0, -1, -1],
        complete: false,
    };
    grid.blocks = grid.blocks_of(grid.reach(&tiles));
    Ok(Plan {
        grid,
        sources: paths.to_vec(),
        bands: infos[0].rgb_bands,
        res_m,
        cover,
    })
}

/// An epoch's plan, the blocks left to make (bx, by), and whether its stored grid is
/// already the same and complete.
type PlannedEpoch = (Plan, Vec<(i64, i64)>, bool);

/// What [`make_features`] makes, checked before the gallery is written: each epoch's plan,
/// the blocks left to make, and whether its stored grid is already the same and complete.
fn plan_features(db: &Path, epochs: &[String], replace: bool) -> Result<Vec<PlannedEpoch>> {
    let store = Store::open_read(db)?;
    let summary = store.summary()?;
    let params = summary
        .params
        .ok_or_else(|| Error::gallery(db, "has no tiles (build it first)"))?;
    let mosaics = summary.epoch_mosaics();
    let labels: Vec<String> = if epochs.is_empty() {
        let v: Vec<String> = summary
            .epochs
            .iter()
            .filter(|e| mosaics.get(&e.epoch).is_some_and(|p| !p.is_empty()))
            .map(|e| e.epoch.clone())
            .collect();
        if v.is_empty() {
            return Err(Error::gallery(
                db,
                "has no epoch with a georeferenced mosaic to make features from",
            ));
        }
        v
    } else {
        // Each epoch once, in the order given.
        let mut v: Vec<String> = Vec::new();
        for e in epochs {
            if !v.contains(e) {
                v.push(e.clone());
            }
        }
        v
    };
    let stored = store.feature_grids()?;
    let mut plans = Vec::new();
    for label in &labels {
        let paths = mosaics.get(label).cloned().unwrap_or_default();
        let plan = plan_epoch(&store, label, params.zoom, &paths)?;
        let old = stored.iter().find(|g| g.epoch_id == plan.grid.epoch_id);
        if let Some(old) = old {
            if !replace && !old.same_settings(&plan.grid) {
                return Err(Error::gallery(
                    db,
                    format!(
                        "epoch {label} holds features made with other settings ({} at {:.3} m/px; \
                         now {} at {:.3}): rerun with --replace to make them anew",
                        old.detector, old.merc_px, plan.grid.detector, plan.grid.merc_px
                    ),
                ));
            }
        }
        // The blocks to make: all of them anew with --replace, else those not stored.
        let done = if replace {
            HashSet::new()
        } else {
            store.feature_blocks_done(plan.grid.epoch_id)?
        };
        let [x0, y0, x1, y1] = plan.grid.blocks;
        let left: Vec<(i64, i64)> = (y0..=y1)
            .flat_map(|by| (x0..=x1).map(move |bx| (bx, by)))
            .filter(|b| !done.contains(b))
            .collect();
        // Nothing to write: the same grid, complete, every block there.
        let current = left.is_empty()
            && old.is_some_and(|o| {
                o.complete && o.same_settings(&plan.grid) && o.blocks == plan.grid.blocks
            });
        plans.push((plan, left, current));
    }
    Ok(plans)
}

/// Makes the refinement features of the gallery at `db`: of the epochs `epochs`, or of
/// every epoch with a georeferenced mosaic when empty. Resumable: blocks already stored are
/// kept, each block is committed on its own, and an interrupted run stops after the block
/// it is committing. Features made by other settings (another detector, resolution or
/// layout) are refused unless `replace`, which makes them anew. Everything is checked
/// (epochs, mosaics, settings) before the gallery is written.
pub fn make_features(
    db: &Path,
    epochs: &[String],
    replace: bool,
    progress: &dyn Progress,
) -> Result<FeaturesReport> {
    let t0 = Instant::now();
    if !Store::check(db)? {
        return Err(Error::NotSkyfixDb {
            path: db.to_path_buf(),
            why: "no such gallery (build one with skyfix build)".into(),
            kind: crate::error::ErrorKind::NotFound,
        });
    }
    let plans = plan_features(db, epochs, replace)?;
    let mut store = Store::open_write(db)?;
    progress.start(plans.iter().map(|p| p.1.len() as u64).sum());
    let mut sift = block_detector()?;
    let mut made_all = 0u64;
    let mut out = Vec::new();
    for (p, left, current) in &plans {
        let id = p.grid.epoch_id;
        // Each epoch's grid is set when its turn comes: a run stopped before it leaves it
        // as it was.
        if !current {
            store.set_feature_grid(&p.grid)?;
            if replace {
                store.clear_feature_blocks(id)?;
            }
            if left.is_empty() {
                store.write_feature_blocks(id, &[], true)?;
            }
        }
        for (i, &(bx, by)) in left.iter().enumerate() {
            let outside = {
                let m = block_merc(&p.grid, bx, by, 0.0);
                m[2] <= p.cover[0] || m[0] >= p.cover[2] || m[3] <= p.cover[1] || m[1] >= p.cover[3]
            };
            let feats = if outside {
                Vec::new()
            } else {
                make_block(&p.grid, &p.sources, p.bands, &mut sift, bx, by)?
            };
            let row: BlockRow = (bx, by, feats.len() as u32, encode(&feats));
            store.write_feature_blocks(id, &[row], i + 1 == left.len())?;
            made_all += 1;
            progress.advance(1);
            interrupt::check()?;
        }
        let c = store.feature_counts(&p.grid)?;
        out.push(EpochFeatures {
            epoch: p.grid.epoch.clone(),
            res_m: p.res_m,
            blocks: p.grid.block_count(),
            made: left.len() as u64,
            existing: p.grid.block_count() - left.len() as u64,
            features: c.features,
            bytes: c.bytes,
        });
    }
    progress.finish();
    let seconds = t0.elapsed().as_secs_f64();
    Ok(FeaturesReport {
        db: db.display().to_string(),
        epochs: out,
        seconds,
        blocks_per_s: if seconds > 0.0 {
            made_all as f64 / seconds
        } else {
            0.0
        },
    })
}

/// A decoded block's key: epoch id, bx, by.
type BlockKey = (i64, i64, i64);

/// The stored features a refiner reads: the complete grids of a gallery and its blocks,
/// decoded on first use.
pub struct StoredFeatures {
    store: Store,
    /// Epoch label -> its grid.
    grids: HashMap<String, FeatureGrid>,
    /// Decoded blocks by (epoch id, bx, by), most recent at the back.
    blocks: VecDeque<(BlockKey, Arc<Vec<Stored>>)>,
}

impl StoredFeatures {
    /// The gallery's complete feature grids; None when it has none.
    pub fn open(store: Store) -> Result<Option<StoredFeatures>> {
        let grids: HashMap<String, FeatureGrid> = store
            .feature_grids()?
            .into_iter()
            .filter(|g| g.complete && g.detector == detector())
            .map(|g| (g.epoch.clone(), g))
            .collect();
        Ok((!grids.is_empty()).then_some(StoredFeatures {
            store,
            grids,
            blocks: VecDeque::new(),
        }))
    }

    /// Whether an epoch's windows come from here.
    pub fn has(&self, epoch: &str) -> bool {
        self.grids.contains_key(epoch)
    }

    /// Ground metres per pixel of an epoch's windows at latitude `lat`, when they come from
    /// here.
    pub fn res_m(&self, epoch: &str, lat: f64) -> Option<f64> {
        self.grids
            .get(epoch)
            .map(|g| g.merc_px * lat.to_radians().cos())
    }

    /// Whether the window of side `side_m` centred on (lat, lon) lies inside the blocks an
    /// epoch's grid made (a window beyond them, for a photo footprint wider than the grid's
    /// margin, is better cut from the mosaic).
    pub fn covers(&self, epoch: &str, lat: f64, lon: f64, side_m: f64) -> bool {
        self.grids.get(epoch).is_some_and(|g| {
            let [a0, b0, a1, b1] = g.blocks_of(window_box(g, lat, lon, side_m).0);
            let [x0, y0, x1, y1] = g.blocks;
            a0 >= x0 && b0 >= y0 && a1 <= x1 && b1 <= y1
        })
    }

    fn block(&mut self, g: &FeatureGrid, bx: i64, by: i64) -> Result<Arc<Vec<Stored>>> {
        let key = (g.epoch_id, bx, by);
        if let Some(i) = self.blocks.iter().position(|(k, _)| *k == key) {
            let e = self.blocks.remove(i).expect("found");
            let v = e.1.clone();
            self.blocks.push_back(e);
            return Ok(v);
        }
        let v = match self.store.feature_block(g.epoch_id, bx, by)? {
            Some((n, data)) => decode(n, &data).ok_or_else(|| {
                Error::gallery(
                    &self.store.path,
                    format!("features of epoch {} block {bx},{by} are corrupt", g.epoch),
                )
            })?,
            // Outside the grid's range: nothing was made there.
            None => Vec::new(),
        };
        let v = Arc::new(v);
        if self.blocks.len() == BLOCK_CACHE {
            self.blocks.pop_front();
        }
        self.blocks.push_back((key, v.clone()));
        Ok(v)
    }

    /// The window of side `side_m` ground metres centred on (lat, lon) of `epoch`, with its
    /// features: all stored ones inside it for `dense`, else those the sparse detector keeps;
    /// the strongest first, as many as the detector would keep.
    pub(super) fn window(
        &mut self,
        epoch: &str,
        lat: f64,
        lon: f64,
        side_m: f64,
        dense: bool,
    ) -> Result<(Win, Features)> {
        let g = self.grids[epoch].clone();
        let cos = lat.to_radians().cos();
        let (merc, [gx0, gy0, gx1, gy1]) = window_box(&g, lat, lon, side_m);
        let b = f64::from(g.block_px);
        let min_response = if dense {
            0.0
        } else {
            (SIFT_CONTRAST / f64::from(SIFT_LAYERS)) as f32
        };
        let mut picked: Vec<(f32, f32, f32, [u8; 128])> = Vec::new();
        let [bx0, by0, bx1, by1] = g.blocks_of(merc);
        for by in by0..=by1 {
            for bx in bx0..=bx1 {
                let feats = self.block(&g, bx, by)?;
                // Window pixels as a window cut for the candidate numbers them: OpenCV's,
                // with pixel centres on whole numbers.
                let (ox, oy) = (bx as f64 * b - gx0 - 0.5, by as f64 * b - gy0 - 0.5);
                for f in feats.iter() {
                    let (u, v) = (ox + f64::from(f.x), oy + f64::from(f.y));
                    if f.response >= min_response
                        && (-0.5..gx1 - gx0 - 0.5).contains(&u)
                        && (-0.5..gy1 - gy0 - 0.5).contains(&v)
                    {
                        picked.push((u as f32, v as f32, f.response, f.desc));
                    }
                }
            }
        }
        let keep = if dense {
            GUIDED_FEATURES
        } else {
            SIFT_FEATURES
        } as usize;
        picked.sort_by(|a, b| b.2.total_cmp(&a.2));
        picked.truncate(keep);
        let mut kp = Vector::<KeyPoint>::with_capacity(picked.len());
        let mut desc = Mat::new_rows_cols_with_default(
            picked.len() as i32,
            128,
            CV_32F,
            opencv::core::Scalar::all(0.0),
        )
        .map_err(cv)?;
        for (i, (u, v, r, d)) in picked.iter().enumerate() {
            kp.push(KeyPoint::new_coords(*u, *v, 1.0, -1.0, *r, 0, -1).map_err(cv)?);
            let row = desc.at_row_mut::<f32>(i as i32).map_err(cv)?;
            for (o, x) in row.iter_mut().zip(d) {
                *o = f32::from(*x);
            }
        }
        let px = (gx1 - gx0).round().max(1.0) as u32;
        let win = Win {
            px: (px, px),
            merc,
            merc_px: g.merc_px,
            res_m: g.merc_px * cos,
        };
        Ok((win, Features { kp, desc }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_bad_lengths_are_refused() {
        let v: Vec<Stored> = (0..3)
            .map(|i| Stored {
                x: i as f32 * 1.5,
                y: 511.75 - i as f32,
                response: 0.01 * i as f32,
                desc: [i as u8 * 7; 128],
            })
            .collect();
        let data = encode(&v);
        assert_eq!(data.len(), 3 * RECORD);
        assert_eq!(decode(3, &data).unwrap(), v);
        assert!(decode(2, &data).is_none());
        assert!(decode(3, &data[..data.len() - 1]).is_none());
    }

    #[test]
    fn blocks_tile_the_grid_without_gaps() {
        let g = FeatureGrid {
            epoch_id: 1,
            epoch: "e".into(),
            merc_px: 0.25,
            block_px: BLOCK_PX,
            margin_px: MARGIN_PX,
            margin_m: 0.0,
            detector: detector(),
            blocks: [0, 0, 0, 0],
            complete: true,
        };
        let a = block_merc(&g, 10, -3, 0.0);
        let right = block_merc(&g, 11, -3, 0.0);
        let below = block_merc(&g, 10, -2, 0.0);
        assert!((a[2] - right[0]).abs() < 1e-9);
        // Rows run south: the block below ends where this one begins.
        assert!((a[1] - below[3]).abs() < 1e-9);
        assert!((a[2] - a[0] - 0.25 * f64::from(BLOCK_PX)).abs() < 1e-9);
        let (px, py) = grid_px(&g, a[0], a[3]);
        assert_eq!((px.round(), py.round()), (10.0 * 512.0, -3.0 * 512.0));
    }
}
