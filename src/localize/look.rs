//! Where the camera looks: its optical axis's lean from straight down, when the attitude
//! is known (a gimbal's pitch in the photo's XMP, `--look-deg`, the flight controller's
//! attitude for a camera fixed to the airframe).
//!
//! A look is a rotation from the camera's axes (x right, y down the image, z along the
//! optical axis) to those of the same camera looking straight down with the same heading:
//! pitched `forward_deg` about its x axis (the optical axis toward the image's top edge),
//! then rolled `right_deg` about its y axis (toward the image's right edge), as
//! `cut-queries`' camera renders it. Knowing it, a photo's pixels can be turned into those
//! of that nadir camera (a homography `K R K^-1` of the image plane, the same for every
//! point whatever the ground): then a similarity maps them to the map and the principal
//! point to the camera's nadir, where the aircraft is. An error `e` in the look moves the
//! nadir by `h tan e` at height `h`.

use serde::Serialize;

use crate::error::{Error, Result};

/// Largest lean a photo is turned to nadir from: beyond, the turned frame stretches its far
/// side too much for features to match (such a photo keeps a homography fit).
pub const MAX_DEROTATE_DEG: f64 = 45.0;

/// Where the optical axis leans from straight down, degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Look {
    /// Toward the image's top edge (a gimbal's pitch + 90).
    pub forward_deg: f64,
    /// Toward the image's right edge.
    pub right_deg: f64,
}

/// A homography of the image plane, row-major.
pub type Homography = [f64; 9];

impl Look {
    /// Straight down.
    pub const NADIR: Look = Look {
        forward_deg: 0.0,
        right_deg: 0.0,
    };

    /// `FORWARD,RIGHT` degrees, each within ±80 (`flag` names the value in errors).
    pub fn parse(flag: &'static str, s: &str) -> Result<Look> {
        let [f, r] = crate::value::pair(flag, s, "FORWARD,RIGHT (two numbers, degrees)")?;
        Look::new(flag, f, r)
    }

    /// A look, each angle checked to be within ±80 degrees.
    pub fn new(flag: &'static str, forward_deg: f64, right_deg: f64) -> Result<Look> {
        use crate::value::{number, Bound::Incl};
        for v in [forward_deg, right_deg] {
            number(flag, v, Incl(-80.0), Incl(80.0))?;
        }
        Ok(Look {
            forward_deg,
            right_deg,
        })
    }

    /// The look of a gimbal pitched `pitch_deg` (-90 straight down; its roll, at nadir a
    /// turn about the optical axis, is the heading's business).
    pub fn from_gimbal_pitch(pitch_deg: f64) -> Look {
        Look {
            forward_deg: pitch_deg + 90.0,
            right_deg: 0.0,
        }
    }

    /// The angle between the optical axis and straight down, degrees.
    pub fn tilt_deg(&self) -> f64 {
        let a = self.axis();
        a[2].clamp(-1.0, 1.0).acos().to_degrees()
    }

    /// The rotation from this camera's axes to the nadir camera's.
    fn rotation(&self) -> [[f64; 3]; 3] {
        let (sp, cp) = self.forward_deg.to_radians().sin_cos();
        let (sr, cr) = self.right_deg.to_radians().sin_cos();
        // Rx(forward) * Ry(right).
        [
            [cr, 0.0, sr],
            [sp * sr, cp, -sp * cr],
            [-cp * sr, sp, cp * cr],
        ]
    }

    /// The optical axis in the nadir camera's axes.
    fn axis(&self) -> [f64; 3] {
        let r = self.rotation();
        [r[0][2], r[1][2], r[2][2]]
    }

    /// The homography from this camera's pixels to the nadir camera's, for a focal length
    /// `f` and principal point `c` in pixels (the same for both).
    pub fn derotation(&self, f: f64, c: (f64, f64)) -> Homography {
        let r = self.rotation();
        // K R K^-1 with K = [f 0 cx; 0 f cy; 0 0 1].
        let k = [[f, 0.0, c.0], [0.0, f, c.1], [0.0, 0.0, 1.0]];
        let k_inv = [
            [1.0 / f, 0.0, -c.0 / f],
            [0.0, 1.0 / f, -c.1 / f],
            [0.0, 0.0, 1.0],
        ];
        let m = mul(&mul(&k, &r), &k_inv);
        [
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        ]
    }

    /// Where the optical axis meets the ground from `height` above it: right and down the
    /// image from the nadir, in the units of `height`.
    pub fn centre_offset(&self, height: f64) -> (f64, f64) {
        let a = self.axis();
        (height * a[0] / a[2], height * a[1] / a[2])
    }
}

/// The camera's nadir from where its photo's centre lies (`lat`, `lon`): `height` metres up,
/// its image's top edge facing `heading_deg`, looking `look`.
pub fn nadir_from_centre(
    look: Look,
    height: f64,
    heading_deg: f64,
    lat: f64,
    lon: f64,
) -> (f64, f64) {
    let (right, down) = look.centre_offset(height);
    let (s, c) = heading_deg.to_radians().sin_cos();
    // The image's right is (cos, -sin) east/north, its down (-sin, -cos).
    let (e, n) = (right * c - down * s, -right * s - down * c);
    let d = e.hypot(n);
    if d < 1e-9 {
        return (lat, lon);
    }
    crate::geo::destination(lat, lon, e.atan2(n).to_degrees() + 180.0, d)
}

