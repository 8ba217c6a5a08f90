//! Small helpers on images and image sets shared by the dataset readers, the builders and
//! the localizer: decoding, the centred square, tile encodings ([`TileFormat`]) and their
//! encoder, photo listings, and the query-set type (a photo and where it truly is).

mod scan;

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::error::{Error, Result};
use crate::named::Named;

/// Tile image encoding inside the database.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TileFormat {
    Jpeg,
    Png,
    Webp,
}

crate::named_enum!(TileFormat { Jpeg => "jpeg", Png => "png", Webp => "webp" });

impl TileFormat {
    /// The name, also accepting `jpg`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "jpg" => Some(TileFormat::Jpeg),
            s => TileFormat::from_name(s),
        }
    }

    /// File extension of the format (`jpg`, `png`, `webp`).
    pub fn extension(self) -> &'static str {
        match self {
            TileFormat::Jpeg => "jpg",
            TileFormat::Png => "png",
            TileFormat::Webp => "webp",
        }
    }
}

/// A query photo and where it truly is.
#[derive(Debug, Clone, PartialEq)]
pub struct Query {
    pub path: PathBuf,
    pub lat: f64,
    pub lon: f64,
    /// Class label (DenseUAV sampling point), when the set has them.
    pub class: Option<String>,
}

/// Files of `dir` with one of `exts` (case-insensitive), sorted.
pub fn files_with(dir: &Path, exts: &[&str]) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::input(dir, format!("cannot list: {e}")))?;
    let mut v: Vec<PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .map(|e| exts.iter().any(|x| e.eq_ignore_ascii_case(x)))
                    .unwrap_or(false)
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Largest image side skyfix decodes, pixels.
pub const MAX_IMAGE_SIDE: u32 = 16384;
/// Most pixels skyfix decodes in one image (64 Mpx: 8000 x 6000 photos fit).
pub const MAX_IMAGE_PIXELS: u64 = 64 << 20;
/// Most bytes a decoder may allocate for one image.
const MAX_DECODE_BYTES: u64 = 512 << 20;

/// Decodes image bytes strictly: at most [`MAX_IMAGE_SIDE`] a side and [`MAX_IMAGE_PIXELS`]
/// (checked from the header, before decoding), and a JPEG must be whole: the `image` crate
/// decodes a truncated JPEG without a word, filling the missing part, so a JPEG without its
/// end-of-image marker is refused here. Errors are the reason, for the caller to name the file.
pub fn decode(bytes: &[u8]) -> std::result::Result<image::DynamicImage, String> {
    let reader = || {
        let mut r = image::ImageReader::new(Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| format!("cannot read: {e}"))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_IMAGE_SIDE);
        limits.max_image_height = Some(MAX_IMAGE_SIDE);
        limits.max_alloc = Some(MAX_DECODE_BYTES);
        r.limits(limits);
        Ok::<_, String>(r)
    };
    let (w, h) = reader()?
        .into_dimensions()
        .map_err(|e| format!("cannot decode: {e}"))?;
    if w == 0 || h == 0 {
        return Err("has no pixels".into());
    }
    if u64::from(w) * u64::from(h) > MAX_IMAGE_PIXELS {
        return Err(format!(
            "is {w} x {h} px, more than the {} Mpx skyfix decodes",
            MAX_IMAGE_PIXELS >> 20
        ));
    }
    if !jpeg_complete(bytes) {
        return Err("is truncated: the JPEG data ends before its end-of-image marker".into());
    }
    if bytes.starts_with(&[0xFF, 0xD8]) {
        scan::check(bytes)?;
    }
    reader()?
        .decode()
        .map_err(|e| format!("cannot decode: {e}"))
}

/// False for a JPEG whose entropy-coded data has no end-of-image marker (FF D9) after its
/// first start-of-scan; true for complete JPEGs and for other formats. Marker segments before
/// the scan are skipped by their lengths, so a thumbnail's marker in EXIF does not count.
fn jpeg_complete(b: &[u8]) -> bool {
    if !b.starts_with(&[0xFF, 0xD8]) {
        return true;
    }
    let mut i = 2;
    while i + 4 <= b.len() {
        if b[i] != 0xFF {
            return false;
        }
        match b[i + 1] {
            0xFF => i += 1,
            0x01 | 0xD0..=0xD8 => i += 2,
            0xD9 => return true,
            0xDA => return b[i + 2..].windows(2).rev().any(|w| w == [0xFF, 0xD9]),
            _ => i += 2 + usize::from(u16::from_be_bytes([b[i + 2], b[i + 3]])),
        }
    }
    false
}

