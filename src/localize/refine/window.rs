//! Candidate windows: cut from the mosaics or taken from stored features, and their cache.

use std::path::PathBuf;

use image::{GrayImage, RgbImage};

use super::correlate::WindowField;
use super::features::{detect, Features};
use super::refiner::Refiner;
use super::{RefineOptions, Target};
use crate::error::Result;
use crate::geo;
use crate::mosaic::{self, Resampling};

/// Windows are sampled at twice the mosaic's resolution (or the gallery zoom's, if coarser):
/// SIFT's finest octave then sees the mosaic's own detail. On Brighton (0.5 m/px) this
/// refined 7 of 11 photos against 3 of 11 at the mosaic's resolution and 4 of 11 at 0.4x.
pub(super) const SOURCE_OVERSAMPLE: f64 = 0.5;

/// Candidate windows (with their features) kept between photos: a track sees the same
/// candidates frame after frame.
const WINDOW_CACHE: usize = 24;
/// Window sides are rounded up to a power of this factor.
const WINDOW_STEP: f64 = 1.1;

/// A candidate window's geometry and features, as cached.
pub(super) struct CachedWindow {
    pub(super) win: Win,
    pub(super) features: Features,
    /// The window's grey image and data mask, when it was cut (from the mosaic or the stored
    /// tile, not stored features): what orientation correlation matches against.
    pub(super) image: Option<(GrayImage, GrayImage)>,
    /// The image's orientation field, made the first time a photo is correlated with it
    /// (the next frames of a track meet the same window).
    pub(super) field: std::cell::OnceCell<WindowField>,
}

impl CachedWindow {
    /// The window's orientation field; None without its image (stored features).
    pub(super) fn field(&self) -> Result<Option<&WindowField>> {
        let Some((gray, mask)) = self.image.as_ref() else {
            return Ok(None);
        };
        if self.field.get().is_none() {
            let _ = self.field.set(WindowField::new(gray, mask)?);
        }
        Ok(self.field.get())
    }
}

/// What a window is cut for: unguided matching (sparse SIFT), guided matching (dense SIFT,
/// and the image for orientation correlation where SIFT fails), or a contested place
/// (orientation correlation alone: the image, no features).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum WindowUse {
    Sparse,
    Dense,
    Correlation,
}

/// Key of a cached window: tile, centre (latitude and longitude in 1e-7 degrees, about a
/// centimetre), side in centimetres, what it is for. A guided window is centred on its
/// guide's position, not the tile's, and guided matching predicts where features lie from
/// the window's centre: a window cut for one guide is no window for another on the same tile.
pub(super) type WindowKey = (i64, i64, i64, i64, u8);

/// An epoch's mosaics, their colour bands and (coarsest) ground resolution, m/px.
pub(super) type Sources = (Vec<PathBuf>, [usize; 3], f64);

pub(super) struct Win {
    /// Width and height, pixels.
    pub(super) px: (u32, u32),
    /// min_x, min_y, max_x, max_y (EPSG:3857).
    pub(super) merc: [f64; 4],
    /// Mercator metres per window pixel.
    pub(super) merc_px: f64,
    /// Ground metres per window pixel.
    pub(super) res_m: f64,
}

/// Where a window's features came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum WindowSource {
    /// The cache: an earlier photo used the window.
    Cache,
    /// The gallery's stored features.
    Stored,
    /// Cut from the mosaic (or the stored tile) and described now.
    Cut,
}

/// A window side rounded up to the next step of [`WINDOW_STEP`]: photos of a flight whose
/// footprints differ a little share their candidates' windows (and the cache).
pub(super) fn window_side(side_m: f64) -> f64 {
    // (A side already on a step stays there despite rounding in the logarithm.)
    WINDOW_STEP.powf((side_m.ln() / WINDOW_STEP.ln() - 1e-9).ceil())
}

/// A cut window grey, with its validity mask (255 where the pixel came from valid source
/// data), the two images SIFT detects in.
pub(super) fn gray_and_mask(w: mosaic::Window) -> (GrayImage, GrayImage) {
    let side = w.size as u32;
    let mask = GrayImage::from_fn(side, side, |i, j| {
        image::Luma([if w.valid[(j * side + i) as usize] {
            255
        } else {
            0
        }])
    });
    let rgb = RgbImage::from_raw(side, side, w.rgb).expect("window size");
    (image::DynamicImage::ImageRgb8(rgb).to_luma8(), mask)
}

