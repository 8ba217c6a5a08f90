//! Web Mercator (EPSG:3857) and ground geometry.
//!
//! Web Mercator is a spherical projection with R = 6378137 m:
//! `x = R * lon_rad`, `y = R * ln(tan(pi/4 + lat_rad/2))`.
//! A zoom level `z` has `256 * 2^z` pixels around the equator, so one pixel is
//! `2*pi*R / 256 / 2^z = 156543.03392804097 / 2^z` Mercator metres, and covers
//! `156543.03392804097 * cos(lat) / 2^z` true ground metres at latitude `lat`.
//!
//! True ground distances (grid spacing, tile widths, errors) use the WGS84 ellipsoid
//! through GeographicLib's geodesics (`geo::Geodesic`).

use geo::{Destination, Distance, Geodesic, Point};

/// WGS84 / Web Mercator sphere radius in metres.
pub const EARTH_RADIUS_M: f64 = 6378137.0;
/// Mercator metres per pixel at zoom 0 (`2*pi*R/256`).
pub const RES_Z0: f64 = 156543.033_928_040_97;
/// Largest latitude Web Mercator represents (the square world).
pub const MAX_LAT: f64 = 85.051_128_779_806_59;
/// Highest zoom level skyfix accepts.
pub const MAX_ZOOM: u8 = 24;

const WGS84_A: f64 = 6378137.0;
const WGS84_F: f64 = 1.0 / 298.257223563;

/// Mercator metres per pixel at `zoom` (independent of latitude).
pub fn mercator_res(zoom: u8) -> f64 {
    RES_Z0 / f64::from(1u32 << zoom)
}

/// True ground metres per pixel at `lat` and `zoom`: `156543.03392804097*cos(lat)/2^zoom`.
pub fn ground_res(lat: f64, zoom: u8) -> f64 {
    mercator_res(zoom) * lat.to_radians().cos()
}

/// Whether the plane vector `(dx, dy)` is at most `r` long: `dx.hypot(dy) <= r`, decided
/// by the squared sum where it lies farther from `r^2` than its rounding can reach (a few
/// units in the last place; `r^2` a normal number, so an underflowing sum is still exact
/// enough), by `hypot` itself in the narrow band around `r` and for every other input
/// (negative or no-number `r`, overflowing sums). The same answer as `hypot` always,
/// without its cost in the loops that test every match against a fit.
pub fn within(dx: f64, dy: f64, r: f64) -> bool {
    let (d2, r2) = (dx * dx + dy * dy, r * r);
    if r > 0.0 && r2.is_normal() && (d2 - r2).abs() > 1e-9 * r2 {
        d2 < r2
    } else {
        dx.hypot(dy) <= r
    }
}

/// (lat, lon) in degrees -> Web Mercator (x, y) in metres.
pub fn to_mercator(lat: f64, lon: f64) -> (f64, f64) {
    let x = EARTH_RADIUS_M * lon.to_radians();
    let y = EARTH_RADIUS_M
        * (std::f64::consts::FRAC_PI_4 + lat.to_radians() / 2.0)
            .tan()
            .ln();
    (x, y)
}

/// Web Mercator (x, y) in metres -> (lat, lon) in degrees.
pub fn from_mercator(x: f64, y: f64) -> (f64, f64) {
    let lon = (x / EARTH_RADIUS_M).to_degrees();
    let lat = (2.0 * (y / EARTH_RADIUS_M).exp().atan() - std::f64::consts::FRAC_PI_2).to_degrees();
    (lat, lon)
}

/// XYZ ("slippy map", Google) tile index holding (lat, lon) at `zoom`; y counts from the north.
pub fn tile_xyz(lat: f64, lon: f64, zoom: u8) -> (u32, u32) {
    let n = f64::from(1u32 << zoom);
    let (mx, my) = to_mercator(lat, lon);
    let half = std::f64::consts::PI * EARTH_RADIUS_M;
    let fx = (mx + half) / (2.0 * half) * n;
    let fy = (half - my) / (2.0 * half) * n;
    let clamp = |v: f64| (v.floor().max(0.0) as u32).min((1u32 << zoom) - 1);
    (clamp(fx), clamp(fy))
}

