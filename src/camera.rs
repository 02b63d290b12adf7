//! Camera model shared by every stage: pinhole intrinsics with optional
//! plumb_bob distortion, in the OpenCV convention of DESIGN.md (x right,
//! y down, z forward; pixel (u, v) has its centre at (u + 0.5, v + 0.5)).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Lens distortion as carried by CameraCalibration / CameraInfo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub enum Distortion {
    /// No distortion (or all coefficients zero).
    #[default]
    None,
    /// OpenCV plumb_bob: k1, k2, p1, p2, k3.
    PlumbBob {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
    },
    /// Any other model, kept verbatim so nothing is lost.
    Other {
        model: String,
        coefficients: Vec<f64>,
    },
}

impl Distortion {
    /// Build from a distortion model name and its coefficients as logs carry them.
    pub fn from_model(model: &str, d: &[f64]) -> Self {
        if d.iter().all(|c| *c == 0.0) {
            return Distortion::None;
        }
        match model {
            "plumb_bob" if d.len() >= 5 => Distortion::PlumbBob {
                k1: d[0],
                k2: d[1],
                p1: d[2],
                p2: d[3],
                k3: d[4],
            },
            _ => Distortion::Other {
                model: model.to_string(),
                coefficients: d.to_vec(),
            },
        }
    }

    /// Model name and coefficients for writing back into a log.
    pub fn to_model(&self) -> (String, Vec<f64>) {
        match self {
            Distortion::None => ("plumb_bob".to_string(), vec![0.0; 5]),
            Distortion::PlumbBob { k1, k2, p1, p2, k3 } => {
                ("plumb_bob".to_string(), vec![*k1, *k2, *p1, *p2, *k3])
            }
            Distortion::Other {
                model,
                coefficients,
            } => (model.clone(), coefficients.clone()),
        }
    }
}

/// Pinhole intrinsics of one camera at a given image size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub distortion: Distortion,
}

impl Intrinsics {
    /// Principal point at the image centre, no distortion.
    pub fn centered(width: u32, height: u32, fx: f64, fy: f64) -> Self {
        Intrinsics {
            width,
            height,
            fx,
            fy,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            distortion: Distortion::None,
        }
    }

    /// The 3x3 matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Row-major K as logs store it.
    pub fn k_row_major(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// Unit ray in the camera frame through the centre of pixel (u, v) (integer indices).
    pub fn pixel_ray(&self, u: u32, v: u32) -> Vector3<f64> {
        self.ray_at(u as f64 + 0.5, v as f64 + 0.5)
    }

    /// Unit ray in the camera frame through continuous image point (x, y).
    pub fn ray_at(&self, x: f64, y: f64) -> Vector3<f64> {
        Vector3::new((x - self.cx) / self.fx, (y - self.cy) / self.fy, 1.0).normalize()
    }

    /// Project a camera-frame point; None when behind the camera.
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<(f64, f64)> {
        if p_cam.z <= 1e-9 {
            return None;
        }
        Some((
            self.fx * p_cam.x / p_cam.z + self.cx,
            self.fy * p_cam.y / p_cam.z + self.cy,
        ))
    }

    /// The same camera seen through an image scaled by (sx, sy) and then shifted by (ox, oy) pixels.
    pub fn scaled_and_shifted(
        &self,
        sx: f64,
        sy: f64,
        ox: f64,
        oy: f64,
        width: u32,
        height: u32,
    ) -> Self {
        Intrinsics {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx + ox,
            cy: self.cy * sy + oy,
            distortion: self.distortion.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_pixel_ray_is_optical_axis() {
        let k = Intrinsics::centered(64, 48, 50.0, 50.0);
        // Pixel (31, 23) has its centre at (31.5, 23.5): half a pixel left/up of the principal point.
        let r = k.ray_at(32.0, 24.0);
        assert!((r - Vector3::z()).norm() < 1e-12);
        let r = k.pixel_ray(31, 23);
        assert!(r.x < 0.0 && r.y < 0.0);
    }

    #[test]
    fn project_inverts_ray() {
        let k = Intrinsics::centered(640, 480, 500.0, 520.0);
        let r = k.pixel_ray(100, 400);
        let (x, y) = k.project(&(r * 7.0)).unwrap();
        assert!((x - 100.5).abs() < 1e-9 && (y - 400.5).abs() < 1e-9);
    }

    #[test]
    fn plumb_bob_roundtrip() {
        let d = Distortion::from_model("plumb_bob", &[0.1, -0.01, 0.0, 0.0, 0.001]);
        assert!(matches!(d, Distortion::PlumbBob { .. }));
        assert_eq!(d.to_model().1, vec![0.1, -0.01, 0.0, 0.0, 0.001]);
        assert_eq!(
            Distortion::from_model("plumb_bob", &[0.0; 5]),
            Distortion::None
        );
    }
}