impl Refiner {
    /// The windows' resolution for `targets`, m/px: the stored features' (where the mosaic
    /// may be gone), else the zoom's or twice the mosaic's.
    pub(super) fn windows_res_m(&mut self, targets: &[Target], zoom: u8) -> f64 {
        let lat0 = targets.first().map(|t| t.lat).unwrap_or(0.0);
        let stored_res = targets
            .first()
            .and_then(|t| self.stored.as_ref().and_then(|s| s.res_m(&t.epoch, lat0)));
        match stored_res {
            Some(r) => r,
            None => {
                let src_res = targets
                    .first()
                    .and_then(|t| self.sources(&t.epoch))
                    .map_or(0.0, |s| s.2);
                geo::ground_res(lat0, zoom).max(src_res * SOURCE_OVERSAMPLE)
            }
        }
    }

    /// The epoch's mosaics if all are still at their paths.
    pub(super) fn sources(&mut self, epoch: &str) -> Option<Sources> {
        if !self.mosaics.contains_key(epoch) {
            let paths = self.epoch_paths.get(epoch).cloned().unwrap_or_default();
            let ok = !paths.is_empty() && paths.iter().all(|p| p.exists());
            let v = if ok {
                let infos: Option<Vec<mosaic::MosaicInfo>> = paths
                    .iter()
                    .map(|p| mosaic::inspect(p, None).ok())
                    .collect();
                infos.map(|infos| {
                    // Ground metres per source pixel across the middle of each footprint.
                    let res = infos
                        .iter()
                        .map(|i| {
                            let lat = (i.bbox.min_lat + i.bbox.max_lat) / 2.0;
                            geo::distance_m(lat, i.bbox.min_lon, lat, i.bbox.max_lon)
                                / i.width as f64
                        })
                        .fold(0.0, f64::max);
                    (paths.clone(), infos[0].rgb_bands, res)
                })
            } else {
                None
            };
            self.mosaics.insert(epoch.to_string(), v);
        }
        self.mosaics[epoch].clone()
    }

    /// Puts a candidate's window with its features (sparse SIFT, or the dense one of guided
    /// matching) at the back of the cache: from the cache itself when an earlier photo used
    /// it, else from the stored features when the gallery has its epoch's, else cut from the
    /// mosaic (or the stored tile) and described.
    pub(super) fn window_features(
        &mut self,
        t: &Target,
        side_m: f64,
        zoom: u8,
        o: &RefineOptions,
        tile_image: &mut dyn FnMut(i64) -> Result<RgbImage>,
        purpose: WindowUse,
    ) -> Result<WindowSource> {
        let key = (
            t.id,
            (t.lat * 1e7).round() as i64,
            (t.lon * 1e7).round() as i64,
            (side_m * 100.0).round() as i64,
            purpose as u8,
        );
        let dense = purpose != WindowUse::Sparse;
        if let Some(i) = self.cache.iter().position(|(k, _)| *k == key) {
            let e = self.cache.remove(i).expect("found");
            self.cache.push_back(e);
            return Ok(WindowSource::Cache);
        }
        // Stored features where they cover the window, or where there is no mosaic to cut
        // it from (then what they cover of it).
        let use_stored = match &self.stored {
            Some(s) if s.has(&t.epoch) => {
                s.covers(&t.epoch, t.lat, t.lon, side_m) || self.sources(&t.epoch).is_none()
            }
            _ => false,
        };
        let (win, features, source, image) = match self.stored.as_mut().filter(|_| use_stored) {
            Some(s) => {
                let (win, f) = s.window(&t.epoch, t.lat, t.lon, side_m, dense)?;
                (win, f, WindowSource::Stored, None)
            }
            None => {
                let (win, gray, mask) = self.window(t, side_m, zoom, o, tile_image)?;
                let sift = if dense {
                    &mut self.sift_dense
                } else {
                    &mut self.sift
                };
                let f = match purpose {
                    WindowUse::Correlation => Features::none(),
                    _ => detect(sift, &gray, Some(&mask))?,
                };
                (win, f, WindowSource::Cut, Some((gray, mask)))
            }
        };
        if self.cache.len() == WINDOW_CACHE {
            self.cache.pop_front();
        }
        self.cache.push_back((
            key,
            CachedWindow {
                win,
                features,
                image,
                field: std::cell::OnceCell::new(),
            },
        ));
        Ok(source)
    }

    /// Whether a window can be centred anywhere near a candidate of `epoch`: its mosaic is
    /// there, or stored features cover the window (an onboard gallery's stored tile is fixed).
    pub(super) fn can_centre(&mut self, epoch: &str, lat: f64, lon: f64, side_m: f64) -> bool {
        self.sources(epoch).is_some()
            || self
                .stored
                .as_ref()
                .is_some_and(|s| s.has(epoch) && s.covers(epoch, lat, lon, side_m))
    }

