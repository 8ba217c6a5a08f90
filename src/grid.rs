//! Where tiles go: a grid of centres with a fixed spacing in true ground metres.
//!
//! Row `r` lies `r * spacing` metres north (south when negative) of the gallery's origin along
//! its meridian (a WGS84 geodesic); along each row, centres are `spacing` metres apart on the
//! parallel: `lon = lon0 + col * spacing / m_per_deg_lon(lat)`. The origin is fixed when the
//! gallery is created, so every epoch and every later build shares the same centres.

use crate::geo::{self, BBox};

/// Most grid cells one build cuts per epoch (per scale): a spacing that puts more into the
/// mosaics' extent is refused before anything is enumerated.
pub const MAX_CELLS: u64 = 10_000_000;

/// The grid of a gallery.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub origin_lat: f64,
    pub origin_lon: f64,
    pub spacing_m: f64,
}

/// One grid centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    pub row: i64,
    pub col: i64,
    pub lat: f64,
    pub lon: f64,
}

impl Grid {
    /// Latitude of row `row`.
    pub fn row_lat(&self, row: i64) -> f64 {
        let bearing = if row >= 0 { 0.0 } else { 180.0 };
        geo::destination(
            self.origin_lat,
            self.origin_lon,
            bearing,
            row.unsigned_abs() as f64 * self.spacing_m,
        )
        .0
    }

    /// The (fractional) row at latitude `lat`: the geodesic length along the origin's
    /// meridian in spacings, exact however far from the origin (a linear estimate drifts by
    /// rows hundreds of kilometres away).
    fn row_at(&self, lat: f64) -> f64 {
        let d = geo::distance_m(self.origin_lat, self.origin_lon, lat, self.origin_lon);
        d.copysign(lat - self.origin_lat) / self.spacing_m
    }

    /// Centre of cell (row, col).
    pub fn centre(&self, row: i64, col: i64) -> (f64, f64) {
        let lat = self.row_lat(row);
        (lat, self.col_lon(lat, col))
    }

    fn col_lon(&self, lat: f64, col: i64) -> f64 {
        self.origin_lon + col as f64 * self.spacing_m / geo::metres_per_deg_lon(lat)
    }

    /// Every cell whose centre lies inside `bbox`, in row then column order.
    pub fn cells_in(&self, bbox: &BBox) -> Vec<Cell> {
        self.rows_in(*bbox).flatten().collect()
    }

    /// The cells inside `bbox` row by row (south to north, each west to east), made as they
    /// are asked for: memory holds one row, whatever the grid's size.
    pub fn rows_in(self, bbox: BBox) -> impl Iterator<Item = Vec<Cell>> {
        let r0 = self.row_at(bbox.min_lat).floor() as i64 - 1;
        let r1 = self.row_at(bbox.max_lat).ceil() as i64 + 1;
        (r0..=r1).filter_map(move |row| {
            let lat = self.row_lat(row);
            if lat < bbox.min_lat || lat > bbox.max_lat {
                return None;
            }
            let per_col = self.spacing_m / geo::metres_per_deg_lon(lat);
            let c0 = ((bbox.min_lon - self.origin_lon) / per_col).floor() as i64 - 1;
            let c1 = ((bbox.max_lon - self.origin_lon) / per_col).ceil() as i64 + 1;
            let cells: Vec<Cell> = (c0..=c1)
                .map(|col| Cell {
                    row,
                    col,
                    lat,
                    lon: self.col_lon(lat, col),
                })
                .filter(|c| bbox.contains(c.lat, c.lon))
                .collect();
            Some(cells)
        })
    }

