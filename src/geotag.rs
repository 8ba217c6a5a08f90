//! A located flight written where photogrammetry tools read photo positions: a CSV, ODM's
//! `geo.txt`, and EXIF GPS tags in JPEGs.
//!
//! The EXIF writer changes nothing of the photo but its GPS: the existing TIFF structure of
//! the `Exif` APP1 segment stays byte for byte where it is (maker notes keep their
//! offsets); a new GPS IFD and a copy of IFD0 whose `GPSInfo` points to it are appended to
//! it, and the header is pointed at the new IFD0. A JPEG without EXIF gets a minimal one.
//! Tags written: GPSVersionID 2.3, latitude and longitude (degrees, minutes, and seconds
//! to a millionth: readers that print rationals to six digits, as GDAL does, still get the
//! position to a few millimetres), altitude when known, image direction (true north) when the
//! heading is known, map datum WGS-84, `GPSHPositioningError` (the fix's `error_m`) and
//! `GPSProcessingMethod` naming skyfix as the source.

use std::fmt::Write as _;

/// One photo's position, ready to be written.
#[derive(Debug, Clone)]
pub struct Geotag {
    /// The photo's file name (ODM matches positions by file name).
    pub image: String,
    pub lat: f64,
    pub lon: f64,
    /// 1-sigma horizontal uncertainty per axis, metres.
    pub error_m: f64,
    /// Altitude above mean sea level from the photo's own metadata (skyfix does not
    /// measure it).
    pub alt_m: Option<f64>,
    /// Heading of the photo's top edge, clockwise from north.
    pub heading_deg: Option<f64>,
    /// Gimbal pitch (-90 = nadir) and roll from the photo's metadata.
    pub pitch_deg: Option<f64>,
    pub roll_deg: Option<f64>,
    /// What the position is: `skyfix refined`, `skyfix retrieval`, `skyfix track`...
    pub source: String,
}

/// Vertical accuracy written to `geo.txt` for a photo's own altitude, metres (a barometer
/// or GNSS altitude skyfix cannot check).
pub const ODM_VERT_ACCURACY_M: f64 = 10.0;
/// Pitch of a nadir camera (DJI gimbal convention) when the photo does not say.
const NADIR_PITCH_DEG: f64 = -90.0;

/// The CSV header of [`csv_row`].
pub const CSV_HEADER: &str = "image,lat,lon,alt_m,error_m,heading_deg,source";

/// One CSV line.
pub fn csv_row(g: &Geotag) -> String {
    let opt = |v: Option<f64>, p: usize| v.map(|x| format!("{x:.p$}")).unwrap_or_default();
    let name = if g.image.contains([',', '"', '\n']) {
        format!("\"{}\"", g.image.replace('"', "\"\""))
    } else {
        g.image.clone()
    };
    format!(
        "{name},{:.8},{:.8},{},{:.2},{},{}",
        g.lat,
        g.lon,
        opt(g.alt_m, 2),
        g.error_m,
        opt(g.heading_deg.map(crate::geo::wrap_deg), 1),
        g.source
    )
}

/// ODM's `geo.txt`: `EPSG:4326`, then `image lon lat alt yaw pitch roll horz vert` per
/// photo (yaw, pitch and roll only with a heading; an unknown altitude is 0 with a vertical
/// accuracy of 10 km, so it does not weigh).
pub fn odm_geo(tags: &[Geotag]) -> String {
    let mut out = String::from("EPSG:4326\n");
    for g in tags {
        let (alt, vert) = match g.alt_m {
            Some(a) => (a, ODM_VERT_ACCURACY_M),
            None => (0.0, 10_000.0),
        };
        let _ = write!(out, "{} {:.8} {:.8} {alt:.3}", g.image, g.lon, g.lat);
        if let Some(h) = g.heading_deg {
            let pitch = g.pitch_deg.unwrap_or(NADIR_PITCH_DEG);
            let roll = g.roll_deg.unwrap_or(0.0);
            let _ = write!(
                out,
                " {:.2} {pitch:.2} {roll:.2} {:.3} {vert:.3}",
                crate::geo::wrap_deg(h),
                g.error_m
            );
        }
        out.push('\n');
    }
    out
}