/// Web Mercator bounds (min_x, min_y, max_x, max_y) of XYZ tile (z, x, y).
pub fn tile_bounds(z: u8, x: u32, y: u32) -> [f64; 4] {
    let half = std::f64::consts::PI * EARTH_RADIUS_M;
    let size = 2.0 * half / f64::from(1u32 << z);
    let min_x = -half + f64::from(x) * size;
    let max_y = half - f64::from(y) * size;
    [min_x, max_y - size, min_x + size, max_y]
}

/// Geodesic distance in metres between two (lat, lon) points on WGS84.
pub fn distance_m(lat1: f64, lon1: f64, lat2: f64, lon2: f64) -> f64 {
    Geodesic.distance(Point::new(lon1, lat1), Point::new(lon2, lat2))
}

/// The point `dist_m` metres from (lat, lon) along `bearing_deg` (clockwise from north).
pub fn destination(lat: f64, lon: f64, bearing_deg: f64, dist_m: f64) -> (f64, f64) {
    let p = Geodesic.destination(Point::new(lon, lat), bearing_deg, dist_m);
    (p.y(), p.x())
}

/// A heading in degrees clockwise from north, wrapped into 0..360: -720 is 0 (not -0), and a
/// tiny negative angle that would round to 360 is 0.
pub fn wrap_deg(h: f64) -> f64 {
    let w = h.rem_euclid(360.0) + 0.0;
    if w >= 360.0 {
        0.0
    } else {
        w
    }
}

/// Length in metres of one degree of longitude along the parallel at `lat` (WGS84):
/// `pi/180 * a*cos(lat) / sqrt(1 - e^2 sin^2(lat))`.
pub fn metres_per_deg_lon(lat: f64) -> f64 {
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let phi = lat.to_radians();
    std::f64::consts::PI / 180.0 * WGS84_A * phi.cos() / (1.0 - e2 * phi.sin().powi(2)).sqrt()
}

/// Length in metres of one degree of latitude at `lat` (WGS84 meridian radius of curvature):
/// `pi/180 * a(1-e^2) / (1 - e^2 sin^2(lat))^1.5`.
pub fn metres_per_deg_lat(lat: f64) -> f64 {
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let phi = lat.to_radians();
    std::f64::consts::PI / 180.0 * WGS84_A * (1.0 - e2) / (1.0 - e2 * phi.sin().powi(2)).powf(1.5)
}

/// A position, degrees (WGS 84).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LatLon {
    pub lat: f64,
    pub lon: f64,
}

/// A (lat, lon) bounding box in degrees.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BBox {
    pub min_lat: f64,
    pub min_lon: f64,
    pub max_lat: f64,
    pub max_lon: f64,
}

/// Relative slack added to a radius's bounding box, so that rounding never drops a point
/// exactly on the circle (callers filter by the exact distance afterwards).
const RADIUS_BOX_SLACK: f64 = 1.001;

/// The (lat, lon) box holding every point within `radius_m` ground metres of (lat, lon):
/// `radius / m_per_deg` in each axis (longitude clamped below the poles), with slack.
pub fn radius_bbox(lat: f64, lon: f64, radius_m: f64) -> BBox {
    let dlat = radius_m / metres_per_deg_lat(lat) * RADIUS_BOX_SLACK + 1e-9;
    let dlon = (radius_m / metres_per_deg_lon(lat.clamp(-89.9, 89.9)) * RADIUS_BOX_SLACK)
        .min(360.0)
        + 1e-9;
    BBox {
        min_lat: lat - dlat,
        max_lat: lat + dlat,
        min_lon: lon - dlon,
        max_lon: lon + dlon,
    }
}

impl BBox {
    /// Parses `W,S,E,N` in degrees (the order of GDAL's `-te` and of GeoJSON bboxes):
    /// four finite numbers with -180 <= W < E <= 180 and -90 <= S < N <= 90.
    pub fn parse_wsen(spec: &str) -> crate::Result<BBox> {
        let bad = |why: &str| crate::Error::invalid("bbox", spec, why);
        let v: Vec<f64> = spec
            .split(',')
            .map(|p| p.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| bad("expected W,S,E,N in degrees"))?;
        let [w, s, e, n] = v[..] else {
            return Err(bad("expected W,S,E,N in degrees"));
        };
        if !(w < e && s < n && w >= -180.0 && e <= 180.0 && s >= -90.0 && n <= 90.0) {
            return Err(bad("needs -180 <= W < E <= 180 and -90 <= S < N <= 90"));
        }
        Ok(BBox {
            min_lon: w,
            min_lat: s,
            max_lon: e,
            max_lat: n,
        })
    }

