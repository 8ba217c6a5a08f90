//! The area an export covers: a bounding box, or a flight route buffered by true metres.
//!
//! Routes are read with OGR (GeoJSON, KML, and any vector format GDAL opens): every
//! LineString, MultiLineString, Polygon or MultiPolygon (points too) of every layer. They are
//! buffered in an azimuthal equidistant projection centred on the route (distances from the
//! centre are true, so the buffer is in ground metres across a flight's extent) by GEOS
//! through OGR, then brought back to WGS84 longitude/latitude.

use std::path::Path;

use ::geo::{Contains, Intersects};
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::vector::{Geometry, LayerAccess};

use crate::error::{Error, Result};
use crate::geo::BBox;

/// A WGS84 polygon (or multipolygon), longitude = x.
#[derive(Debug, Clone)]
pub struct Area {
    pub shape: ::geo::Geometry<f64>,
    pub bbox: BBox,
}

fn wgs84() -> Result<SpatialRef> {
    let mut s = SpatialRef::from_epsg(4326)?;
    s.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    Ok(s)
}

impl Area {
    fn from_geometry(g: &Geometry) -> Result<Area> {
        let e = g.envelope();
        Ok(Area {
            shape: g.to_geo()?,
            bbox: BBox {
                min_lat: e.MinY,
                min_lon: e.MinX,
                max_lat: e.MaxY,
                max_lon: e.MaxX,
            },
        })
    }

    /// The box `W,S,E,N` in degrees (see [`BBox::parse_wsen`]).
    pub fn from_bbox(spec: &str) -> Result<Area> {
        let b = BBox::parse_wsen(spec)?;
        Area::from_geometry(&Geometry::bbox(b.min_lon, b.min_lat, b.max_lon, b.max_lat)?)
    }

    /// Every geometry of the vector file at `path`, buffered by `buffer_m` ground metres.
    pub fn from_route(path: &Path, buffer_m: f64) -> Result<Area> {
        if !(buffer_m.is_finite() && buffer_m >= 0.0) {
            return Err(Error::invalid("buffer-m", buffer_m, "must be >= 0"));
        }
        crate::mosaic::init_gdal();
        crate::input::check(path, crate::input::TEXT)?;
        let bad = |why: String| Error::input(path, why);
        let ds = gdal::Dataset::open_ex(
            path,
            gdal::DatasetOptions {
                open_flags: gdal::GdalOpenFlags::GDAL_OF_VECTOR,
                ..Default::default()
            },
        )
        .map_err(|e| bad(format!("cannot be read as a route (GeoJSON, KML...): {e}")))?;
        let to_wgs84 = wgs84()?;
        let mut parts: Vec<Geometry> = Vec::new();
        for mut layer in ds.layers() {
            let ct = match layer.spatial_ref() {
                Some(mut s) => {
                    s.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
                    Some(CoordTransform::new(&s, &to_wgs84)?)
                }
                None => None,
            };
            for f in layer.features() {
                let Some(g) = f.geometry() else { continue };
                if g.is_empty() {
                    continue;
                }
                let mut g = match &ct {
                    Some(ct) => g.transform(ct)?,
                    None => g.clone(),
                };
                g.flatten_to_2d();
                parts.push(g);
            }
        }
        if parts.is_empty() {
            return Err(bad(
                "has no line, polygon or point: the route is empty".into()
            ));
        }
        let mut all = Geometry::empty(gdal_sys::OGRwkbGeometryType::wkbGeometryCollection)?;
        for g in parts {
            all.add_geometry(g)?;
        }
        // An azimuthal equidistant plane centred on the route.
        let e = all.envelope();
        let (lat0, lon0) = ((e.MinY + e.MaxY) / 2.0, (e.MinX + e.MaxX) / 2.0);
        let mut local = SpatialRef::from_proj4(&format!(
            "+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m +no_defs"
        ))?;
        local.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let there = CoordTransform::new(&to_wgs84, &local)?;
        let back = CoordTransform::new(&local, &to_wgs84)?;
        let buffered = all.transform(&there)?.buffer(buffer_m, 16)?;
        if buffered.is_empty() || buffered.area() <= 0.0 {
            return Err(Error::invalid(
                "buffer-m",
                buffer_m,
                format!("gives {} no area: use a buffer > 0", path.display()),
            ));
        }
        Area::from_geometry(&buffered.transform(&back)?)
    }

    /// The union of `boxes` (degrees; at least one).
    pub fn from_boxes(boxes: &[BBox]) -> Area {
        let polys: Vec<::geo::Polygon<f64>> = boxes
            .iter()
            .map(|b| {
                ::geo::Rect::new(
                    ::geo::coord! { x: b.min_lon, y: b.min_lat },
                    ::geo::coord! { x: b.max_lon, y: b.max_lat },
                )
                .to_polygon()
            })
            .collect();
        let bbox = boxes[1..].iter().fold(boxes[0], |a, b| a.union(b));
        Area {
            shape: ::geo::Geometry::MultiPolygon(::geo::MultiPolygon(polys)),
            bbox,
        }
    }

    /// Whether the box (degrees) touches the area.
    pub fn intersects(&self, b: &BBox) -> bool {
        if !self.bbox.intersects(b) {
            return false;
        }
        let r = ::geo::Rect::new(
            ::geo::coord! { x: b.min_lon, y: b.min_lat },
            ::geo::coord! { x: b.max_lon, y: b.max_lat },
        );
        self.shape.intersects(&r)
    }

    /// Whether the point lies inside the area.
    pub fn contains(&self, lat: f64, lon: f64) -> bool {
        self.bbox.contains(lat, lon) && self.shape.contains(&::geo::point! { x: lon, y: lat })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bbox_parses_and_checks() {
        let a = Area::from_bbox("-92.1,46.8,-92.0,46.9").unwrap();
        assert!(a.contains(46.85, -92.05));
        assert!(!a.contains(46.95, -92.05));
        for bad in ["1,2,3", "-92,46.9,-92.1,46.8", "a,b,c,d", "-200,0,0,1"] {
            assert!(Area::from_bbox(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn route_buffer_is_in_true_metres() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.geojson");
        // 1 km east along 46.8 N.
        let (lat, lon0) = (46.8, -92.1);
        let lon1 = lon0 + 1000.0 / crate::geo::metres_per_deg_lon(lat);
        std::fs::write(
            &p,
            format!(
                r#"{{"type":"FeatureCollection","features":[{{"type":"Feature","properties":{{}},
                "geometry":{{"type":"LineString","coordinates":[[{lon0},{lat}],[{lon1},{lat}]]}}}}]}}"#
            ),
        )
        .unwrap();
        let a = Area::from_route(&p, 300.0).unwrap();
        let north = (a.bbox.max_lat - lat) * crate::geo::metres_per_deg_lat(lat);
        let west = (lon0 - a.bbox.min_lon) * crate::geo::metres_per_deg_lon(lat);
        assert!((north - 300.0).abs() < 3.0, "{north}");
        assert!((west - 300.0).abs() < 3.0, "{west}");
        let mid = (lon0 + lon1) / 2.0;
        let d = |m: f64| m / crate::geo::metres_per_deg_lat(lat);
        assert!(a.contains(lat + d(290.0), mid));
        assert!(!a.contains(lat + d(310.0), mid));
        std::fs::write(&p, r#"{"type":"FeatureCollection","features":[]}"#).unwrap();
        let e = Area::from_route(&p, 300.0).unwrap_err().to_string();
        assert!(e.contains("route is empty"), "{e}");
    }
}
