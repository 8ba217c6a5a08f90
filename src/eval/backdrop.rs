//! The map plot's background: the gallery's own tiles of one epoch, pasted north-up into
//! the plot's pixels at their footprints. Only the tiles needed to cover the view are
//! decoded (a tile whose middle is already covered is skipped), so a large gallery costs
//! about as much as a small one.

use image::{Rgb, RgbImage};

use crate::error::Result;
use crate::geo::{self, BBox};
use crate::store::{Store, TileFilter, TileRow};

/// Most tiles decoded for one background.
const MAX_DECODED: usize = 4000;

/// The map's frame: metres east/north of a centre (`lat0`, `lon0`).
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    pub lat0: f64,
    pub lon0: f64,
    mx: f64,
    my: f64,
}

impl Frame {
    /// The frame centred on `bb`.
    pub fn of(bb: &BBox) -> Frame {
        Frame::at(
            (bb.min_lat + bb.max_lat) / 2.0,
            (bb.min_lon + bb.max_lon) / 2.0,
        )
    }

    pub fn at(lat0: f64, lon0: f64) -> Frame {
        Frame {
            lat0,
            lon0,
            mx: geo::metres_per_deg_lon(lat0),
            my: geo::metres_per_deg_lat(lat0),
        }
    }

    /// (east, north) metres of a position.
    pub fn xy(&self, lat: f64, lon: f64) -> (f64, f64) {
        ((lon - self.lon0) * self.mx, (lat - self.lat0) * self.my)
    }
}

/// The view: plot pixels of `w` x `h` spanning metres `x0..x1` east and `y0..y1` north in
/// `frame`.
#[derive(Debug, Clone, Copy)]
pub struct View {
    pub w: u32,
    pub h: u32,
    pub x0: f64,
    pub x1: f64,
    pub y0: f64,
    pub y1: f64,
    pub frame: Frame,
}

impl View {
    /// The pixel rectangle (left, top, right, bottom; may lie outside) of a tile.
    fn rect(&self, t: &TileRow) -> (i64, i64, i64, i64) {
        let (cx, cy) = self.frame.xy(t.lat, t.lon);
        let half = t.width_m / 2.0;
        let px = |x: f64| ((x - self.x0) / (self.x1 - self.x0) * f64::from(self.w)).round() as i64;
        let py = |y: f64| ((self.y1 - y) / (self.y1 - self.y0) * f64::from(self.h)).round() as i64;
        (px(cx - half), py(cy + half), px(cx + half), py(cy - half))
    }
}

/// The epoch shown: `wanted` when given, else the gallery's newest.
pub fn epoch(store: &Store, wanted: Option<&str>) -> Result<Option<String>> {
    if let Some(e) = wanted {
        return Ok(Some(e.to_string()));
    }
    Ok(store.epochs()?.into_iter().map(|e| e.epoch).max())
}

/// The background of `view` from `epoch`'s tiles of its finest scale, washed out so the
/// markers stand out; `None` when no tile falls in the view.
pub fn render(store: &Store, epoch: &str, view: &View) -> Result<Option<RgbImage>> {
    let mut tiles = Vec::new();
    store.for_each_tile(
        &TileFilter {
            epoch: Some(epoch.to_string()),
            scale: None,
        },
        |t| {
            tiles.push(t);
            Ok(())
        },
    )?;
    let Some(finest) = tiles.iter().map(|t| t.scale).min_by(f64::total_cmp) else {
        return Ok(None);
    };
    tiles.retain(|t| (t.scale - finest).abs() < 1e-9);
    let mut img = RgbImage::from_pixel(view.w, view.h, Rgb([255, 255, 255]));
    let mut covered = vec![false; (view.w * view.h) as usize];
    let mut decoded = 0;
    for t in &tiles {
        let r = view.rect(t);
        let Some(clip) = clip(r, view) else { continue };
        if decoded >= MAX_DECODED || middle_covered(r, view, &covered) {
            continue;
        }
        let (bytes, _) = store.tile_image(t.id)?;
        let Ok(tile) = image::load_from_memory(&bytes) else {
            continue;
        };
        decoded += 1;
        paste(&mut img, &mut covered, &tile.to_rgb8(), r, clip, view.w);
    }
    if decoded == 0 {
        return Ok(None);
    }
    for p in img.pixels_mut() {
        p.0 = p.0.map(|v| (f32::from(v) * 0.6 + 255.0 * 0.4) as u8);
    }
    Ok(Some(img))
}

