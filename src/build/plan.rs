//! What a build would do, before it does it: the zoom a mosaic's own resolution calls for
//! (`--zoom auto`), the warning for a zoom that upsamples the mosaic, and the totals of
//! `build --dry-run` (cells, tiles, disk, and a time measured by cutting a sample of the
//! cells on this machine).

use std::time::Instant;

use image::RgbImage;
use serde::Serialize;

use super::{count_cells, plan_epochs, resolve_params, unique_scales, validate, BuildOptions};
use super::{cut_cell, EpochPlan, Task};
use crate::error::Result;
use crate::geo;
use crate::mosaic::MosaicInfo;
use crate::store::Store;

/// A zoom that upsamples the finest mosaic more than this is warned about.
pub const MAX_UPSAMPLING: f64 = 2.0;
/// Cells cut to measure the cutting rate in a dry run.
const SAMPLE_CELLS: usize = 8;

/// What `build --dry-run --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct BuildPlan {
    pub db: String,
    /// False when the gallery exists: its grid is kept and its cells count as done.
    pub new_gallery: bool,
    pub zoom: u8,
    /// The zoom was chosen from the mosaics' resolution (`--zoom auto`).
    pub zoom_auto: bool,
    /// True ground metres per pixel of the zoom at the mosaics' centre.
    pub zoom_res_m: f64,
    /// Ground metres per pixel of the finest mosaic.
    pub mosaic_res_m: f64,
    /// `mosaic_res_m / zoom_res_m`: above 1 the tiles are upsampled.
    pub upsampling: f64,
    pub spacing_m: f64,
    pub tile_px: u32,
    pub out_px: u32,
    pub scales: Vec<f64>,
    /// Grid cells per epoch, in epoch order.
    pub epochs: Vec<EpochCells>,
    /// Cells times scales: the tiles at most (no-data cells are skipped when cut).
    pub tiles: u64,
    /// Estimated size of the stored tiles, bytes (from the sample's encoded sizes).
    pub disk_bytes: Option<u64>,
    /// Seconds to cut one tile on one core, measured on the sample.
    pub cut_s_per_tile: Option<f64>,
    /// Estimated seconds to cut every tile on this machine's cores.
    pub cut_seconds: Option<f64>,
    /// The sample's tiles (for timing an embedding model).
    #[serde(skip)]
    pub sample: Vec<RgbImage>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpochCells {
    pub epoch: String,
    pub cells: u64,
}

/// Ground metres per pixel of a mosaic at its centre (the geometric mean of its two axes,
/// from its footprint and size).
pub fn mosaic_res_m(m: &MosaicInfo) -> f64 {
    let b = &m.bbox;
    let lat = (b.min_lat + b.max_lat) / 2.0;
    let w = (b.max_lon - b.min_lon) * geo::metres_per_deg_lon(lat) / m.width.max(1) as f64;
    let h = (b.max_lat - b.min_lat) * geo::metres_per_deg_lat(lat) / m.height.max(1) as f64;
    (w * h).sqrt()
}

/// The coarsest zoom that keeps the finest mosaic's detail (its ground resolution at most
/// the mosaic's, 5% of slack), as gdal2tiles chooses its highest zoom: it upsamples less
/// than 2x and never throws detail away.
pub fn auto_zoom(infos: &[MosaicInfo]) -> u8 {
    let (lat, res) = finest(infos);
    let z = ((geo::ground_res(lat, 0) / res).log2() - 1.05f64.log2()).ceil();
    z.clamp(0.0, f64::from(geo::MAX_ZOOM)) as u8
}

/// The tile side a zoom chosen from the mosaic gets: the ground the default
/// [`super::DEFAULT_TILE_PX`] covers at zoom 20 (about 80 m, a UAV photo's footprint at
/// 100 m), but never fewer than 256 of the mosaic's pixels (coarse imagery gets larger
/// tiles) nor more than the largest tile side.
pub fn auto_tile_px(zoom: u8) -> u32 {
    let same_ground = f64::from(super::DEFAULT_TILE_PX) * 2f64.powi(i32::from(zoom) - 20);
    (same_ground.round() as u32).clamp(256, *crate::store::params::TILE_PX.end())
}

/// (centre latitude, resolution) of the finest mosaic.
fn finest(infos: &[MosaicInfo]) -> (f64, f64) {
    infos
        .iter()
        .map(|m| ((m.bbox.min_lat + m.bbox.max_lat) / 2.0, mosaic_res_m(m)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0.0, 1.0))
}

/// The warning for a zoom that upsamples the finest mosaic more than [`MAX_UPSAMPLING`].
pub fn upsampling_warning(zoom: u8, infos: &[MosaicInfo]) -> Option<String> {
    let (lat, res) = finest(infos);
    let z = geo::ground_res(lat, zoom);
    let m = infos
        .iter()
        .min_by(|a, b| mosaic_res_m(a).total_cmp(&mosaic_res_m(b)))?;
    (res / z > MAX_UPSAMPLING).then(|| {
        format!(
            "{} is {res:.2} m/px; zoom {zoom} is {z:.2} m/px here ({:.0}x upsampling): --zoom {} (or --zoom auto) matches the mosaic",
            m.path.display(),
            res / z,
            auto_zoom(infos)
        )
    })
}