    /// `[W, S, E, N]`.
    pub fn wsen(&self) -> [f64; 4] {
        [self.min_lon, self.min_lat, self.max_lon, self.max_lat]
    }

    pub fn union(&self, o: &BBox) -> BBox {
        BBox {
            min_lat: self.min_lat.min(o.min_lat),
            min_lon: self.min_lon.min(o.min_lon),
            max_lat: self.max_lat.max(o.max_lat),
            max_lon: self.max_lon.max(o.max_lon),
        }
    }

    /// The box both boxes hold, or None when they do not meet.
    pub fn intersection(&self, o: &BBox) -> Option<BBox> {
        let b = BBox {
            min_lat: self.min_lat.max(o.min_lat),
            min_lon: self.min_lon.max(o.min_lon),
            max_lat: self.max_lat.min(o.max_lat),
            max_lon: self.max_lon.min(o.max_lon),
        };
        (b.min_lat <= b.max_lat && b.min_lon <= b.max_lon).then_some(b)
    }

    pub fn contains(&self, lat: f64, lon: f64) -> bool {
        lat >= self.min_lat && lat <= self.max_lat && lon >= self.min_lon && lon <= self.max_lon
    }

    pub fn intersects(&self, o: &BBox) -> bool {
        self.min_lat <= o.max_lat
            && o.min_lat <= self.max_lat
            && self.min_lon <= o.max_lon
            && o.min_lon <= self.max_lon
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};

    fn osr(from: u32, to: u32) -> CoordTransform {
        let mut a = SpatialRef::from_epsg(from).unwrap();
        let mut b = SpatialRef::from_epsg(to).unwrap();
        a.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        b.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        CoordTransform::new(&a, &b).unwrap()
    }

    const PLACES: [(f64, f64); 5] = [
        (46.7657, -92.1137),  // Duluth
        (47.0, -99.0),        // North Dakota
        (39.6, -104.9),       // Colorado
        (-33.8688, 151.2093), // Sydney
        (0.0, 0.0),
    ];

    /// `within` gives `hypot`'s answer: random vectors, vectors on and one unit in the last
    /// place either side of the radius, tiny, huge, negative, infinite and no-number values.
    #[test]
    fn headings_wrap_without_negative_zero() {
        for (h, w) in [
            (-720.0, 0.0),
            (-90.0, 270.0),
            (360.0, 0.0),
            (725.5, 5.5),
            (-1e-17, 0.0),
        ] {
            let got = wrap_deg(h);
            assert!(got == w && got.is_sign_positive(), "{h}: {got}");
        }
    }

    #[test]
    fn within_is_hypots_answer() {
        let mut r = crate::testutil::XorShift(0x9e37_79b9_7f4a_7c15);
        let mut next = || r.unit();
        let mut cases = vec![
            (0.0, 0.0, 0.0),
            (1.0, 0.0, -1.0),
            (f64::NAN, 0.0, 1.0),
            (0.0, 0.0, f64::NAN),
            (f64::INFINITY, 0.0, 1e300),
            (1e200, 1e200, 1e200),
            (1e-170, 0.0, 1e-160),
            (1e-200, 1e-200, 1e-201),
            (1e-160, 0.0, 1e-160),
        ];
        for _ in 0..20_000 {
            let (a, r) = (next() * std::f64::consts::TAU, next() * 500.0 + 1e-3);
            let (x, y) = (r * a.cos(), r * a.sin());
            let h = x.hypot(y);
            for d in [h, h.next_up(), h.next_down(), r, r.next_up(), r.next_down()] {
                cases.push((x, y, d));
            }
            let scale = next() * 3.0;
            cases.push((x * scale, -y * scale, r));
        }
        for (dx, dy, r) in cases {
            assert_eq!(
                within(dx, dy, r),
                dx.hypot(dy) <= r,
                "({dx:e}, {dy:e}) against {r:e}"
            );
        }
    }

