//! The camera of `cut-queries`: queries that look like photos rather than crops.
//!
//! A pinhole camera `altitude` metres above its nadir point (the query's truth, where a
//! GNSS puts the aircraft), `hfov` wide, looking down with its top edge facing the heading,
//! then pitched and rolled (about the camera's own x and y axes) by up to `tilt` degrees
//! each, with radial distortion `x_d = x_u (1 + k1 r^2 + k2 r^4)` in normalised image
//! coordinates. Every output pixel's ray is followed to the ground plane; the ground is
//! sampled (bilinear) from a north-up window that GDAL's warper cuts from the mosaic at
//! twice the nadir ground resolution. Then, in the order a camera and its pipeline apply
//! them: Gaussian blur (`blur` px sigma), exposure, white balance and gamma jitter
//! (`photometric`), and optionally the frame **rectified** as another tool delivers it: the
//! image draped back on the ground plane, north-up at the nadir ground resolution, on the
//! canvas that bounds the camera's view, black (no-data) outside it. A rectified frame has
//! no camera left in it, so its truth is the ground at the canvas centre (the nadir is
//! recorded beside it). The
//! footprint the localizer is told is the true one times `1 + e`, `e` uniform within
//! `±footprint_error` (a barometric altitude is off by 10-20%).
//!
//! All random parts of a shot come from a generator seeded by the set's seed and the
//! candidate's draw number, so the positions and headings of a seed are those of the same
//! seed without the camera (a candidate the camera's wider view rejects aside).

use image::RgbImage;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo;
use crate::mosaic::{self, Resampling};

/// The camera and its pipeline.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Camera {
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Largest pitch and roll, degrees (each uniform within ±this).
    pub tilt_deg: f64,
    /// Radial distortion coefficients.
    pub k1: f64,
    pub k2: f64,
    /// Largest relative error of the footprint the localizer is told.
    pub footprint_error: f64,
    /// Largest error of the look (pitch and roll) the localizer is told, degrees, per axis.
    pub look_error_deg: f64,
    /// Gaussian blur sigma, output pixels (0: none).
    pub blur_px: f64,
    pub jpeg_quality: u8,
    pub photometric: bool,
    pub rectified: bool,
}

/// Default horizontal field of view (a DJI Mavic 3 or Phantom 4 wide camera is 70-84).
pub const DEFAULT_HFOV_DEG: f64 = 70.0;
/// JPEG quality of the written queries.
pub const DEFAULT_JPEG_QUALITY: u8 = 95;
/// Largest tilt accepted: beyond it the far edge nears the horizon.
pub const MAX_TILT_DEG: f64 = 30.0;
/// Largest angle from nadir of any ray of a shot (its corner at the largest tilt).
const MAX_RAY_DEG: f64 = 75.0;
/// Largest side of a rectified canvas, pixels.
const MAX_CANVAS_PX: f64 = 4096.0;
/// Photometric jitter: gamma `exp(±0.2)`, exposure `2^(±0.5)`, each channel's gain
/// `exp(±0.08)`.
const GAMMA_LOG: f64 = 0.2;
const EXPOSURE_EV: f64 = 0.5;
const WHITE_BALANCE_LOG: f64 = 0.08;

impl Default for Camera {
    fn default() -> Self {
        Camera {
            hfov_deg: DEFAULT_HFOV_DEG,
            tilt_deg: 0.0,
            k1: 0.0,
            k2: 0.0,
            footprint_error: 0.0,
            look_error_deg: 0.0,
            blur_px: 0.0,
            jpeg_quality: DEFAULT_JPEG_QUALITY,
            photometric: false,
            rectified: false,
        }
    }
}

impl Camera {
    /// Whether the camera changes anything but the JPEG quality: without, queries are the
    /// plain squares (GDAL's cubic crop, at that quality).
    pub fn is_plain(&self) -> bool {
        Camera {
            hfov_deg: self.hfov_deg,
            jpeg_quality: self.jpeg_quality,
            ..Camera::default()
        } == *self
    }

