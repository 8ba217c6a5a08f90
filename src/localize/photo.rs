//! What a UAV photo carries about itself: EXIF (orientation, GPS, capture time, focal
//! length) and DJI's XMP (`drone-dji:RelativeAltitude`, `GimbalYawDegree`, ...).

use std::path::Path;

use exif::{In, Tag, Value};
use serde::Serialize;

/// Metadata of one photo. Every field is optional: photos carry what their camera wrote.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PhotoMeta {
    /// EXIF GPS position (a prior only, never the answer).
    pub gps: Option<(f64, f64)>,
    /// Height above the take-off point, metres (DJI XMP `RelativeAltitude`).
    pub relative_altitude_m: Option<f64>,
    /// Compass direction of the photo's top edge, degrees clockwise from north
    /// (DJI XMP `GimbalYawDegree`, else `FlightYawDegree`).
    pub yaw_deg: Option<f64>,
    /// Gimbal pitch, degrees (-90 = nadir).
    pub pitch_deg: Option<f64>,
    /// 35 mm equivalent focal length, mm.
    pub focal_35mm: Option<f64>,
    /// EXIF orientation tag (1..=8), 1 when absent.
    pub orientation: u32,
    /// Capture time, seconds since 1970 (local camera clock; only differences matter).
    pub time_s: Option<f64>,
    /// Values the photo carries that cannot be true (EXIF latitude 999, a NaN yaw): each was
    /// left out, and says so here.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

fn rational(v: &Value, i: usize) -> Option<f64> {
    match v {
        Value::Rational(r) => r.get(i).map(|r| r.to_f64()),
        Value::SRational(r) => r.get(i).map(|r| r.to_f64()),
        _ => None,
    }
}

fn dms(exif: &exif::Exif, tag: Tag, reftag: Tag, neg: &str) -> Option<f64> {
    let f = exif.get_field(tag, In::PRIMARY)?;
    let v =
        rational(&f.value, 0)? + rational(&f.value, 1)? / 60.0 + rational(&f.value, 2)? / 3600.0;
    let r = exif
        .get_field(reftag, In::PRIMARY)?
        .display_value()
        .to_string();
    Some(if r.contains(neg) { -v } else { v })
}

/// Days from 1970-01-01 to a civil date (proleptic Gregorian).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146097 + doe - 719468
}

/// Parses EXIF `YYYY:MM:DD HH:MM:SS` (also `YYYY-MM-DD`, as the exif crate displays it).
fn exif_time(s: &str) -> Option<f64> {
    let s = s.trim().trim_matches('"');
    let (date, time) = s.split_once(' ')?;
    let d: Vec<i64> = date
        .split([':', '-'])
        .filter_map(|p| p.parse().ok())
        .collect();
    let t: Vec<i64> = time.split(':').filter_map(|p| p.parse().ok()).collect();
    if d.len() != 3 || t.len() != 3 {
        return None;
    }
    Some((days_from_civil(d[0], d[1], d[2]) * 86400 + t[0] * 3600 + t[1] * 60 + t[2]) as f64)
}

/// Value of a DJI XMP property, written either as an attribute (`drone-dji:K="v"`) or as
/// an element (`<drone-dji:K>v</drone-dji:K>`).
pub fn xmp_value(bytes: &[u8], key: &str) -> Option<f64> {
    // Searched in the bytes (memchr's SIMD search): a copy of a full-size photo as text for
    // each key cost milliseconds, seconds for a 10 MB one.
    let tag = format!("drone-dji:{key}");
    memchr::memmem::find_iter(bytes, tag.as_bytes()).find_map(|pos| {
        let rest = &bytes[pos + tag.len()..];
        let value = match rest.strip_prefix(b"=\"") {
            Some(r) => Some(until(r, b'"')),
            None => rest.strip_prefix(b">").map(|r| until(r, b'<')),
        };
        value
            .and_then(|v| std::str::from_utf8(v).ok())
            .and_then(|v| v.trim().trim_start_matches('+').parse::<f64>().ok())
    })
}

/// `bytes` up to the first `end` (all of them when there is none).
fn until(bytes: &[u8], end: u8) -> &[u8] {
    bytes
        .iter()
        .position(|&c| c == end)
        .map_or(bytes, |n| &bytes[..n])
}

