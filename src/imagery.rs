//! Small helpers on images and image sets shared by the dataset readers, the builders and
//! the localizer: decoding, the centred square, tile encoding, photo listings, and the
//! query-set type (a photo and where it truly is).

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::error::{Error, Result};
use crate::store::TileFormat;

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

/// Opens an image file (any format the `image` crate reads), refusing empty images.
pub fn open_image(path: &Path) -> Result<image::DynamicImage> {
    let img = image::ImageReader::open(path)
        .map_err(|e| Error::image(path, format!("cannot read: {e}")))?
        .with_guessed_format()
        .map_err(|e| Error::image(path, format!("cannot read: {e}")))?
        .decode()
        .map_err(|e| Error::image(path, format!("cannot decode: {e}")))?;
    if img.width() == 0 || img.height() == 0 {
        return Err(Error::image(path, "has no pixels"));
    }
    Ok(img)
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