    /// The cells inside `bbox` and `window`, row by row as [`Grid::rows_in`] makes them:
    /// the rows and columns outside the window are never made, so a small window of a large
    /// area costs its own cells only.
    pub fn rows_in_window(self, bbox: BBox, window: CellWindow) -> impl Iterator<Item = Vec<Cell>> {
        let inside = window.bbox(&self).and_then(|w| w.intersection(&bbox));
        inside
            .into_iter()
            .flat_map(move |b| self.rows_in(b))
            .map(move |row| {
                row.into_iter()
                    .filter(|c| window.contains(c))
                    .collect::<Vec<_>>()
            })
            .filter(|row| !row.is_empty())
    }

    /// How many cells lie inside `bbox` and `window`, counted row by row without making the
    /// cells (each row's column range is solved, then its two ends checked as
    /// [`Grid::rows_in`] checks every cell, so the count is the same).
    pub fn count_in_window(&self, bbox: &BBox, window: CellWindow) -> u64 {
        let Some(b) = window.bbox(self).and_then(|w| w.intersection(bbox)) else {
            return 0;
        };
        let r0 = (self.row_at(b.min_lat).floor() as i64 - 1).max(window.rows[0]);
        let r1 = (self.row_at(b.max_lat).ceil() as i64 + 1).min(window.rows[1] - 1);
        let mut n = 0u64;
        for row in r0..=r1 {
            let lat = self.row_lat(row);
            if lat < b.min_lat || lat > b.max_lat {
                continue;
            }
            let per_col = self.spacing_m / geo::metres_per_deg_lon(lat);
            let inside = |col: i64| b.contains(lat, self.col_lon(lat, col));
            let mut c0 = ((b.min_lon - self.origin_lon) / per_col).ceil() as i64;
            let mut c1 = ((b.max_lon - self.origin_lon) / per_col).floor() as i64;
            // Rounding may put either end one column off: settle both by the cell test.
            while inside(c0 - 1) {
                c0 -= 1;
            }
            while c0 <= c1 && !inside(c0) {
                c0 += 1;
            }
            while inside(c1 + 1) {
                c1 += 1;
            }
            while c1 >= c0 && !inside(c1) {
                c1 -= 1;
            }
            let (lo, hi) = (c0.max(window.cols[0]), c1.min(window.cols[1] - 1));
            n += (hi - lo + 1).max(0) as u64;
        }
        n
    }

    /// Bounds `[first row, last row, first column, last column]` of the cells of `bbox`,
    /// a row or column wider on each side (every cell inside lies within them).
    pub fn index_bounds(&self, bbox: &BBox) -> [i64; 4] {
        let r0 = self.row_at(bbox.min_lat).floor() as i64 - 1;
        let r1 = self.row_at(bbox.max_lat).ceil() as i64 + 1;
        let mut lats = vec![bbox.min_lat, bbox.max_lat];
        if bbox.min_lat < 0.0 && bbox.max_lat > 0.0 {
            lats.push(0.0);
        }
        let (mut c0, mut c1) = (f64::INFINITY, f64::NEG_INFINITY);
        for lat in lats {
            let per_col = self.spacing_m / geo::metres_per_deg_lon(lat.clamp(-89.9, 89.9));
            for lon in [bbox.min_lon, bbox.max_lon] {
                let c = (lon - self.origin_lon) / per_col;
                c0 = c0.min(c);
                c1 = c1.max(c);
            }
        }
        [r0, r1, c0.floor() as i64 - 1, c1.ceil() as i64 + 1]
    }

    /// An upper bound of the cells inside `bbox` from its size alone (nothing enumerated):
    /// rows across its latitude span times columns across its longitude span where a degree
    /// of longitude is longest (nearest the equator), plus the edges.
    pub fn estimate(&self, bbox: &BBox) -> f64 {
        let mid = (bbox.min_lat + bbox.max_lat) / 2.0;
        let rows = (bbox.max_lat - bbox.min_lat) * geo::metres_per_deg_lat(mid) / self.spacing_m;
        let widest = if bbox.min_lat > 0.0 {
            bbox.min_lat
        } else {
            bbox.max_lat.min(0.0)
        };
        let cols = (bbox.max_lon - bbox.min_lon) * geo::metres_per_deg_lon(widest) / self.spacing_m;
        (rows + 3.0) * (cols + 3.0)
    }
}