    /// Refuses values outside their ranges, naming the flag.
    pub fn check(&self) -> Result<()> {
        let bad = |flag: &'static str, v: f64, why: &str| Err(Error::invalid(flag, v, why));
        if !(self.hfov_deg > 1.0 && self.hfov_deg < 150.0) {
            return bad("hfov-deg", self.hfov_deg, "must be within 1..150 degrees");
        }
        if !(0.0..=MAX_TILT_DEG).contains(&self.tilt_deg) {
            return bad("tilt-deg", self.tilt_deg, "must be within 0..=30 degrees");
        }
        // The corner ray of the most tilted shot must stay well below the horizon.
        let corner = ((self.hfov_deg.to_radians() / 2.0).tan() * std::f64::consts::SQRT_2).atan();
        let tilt = (self.tilt_deg.to_radians().tan() * std::f64::consts::SQRT_2).atan();
        if (corner + tilt).to_degrees() > MAX_RAY_DEG {
            let (flag, value) = if self.tilt_deg > 0.0 {
                ("tilt-deg", self.tilt_deg)
            } else {
                ("hfov-deg", self.hfov_deg)
            };
            return Err(Error::invalid(
                flag,
                value,
                format!(
                    "puts the frame's corner {:.0} degrees off nadir (--hfov-deg {}, --tilt-deg {}), beyond {MAX_RAY_DEG}: the view would reach the horizon",
                    (corner + tilt).to_degrees(),
                    self.hfov_deg,
                    self.tilt_deg
                ),
            ));
        }
        for (v, name) in [(self.k1, "K1"), (self.k2, "K2")] {
            if !(v.is_finite() && v.abs() <= 1.0) {
                return Err(Error::invalid(
                    "distortion",
                    v,
                    format!("{name} must be within -1..=1"),
                ));
            }
        }
        if !(0.0..=10.0).contains(&self.look_error_deg) {
            return bad(
                "look-error",
                self.look_error_deg,
                "must be within 0..=10 degrees",
            );
        }
        if !(0.0..=0.5).contains(&self.footprint_error) {
            return bad(
                "footprint-error",
                self.footprint_error * 100.0,
                "must be within 0..=50 percent",
            );
        }
        if !(0.0..=20.0).contains(&self.blur_px) {
            return bad("blur", self.blur_px, "must be within 0..=20 pixels");
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return bad(
                "jpeg-quality",
                f64::from(self.jpeg_quality),
                "must be within 1..=100",
            );
        }
        self.check_distortion()
    }

    /// Distortion must map the undistorted rays monotonically onto every radius up to the
    /// image's corner (a fold, or a curve that turns back before the corner, leaves pixels
    /// without a ray or with two).
    fn check_distortion(&self) -> Result<()> {
        let corner = (self.hfov_deg.to_radians() / 2.0).tan() * std::f64::consts::SQRT_2;
        let d = |r: f64| r * (1.0 + self.k1 * r * r + self.k2 * r.powi(4));
        let slope = |r: f64| 1.0 + 3.0 * self.k1 * r * r + 5.0 * self.k2 * r.powi(4);
        let mut r = 0.0;
        while d(r) < corner {
            if slope(r) <= 0.05 || r > 10.0 * corner {
                return Err(Error::invalid(
                    "distortion",
                    format!("{},{}", self.k1, self.k2),
                    "folds before the image's corners at this field of view (too strong)",
                ));
            }
            r += corner / 200.0;
        }
        Ok(())
    }
}

/// SplitMix64: a small seeded generator, the same sequence everywhere.
pub(super) struct Rng(pub(super) u64);

impl Rng {
    pub(super) fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform within ±`a`.
    fn symmetric(&mut self, a: f64) -> f64 {
        (2.0 * self.next_f64() - 1.0) * a
    }
}

/// The random parts of one shot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shot {
    pub pitch_deg: f64,
    pub roll_deg: f64,
    /// The told footprint per true footprint.
    pub told: f64,
    /// The look the localizer is told: pitch and roll, each off by up to the camera's
    /// `look_error_deg`.
    pub told_look: (f64, f64),
    gamma: f64,
    gains: [f64; 3],
}

