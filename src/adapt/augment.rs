//! Augmented views of a tile: what a later flight changes about a place, for galleries of a
//! single epoch, whose only positive pairs are a tile and its views.
//!
//! Each view turns the tile by a random angle about its centre (the photo's heading is
//! unknown) with a scale of 0.9-1.1 (altitude), then changes its colours (per-channel gain,
//! offset, gamma, saturation: another sensor, season or sun), blurs it (another lens or
//! resolution) and adds sensor noise. Pixels turned in from outside the tile repeat its
//! edge; verification and the circle-masked VLAD only look inside the inscribed circle.

use image::{Rgb, RgbImage};

use super::kmeans::Rng;

/// Ranges of the random changes.
const SCALE: (f64, f64) = (0.9, 1.1);
const GAIN: (f64, f64) = (0.8, 1.2);
const OFFSET: (f64, f64) = (-20.0, 20.0);
const GAMMA: (f64, f64) = (0.8, 1.25);
const SATURATION: (f64, f64) = (0.6, 1.4);
const BLUR_SIGMA: (f64, f64) = (0.0, 1.5);
const NOISE_SIGMA: (f64, f64) = (0.0, 6.0);

fn uniform(r: &mut Rng, (a, b): (f64, f64)) -> f64 {
    a + (b - a) * r.next_f64()
}

/// A standard normal draw (Box-Muller).
fn normal(r: &mut Rng) -> f64 {
    let u = r.next_f64().max(1e-12);
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * r.next_f64()).cos()
}

/// Bilinear sample of `img` at (x, y), clamped to the edge.
fn sample(img: &RgbImage, x: f64, y: f64) -> [f64; 3] {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let x = x.clamp(0.0, w - 1.0);
    let y = y.clamp(0.0, h - 1.0);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x1, y1) = ((x0 + 1.0).min(w - 1.0), (y0 + 1.0).min(h - 1.0));
    let px = |xx: f64, yy: f64| img.get_pixel(xx as u32, yy as u32).0;
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    std::array::from_fn(|k| {
        let top = f64::from(a[k]) * (1.0 - fx) + f64::from(b[k]) * fx;
        let bot = f64::from(c[k]) * (1.0 - fx) + f64::from(d[k]) * fx;
        top * (1.0 - fy) + bot * fy
    })
}

/// One augmented view of `img` (see the module docs), the same for the same seed.
pub fn view(img: &RgbImage, seed: u64) -> RgbImage {
    let mut r = Rng(seed);
    let angle = uniform(&mut r, (0.0, 360.0)).to_radians();
    let scale = uniform(&mut r, SCALE);
    let gain: [f64; 3] = std::array::from_fn(|_| uniform(&mut r, GAIN));
    let offset = uniform(&mut r, OFFSET);
    let gamma = uniform(&mut r, GAMMA);
    let sat = uniform(&mut r, SATURATION);
    let sigma = if r.next_f64() < 0.5 {
        uniform(&mut r, BLUR_SIGMA)
    } else {
        0.0
    };
    let noise = uniform(&mut r, NOISE_SIGMA);
    let (w, h) = (img.width(), img.height());
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let (s, c) = angle.sin_cos();
    let mut out = RgbImage::new(w, h);
    for (x, y, p) in out.enumerate_pixels_mut() {
        // Inverse map: output pixel -> source position.
        let (dx, dy) = ((x as f64 + 0.5 - cx) / scale, (y as f64 + 0.5 - cy) / scale);
        let (sx, sy) = (c * dx + s * dy + cx - 0.5, -s * dx + c * dy + cy - 0.5);
        let v = sample(img, sx, sy);
        let grey = (v[0] + v[1] + v[2]) / 3.0;
        let px: [u8; 3] = std::array::from_fn(|k| {
            let sat_v = grey + (v[k] - grey) * sat;
            let lin = (sat_v * gain[k] + offset).clamp(0.0, 255.0) / 255.0;
            (lin.powf(gamma) * 255.0).round().clamp(0.0, 255.0) as u8
        });
        *p = Rgb(px);
    }
    if sigma > 0.3 {
        out = image::imageops::blur(&out, sigma as f32);
    }
    if noise > 0.0 {
        for p in out.pixels_mut() {
            for v in p.0.iter_mut() {
                *v = (f64::from(*v) + noise * normal(&mut r))
                    .round()
                    .clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn views_are_seeded_and_change_the_tile() {
        let img = RgbImage::from_fn(64, 64, |x, y| Rgb([(x * 4) as u8, (y * 4) as u8, 128]));
        let (a, b) = (view(&img, 3), view(&img, 3));
        assert_eq!(a, b);
        assert_ne!(a, view(&img, 4));
        assert_ne!(a, img);
        assert_eq!(a.dimensions(), img.dimensions());
    }
}