/// A block of grid cells: rows `rows[0]..rows[1]` and columns `cols[0]..cols[1]` (ends
/// excluded). Columns are ground metres along each row's parallel, so a window is a
/// rectangle of fixed metric size wherever it lies (a shard of a plan).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CellWindow {
    pub rows: [i64; 2],
    pub cols: [i64; 2],
}

impl CellWindow {
    pub fn contains(&self, c: &Cell) -> bool {
        (self.rows[0]..self.rows[1]).contains(&c.row)
            && (self.cols[0]..self.cols[1]).contains(&c.col)
    }

    /// The window grown by `m` cells on every side.
    pub fn grown(&self, m: i64) -> CellWindow {
        CellWindow {
            rows: [self.rows[0] - m, self.rows[1] + m],
            cols: [self.cols[0] - m, self.cols[1] + m],
        }
    }

    /// A box holding every cell centre of the window (None for an empty window): its first
    /// and last rows' latitudes, and the columns' longitudes on both, where a column lies
    /// farthest from the origin's meridian, with a little slack for rounding.
    pub fn bbox(&self, g: &Grid) -> Option<BBox> {
        if self.rows[0] >= self.rows[1] || self.cols[0] >= self.cols[1] {
            return None;
        }
        let lats = [g.row_lat(self.rows[0]), g.row_lat(self.rows[1] - 1)];
        let lons: Vec<f64> = lats
            .iter()
            .flat_map(|&lat| {
                [
                    g.col_lon(lat, self.cols[0]),
                    g.col_lon(lat, self.cols[1] - 1),
                ]
            })
            .collect();
        let slack = 1e-9;
        // Between its two ends a row's longitudes pass through the equator's, the least.
        let mut b = BBox {
            min_lat: lats[0] - slack,
            max_lat: lats[1] + slack,
            min_lon: lons.iter().copied().fold(f64::INFINITY, f64::min) - slack,
            max_lon: lons.iter().copied().fold(f64::NEG_INFINITY, f64::max) + slack,
        };
        if lats[0] < 0.0 && lats[1] > 0.0 {
            for col in [self.cols[0], self.cols[1] - 1] {
                let lon = g.col_lon(0.0, col);
                b.min_lon = b.min_lon.min(lon - slack);
                b.max_lon = b.max_lon.max(lon + slack);
            }
        }
        Some(b)
    }
}

/// The ground square of a tile of `scale` centred at (lat, lon): it covers
/// `tile_px * scale` pixels of the zoom's resolution, north-up.
#[derive(Debug, Clone, Copy)]
pub struct Footprint {
    /// Web Mercator bounds [min_x, min_y, max_x, max_y].
    pub merc: [f64; 4],
    /// True ground width in metres (`tile_px * scale * ground_res(lat, zoom)`).
    pub width_m: f64,
    /// WGS84 bounds.
    pub bbox: BBox,
}