impl Shot {
    /// The shot of draw number `draw` of a set seeded `seed`.
    pub fn draw(cam: &Camera, seed: u64, draw: u64) -> Shot {
        let mut r = Rng(seed ^ draw.wrapping_add(1).wrapping_mul(0xD1B5_4A32_D192_ED03));
        let pitch_deg = r.symmetric(cam.tilt_deg);
        let roll_deg = r.symmetric(cam.tilt_deg);
        let told = 1.0 + r.symmetric(cam.footprint_error);
        let (gamma, gains) = if cam.photometric {
            let gamma = r.symmetric(GAMMA_LOG).exp();
            let exposure = r.symmetric(EXPOSURE_EV).exp2();
            let g = [0; 3].map(|_| exposure * r.symmetric(WHITE_BALANCE_LOG).exp());
            (gamma, g)
        } else {
            (1.0, [1.0; 3])
        };
        // Drawn last, so that the draws above are those of a camera without it.
        let told_look = (
            pitch_deg + r.symmetric(cam.look_error_deg),
            roll_deg + r.symmetric(cam.look_error_deg),
        );
        Shot {
            pitch_deg,
            roll_deg,
            told,
            told_look,
            gamma,
            gains,
        }
    }
}

/// A camera placed: rotation from camera axes (x right, y down the image, z along the
/// optical axis) to ground axes (east, north, up), height, focal length and principal
/// point in pixels, distortion.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    r: [[f64; 3]; 3],
    h: f64,
    f: f64,
    c: f64,
    k1: f64,
    k2: f64,
}

impl Pose {
    /// The camera of `cam` for a `px`-pixel square image at `altitude_m`, top edge facing
    /// `heading_deg`, tilted as `shot` says.
    pub fn new(cam: &Camera, shot: &Shot, heading_deg: f64, altitude_m: f64, px: u32) -> Pose {
        let (s, c) = heading_deg.to_radians().sin_cos();
        // Nadir: x (right) = (cos, -sin, 0), y (down the image) = (-sin, -cos, 0), z down.
        let base = [[c, -s, 0.0], [-s, -c, 0.0], [0.0, 0.0, -1.0]];
        let (sp, cp) = shot.pitch_deg.to_radians().sin_cos();
        let (sr, cr) = shot.roll_deg.to_radians().sin_cos();
        // Pitch about the camera's x axis, then roll about its y axis: columns of the
        // camera-to-ground rotation are the camera axes in ground coordinates.
        let rx = [[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]];
        let ry = [[cr, 0.0, sr], [0.0, 1.0, 0.0], [-sr, 0.0, cr]];
        let cols = mat_mul(&mat_mul(&transpose(&base), &rx), &ry);
        let half = f64::from(px) / 2.0;
        Pose {
            r: cols,
            h: altitude_m,
            f: half / (cam.hfov_deg.to_radians() / 2.0).tan(),
            c: half,
            k1: cam.k1,
            k2: cam.k2,
        }
    }

    /// The ground point (east, north metres from the nadir) that pixel position (`u`, `v`)
    /// sees (pixel centres at +0.5), None at or above the horizon.
    pub fn ground(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let (xd, yd) = ((u - self.c) / self.f, (v - self.c) / self.f);
        let (xu, yu) = match self.undistort(xd.hypot(yd)) {
            Some(s) => (xd * s, yd * s),
            None => return None,
        };
        let m = &self.r;
        let d = [0, 1, 2].map(|i| m[i][0] * xu + m[i][1] * yu + m[i][2]);
        (d[2] < -1e-6).then(|| {
            let t = self.h / -d[2];
            (t * d[0], t * d[1])
        })
    }

