//! No-data in query photos: the black, white or transparent borders that rectified frames
//! come with, and constant fills, found so that they stay out of the embedding (token
//! masking) and out of the matching.
//!
//! A pixel is no-data when it is near-black (every channel at most [`DARK`]) or near-white
//! (every channel at least [`LIGHT`]) and connected through such pixels of the same kind to
//! the image's border (a flood fill: a dark roof inside the frame stays), or when it lies in
//! a run of flat 8 x 8 blocks (each channel's range at most [`FLAT_RANGE`]) that touches the
//! border and covers at least [`FLAT_SHARE`] of the image (a fill of any colour; a lake or a
//! snowfield inside the frame stays). Transparent pixels (alpha below half) are made pure
//! black first ([`paint_transparent`]), so those connected to the border are no-data too.
//! The border part then grows by [`RING_PX`] pixels: JPEG rings along the edge of a black
//! corner.

use image::{DynamicImage, GrayImage, RgbImage};

/// Near-black: every channel at most this.
const DARK: u8 = 12;
/// Near-white: every channel at least this.
const LIGHT: u8 = 243;
/// A flat block: each channel's range within it at most this.
const FLAT_RANGE: u8 = 1;
const BLOCK: u32 = 8;
/// A run of flat blocks is no-data when it covers this share of the image.
const FLAT_SHARE: f64 = 0.02;
/// JPEG ringing along a no-data border, pixels.
const RING_PX: u32 = 2;
/// A resampled mask (255 valid) counts as valid from this value: only where every pixel it
/// draws on is.
pub const MASK_VALID: u8 = 250;
/// Fewer valid pixels than this share: the photo is refused (nothing to match).
pub const MIN_VALID_SHARE: f64 = 0.25;

/// Makes transparent pixels (alpha below 128) pure black, so they count as no-data; None
/// when the image has no alpha channel.
pub fn paint_transparent(img: &DynamicImage) -> Option<RgbImage> {
    if !img.color().has_alpha() {
        return None;
    }
    let rgba = img.to_rgba8();
    Some(RgbImage::from_fn(rgba.width(), rgba.height(), |x, y| {
        let p = rgba.get_pixel(x, y).0;
        image::Rgb(if p[3] < 128 {
            [0, 0, 0]
        } else {
            [p[0], p[1], p[2]]
        })
    }))
}

/// The pixels of `img` that hold data (row-major), None when all of them do. Both searches
/// start from the border, so a photo whose border holds data costs a pass over its edge.
pub fn valid_mask(img: &RgbImage) -> Option<Vec<bool>> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return None;
    }
    let mut bad = border_fill(img);
    let flat = flat_runs(img);
    if bad.is_none() && flat.is_none() {
        return None;
    }
    let mut out = vec![false; w * h];
    if let Some(b) = bad.as_mut() {
        grow(b, w, h, RING_PX as usize);
        out.copy_from_slice(b);
    }
    if let Some(f) = flat {
        for (o, f) in out.iter_mut().zip(f) {
            *o |= f;
        }
    }
    out.iter()
        .any(|b| *b)
        .then(|| out.iter().map(|b| !b).collect())
}

/// Share of valid pixels in a mask (1 without one).
pub fn valid_share(valid: Option<&[bool]>) -> f64 {
    valid.map_or(1.0, |v| {
        v.iter().filter(|x| **x).count() as f64 / v.len().max(1) as f64
    })
}

/// The indices of a row-major `w` x `h` grid's edge (corners listed twice).
fn edge(w: usize, h: usize) -> Vec<usize> {
    (0..w)
        .flat_map(|x| [x, (h - 1) * w + x])
        .chain((0..h).flat_map(|y| [y * w, y * w + w - 1]))
        .collect()
}

/// The 4-connected neighbours of index `i` in a row-major `w` x `h` grid.
fn neighbours(i: usize, w: usize, h: usize) -> [Option<usize>; 4] {
    let (x, y) = (i % w, i / w);
    [
        (x > 0).then(|| i - 1),
        (x + 1 < w).then(|| i + 1),
        (y > 0).then(|| i - w),
        (y + 1 < h).then(|| i + w),
    ]
}

/// 0 near-black, 1 near-white, 2 neither.
fn kind(p: [u8; 3]) -> u8 {
    if p.iter().all(|c| *c <= DARK) {
        0
    } else if p.iter().all(|c| *c >= LIGHT) {
        1
    } else {
        2
    }
}