/// The photo's own altitude above sea level: DJI XMP `AbsoluteAltitude`, else EXIF
/// `GPSAltitude` (with its reference).
pub fn photo_altitude(bytes: &[u8]) -> Option<f64> {
    if let Some(a) = crate::localize::photo::xmp_value(bytes, "AbsoluteAltitude") {
        return a.is_finite().then_some(a);
    }
    let exif = exif::Reader::new()
        .read_from_container(&mut std::io::Cursor::new(bytes))
        .ok()?;
    let f = exif.get_field(exif::Tag::GPSAltitude, exif::In::PRIMARY)?;
    let exif::Value::Rational(r) = &f.value else {
        return None;
    };
    let below = exif
        .get_field(exif::Tag::GPSAltitudeRef, exif::In::PRIMARY)
        .and_then(|f| f.value.get_uint(0))
        == Some(1);
    let a = r.first()?.to_f64();
    a.is_finite().then_some(if below { -a } else { a })
}

/// TIFF field types used.
const BYTE: u16 = 1;
const ASCII: u16 = 2;
const LONG: u16 = 4;
const RATIONAL: u16 = 5;
const UNDEFINED: u16 = 7;
/// IFD0's pointer to the GPS IFD.
const GPS_INFO: u16 = 0x8825;

/// One IFD entry: tag, type, count and the value's bytes (in the TIFF's byte order).
struct Entry {
    tag: u16,
    kind: u16,
    count: u32,
    value: Vec<u8>,
}

/// Byte order of a TIFF.
#[derive(Clone, Copy)]
struct Order(bool);

impl Order {
    fn u16(self, v: u16) -> [u8; 2] {
        if self.0 {
            v.to_le_bytes()
        } else {
            v.to_be_bytes()
        }
    }

    fn u32(self, v: u32) -> [u8; 4] {
        if self.0 {
            v.to_le_bytes()
        } else {
            v.to_be_bytes()
        }
    }

    fn get16(self, b: &[u8], at: usize) -> Option<u16> {
        let a: [u8; 2] = b.get(at..at + 2)?.try_into().ok()?;
        Some(if self.0 {
            u16::from_le_bytes(a)
        } else {
            u16::from_be_bytes(a)
        })
    }

    fn get32(self, b: &[u8], at: usize) -> Option<u32> {
        let a: [u8; 4] = b.get(at..at + 4)?.try_into().ok()?;
        Some(if self.0 {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        })
    }

    fn rationals(self, v: &[(u32, u32)]) -> Vec<u8> {
        v.iter()
            .flat_map(|(n, d)| [self.u32(*n), self.u32(*d)].concat())
            .collect()
    }
}

/// Degrees as EXIF `dd/1, mm/1, ssssssss/1000000` (whole degrees and minutes, seconds to
/// a millionth).
fn degrees_minutes_seconds(v: f64) -> [(u32, u32); 3] {
    const PER_S: u64 = 1_000_000;
    let total = (v.abs() * 3600.0 * PER_S as f64).round() as u64;
    let (per_min, per_deg) = (60 * PER_S, 3600 * PER_S);
    [
        ((total / per_deg) as u32, 1),
        ((total % per_deg / per_min) as u32, 1),
        ((total % per_min) as u32, PER_S as u32),
    ]
}

fn rational(v: f64, den: u32) -> (u32, u32) {
    (
        (v * den as f64).round().clamp(0.0, u32::MAX as f64) as u32,
        den,
    )
}