    /// The factor from a distorted radius `rd` to its undistorted one (Newton on
    /// `r (1 + k1 r^2 + k2 r^4) = rd`); None when it does not converge.
    fn undistort(&self, rd: f64) -> Option<f64> {
        if rd < 1e-12 || (self.k1 == 0.0 && self.k2 == 0.0) {
            return Some(1.0);
        }
        let mut r = rd;
        for _ in 0..30 {
            let (r2, r4) = (r * r, r.powi(4));
            let f = r * (1.0 + self.k1 * r2 + self.k2 * r4) - rd;
            let df = 1.0 + 3.0 * self.k1 * r2 + 5.0 * self.k2 * r4;
            if df <= 0.0 {
                return None;
            }
            let step = f / df;
            r -= step;
            if step.abs() < 1e-12 * rd.max(1.0) {
                return (r > 0.0).then_some(r / rd);
            }
        }
        None
    }

    /// The pixel position that sees ground point (`e`, `n`), None behind the camera.
    pub fn pixel(&self, e: f64, n: f64) -> Option<(f64, f64)> {
        let p = [e, n, -self.h];
        let m = &self.r;
        let q = [0, 1, 2].map(|j| m[0][j] * p[0] + m[1][j] * p[1] + m[2][j] * p[2]);
        (q[2] > 1e-9).then(|| {
            let (xu, yu) = (q[0] / q[2], q[1] / q[2]);
            let r2 = xu * xu + yu * yu;
            let g = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
            (self.c + self.f * xu * g, self.c + self.f * yu * g)
        })
    }
}

fn transpose(a: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| a[j][i]))
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// What one rendered shot gives: the image (None when its view touches no-data), its
/// heading as the image shows it, and the footprint the localizer is told.
pub struct Rendered {
    pub image: RgbImage,
    /// Heading of the image's top edge (0 for a rectified, north-up canvas).
    pub heading_deg: f64,
    /// Ground width of the image, metres: the pinhole's at nadir (`2 h tan(hfov / 2)`,
    /// distortion aside) or the rectified canvas's.
    pub footprint_m: f64,
    /// Where the image's centre lies, east and north metres from the nadir: (0, 0) but for
    /// a rectified frame, whose canvas bounds the view.
    pub centre_m: (f64, f64),
}

/// Where to render: the mosaic and the nadir point.
pub struct Scene<'a> {
    pub sources: &'a [std::path::PathBuf],
    pub info: &'a mosaic::MosaicInfo,
    pub fill_rgb: Option<[u8; 3]>,
    pub lat: f64,
    pub lon: f64,
}

/// Renders the shot of `cam` at `scene`, `heading_deg`, `footprint_m` wide at nadir, `px`
/// square; None when the camera sees no-data.
pub fn render(
    cam: &Camera,
    shot: &Shot,
    scene: &Scene,
    heading_deg: f64,
    footprint_m: f64,
    px: u32,
) -> Result<Option<Rendered>> {
    let altitude = footprint_m / 2.0 / (cam.hfov_deg.to_radians() / 2.0).tan();
    let pose = Pose::new(cam, shot, heading_deg, altitude, px);
    let n = px as usize;
    let mut ground = Vec::with_capacity(n * n);
    for v in 0..n {
        for u in 0..n {
            match pose.ground(u as f64 + 0.5, v as f64 + 0.5) {
                Some(g) => ground.push(g),
                None => return Ok(None),
            }
        }
    }
    let reach = ground
        .iter()
        .fold(0.0f64, |m, &(e, n)| m.max(e.abs()).max(n.abs()));
    let gsd = footprint_m / f64::from(px);
    let win = GroundWindow::cut(scene, reach + 2.0 * gsd, gsd / 2.0)?;
    let mut rgb = Vec::with_capacity(n * n * 3);
    for &(e, no) in &ground {
        match win.sample(e, no) {
            Some(p) => rgb.extend_from_slice(&p),
            None => return Ok(None),
        }
    }
    let mut image = RgbImage::from_raw(px, px, rgb).expect("size matches");
    if cam.blur_px > 0.0 {
        image = image::imageops::blur(&image, cam.blur_px as f32);
    }
    photometric(&mut image, shot);
    if cam.rectified {
        let (canvas, centre) = rectify(&image, &pose, &Extent::of(&ground), gsd);
        let w = f64::from(canvas.width()) * gsd;
        return Ok(Some(Rendered {
            image: canvas,
            heading_deg: 0.0,
            footprint_m: w,
            centre_m: centre,
        }));
    }
    Ok(Some(Rendered {
        image,
        heading_deg: geo::wrap_deg(heading_deg),
        footprint_m,
        centre_m: (0.0, 0.0),
    }))
}