/// Near-black and near-white pixels connected to the border through their own kind; None
/// when no border pixel is either.
fn border_fill(img: &RgbImage) -> Option<Vec<bool>> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw = img.as_raw();
    let kind_at = |i: usize| kind([raw[3 * i], raw[3 * i + 1], raw[3 * i + 2]]);
    let border = edge(w, h);
    let seeds: Vec<usize> = border.into_iter().filter(|&i| kind_at(i) < 2).collect();
    if seeds.is_empty() {
        return None;
    }
    let mut bad = vec![false; w * h];
    let mut stack = Vec::new();
    for i in seeds {
        if !bad[i] {
            bad[i] = true;
            stack.push(i);
        }
    }
    while let Some(i) = stack.pop() {
        let k = kind_at(i);
        let near = neighbours(i, w, h);
        for j in near.into_iter().flatten() {
            if !bad[j] && kind_at(j) == k {
                bad[j] = true;
                stack.push(j);
            }
        }
    }
    Some(bad)
}

/// `bad` grown by `r` pixels (a square neighbourhood), in place.
fn grow(bad: &mut [bool], w: usize, h: usize, r: usize) {
    if r == 0 || !bad.iter().any(|b| *b) {
        return;
    }
    let src = bad.to_vec();
    // Rows, then columns: a square dilation as two passes.
    let mut rows = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            rows[y * w + x] = src[y * w + a..=y * w + b].iter().any(|v| *v);
        }
    }
    for y in 0..h {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            bad[y * w + x] = (a..=b).any(|yy| rows[yy * w + x]);
        }
    }
}

/// Pixels in runs of flat blocks that touch the border and cover at least `FLAT_SHARE` of
/// the image (blocks of the last column and row reach the image's edge); None when there
/// are none. The runs grow from the border's flat blocks, so only they and their
/// neighbours are read.
fn flat_runs(img: &RgbImage) -> Option<Vec<bool>> {
    let (w, h) = (img.width(), img.height());
    let (bw, bh) = ((w / BLOCK) as usize, (h / BLOCK) as usize);
    if bw == 0 || bh == 0 {
        return None;
    }
    let mut flat: Vec<Option<bool>> = vec![None; bw * bh];
    let mut is_flat = |b: usize| {
        *flat[b].get_or_insert_with(|| {
            block_is_flat(img, (b % bw) as u32 * BLOCK, (b / bw) as u32 * BLOCK)
        })
    };
    let border = edge(bw, bh);
    let min_blocks =
        ((FLAT_SHARE * f64::from(w) * f64::from(h)) / f64::from(BLOCK * BLOCK)).ceil() as usize;
    let mut seen = vec![false; bw * bh];
    let mut out: Option<Vec<bool>> = None;
    for start in border {
        if seen[start] || !is_flat(start) {
            continue;
        }
        let run = component(&mut is_flat, &mut seen, bw, bh, start);
        if run.len() < min_blocks.max(4) {
            continue;
        }
        let out = out.get_or_insert_with(|| vec![false; (w * h) as usize]);
        for b in run {
            let (bx, by) = ((b % bw) as u32, (b / bw) as u32);
            let x1 = if bx as usize + 1 == bw {
                w
            } else {
                (bx + 1) * BLOCK
            };
            let y1 = if by as usize + 1 == bh {
                h
            } else {
                (by + 1) * BLOCK
            };
            for y in by * BLOCK..y1 {
                for x in bx * BLOCK..x1 {
                    out[(y * w + x) as usize] = true;
                }
            }
        }
    }
    out
}