    /// Our closed-form Web Mercator against GDAL/PROJ's EPSG:4326 -> EPSG:3857.
    #[test]
    fn mercator_matches_gdal() {
        let t = osr(4326, 3857);
        let inv = osr(3857, 4326);
        for (lat, lon) in PLACES {
            let (mut x, mut y) = ([lon], [lat]);
            t.transform_coords(&mut x, &mut y, &mut []).unwrap();
            let (ox, oy) = to_mercator(lat, lon);
            assert!((ox - x[0]).abs() < 1e-6, "{lat},{lon}: x {ox} vs {}", x[0]);
            assert!((oy - y[0]).abs() < 1e-6, "{lat},{lon}: y {oy} vs {}", y[0]);
            let (mut lo, mut la) = ([ox + 1234.5], [oy - 987.25]);
            inv.transform_coords(&mut lo, &mut la, &mut []).unwrap();
            let (blat, blon) = from_mercator(ox + 1234.5, oy - 987.25);
            assert!((blat - la[0]).abs() < 1e-11 && (blon - lo[0]).abs() < 1e-11);
        }
    }

    /// Tile indices from GDAL's Mercator coordinates and the tile size 2*pi*R/2^z.
    #[test]
    fn tile_index_matches_gdal() {
        let t = osr(4326, 3857);
        for (lat, lon) in PLACES {
            let (mut x, mut y) = ([lon], [lat]);
            t.transform_coords(&mut x, &mut y, &mut []).unwrap();
            for z in [0u8, 1, 10, 15, 20, 24] {
                let world = 2.0 * 20037508.342789244;
                let size = world / 2f64.powi(z as i32);
                let ex = ((x[0] + world / 2.0) / size).floor() as u32;
                let ey = ((world / 2.0 - y[0]) / size).floor() as u32;
                let ex = ex.min((1 << z) - 1);
                let ey = ey.min((1 << z) - 1);
                assert_eq!(tile_xyz(lat, lon, z), (ex, ey), "{lat},{lon} z{z}");
                let b = tile_bounds(z, ex, ey);
                assert!(b[0] <= x[0] + 1e-6 && x[0] <= b[2] + 1e-6);
                assert!(b[1] <= y[0] + 1e-6 && y[0] <= b[3] + 1e-6);
            }
        }
        // Berlin (52.52 N, 13.405 E) at z=13, from the OSM wiki formula computed by hand.
        assert_eq!(tile_xyz(52.52, 13.405, 13), (4401, 2686));
    }

    /// Ground resolution: the geodesic length of one Mercator pixel, measured with GDAL's
    /// inverse projection and GeographicLib, agrees with the cos(lat) formula (the sphere
    /// formula differs from the ellipsoid by well under 0.5%).
    #[test]
    fn ground_resolution_matches_geodesic() {
        let inv = osr(3857, 4326);
        for (lat, lon) in PLACES {
            let (mx, my) = to_mercator(lat, lon);
            let z = 20u8;
            let n = 1000.0; // measure over 1000 px to avoid rounding
            let step = 20037508.342789244 * 2.0 / 256.0 / 2f64.powi(z as i32);
            let (mut xs, mut ys) = ([mx, mx + n * step], [my, my]);
            inv.transform_coords(&mut xs, &mut ys, &mut []).unwrap();
            let d = distance_m(ys[0], xs[0], ys[1], xs[1]) / n;
            let r = ground_res(lat, z);
            assert!(
                (d - r).abs() / r < 0.005,
                "{lat}: geodesic {d} vs formula {r}"
            );
        }
        assert!((ground_res(0.0, 20) - 0.149291).abs() < 1e-5);
    }

    #[test]
    fn degree_lengths_match_geodesic() {
        for (lat, _) in PLACES {
            let lat = lat.clamp(-80.0, 80.0);
            let dlon = distance_m(lat, 10.0, lat, 10.001) / 0.001;
            assert!((dlon - metres_per_deg_lon(lat)).abs() / dlon < 1e-6);
            let dlat = distance_m(lat - 0.0005, 10.0, lat + 0.0005, 10.0) / 0.001;
            assert!((dlat - metres_per_deg_lat(lat)).abs() / dlat < 1e-6);
        }
        let (la, lo) = destination(46.0, -92.0, 0.0, 20.0);
        assert!((distance_m(46.0, -92.0, la, lo) - 20.0).abs() < 1e-6 && lo == -92.0);
    }
}