/// The GPS IFD's entries for `g`, in tag order.
fn gps_entries(g: &Geotag, o: Order) -> Vec<Entry> {
    let ascii = |s: &str| [s.as_bytes(), b"\0"].concat();
    let e = |tag, kind, count, value| Entry {
        tag,
        kind,
        count,
        value,
    };
    let mut v = vec![
        e(0x0000, BYTE, 4, vec![2, 3, 0, 0]),
        e(0x0001, ASCII, 2, ascii(if g.lat < 0.0 { "S" } else { "N" })),
        e(
            0x0002,
            RATIONAL,
            3,
            o.rationals(&degrees_minutes_seconds(g.lat)),
        ),
        e(0x0003, ASCII, 2, ascii(if g.lon < 0.0 { "W" } else { "E" })),
        e(
            0x0004,
            RATIONAL,
            3,
            o.rationals(&degrees_minutes_seconds(g.lon)),
        ),
    ];
    if let Some(a) = g.alt_m.filter(|a| a.is_finite()) {
        v.push(e(0x0005, BYTE, 1, vec![u8::from(a < 0.0)]));
        v.push(e(
            0x0006,
            RATIONAL,
            1,
            o.rationals(&[rational(a.abs(), 1000)]),
        ));
    }
    if let Some(h) = g.heading_deg.filter(|h| h.is_finite()) {
        let cd = (crate::geo::wrap_deg(h) * 100.0).round() as u32 % 36_000;
        v.push(e(0x0010, ASCII, 2, ascii("T")));
        v.push(e(0x0011, RATIONAL, 1, o.rationals(&[(cd, 100)])));
    }
    v.push(e(0x0012, ASCII, 7, ascii("WGS-84")));
    let method = [b"ASCII\0\0\0".as_slice(), g.source.as_bytes()].concat();
    v.push(e(0x001B, UNDEFINED, method.len() as u32, method));
    let err = rational(g.error_m.max(0.0), 1000);
    v.push(e(0x001F, RATIONAL, 1, o.rationals(&[err])));
    v
}

/// Appends an IFD of `entries` (sorted here) to `tiff` at an even offset, with `next` as
/// its next-IFD pointer; returns its offset.
fn append_ifd(tiff: &mut Vec<u8>, o: Order, mut entries: Vec<Entry>, next: u32) -> u32 {
    entries.sort_by_key(|e| e.tag);
    if tiff.len() % 2 == 1 {
        tiff.push(0);
    }
    let at = tiff.len();
    let mut data_at = at + 2 + 12 * entries.len() + 4;
    let mut data = Vec::new();
    tiff.extend(o.u16(entries.len() as u16));
    for e in &entries {
        tiff.extend(o.u16(e.tag));
        tiff.extend(o.u16(e.kind));
        tiff.extend(o.u32(e.count));
        if e.value.len() <= 4 {
            let mut inline = e.value.clone();
            inline.resize(4, 0);
            tiff.extend(inline);
        } else {
            tiff.extend(o.u32(data_at as u32));
            data.extend(&e.value);
            if data.len() % 2 == 1 {
                data.push(0);
            }
            data_at = at + 2 + 12 * entries.len() + 4 + data.len();
        }
    }
    tiff.extend(o.u32(next));
    tiff.extend(data);
    at as u32
}

/// `tiff` (an EXIF TIFF structure) with the GPS IFD of `g`, leaving every existing byte in
/// place.
fn with_gps(mut tiff: Vec<u8>, g: &Geotag) -> Result<Vec<u8>, String> {
    let o = match tiff.get(0..2) {
        Some(b"II") => Order(true),
        Some(b"MM") => Order(false),
        _ => return Err("EXIF is not a TIFF structure".into()),
    };
    let bad = || "EXIF IFD0 is cut short".to_string();
    if o.get16(&tiff, 2) != Some(42) {
        return Err("EXIF TIFF header has no 42".into());
    }
    let ifd0 = o.get32(&tiff, 4).ok_or_else(bad)? as usize;
    let n = o.get16(&tiff, ifd0).ok_or_else(bad)? as usize;
    let next = o.get32(&tiff, ifd0 + 2 + 12 * n).ok_or_else(bad)?;
    let mut entries = Vec::with_capacity(n + 1);
    for i in 0..n {
        let at = ifd0 + 2 + 12 * i;
        let tag = o.get16(&tiff, at).ok_or_else(bad)?;
        if tag != GPS_INFO {
            entries.push(Entry {
                tag,
                kind: o.get16(&tiff, at + 2).ok_or_else(bad)?,
                count: o.get32(&tiff, at + 4).ok_or_else(bad)?,
                value: tiff[at + 8..at + 12].to_vec(),
            });
        }
    }
    let gps = append_ifd(&mut tiff, o, gps_entries(g, o), 0);
    entries.push(Entry {
        tag: GPS_INFO,
        kind: LONG,
        count: 1,
        value: o.u32(gps).to_vec(),
    });
    let new0 = append_ifd(&mut tiff, o, entries, next);
    tiff[4..8].copy_from_slice(&o.u32(new0));
    Ok(tiff)
}