/// The ground box a view covers: west, south, east, north, metres from the nadir.
struct Extent([f64; 4]);

impl Extent {
    fn of(ground: &[(f64, f64)]) -> Extent {
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for &(e, n) in ground {
            b = [b[0].min(e), b[1].min(n), b[2].max(e), b[3].max(n)];
        }
        Extent(b)
    }
}

/// A north-up window of the mosaic around the nadir, `2 * reach` metres wide.
struct GroundWindow {
    win: mosaic::Window,
    reach: f64,
    res: f64,
}

impl GroundWindow {
    /// Cut at `res` metres per pixel (at most 2048 px).
    fn cut(scene: &Scene, reach: f64, res: f64) -> Result<GroundWindow> {
        let size = ((2.0 * reach / res).ceil() as usize).clamp(8, 2048);
        let res = 2.0 * reach / size as f64;
        let side = 2.0 * reach / scene.lat.to_radians().cos();
        let win = mosaic::warp_rotated(
            scene.sources,
            geo::to_mercator(scene.lat, scene.lon),
            side,
            0.0,
            size,
            Resampling::Cubic,
            scene.info.rgb_bands,
            scene.fill_rgb,
        )?;
        Ok(GroundWindow { win, reach, res })
    }

    /// The colour at ground point (`e`, `n`), bilinear; None where it touches no-data.
    fn sample(&self, e: f64, n: f64) -> Option<[u8; 3]> {
        let x = (e + self.reach) / self.res - 0.5;
        let y = (self.reach - n) / self.res - 0.5;
        bilinear(
            &self.win.rgb,
            Some(&self.win.valid),
            self.win.size,
            self.win.size,
            x,
            y,
        )
    }
}

/// Bilinear sample of a row-major RGB image at pixel position (`x`, `y`) (pixel centres at
/// integers; positions past the edge take the edge's pixels), None where a neighbour is
/// invalid.
fn bilinear(
    rgb: &[u8],
    valid: Option<&[bool]>,
    w: usize,
    h: usize,
    x: f64,
    y: f64,
) -> Option<[u8; 3]> {
    let (x, y) = (x.clamp(-0.5, w as f64 - 0.5), y.clamp(-0.5, h as f64 - 0.5));
    let (x0, y0) = (x.floor().max(0.0) as usize, y.floor().max(0.0) as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (
        (x - x0 as f64).clamp(0.0, 1.0),
        (y - y0 as f64).clamp(0.0, 1.0),
    );
    let idx = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)].map(|(a, b)| b * w + a);
    if let Some(v) = valid {
        if idx.iter().any(|&i| !v[i]) {
            return None;
        }
    }
    let wts = [
        (1.0 - fx) * (1.0 - fy),
        fx * (1.0 - fy),
        (1.0 - fx) * fy,
        fx * fy,
    ];
    Some([0, 1, 2].map(|k| {
        let s: f64 = idx
            .iter()
            .zip(wts)
            .map(|(&i, wt)| wt * f64::from(rgb[i * 3 + k]))
            .sum();
        s.round().clamp(0.0, 255.0) as u8
    }))
}

/// Exposure and white balance (linear gains), then gamma.
fn photometric(img: &mut RgbImage, shot: &Shot) {
    if shot.gamma == 1.0 && shot.gains == [1.0; 3] {
        return;
    }
    let lut: Vec<[u8; 256]> = shot
        .gains
        .iter()
        .map(|g| {
            let mut t = [0u8; 256];
            for (v, o) in t.iter_mut().enumerate() {
                let x = (g * v as f64 / 255.0).clamp(0.0, 1.0).powf(shot.gamma);
                *o = (x * 255.0).round() as u8;
            }
            t
        })
        .collect();
    for p in img.pixels_mut() {
        for k in 0..3 {
            p.0[k] = lut[k][p.0[k] as usize];
        }
    }
}