/// Applies a homography to a point; None at or beyond the horizon (the point would land
/// behind the nadir camera).
pub fn apply(h: &Homography, x: f64, y: f64) -> Option<(f64, f64)> {
    let w = h[6] * x + h[7] * y + h[8];
    (w > 1e-9).then(|| {
        (
            (h[0] * x + h[1] * y + h[2]) / w,
            (h[3] * x + h[4] * y + h[5]) / w,
        )
    })
}

fn mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// A look given for each query ([`Look::new`] with the file's value), as an input error.
pub fn checked(path: &std::path::Path, forward_deg: f64, right_deg: f64) -> Result<Look> {
    Look::new("look", forward_deg, right_deg).map_err(|e| Error::input(path, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::camera::{Camera, Pose, Shot};

    /// Ground points seen by `cut-queries`' tilted camera, turned to nadir by the look of
    /// its pitch and roll, lie where a nadir camera sees them: a similarity of the ground
    /// (scale f / h, the heading's turn) with the nadir at the principal point.
    #[test]
    fn derotated_pixels_are_a_nadir_cameras() {
        let cam = Camera::default();
        let (h, px) = (120.0, 800u32);
        for (pitch, roll, heading) in [(8.0, -6.0, 30.0), (-10.0, 10.0, 200.0), (0.0, 0.0, 0.0)] {
            let mut shot = Shot::draw(&cam, 1, 0);
            (shot.pitch_deg, shot.roll_deg) = (pitch, roll);
            let pose = Pose::new(&cam, &shot, heading, h, px);
            let f = f64::from(px) / 2.0 / (cam.hfov_deg.to_radians() / 2.0).tan();
            let c = f64::from(px) / 2.0;
            let look = Look::new("look", pitch, roll).unwrap();
            let d = look.derotation(f, (c, c));
            let (s, co) = f64::to_radians(heading).sin_cos();
            for (e, n) in [(0.0, 0.0), (20.0, -15.0), (-30.0, 40.0), (50.0, 10.0)] {
                let (u, v) = pose.pixel(e, n).unwrap();
                let (x, y) = apply(&d, u, v).unwrap();
                // The nadir camera's right is (cos, -sin) in east/north, its down
                // (-sin, -cos).
                let (right, down) = (e * co - n * s, -e * s - n * co);
                let (xe, ye) = (c + f / h * right, c + f / h * down);
                assert!((x - xe).hypot(y - ye) < 1e-6, "{x},{y} vs {xe},{ye}");
            }
            // The photo's centre sees the ground at the look's offset from the nadir.
            let (ox, oy) = look.centre_offset(h);
            let (e, n) = pose.ground(c, c).unwrap();
            let (right, down) = (e * co - n * s, -e * s - n * co);
            assert!((right - ox).hypot(down - oy) < 1e-6);
        }
    }

    /// A camera 100 m up pitched 10 degrees forward, facing east: its centre lies 17.6 m
    /// east of its nadir, which is found 17.6 m west of the centre.
    #[test]
    fn the_nadir_lies_behind_a_forward_look() {
        let look = Look::new("look", 10.0, 0.0).unwrap();
        let (lat, lon) = nadir_from_centre(look, 100.0, 90.0, 46.0, -92.0);
        let d = crate::geo::distance_m(46.0, -92.0, lat, lon);
        assert!((d - 100.0 * 10f64.to_radians().tan()).abs() < 0.01, "{d}");
        assert!(lon < -92.0 && (lat - 46.0).abs() < 1e-7);
        assert_eq!(
            nadir_from_centre(Look::NADIR, 100.0, 0.0, 46.0, -92.0),
            (46.0, -92.0)
        );
    }

    #[test]
    fn looks_parse_and_refuse() {
        let l = Look::parse("look-deg", "5,-3.5").unwrap();
        assert_eq!((l.forward_deg, l.right_deg), (5.0, -3.5));
        assert!((Look::NADIR.tilt_deg()).abs() < 1e-12);
        assert!((Look::parse("look-deg", "10,0").unwrap().tilt_deg() - 10.0).abs() < 1e-9);
        for bad in ["5", "a,b", "5,90", "NaN,0", "1,2,3"] {
            let e = Look::parse("look-deg", bad).unwrap_err().to_string();
            assert!(e.contains("look-deg"), "{e}");
        }
        assert_eq!(Look::from_gimbal_pitch(-90.0), Look::NADIR);
        assert!((Look::from_gimbal_pitch(-80.0).tilt_deg() - 10.0).abs() < 1e-9);
        assert!((Look::from_gimbal_pitch(0.0).tilt_deg() - 90.0).abs() < 1e-9);
    }
}