    /// The north-up window around a candidate, grey with its validity mask.
    fn window(
        &mut self,
        t: &Target,
        side_m: f64,
        zoom: u8,
        o: &RefineOptions,
        tile_image: &mut dyn FnMut(i64) -> Result<RgbImage>,
    ) -> Result<(Win, GrayImage, GrayImage)> {
        let scale = 1.0 / t.lat.to_radians().cos();
        let (x, y) = geo::to_mercator(t.lat, t.lon);
        match self.sources(&t.epoch) {
            Some((paths, bands, src_res)) => {
                // The gallery's resolution, or the mosaic's when it is coarser.
                let res = geo::ground_res(t.lat, zoom).max(src_res * SOURCE_OVERSAMPLE);
                let px = ((side_m / res).round() as u32).clamp(64, o.max_window_px);
                let half = side_m / 2.0 * scale;
                let merc = [x - half, y - half, x + half, y + half];
                // One window, wanted now: on all the threads (GDAL's warper where it is cut
                // by GDAL).
                let w = mosaic::cut_window(
                    &paths,
                    merc,
                    px as usize,
                    Resampling::Cubic,
                    bands,
                    None,
                    rayon::current_num_threads(),
                )?;
                let (gray, mask) = gray_and_mask(w);
                let win = Win {
                    px: (px, px),
                    merc,
                    merc_px: 2.0 * half / f64::from(px),
                    res_m: side_m / f64::from(px),
                };
                Ok((win, gray, mask))
            }
            None => {
                // The mosaic is gone (an onboard gallery): the stored tile, no margin.
                let img = tile_image(t.id)?;
                let px = img.width();
                let half = t.width_m / 2.0 * scale;
                let win = Win {
                    px: (px, img.height()),
                    merc: [x - half, y - half, x + half, y + half],
                    merc_px: 2.0 * half / f64::from(px),
                    res_m: t.width_m / f64::from(px),
                };
                let mask = GrayImage::from_pixel(px, img.height(), image::Luma([255]));
                Ok((win, image::DynamicImage::ImageRgb8(img).to_luma8(), mask))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::super::Guide;
    use super::*;

    /// A guided window is cut around its guide's position: a second guide on the same tile
    /// at another place gets a window of its own (not the first one's, from the cache), and
    /// the same place again is a cache hit.
    #[test]
    fn guided_windows_are_cached_by_their_centre() {
        let ortho = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/brighton_beach/ortho/webodm_fixture_orthophoto.tif");
        let mut r = Refiner::new(HashMap::from([("2016".to_string(), vec![ortho])]), None).unwrap();
        let target = |lat: f64| Target {
            id: 7,
            lat,
            lon: -91.99381,
            width_m: 26.1,
            epoch: "2016".into(),
            guide: Some(Guide {
                contested: false,
                heading_deg: 0.0,
                radius_m: 5.0,
            }),
        };
        // The orthophoto's centre, and 11 m north of it.
        let (a, b) = (target(46.84265), target(46.84275));
        let o = RefineOptions::default();
        let mut no_tiles =
            |id: i64| -> Result<RgbImage> { panic!("tile {id} read: the mosaic is there") };
        let mut cut = |r: &mut Refiner, t: &Target| {
            let hit = r
                .window_features(t, 60.0, 20, &o, &mut no_tiles, WindowUse::Dense)
                .unwrap()
                == WindowSource::Cache;
            let m = r.cache.back().unwrap().1.win.merc;
            let (x, y) = geo::to_mercator(t.lat, t.lon);
            assert!(
                ((m[0] + m[2]) / 2.0 - x).abs() < 1e-6 && ((m[1] + m[3]) / 2.0 - y).abs() < 1e-6
            );
            hit
        };
        assert!(!cut(&mut r, &a));
        assert!(
            !cut(&mut r, &b),
            "another guided position on the same tile is another window"
        );
        assert!(
            cut(&mut r, &b),
            "the same position again comes from the cache"
        );
        assert!(cut(&mut r, &a));
    }

    /// Window sides round up by less than one step, and nearby sides share a window.
    #[test]
    fn window_sides_round_up_to_shared_steps() {
        for side in [20.0, 49.0, 63.7, 100.0, 835.0] {
            let w = window_side(side);
            assert!(
                w >= side - 1e-9 && w < side * WINDOW_STEP + 1e-9,
                "{side} -> {w}"
            );
            assert_eq!(window_side(w), w);
        }
        assert_eq!(window_side(61.0), window_side(62.0));
    }
}