/// The part of `r` inside the view, as pixel ranges; `None` when it is outside.
fn clip(r: (i64, i64, i64, i64), v: &View) -> Option<(u32, u32, u32, u32)> {
    let (l, t) = (r.0.max(0), r.1.max(0));
    let (rr, b) = (r.2.min(i64::from(v.w)), r.3.min(i64::from(v.h)));
    (l < rr && t < b).then_some((l as u32, t as u32, rr as u32, b as u32))
}

/// Whether the middle half of `r` (what is inside the view) is covered already.
fn middle_covered(r: (i64, i64, i64, i64), v: &View, covered: &[bool]) -> bool {
    let (qw, qh) = ((r.2 - r.0) / 4, (r.3 - r.1) / 4);
    let Some((l, t, rr, b)) = clip((r.0 + qw, r.1 + qh, r.2 - qw, r.3 - qh), v) else {
        return true;
    };
    (t..b).all(|y| (l..rr).all(|x| covered[(y * v.w + x) as usize]))
}

/// Pastes `tile`, stretched over `r`, into the pixels of `clip`; pure white or black
/// pixels (no-data fill) are left out.
fn paste(
    img: &mut RgbImage,
    covered: &mut [bool],
    tile: &RgbImage,
    r: (i64, i64, i64, i64),
    clip: (u32, u32, u32, u32),
    w: u32,
) {
    let (tw, th) = (tile.width() as f64, tile.height() as f64);
    let (rw, rh) = ((r.2 - r.0).max(1) as f64, (r.3 - r.1).max(1) as f64);
    for y in clip.1..clip.3 {
        let ty = ((f64::from(y) - r.1 as f64 + 0.5) / rh * th) as u32;
        for x in clip.0..clip.2 {
            let tx = ((f64::from(x) - r.0 as f64 + 0.5) / rw * tw) as u32;
            let p = *tile.get_pixel(tx.min(tile.width() - 1), ty.min(tile.height() - 1));
            if p.0 == [255, 255, 255] || p.0 == [0, 0, 0] {
                continue;
            }
            img.put_pixel(x, y, p);
            covered[(y * w + x) as usize] = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view() -> View {
        View {
            w: 100,
            h: 50,
            x0: -50.0,
            x1: 50.0,
            y0: -25.0,
            y1: 25.0,
            frame: Frame::at(40.0, -100.0),
        }
    }

    #[test]
    fn tiles_land_at_their_footprints_and_covered_middles_are_skipped() {
        let v = view();
        let t = TileRow {
            id: 1,
            epoch: "e".into(),
            scale: 1.0,
            lat: 40.0,
            lon: -100.0,
            width_m: 20.0,
            px: 256,
            z: 20,
            x: 0,
            y: 0,
            row: 0,
            col: 0,
            mosaic: String::new(),
            format: "jpeg".into(),
            nodata: 0.0,
        };
        // 1 m per pixel, centred: 20 m wide from x 40..60, y 15..35.
        assert_eq!(v.rect(&t), (40, 15, 60, 35));
        let mut img = RgbImage::new(100, 50);
        let mut covered = vec![false; 5000];
        assert!(!middle_covered(v.rect(&t), &v, &covered));
        let tile = RgbImage::from_pixel(8, 8, Rgb([10, 200, 30]));
        paste(
            &mut img,
            &mut covered,
            &tile,
            v.rect(&t),
            (40, 15, 60, 35),
            100,
        );
        assert_eq!(img.get_pixel(50, 25).0, [10, 200, 30]);
        assert_eq!(img.get_pixel(39, 25).0, [0, 0, 0]);
        assert!(middle_covered(v.rect(&t), &v, &covered));
        // Far outside the view: nothing to paste.
        assert_eq!(clip((200, 0, 300, 10), &v), None);
    }
}