/// A TIFF with an empty IFD0, for a JPEG that has no EXIF.
fn empty_tiff() -> Vec<u8> {
    [
        b"II*\0".as_slice(),
        &8u32.to_le_bytes(),
        &[0, 0],
        &[0, 0, 0, 0],
    ]
    .concat()
}

const EXIF_HEADER: &[u8] = b"Exif\0\0";

/// The JPEG `jpeg` with the GPS position of `g` in its EXIF (see the module's doc).
pub fn write_gps(jpeg: &[u8], g: &Geotag) -> Result<Vec<u8>, String> {
    if !jpeg.starts_with(&[0xFF, 0xD8]) {
        return Err("is not a JPEG (EXIF is written into JPEG copies only)".into());
    }
    // Segments up to the start of scan: (start, end) of each, marker included.
    let (mut at, mut exif, mut app0_end) = (2usize, None, 2usize);
    while at + 4 <= jpeg.len() && jpeg[at] == 0xFF {
        let marker = jpeg[at + 1];
        if marker == 0xDA {
            break;
        }
        let len = u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]) as usize;
        let end = at + 2 + len;
        if len < 2 || end > jpeg.len() {
            return Err(format!("JPEG segment at byte {at} is cut short"));
        }
        if marker == 0xE0 && at == 2 {
            app0_end = end;
        }
        if marker == 0xE1 && exif.is_none() && jpeg[at + 4..end].starts_with(EXIF_HEADER) {
            exif = Some((at, end));
        }
        at = end;
    }
    let (before, tiff, after) = match exif {
        Some((s, e)) => (s, jpeg[s + 4 + EXIF_HEADER.len()..e].to_vec(), e),
        None => (app0_end, empty_tiff(), app0_end),
    };
    let tiff = with_gps(tiff, g)?;
    let len = 2 + EXIF_HEADER.len() + tiff.len();
    if len > u16::MAX as usize {
        return Err(format!(
            "EXIF with the GPS tags would be {len} bytes, over the 65535 of a JPEG segment"
        ));
    }
    let mut out = Vec::with_capacity(jpeg.len() + 512);
    out.extend(&jpeg[..before]);
    out.extend([0xFF, 0xE1]);
    out.extend((len as u16).to_be_bytes());
    out.extend(EXIF_HEADER);
    out.extend(tiff);
    out.extend(&jpeg[after..]);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tag(lat: f64, lon: f64) -> Geotag {
        Geotag {
            image: "a.jpg".into(),
            lat,
            lon,
            error_m: 2.25,
            alt_m: Some(-12.5),
            heading_deg: Some(-90.0),
            pitch_deg: None,
            roll_deg: None,
            source: "skyfix refined".into(),
        }
    }

    fn jpeg() -> Vec<u8> {
        let img = image::RgbImage::from_pixel(16, 16, image::Rgb([90, 120, 30]));
        let mut buf = std::io::Cursor::new(Vec::new());
        img.write_to(&mut buf, image::ImageFormat::Jpeg).unwrap();
        buf.into_inner()
    }

    /// The GPS tags as kamadak-exif reads them: (lat, lon, alt, error, direction, method).
    fn read_back(bytes: &[u8]) -> (f64, f64, f64, f64, f64, String) {
        use exif::{In, Tag, Value};
        let e = exif::Reader::new()
            .read_from_container(&mut std::io::Cursor::new(bytes))
            .unwrap();
        let f = |t| e.get_field(t, In::PRIMARY).unwrap();
        let r = |t| match &f(t).value {
            Value::Rational(v) => v.iter().map(|x| x.to_f64()).collect::<Vec<_>>(),
            v => panic!("{v:?}"),
        };
        let dms = |t, rt, neg: &str| {
            let v = r(t);
            let s = f(rt).display_value().to_string();
            (v[0] + v[1] / 60.0 + v[2] / 3600.0) * if s.contains(neg) { -1.0 } else { 1.0 }
        };
        let below = f(Tag::GPSAltitudeRef).value.get_uint(0) == Some(1);
        let method = match &f(Tag::GPSProcessingMethod).value {
            Value::Undefined(b, _) => String::from_utf8_lossy(&b[8..]).into_owned(),
            v => panic!("{v:?}"),
        };
        (
            dms(Tag::GPSLatitude, Tag::GPSLatitudeRef, "S"),
            dms(Tag::GPSLongitude, Tag::GPSLongitudeRef, "W"),
            r(Tag::GPSAltitude)[0] * if below { -1.0 } else { 1.0 },
            r(Tag::GPSHPositioningError)[0],
            r(Tag::GPSImgDirection)[0],
            method,
        )
    }

    #[test]
    fn gps_tags_are_written_into_a_jpeg_without_exif_and_read_back() {
        let src = jpeg();
        let out = write_gps(&src, &tag(-33.8567844, 151.2152967)).unwrap();
        let (lat, lon, alt, err, dir, method) = read_back(&out);
        assert!((lat + 33.8567844).abs() < 1e-9 && (lon - 151.2152967).abs() < 1e-9);
        assert_eq!((alt, err, dir), (-12.5, 2.25, 270.0));
        assert_eq!(method, "skyfix refined");
        // The image itself is untouched.
        let a = image::load_from_memory(&src).unwrap().to_rgb8();
        let b = image::load_from_memory(&out).unwrap().to_rgb8();
        assert_eq!(a, b);
    }

    #[test]
    fn an_existing_position_is_replaced_and_other_tags_kept() {
        let first = write_gps(&jpeg(), &tag(50.0, -0.5)).unwrap();
        let mut t = tag(50.8158539, -0.1169232);
        t.alt_m = None;
        let second = write_gps(&first, &t).unwrap();
        let e = exif::Reader::new()
            .read_from_container(&mut std::io::Cursor::new(&second))
            .unwrap();
        assert!(e
            .get_field(exif::Tag::GPSAltitude, exif::In::PRIMARY)
            .is_none());
        let mut with_alt = t.clone();
        with_alt.alt_m = Some(1.0);
        let third = write_gps(&second, &with_alt).unwrap();
        let (lat, lon, ..) = read_back(&third);
        assert!((lat - 50.8158539).abs() < 1e-9 && (lon + 0.1169232).abs() < 1e-9);
        // One APP1 segment, grown by what was appended.
        let app1s = third.windows(6).filter(|w| *w == b"Exif\0\0").count();
        assert_eq!(app1s, 1);
    }

    #[test]
    fn odm_geo_and_csv_lines() {
        let g = tag(50.8, -0.1);
        let text = odm_geo(std::slice::from_ref(&g));
        assert_eq!(
            text,
            "EPSG:4326\na.jpg -0.10000000 50.80000000 -12.500 270.00 -90.00 0.00 2.250 10.000\n"
        );
        assert_eq!(
            csv_row(&g),
            "a.jpg,50.80000000,-0.10000000,-12.50,2.25,270.0,skyfix refined"
        );
        assert!(write_gps(b"\x89PNG", &g).is_err());
    }
}