/// Reads a photo's metadata from its bytes (missing or broken EXIF gives empty fields).
pub fn read_meta(bytes: &[u8]) -> PhotoMeta {
    let mut m = PhotoMeta {
        orientation: 1,
        ..Default::default()
    };
    if let Ok(exif) = exif::Reader::new().read_from_container(&mut std::io::Cursor::new(bytes)) {
        if let (Some(lat), Some(lon)) = (
            dms(&exif, Tag::GPSLatitude, Tag::GPSLatitudeRef, "S"),
            dms(&exif, Tag::GPSLongitude, Tag::GPSLongitudeRef, "W"),
        ) {
            if lat.abs() <= 90.0 && lon.abs() <= 180.0 && (lat != 0.0 || lon != 0.0) {
                m.gps = Some((lat, lon));
            } else if lat != 0.0 || lon != 0.0 {
                m.warnings.push(format!(
                    "EXIF GPS {lat},{lon} is not a position on Earth: not used as a prior"
                ));
            }
        }
        if let Some(f) = exif.get_field(Tag::Orientation, In::PRIMARY) {
            m.orientation = f
                .value
                .get_uint(0)
                .filter(|o| (1..=8).contains(o))
                .unwrap_or(1);
        }
        if let Some(f) = exif.get_field(Tag::FocalLengthIn35mmFilm, In::PRIMARY) {
            m.focal_35mm = f.value.get_uint(0).map(f64::from).filter(|f| *f > 0.0);
        }
        for tag in [Tag::DateTimeOriginal, Tag::DateTime] {
            if m.time_s.is_none() {
                if let Some(f) = exif.get_field(tag, In::PRIMARY) {
                    m.time_s = exif_time(&f.display_value().to_string());
                }
            }
        }
        if let (Some(t), Some(f)) = (
            m.time_s,
            exif.get_field(Tag::SubSecTimeOriginal, In::PRIMARY),
        ) {
            let s = f.display_value().to_string();
            let digits: String = s.chars().filter(|c| c.is_ascii_digit()).collect();
            if let Ok(v) = format!("0.{digits}").parse::<f64>() {
                m.time_s = Some(t + v);
            }
        }
    }
    m.relative_altitude_m = xmp_value(bytes, "RelativeAltitude");
    m.yaw_deg = xmp_value(bytes, "GimbalYawDegree").or_else(|| xmp_value(bytes, "FlightYawDegree"));
    m.pitch_deg = xmp_value(bytes, "GimbalPitchDegree");
    drop_impossible(&mut m);
    m
}

/// Leaves out XMP values that cannot be true (NaN, infinite, a pitch beyond a half turn),
/// with a warning each. An altitude that is finite but absurd stays: the footprint it gives
/// is refused where the query is prepared.
fn drop_impossible(m: &mut PhotoMeta) {
    let mut check = |name: &str, v: &mut Option<f64>, max: f64| {
        if let Some(x) = *v {
            if !(x.is_finite() && x.abs() <= max) {
                m.warnings
                    .push(format!("XMP {name} {x} is impossible: not used"));
                *v = None;
            }
        }
    };
    check("RelativeAltitude", &mut m.relative_altitude_m, f64::MAX);
    check("yaw", &mut m.yaw_deg, 1e6);
    check("GimbalPitchDegree", &mut m.pitch_deg, 180.0);
}

/// Reads a photo file's metadata (a bounded read, see [`crate::input`]).
pub fn read_meta_file(path: &Path) -> crate::Result<PhotoMeta> {
    Ok(read_meta(&crate::input::read(path, crate::input::IMAGE)?))
}

/// Applies an EXIF orientation so the image is as the camera saw it.
pub fn apply_orientation(img: image::DynamicImage, orientation: u32) -> image::DynamicImage {
    match orientation {
        2 => img.fliph(),
        3 => img.rotate180(),
        4 => img.flipv(),
        5 => img.rotate90().fliph(),
        6 => img.rotate90(),
        7 => img.rotate270().fliph(),
        8 => img.rotate270(),
        _ => img,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xmp_both_forms() {
        let a = br#"<rdf:Description drone-dji:RelativeAltitude="+40.00" drone-dji:GimbalYawDegree="-12.5"/>"#;
        assert_eq!(xmp_value(a, "RelativeAltitude"), Some(40.0));
        assert_eq!(xmp_value(a, "GimbalYawDegree"), Some(-12.5));
        let b = b"<drone-dji:GimbalYawDegree>+45.30</drone-dji:GimbalYawDegree>";
        assert_eq!(xmp_value(b, "GimbalYawDegree"), Some(45.3));
        assert_eq!(xmp_value(b, "FlightYawDegree"), None);
        // A broken first occurrence is skipped; invalid UTF-8 around the value is harmless,
        // inside it the value is unreadable; an unterminated value runs to the end.
        let c = b"drone-dji:RelativeAltitude=\"x\" \xff\xfe drone-dji:RelativeAltitude=\"12.5\"";
        assert_eq!(xmp_value(c, "RelativeAltitude"), Some(12.5));
        assert_eq!(
            xmp_value(b"drone-dji:GimbalYawDegree=\"1\xff\"", "GimbalYawDegree"),
            None
        );
        assert_eq!(
            xmp_value(b"drone-dji:GimbalYawDegree=\"-3", "GimbalYawDegree"),
            Some(-3.0)
        );
        assert_eq!(
            xmp_value(b"drone-dji:GimbalYawDegree", "GimbalYawDegree"),
            None
        );
    }

    #[test]
    fn exif_times() {
        assert_eq!(exif_time("1970:01:02 00:00:01"), Some(86401.0));
        let a = exif_time("2016:06:23 16:32:27").unwrap();
        let b = exif_time("2016:06:23 16:32:31").unwrap();
        assert_eq!(b - a, 4.0);
        // 2016-06-23 is day 16975 since 1970 (checked with `date -d 2016-06-23 +%s` / 86400).
        assert_eq!((a / 86400.0).floor(), 16975.0);
        assert_eq!(exif_time("2016-06-23 16:32:27"), Some(a));
        assert!(exif_time("garbage").is_none());
    }
}