/// The image draped on the ground, north-up at `gsd`, on the canvas that bounds the view
/// (`extent`), black outside the camera's view; and the canvas centre, metres east and
/// north of the nadir.
fn rectify(img: &RgbImage, pose: &Pose, extent: &Extent, gsd: f64) -> (RgbImage, (f64, f64)) {
    let [w0, s0, e0, n0] = extent.0;
    let (cw, ch) = (
        ((e0 - w0) / gsd).ceil().clamp(1.0, MAX_CANVAS_PX) as u32,
        ((n0 - s0) / gsd).ceil().clamp(1.0, MAX_CANVAS_PX) as u32,
    );
    let centre = ((w0 + e0) / 2.0, (s0 + n0) / 2.0);
    let (w, h) = (img.width() as usize, img.height() as usize);
    let canvas = RgbImage::from_fn(cw, ch, |i, j| {
        let e = centre.0 + (f64::from(i) + 0.5 - f64::from(cw) / 2.0) * gsd;
        let no = centre.1 - (f64::from(j) + 0.5 - f64::from(ch) / 2.0) * gsd;
        let inside = pose
            .pixel(e, no)
            .filter(|&(u, v)| (0.0..w as f64).contains(&u) && (0.0..h as f64).contains(&v));
        let p = inside.and_then(|(u, v)| bilinear(img.as_raw(), None, w, h, u - 0.5, v - 0.5));
        image::Rgb(p.unwrap_or([0, 0, 0]))
    });
    (canvas, centre)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera::default()
    }

    /// A nadir camera sees the centre at the nadir, the top edge's middle in the heading's
    /// direction, and a footprint of 2 h tan(hfov / 2).
    #[test]
    fn nadir_pose_looks_down_the_heading() {
        let shot = Shot::draw(&cam(), 1, 0);
        assert_eq!((shot.pitch_deg, shot.roll_deg, shot.told), (0.0, 0.0, 1.0));
        let h = 100.0;
        let half_w = h * (35f64).to_radians().tan();
        for heading in [0.0, 90.0, 200.0] {
            let p = Pose::new(&cam(), &shot, heading, h, 200);
            let (e, n) = p.ground(100.0, 100.0).unwrap();
            assert!(e.abs() < 1e-9 && n.abs() < 1e-9);
            let (e, n) = p.ground(100.0, 0.0).unwrap();
            let (s, c) = f64::to_radians(heading).sin_cos();
            assert!(
                (e - half_w * s).abs() < 1e-6 && (n - half_w * c).abs() < 1e-6,
                "{e} {n}"
            );
        }
    }

    /// `pixel` inverts `ground` with tilt and distortion.
    #[test]
    fn pixel_inverts_ground() {
        let c = Camera {
            tilt_deg: 12.0,
            k1: -0.12,
            k2: 0.02,
            ..cam()
        };
        c.check().unwrap();
        for draw in 0..5 {
            let shot = Shot::draw(&c, 3, draw);
            let p = Pose::new(&c, &shot, 37.0 * draw as f64, 80.0, 300);
            for (u, v) in [(0.5, 0.5), (150.0, 150.0), (299.5, 10.0), (40.0, 260.0)] {
                let (e, n) = p.ground(u, v).unwrap();
                let (u2, v2) = p.pixel(e, n).unwrap();
                assert!(
                    (u - u2).abs() < 1e-6 && (v - v2).abs() < 1e-6,
                    "{u},{v} -> {u2},{v2}"
                );
            }
        }
    }

    /// A camera pitched forward (top edge up) by t sees its centre ahead of the nadir by
    /// h tan t.
    #[test]
    fn pitch_moves_the_centre_by_h_tan_t() {
        let shot = Shot {
            pitch_deg: 10.0,
            roll_deg: 0.0,
            told: 1.0,
            told_look: (10.0, 0.0),
            gamma: 1.0,
            gains: [1.0; 3],
        };
        let p = Pose::new(&cam(), &shot, 0.0, 100.0, 200);
        let (e, n) = p.ground(100.0, 100.0).unwrap();
        assert!(e.abs() < 1e-9);
        assert!(
            (n.abs() - 100.0 * 10f64.to_radians().tan()).abs() < 1e-6,
            "{n}"
        );
    }

    /// Seeded: the same draw gives the same shot; another draw another; all within range.
    #[test]
    fn shots_are_seeded_and_bounded() {
        let c = Camera {
            tilt_deg: 10.0,
            footprint_error: 0.15,
            photometric: true,
            ..cam()
        };
        let with_look = Camera {
            look_error_deg: 1.0,
            ..c.clone()
        };
        assert_eq!(Shot::draw(&c, 7, 3), Shot::draw(&c, 7, 3));
        assert_ne!(Shot::draw(&c, 7, 3), Shot::draw(&c, 7, 4));
        for d in 0..200 {
            let s = Shot::draw(&c, 7, d);
            assert!(s.pitch_deg.abs() <= 10.0 && s.roll_deg.abs() <= 10.0);
            assert!((0.85..=1.15).contains(&s.told));
            assert!((0.8..1.25).contains(&s.gamma));
            assert_eq!(s.told_look, (s.pitch_deg, s.roll_deg));
            // The look's error changes nothing else of the shot.
            let l = Shot::draw(&with_look, 7, d);
            assert_eq!(
                (l.pitch_deg, l.roll_deg, l.told, l.gamma),
                (s.pitch_deg, s.roll_deg, s.told, s.gamma)
            );
            assert!((l.told_look.0 - l.pitch_deg).abs() <= 1.0);
            assert!((l.told_look.1 - l.roll_deg).abs() <= 1.0);
        }
    }

    #[test]
    fn bad_values_name_their_flag() {
        let cases = [
            (
                Camera {
                    tilt_deg: 45.0,
                    ..cam()
                },
                "tilt-deg",
            ),
            (Camera { k1: -0.9, ..cam() }, "distortion"),
            (
                Camera {
                    footprint_error: 0.8,
                    ..cam()
                },
                "footprint-error",
            ),
            (
                Camera {
                    look_error_deg: 12.0,
                    ..cam()
                },
                "look-error",
            ),
            (
                Camera {
                    jpeg_quality: 0,
                    ..cam()
                },
                "jpeg-quality",
            ),
            (
                Camera {
                    hfov_deg: 170.0,
                    ..cam()
                },
                "hfov-deg",
            ),
        ];
        for (c, flag) in cases {
            let e = c.check().unwrap_err().to_string();
            assert!(e.contains(flag), "{e}");
        }
        assert!(cam().is_plain());
        assert!(!Camera {
            blur_px: 1.0,
            ..cam()
        }
        .is_plain());
    }

    /// Rectified: the view's footprint keeps the image, outside it is black.
    #[test]
    fn rectified_canvas_is_black_outside_the_view() {
        let img = RgbImage::from_pixel(100, 100, image::Rgb([200, 150, 100]));
        let shot = Shot::draw(&cam(), 1, 0);
        let p = Pose::new(&cam(), &shot, 45.0, 50.0, 100);
        let gsd = 2.0 * 50.0 * (35f64).to_radians().tan() / 100.0;
        let ground: Vec<_> = [(0.0, 0.0), (100.0, 0.0), (0.0, 100.0), (100.0, 100.0)]
            .iter()
            .map(|&(u, v)| p.ground(u, v).unwrap())
            .collect();
        let (c, centre) = rectify(&img, &p, &Extent::of(&ground), gsd);
        assert!((141..=143).contains(&c.width()), "{}", c.width());
        assert!(centre.0.abs() < 1e-9 && centre.1.abs() < 1e-9, "{centre:?}");
        let mid = c.width() / 2;
        assert_eq!(c.get_pixel(mid, mid).0, [200, 150, 100]);
        assert_eq!(c.get_pixel(2, 2).0, [0, 0, 0]);
        assert_eq!(
            c.get_pixel(mid, 3).0,
            [200, 150, 100],
            "a corner points north"
        );
    }
}