fn block_is_flat(img: &RgbImage, x0: u32, y0: u32) -> bool {
    let mut lo = [255u8; 3];
    let mut hi = [0u8; 3];
    for y in y0..y0 + BLOCK {
        for x in x0..x0 + BLOCK {
            let p = img.get_pixel(x, y).0;
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    (0..3).all(|k| hi[k] - lo[k] <= FLAT_RANGE)
}

/// The 4-connected run of flat blocks holding `start` (marked seen).
fn component(
    is_flat: &mut impl FnMut(usize) -> bool,
    seen: &mut [bool],
    bw: usize,
    bh: usize,
    start: usize,
) -> Vec<usize> {
    let mut run = vec![start];
    seen[start] = true;
    let mut i = 0;
    while i < run.len() {
        let b = run[i];
        let near = neighbours(b, bw, bh);
        for n in near.into_iter().flatten() {
            if !seen[n] && is_flat(n) {
                seen[n] = true;
                run.push(n);
            }
        }
        i += 1;
    }
    run
}

/// The mask as a grey image (255 valid, 0 not), `w` x `h`.
pub fn mask_image(valid: &[bool], w: u32, h: u32) -> GrayImage {
    GrayImage::from_fn(w, h, |x, y| {
        image::Luma([if valid[(y * w + x) as usize] { 255 } else { 0 }])
    })
}

/// A mask (255 valid) scaled to `w` x `h` and shrunk by `r` pixels: features there see no
/// no-data within their support.
pub fn shrink_to(mask: &GrayImage, w: u32, h: u32, r: u32) -> GrayImage {
    let m = if mask.dimensions() == (w, h) {
        mask.clone()
    } else {
        image::imageops::resize(mask, w, h, image::imageops::FilterType::Triangle)
    };
    let mut bad: Vec<bool> = m.pixels().map(|p| p.0[0] < MASK_VALID).collect();
    grow(&mut bad, w as usize, h as usize, r as usize);
    GrayImage::from_fn(w, h, |x, y| {
        image::Luma([if bad[(y * w + x) as usize] { 0 } else { 255 }])
    })
}

/// Replaces the no-data pixels of `rgb` (row-major RGB) with the mean colour of the valid
/// ones (no strong edge along the border for the resampling, the model and the features
/// to see).
pub fn fill_mean(rgb: &mut [u8], valid: &[bool]) {
    let mut sum = [0u64; 3];
    let mut n = 0u64;
    for (p, _) in rgb.chunks_exact(3).zip(valid).filter(|(_, v)| **v) {
        for (s, c) in sum.iter_mut().zip(p) {
            *s += u64::from(*c);
        }
        n += 1;
    }
    let mean = sum.map(|s| (s / n.max(1)) as u8);
    for (p, _) in rgb.chunks_exact_mut(3).zip(valid).filter(|(_, v)| !**v) {
        p.copy_from_slice(&mean);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A textured image (no flat blocks, no near-black or near-white pixels).
    fn texture(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                (40 + (x * 7 + y * 3) % 150) as u8,
                (50 + (x * 13 + y * 5) % 140) as u8,
                (30 + (x * y) % 160) as u8,
            ])
        })
    }

    #[test]
    fn a_full_image_has_no_mask() {
        assert!(valid_mask(&texture(64, 48)).is_none());
    }

    /// Black corners (a rotated frame in a north-up canvas) are masked, grown by the ring;
    /// a dark patch inside the frame is not.
    #[test]
    fn black_corners_are_masked_and_inner_dark_stays() {
        let mut img = texture(100, 100);
        for y in 0..100u32 {
            for x in 0..100u32 {
                let corner = x + y < 30 || (99 - x) + (99 - y) < 30;
                let inner = (45..55).contains(&x) && (45..55).contains(&y);
                if corner || inner {
                    img.put_pixel(x, y, image::Rgb([3, 5, 2]));
                }
            }
        }
        let v = valid_mask(&img).unwrap();
        assert!(!v[0] && !v[99 * 100 + 99]);
        assert!(
            !v[(31 / 2) * 100 + 31 / 2 + 1],
            "the ring past the diagonal"
        );
        assert!(v[50 * 100 + 50], "the dark patch inside stays");
        assert!(v[100 * 40 + 60]);
        let share = valid_share(Some(&v));
        assert!((0.85..0.95).contains(&share), "{share}");
    }

    /// A flat fill of any colour (grey here) over a large part is masked; transparency
    /// counts as black.
    #[test]
    fn flat_fills_and_transparency_are_masked() {
        let mut img = texture(128, 128);
        for y in 64..128 {
            for x in 0..128 {
                img.put_pixel(x, y, image::Rgb([128, 128, 128]));
            }
        }
        let v = valid_mask(&img).unwrap();
        assert!(v[10 * 128 + 10] && !v[100 * 128 + 10]);
        // A flat patch inside the frame (a lake) is not no-data.
        let mut lake = texture(128, 128);
        for y in 40..90 {
            for x in 40..90 {
                lake.put_pixel(x, y, image::Rgb([60, 90, 120]));
            }
        }
        assert!(valid_mask(&lake).is_none());
        let mut rgba = image::RgbaImage::from_fn(40, 40, |x, y| {
            let p = texture(40, 40).get_pixel(x, y).0;
            image::Rgba([p[0], p[1], p[2], if x < 10 { 0 } else { 255 }])
        });
        rgba.put_pixel(20, 20, image::Rgba([0, 0, 0, 0]));
        let painted = paint_transparent(&DynamicImage::ImageRgba8(rgba)).unwrap();
        let v = valid_mask(&painted).unwrap();
        assert!(!v[5] && v[40 * 5 + 30]);
        assert!(paint_transparent(&DynamicImage::ImageRgb8(texture(8, 8))).is_none());
    }

    #[test]
    fn fill_mean_replaces_only_the_invalid() {
        let mut img = RgbImage::from_pixel(2, 1, image::Rgb([10, 20, 30]));
        img.put_pixel(1, 0, image::Rgb([0, 0, 0]));
        fill_mean(&mut img, &[true, false]);
        assert_eq!(img.get_pixel(1, 0).0, [10, 20, 30]);
    }
}