/// Opens an image file: a bounded read ([`crate::input::IMAGE`]) and a strict [`decode`].
pub fn open_image(path: &Path) -> Result<image::DynamicImage> {
    let bytes = crate::input::read(path, crate::input::IMAGE)?;
    decode(&bytes).map_err(|why| Error::image(path, why))
}

/// Shortest side a query photo needs, pixels.
pub const MIN_QUERY_PX: u32 = 32;

/// Refuses a query image that cannot support a fix: fewer than [`MIN_QUERY_PX`] on its
/// short side, or one uniform colour (the luminance of a sample of its pixels varies by
/// less than one grey level).
pub fn check_content(img: &RgbImage) -> std::result::Result<(), String> {
    let (w, h) = img.dimensions();
    if w.min(h) < MIN_QUERY_PX {
        return Err(format!(
            "has {w} x {h} px: too few pixels to match (a query needs at least {MIN_QUERY_PX} px on its short side)"
        ));
    }
    let step = ((u64::from(w) * u64::from(h) / 65536) as f64)
        .sqrt()
        .max(1.0) as usize;
    let (mut n, mut s, mut s2) = (0f64, 0f64, 0f64);
    for y in (0..h).step_by(step) {
        for x in (0..w).step_by(step) {
            let p = img.get_pixel(x, y).0;
            let l = 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]);
            n += 1.0;
            s += l;
            s2 += l * l;
        }
    }
    let var = (s2 / n - (s / n).powi(2)).max(0.0);
    if var.sqrt() < 1.0 {
        return Err("is one uniform colour: no image content to match".into());
    }
    Ok(())
}

/// The centred largest square of an image.
pub fn centre_square(img: &RgbImage) -> RgbImage {
    let s = img.width().min(img.height());
    let (x, y) = ((img.width() - s) / 2, (img.height() - s) / 2);
    image::imageops::crop_imm(img, x, y, s, s).to_image()
}

/// JPEG quality of stored tiles.
const JPEG_QUALITY: u8 = 90;

/// Encodes square RGB pixels as a stored tile (JPEG at quality 90, PNG, or lossless WebP).
pub fn encode_tile(rgb: &[u8], size: u32, format: TileFormat) -> image::ImageResult<Vec<u8>> {
    use image::codecs::{jpeg::JpegEncoder, png::PngEncoder, webp::WebPEncoder};
    use image::{ExtendedColorType, ImageEncoder};
    let mut buf = Cursor::new(Vec::new());
    let t = ExtendedColorType::Rgb8;
    match format {
        TileFormat::Jpeg => {
            JpegEncoder::new_with_quality(&mut buf, JPEG_QUALITY).write_image(rgb, size, size, t)?
        }
        TileFormat::Png => PngEncoder::new(&mut buf).write_image(rgb, size, size, t)?,
        TileFormat::Webp => WebPEncoder::new_lossless(&mut buf).write_image(rgb, size, size, t)?,
    }
    Ok(buf.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noisy_jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| {
            let v = (x.wrapping_mul(2_654_435_761) ^ y.wrapping_mul(40_503)) >> 7;
            image::Rgb([v as u8, (v >> 8) as u8, (x + y) as u8])
        });
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    #[test]
    fn a_jpeg_decodes_as_the_lenient_decoder_does() {
        let jpeg = noisy_jpeg(203, 117);
        let ours = decode(&jpeg).unwrap();
        let theirs = image::load_from_memory(&jpeg).unwrap();
        assert_eq!(ours.color(), theirs.color());
        assert_eq!(ours.as_bytes(), theirs.as_bytes());
        let grey =
            image::DynamicImage::ImageRgb8(image::load_from_memory(&jpeg).unwrap().to_rgb8())
                .to_luma8();
        let mut g = Cursor::new(Vec::new());
        grey.write_to(&mut g, image::ImageFormat::Jpeg).unwrap();
        let g = g.into_inner();
        let (ours, theirs) = (decode(&g).unwrap(), image::load_from_memory(&g).unwrap());
        assert_eq!(
            (ours.color(), ours.as_bytes()),
            (theirs.color(), theirs.as_bytes())
        );
    }

    #[test]
    fn a_jpeg_cut_short_with_its_end_marker_appended_is_refused() {
        let jpeg = noisy_jpeg(400, 300);
        let mut cut = jpeg[..jpeg.len() * 6 / 10].to_vec();
        assert!(image::load_from_memory(&[&cut[..], &[0xFF, 0xD9]].concat()).is_ok());
        let why = |b: &[u8]| {
            decode(b)
                .map(|_| "decoded".to_string())
                .unwrap_or_else(|e| e)
        };
        assert!(why(&cut).contains("truncated"), "{}", why(&cut));
        cut.extend([0xFF, 0xD9]);
        assert!(why(&cut).contains("truncated"), "{}", why(&cut));
    }
}