/// Footprint of a tile centred at (lat, lon).
pub fn footprint(lat: f64, lon: f64, zoom: u8, tile_px: u32, scale: f64) -> Footprint {
    let side_px = f64::from(tile_px) * scale;
    let half = side_px * geo::mercator_res(zoom) / 2.0;
    let (x, y) = geo::to_mercator(lat, lon);
    let merc = [x - half, y - half, x + half, y + half];
    let (min_lat, min_lon) = geo::from_mercator(merc[0], merc[1]);
    let (max_lat, max_lon) = geo::from_mercator(merc[2], merc[3]);
    Footprint {
        merc,
        width_m: side_px * geo::ground_res(lat, zoom),
        bbox: BBox {
            min_lat,
            min_lon,
            max_lat,
            max_lon,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_are_spacing_apart() {
        let g = Grid {
            origin_lat: 46.76,
            origin_lon: -92.12,
            spacing_m: 20.0,
        };
        for (r, c) in [(0, 0), (5, -3), (-7, 11), (300, 40)] {
            let (la, lo) = g.centre(r, c);
            let (la2, lo2) = g.centre(r, c + 1);
            let (la3, lo3) = g.centre(r + 1, c);
            assert!((geo::distance_m(la, lo, la2, lo2) - 20.0).abs() < 1e-3);
            // Rows are on one meridian only at col 0; elsewhere the north step is still 20 m.
            assert!((geo::distance_m(la, lo, la3, lo).abs() - 20.0).abs() < 1e-6);
            assert!((la3 - la) > 0.0 && (lo3 - lo).abs() < 1e-6 * 20.0);
        }
    }

    #[test]
    fn cells_cover_bbox_exactly() {
        let g = Grid {
            origin_lat: 46.0,
            origin_lon: -92.0,
            spacing_m: 25.0,
        };
        let bbox = BBox {
            min_lat: 46.001,
            min_lon: -91.999,
            max_lat: 46.004,
            max_lon: -91.995,
        };
        let cells = g.cells_in(&bbox);
        assert!(!cells.is_empty());
        for c in &cells {
            assert!(bbox.contains(c.lat, c.lon));
            assert_eq!(g.centre(c.row, c.col), (c.lat, c.lon));
        }
        // Each neighbour just outside the list is outside the bbox.
        let set: std::collections::HashSet<_> = cells.iter().map(|c| (c.row, c.col)).collect();
        for c in &cells {
            for (dr, dc) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let k = (c.row + dr, c.col + dc);
                if !set.contains(&k) {
                    let (la, lo) = g.centre(k.0, k.1);
                    assert!(!bbox.contains(la, lo), "{k:?} inside but missing");
                }
            }
        }
        // 0.003 deg lat ~ 333 m -> 13 or 14 rows; 0.004 deg lon ~ 309 m -> 12 or 13 columns.
        let rows: std::collections::HashSet<_> = cells.iter().map(|c| c.row).collect();
        assert!((13..=14).contains(&rows.len()), "{}", rows.len());
    }

    /// A box ten degrees of latitude from the origin gets its cells too (a later epoch far
    /// from the first one's origin).
    #[test]
    fn cells_far_from_the_origin_are_found() {
        let g = Grid {
            origin_lat: 47.0,
            origin_lon: -99.2,
            spacing_m: 100.0,
        };
        let bbox = BBox {
            min_lat: 37.0612,
            min_lon: -94.5094,
            max_lat: 37.0658,
            max_lon: -94.5037,
        };
        let cells = g.cells_in(&bbox);
        // 510 m x 505 m at a 100 m spacing: 5 or 6 rows and columns.
        assert!((25..=36).contains(&cells.len()), "{}", cells.len());
        for c in &cells {
            assert!(bbox.contains(c.lat, c.lon));
        }
        let rows: std::collections::HashSet<i64> = cells.iter().map(|c| c.row).collect();
        for r in [
            rows.iter().min().unwrap() - 1,
            rows.iter().max().unwrap() + 1,
        ] {
            let lat = g.row_lat(r);
            assert!(lat < bbox.min_lat || lat > bbox.max_lat, "row {r} missed");
        }
    }

    #[test]
    fn footprint_width_is_ground_metres() {
        let f = footprint(46.7657, -92.1137, 20, 768, 1.0);
        let expect = 768.0 * 156543.03392804097 * 46.7657f64.to_radians().cos() / 2f64.powi(20);
        assert!((f.width_m - expect).abs() < 1e-9);
        // The geodesic width across the middle agrees to well under 1%.
        let mid = (f.bbox.min_lat + f.bbox.max_lat) / 2.0;
        let d = geo::distance_m(mid, f.bbox.min_lon, mid, f.bbox.max_lon);
        assert!(
            (d - f.width_m).abs() / f.width_m < 0.005,
            "{d} vs {}",
            f.width_m
        );
    }
}
