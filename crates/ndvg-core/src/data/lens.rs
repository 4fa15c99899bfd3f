//! Lens distortion of real cameras, on normalised image coordinates (the pinhole point
//! (x, y) on the plane one focal length in front of the camera):
//! - the radial-tangential model (OpenCV's `OPENCV`/`FULL_OPENCV` without the rational part,
//!   as the Nerfies/HyperNeRF camera and nerfstudio's `OPENCV` camera use it): radial terms
//!   k1..k4 in r^2, tangential p1, p2;
//! - the equidistant fisheye model (nerfstudio's `OPENCV_FISHEYE`): the angle from the axis
//!   theta becomes theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8).
//!
//! `distort` maps where a ray points to where the lens images it; `undistort` inverts it by
//! Newton's method from the distorted point, the way the Nerfies camera builds its rays, and
//! says when it does not converge. In f64: the loaders build rays and boxes from it, and a
//! GPU version is checked against it.

use serde::{Deserialize, Serialize};

/// A camera's lens distortion (`None`: an ideal pinhole).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Distortion {
    #[default]
    None,
    RadialTangential {
        k1: f64,
        k2: f64,
        k3: f64,
        #[serde(default)]
        k4: f64,
        p1: f64,
        p2: f64,
    },
    Fisheye {
        k1: f64,
        k2: f64,
        k3: f64,
        k4: f64,
    },
}

/// Newton steps `undistort` takes at most; it converges in a handful where the model is
/// invertible.
const MAX_ITERATIONS: usize = 20;
/// How close `distort(undistort(p))` must come to `p` (normalised units: 1e-10 is a
/// hundred-millionth of a pixel at a focal length of 1000 px).
const TOLERANCE: f64 = 1e-10;

impl Distortion {
    pub fn is_none(&self) -> bool {
        *self == Distortion::None
    }

    /// Where the lens images the pinhole point (x, y).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        self.distort_with_jacobian(x, y).0
    }

    /// `distort` and its Jacobian [[dxd/dx, dxd/dy], [dyd/dx, dyd/dy]].
    pub fn distort_with_jacobian(&self, x: f64, y: f64) -> ((f64, f64), [[f64; 2]; 2]) {
        match *self {
            Distortion::None => ((x, y), [[1.0, 0.0], [0.0, 1.0]]),
            Distortion::RadialTangential {
                k1,
                k2,
                k3,
                k4,
                p1,
                p2,
            } => {
                let r2 = x * x + y * y;
                let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)));
                // d radial / d r2
                let dr = k1 + r2 * (2.0 * k2 + r2 * (3.0 * k3 + r2 * 4.0 * k4));
                let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                let yd = y * radial + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y);
                let j = [
                    [
                        radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x,
                        2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y,
                    ],
                    [
                        2.0 * x * y * dr + 2.0 * p2 * y + 2.0 * p1 * x,
                        radial + 2.0 * y * y * dr + 2.0 * p2 * x + 6.0 * p1 * y,
                    ],
                ];
                ((xd, yd), j)
            }
            Distortion::Fisheye { k1, k2, k3, k4 } => {
                let r = (x * x + y * y).sqrt();
                let (theta_d, dtheta_d) = fisheye_angle(r.atan(), [k1, k2, k3, k4]);
                if r < 1e-12 {
                    // theta_d / r -> 1 at the centre.
                    return ((x, y), [[1.0, 0.0], [0.0, 1.0]]);
                }
                // xd = x s(r) with s = theta_d(atan r) / r.
                let s = theta_d / r;
                let ds_dr = (dtheta_d / (1.0 + r * r) - s) / r;
                let j = [
                    [s + x * ds_dr * x / r, x * ds_dr * y / r],
                    [y * ds_dr * x / r, s + y * ds_dr * y / r],
                ];
                ((x * s, y * s), j)
            }
        }
    }

    /// The pinhole point the lens images at (xd, yd), or `None` where Newton's method does not
    /// reach it (outside the region where the model is invertible).
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        if !(xd.is_finite() && yd.is_finite()) {
            return None;
        }
        match *self {
            Distortion::None => Some((xd, yd)),
            Distortion::RadialTangential { .. } => {
                let (mut x, mut y) = (xd, yd);
                for _ in 0..MAX_ITERATIONS {
                    let ((fx, fy), [[a, b], [c, d]]) = self.distort_with_jacobian(x, y);
                    let (ex, ey) = (fx - xd, fy - yd);
                    if ex.abs().max(ey.abs()) <= TOLERANCE {
                        // A root past the radius where the lens folds back (the map reverses
                        // orientation there) is no ray of the image.
                        return (a * d - b * c > 0.0 && x * xd + y * yd >= 0.0).then_some((x, y));
                    }
                    let det = a * d - b * c;
                    if det.abs() < 1e-12 || !det.is_finite() {
                        return None;
                    }
                    x -= (d * ex - b * ey) / det;
                    y -= (a * ey - c * ex) / det;
                }
                None
            }
            Distortion::Fisheye { k1, k2, k3, k4 } => {
                let rd = (xd * xd + yd * yd).sqrt();
                if rd < 1e-12 {
                    return Some((xd, yd));
                }
                // Solve theta_d(theta) = rd for theta in [0, pi/2).
                let mut theta = rd.min(1.5);
                for _ in 0..MAX_ITERATIONS {
                    let (td, dtd) = fisheye_angle(theta, [k1, k2, k3, k4]);
                    let e = td - rd;
                    if e.abs() <= TOLERANCE {
                        break;
                    }
                    if dtd <= 0.0 || !dtd.is_finite() {
                        return None;
                    }
                    theta -= e / dtd;
                }
                let (td, _) = fisheye_angle(theta, [k1, k2, k3, k4]);
                if (td - rd).abs() > TOLERANCE
                    || !(0.0..std::f64::consts::FRAC_PI_2).contains(&theta)
                {
                    return None;
                }
                let s = theta.tan() / rd;
                Some((xd * s, yd * s))
            }
        }
    }
}

/// theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8) and its derivative in theta.
fn fisheye_angle(theta: f64, [k1, k2, k3, k4]: [f64; 4]) -> (f64, f64) {
    let t2 = theta * theta;
    let poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)));
    let dpoly = t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)));
    (theta * poly, 1.0 + dpoly)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lenses at the magnitudes phone and action cameras have (COLMAP and Nerfies fits).
    fn lenses() -> Vec<Distortion> {
        vec![
            Distortion::None,
            // A phone's main camera: mild barrel.
            Distortion::RadialTangential {
                k1: 0.12,
                k2: -0.28,
                k3: 0.1,
                k4: 0.0,
                p1: 0.0012,
                p2: -0.0009,
            },
            // Strong barrel, as a wide-angle phone camera.
            Distortion::RadialTangential {
                k1: -0.3,
                k2: 0.12,
                k3: -0.02,
                k4: 0.0,
                p1: -0.002,
                p2: 0.0015,
            },
            // Pincushion with a fourth radial term.
            Distortion::RadialTangential {
                k1: 0.2,
                k2: 0.05,
                k3: 0.01,
                k4: 0.002,
                p1: 0.001,
                p2: 0.001,
            },
            Distortion::Fisheye {
                k1: -0.02,
                k2: 0.01,
                k3: -0.004,
                k4: 0.0005,
            },
            Distortion::Fisheye {
                k1: 0.05,
                k2: -0.01,
                k3: 0.002,
                k4: 0.0,
            },
        ]
    }

    /// Pixel (u, v) of an image W x H with focal length f, principal point off centre and a
    /// little skew, to normalised coordinates and back (the Nerfies camera's convention).
    struct Intrinsics {
        f: f64,
        aspect: f64,
        cx: f64,
        cy: f64,
        skew: f64,
    }
    impl Intrinsics {
        fn to_normalised(&self, u: f64, v: f64) -> (f64, f64) {
            let y = (v - self.cy) / (self.f * self.aspect);
            ((u - self.cx - self.skew * y) / self.f, y)
        }
        fn to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
            (
                x * self.f + self.skew * y + self.cx,
                y * self.f * self.aspect + self.cy,
            )
        }
    }

    #[test]
    fn undistorting_then_distorting_every_pixel_returns_it() {
        let (w, h) = (1920.0, 1080.0);
        let k = Intrinsics {
            f: 1500.0,
            aspect: 1.002,
            cx: 968.5,
            cy: 536.0,
            skew: 0.3,
        };
        for lens in lenses() {
            let mut worst = 0.0f64;
            for j in 0..=36 {
                for i in 0..=64 {
                    let (u, v) = (w * i as f64 / 64.0, h * j as f64 / 36.0);
                    let (xd, yd) = k.to_normalised(u, v);
                    let (x, y) = lens
                        .undistort(xd, yd)
                        .unwrap_or_else(|| panic!("{lens:?} does not undistort pixel ({u}, {v})"));
                    let (x2, y2) = lens.distort(x, y);
                    let (u2, v2) = k.to_pixel(x2, y2);
                    worst = worst.max((u2 - u).abs()).max((v2 - v).abs());
                }
            }
            assert!(
                worst <= 1e-4,
                "{lens:?}: a pixel moved {worst} px through undistort and distort"
            );
        }
    }

    #[test]
    fn the_jacobian_matches_central_differences() {
        let h = 1e-6;
        for lens in lenses() {
            for &(x, y) in &[
                (0.0, 0.0),
                (0.3, -0.2),
                (-0.55, 0.4),
                (0.7, 0.05),
                (1e-8, -2e-8),
            ] {
                let (_, j) = lens.distort_with_jacobian(x, y);
                let dx = |a: (f64, f64), b: (f64, f64)| {
                    [(a.0 - b.0) / (2.0 * h), (a.1 - b.1) / (2.0 * h)]
                };
                let col_x = dx(lens.distort(x + h, y), lens.distort(x - h, y));
                let col_y = dx(lens.distort(x, y + h), lens.distort(x, y - h));
                for r in 0..2 {
                    assert!(
                        (j[r][0] - col_x[r]).abs() < 1e-6 && (j[r][1] - col_y[r]).abs() < 1e-6,
                        "{lens:?} at ({x}, {y}): {j:?} against [{col_x:?}, {col_y:?}] by columns"
                    );
                }
            }
        }
    }

    #[test]
    fn a_point_outside_the_invertible_region_is_refused_not_guessed() {
        // Strong barrel folds back on itself past r of about 1.1: nothing maps that far out.
        let lens = Distortion::RadialTangential {
            k1: -0.3,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
            p1: 0.0,
            p2: 0.0,
        };
        assert_eq!(lens.undistort(2.0, 0.0), None);
        assert_eq!(lens.undistort(f64::NAN, 0.0), None);
        let fisheye = Distortion::Fisheye {
            k1: 0.0,
            k2: 0.0,
            k3: 0.0,
            k4: 0.0,
        };
        // An angle of pi/2 or more from the axis has no pinhole point.
        assert_eq!(fisheye.undistort(1.6, 0.0), None);
    }

    #[test]
    fn the_models_round_trip_through_json_with_their_names() {
        let lens = Distortion::RadialTangential {
            k1: 0.1,
            k2: -0.2,
            k3: 0.0,
            k4: 0.0,
            p1: 0.001,
            p2: 0.0,
        };
        let text = serde_json::to_string(&lens).expect("serialises");
        assert!(text.contains("\"model\":\"radial_tangential\""), "{text}");
        assert_eq!(
            serde_json::from_str::<Distortion>(&text).expect("parses"),
            lens
        );
        assert_eq!(
            serde_json::from_str::<Distortion>(r#"{"model":"none"}"#).expect("parses"),
            Distortion::None
        );
    }
}