/// What `build` would do with `o`, nothing written. With `sample`, a few cells spread over
/// the grid are cut (not stored) to measure the cutting rate and the tiles' size.
pub fn plan(o: &BuildOptions, sample: bool) -> Result<(BuildPlan, Vec<MosaicInfo>)> {
    let o = &unique_scales(o);
    validate(o)?;
    let (infos, plans) = plan_epochs(o)?;
    let existing = if Store::check(&o.db)? {
        Store::open_read(&o.db)?.params()?
    } else {
        None
    };
    let new_gallery = existing.is_none();
    let params = resolve_params(o, existing, &infos, &o.db)?;
    let cells = count_cells(&plans, &params, o.window)?;
    let (lat, res) = finest(&infos);
    let zoom_res_m = geo::ground_res(lat, params.zoom);
    let tiles = cells.iter().sum::<u64>() * o.scales.len() as u64;
    let mut p = BuildPlan {
        db: o.db.display().to_string(),
        new_gallery,
        zoom: params.zoom,
        zoom_auto: new_gallery && o.zoom.is_none() && o.auto_zoom,
        zoom_res_m,
        mosaic_res_m: res,
        upsampling: res / zoom_res_m,
        spacing_m: params.spacing_m,
        tile_px: params.tile_px,
        out_px: params.out_px,
        scales: o.scales.clone(),
        epochs: plans
            .iter()
            .zip(&cells)
            .map(|(e, &n)| EpochCells {
                epoch: e.label.clone(),
                cells: n,
            })
            .collect(),
        tiles,
        disk_bytes: None,
        cut_s_per_tile: None,
        cut_seconds: None,
        sample: Vec::new(),
    };
    if sample {
        measure(&mut p, o, &plans, &params)?;
    }
    Ok((p, infos))
}

/// What cutting a sample of cells measured.
pub(super) struct Sample {
    /// Seconds to cut one tile on one core.
    pub cut_s_per_tile: Option<f64>,
    /// The mean encoded size of the sample's stored tiles.
    pub bytes_per_tile: Option<u64>,
    /// The sample's tiles (for timing an embedding model).
    pub images: Vec<RgbImage>,
}

/// Cuts up to [`SAMPLE_CELLS`] cells spread over the first epoch's grid (of the build's
/// window, when it has one) at scale 1 (or the first scale), storing nothing.
pub(super) fn sample(
    o: &BuildOptions,
    plans: &[EpochPlan],
    params: &crate::store::GalleryParams,
) -> Result<Sample> {
    let grid = params.grid();
    let cells: Vec<_> = super::cells_of(grid, plans[0].bbox, o.window)
        .flatten()
        .collect();
    let step = (cells.len() / SAMPLE_CELLS).max(1);
    let scale_idx = o.scales.iter().position(|&s| s == 1.0).unwrap_or(0);
    let ids = vec![0; plans[0].mosaics.len()];
    let (mut bytes, mut n, mut images) = (0u64, 0u64, Vec::new());
    let t0 = Instant::now();
    for cell in cells.into_iter().step_by(step).take(SAMPLE_CELLS) {
        let t = Task {
            epoch: 0,
            scale_idx,
            cell,
        };
        n += 1;
        if let crate::store::writer::Record::Tile(tile) =
            cut_cell(&t, &plans[0], params, o, 0, &ids)?
        {
            bytes += tile.image.len() as u64;
            if let Ok(img) = crate::imagery::decode(&tile.image) {
                images.push(img.to_rgb8());
            }
        }
    }
    let per = (n > 0).then(|| t0.elapsed().as_secs_f64() / n as f64);
    let kept = images.len() as u64;
    Ok(Sample {
        cut_s_per_tile: per,
        bytes_per_tile: (kept > 0).then(|| bytes / kept),
        images,
    })
}

/// Fills in the plan's rates from a sample of its cells.
fn measure(
    p: &mut BuildPlan,
    o: &BuildOptions,
    plans: &[EpochPlan],
    params: &crate::store::GalleryParams,
) -> Result<()> {
    let s = sample(o, plans, params)?;
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get()) as f64;
    p.cut_s_per_tile = s.cut_s_per_tile;
    p.cut_seconds = s.cut_s_per_tile.map(|per| per * p.tiles as f64 / cores);
    p.disk_bytes = s.bytes_per_tile.map(|b| b * p.tiles);
    p.sample = s.images;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(res_deg: f64, lat: f64, px: usize) -> MosaicInfo {
        MosaicInfo {
            path: "m.tif".into(),
            width: px,
            height: px,
            bands: 3,
            srs_wkt: String::new(),
            srs_name: "EPSG:4326".into(),
            bbox: geo::BBox {
                min_lat: lat,
                max_lat: lat + res_deg * px as f64,
                min_lon: 10.0,
                max_lon: 10.0 + res_deg * px as f64 / lat.to_radians().cos(),
            },
            rgb_bands: [1, 2, 3],
            valid_fraction: 1.0,
        }
    }

    #[test]
    fn the_auto_zoom_keeps_the_mosaics_detail_and_warns_on_upsampling() {
        // 5 m at 47 degrees: zoom 15 (3.3 m), not 14 (6.5 m).
        let naip = [info(5.0 / 111_000.0, 46.8, 900)];
        assert!(
            (mosaic_res_m(&naip[0]) - 5.0).abs() < 0.1,
            "{}",
            mosaic_res_m(&naip[0])
        );
        assert_eq!(auto_zoom(&naip), 15);
        let w = upsampling_warning(20, &naip).unwrap();
        assert!(w.contains("--zoom 15") && w.contains("upsampling"), "{w}");
        assert!(upsampling_warning(15, &naip).is_none());
        // The finest of two mosaics decides; 0.15 m at 39 degrees is zoom 20 (0.116 m).
        let both = [naip[0].clone(), info(0.15 / 111_000.0, 39.0, 400)];
        assert_eq!(auto_zoom(&both), 20);
    }

    #[test]
    fn an_auto_tile_covers_the_default_ground_with_at_least_256_px() {
        let px: Vec<u32> = [15, 18, 19, 20, 21, 22].map(auto_tile_px).to_vec();
        assert_eq!(px, [256, 256, 384, 768, 1536, 3072]);
    }
}
