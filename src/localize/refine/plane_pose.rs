//! The camera's pose over the ground from a homography: PnP on a plane.
//!
//! A homography `H` maps photo pixels to window pixels (the ground plane, north-up). Its
//! inverse `G` maps the plane to the photo, and with the intrinsics `K` (focal length `f`
//! and principal point `c`, pixels) `K^-1 G = s [r1 r2 t]`, the first two columns of the
//! camera's rotation and its translation (Zhang; Hartley and Zisserman 8.1.1). The two
//! columns are made orthonormal (the nearest such pair, symmetric in both), the scale is
//! their mean length, and the camera centre is `C = -R^T t`: its first two coordinates are
//! the camera's nadir on the plane, its third the height, in window pixels. The tilt is the
//! angle between the optical axis and the plane's normal.

/// The camera's nadir and height over the plane, in the plane's pixels, and its tilt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanePose {
    pub nadir: (f64, f64),
    pub height: f64,
    pub tilt_deg: f64,
}

/// The inverse of a 3 x 3 row-major matrix, None when singular.
pub(super) fn inverse(m: &[f64; 9]) -> Option<[f64; 9]> {
    let [a, b, c, d, e, f, g, h, i] = *m;
    let (ca, cb, cc) = (e * i - f * h, f * g - d * i, d * h - e * g);
    let det = a * ca + b * cb + c * cc;
    if !det.is_finite() || det.abs() < 1e-300 {
        return None;
    }
    let adj = [
        ca,
        c * h - b * i,
        b * f - c * e,
        cb,
        a * i - c * g,
        c * d - a * f,
        cc,
        b * g - a * h,
        a * e - b * d,
    ];
    Some(adj.map(|v| v / det))
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

fn unit(a: [f64; 3]) -> [f64; 3] {
    let n = norm(a);
    a.map(|v| v / n)
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// The pose of a camera with focal length `f` and principal point `c` (photo pixels) whose
/// photo `h` maps onto the plane; None for a degenerate homography.
pub fn plane_pose(h: &[f64; 9], f: f64, c: (f64, f64)) -> Option<PlanePose> {
    let g = inverse(h)?;
    // K^-1 G, column by column.
    let col = |j: usize| {
        let (x, y, w) = (g[j], g[3 + j], g[6 + j]);
        [(x - c.0 * w) / f, (y - c.1 * w) / f, w]
    };
    let (m1, m2, m3) = (col(0), col(1), col(2));
    let (n1, n2) = (norm(m1), norm(m2));
    if !(n1 > 0.0 && n2 > 0.0) {
        return None;
    }
    let s = 2.0 / (n1 + n2);
    // The nearest orthonormal pair: the bisectors of the two unit columns, turned 45
    // degrees apart.
    let (a, b) = (unit(m1), unit(m2));
    let p = unit([a[0] + b[0], a[1] + b[1], a[2] + b[2]]);
    let q = unit([a[0] - b[0], a[1] - b[1], a[2] - b[2]]);
    let k = std::f64::consts::FRAC_1_SQRT_2;
    let r1 = [0, 1, 2].map(|i| k * (p[i] + q[i]));
    let r2 = [0, 1, 2].map(|i| k * (p[i] - q[i]));
    let r3 = cross(r1, r2);
    let t = m3.map(|v| v * s);
    let pose = PlanePose {
        nadir: (-dot(r1, t), -dot(r2, t)),
        height: dot(r3, t).abs(),
        tilt_deg: r3[2].abs().clamp(0.0, 1.0).acos().to_degrees(),
    };
    (pose.nadir.0.is_finite() && pose.nadir.1.is_finite() && pose.height > 0.0).then_some(pose)
}

/// The focal length in pixels of a photo `width` pixels wide with horizontal field of view
/// `hfov_deg`.
pub fn focal_px(width: f64, hfov_deg: f64) -> f64 {
    width / 2.0 / (hfov_deg.to_radians() / 2.0).tan()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotation about x by `a`, then y by `b` (radians), row-major.
    fn rotation(a: f64, b: f64) -> [[f64; 3]; 3] {
        let (sa, ca) = a.sin_cos();
        let (sb, cb) = b.sin_cos();
        let rx = [[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]];
        let ry = [[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]];
        [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| rx[i][k] * ry[k][j]).sum()))
    }

    /// The photo-to-plane homography of a camera at `centre` (plane pixels, z down into
    /// the ground: the camera above it is at negative z) rotated by `r` from looking
    /// straight down with its top edge facing -v.
    fn homography(r: [[f64; 3]; 3], centre: [f64; 3], f: f64, c: (f64, f64)) -> [f64; 9] {
        let t: [f64; 3] = [0, 1, 2].map(|i| -(0..3).map(|k| r[i][k] * centre[k]).sum::<f64>());
        // G = K [r1 r2 t]
        let cols = [[r[0][0], r[1][0], r[2][0]], [r[0][1], r[1][1], r[2][1]], t];
        let mut g = [0.0; 9];
        for (j, m) in cols.iter().enumerate() {
            g[j] = f * m[0] + c.0 * m[2];
            g[3 + j] = f * m[1] + c.1 * m[2];
            g[6 + j] = m[2];
        }
        inverse(&g).unwrap()
    }

    #[test]
    fn the_camera_centre_is_recovered() {
        let (f, c) = (400.0, (320.0, 240.0));
        for (pitch, roll) in [(0.0, 0.0), (10.0, 0.0), (-7.0, 12.0), (25.0, -20.0)] {
            let r = rotation(f64::to_radians(pitch), f64::to_radians(roll));
            let centre = [512.0, 300.0, -250.0];
            let h = homography(r, centre, f, c);
            // Any scale and sign of the homography.
            let h = h.map(|v| -3.7 * v);
            let p = plane_pose(&h, f, c).unwrap();
            assert!(
                (p.nadir.0 - 512.0).abs() < 1e-6 && (p.nadir.1 - 300.0).abs() < 1e-6,
                "{pitch} {roll}: {:?}",
                p.nadir
            );
            assert!((p.height - 250.0).abs() < 1e-6);
            let tilt = (r[2][2]).acos().to_degrees();
            assert!((p.tilt_deg - tilt).abs() < 1e-6, "{} vs {tilt}", p.tilt_deg);
        }
    }

    /// A nadir camera's nadir is where its principal point lands.
    #[test]
    fn a_nadir_camera_sits_over_its_centre() {
        let (f, c) = (300.0, (200.0, 200.0));
        let h = homography(rotation(0.0, 0.0), [100.0, 80.0, -120.0], f, c);
        let p = plane_pose(&h, f, c).unwrap();
        let w = h[6] * c.0 + h[7] * c.1 + h[8];
        let at = (
            (h[0] * c.0 + h[1] * c.1 + h[2]) / w,
            (h[3] * c.0 + h[4] * c.1 + h[5]) / w,
        );
        assert!((p.nadir.0 - at.0).abs() < 1e-9 && (p.nadir.1 - at.1).abs() < 1e-9);
        assert!(p.tilt_deg < 1e-6);
        assert!(plane_pose(&[0.0; 9], f, c).is_none());
        assert!((focal_px(200.0, 90.0) - 100.0).abs() < 1e-9);
    }
}
