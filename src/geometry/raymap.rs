//! Raymaps and closed-form camera recovery from them (paper, appendix
//! "Estimating Camera Parameters from Raymaps").
//!
//! A raymap stores per pixel a unit ray direction and the camera centre,
//! `[dx, dy, dz, cx, cy, cz]`, in some reference frame (the window's first
//! camera for pose raymaps, the rig frame for rig raymaps).
//!
//! Recovery fixes the principal point at the image centre (as the paper does)
//! and then alternates two closed-form steps, each using every pixel:
//! focal lengths by linear least squares, rotation by the SVD of the
//! camera/world ray cross-covariance (Arun et al.). Both are exact on raymaps
//! of pinhole cameras with a centred principal point. With direction noise σ
//! the rotation error is linear in σ; the focal fit (a ratio of noisy ray
//! components) adds a small second-order bias of order σ² (1 + tan²θ).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::rotation::{
    all_finite, check_weights, positive_finite, rotation_between_directions, weight_at,
};
use super::GeometryError;
use crate::camera::Intrinsics;

/// Rays whose angle to the optical axis is this close to 90 degrees carry no
/// usable focal-length information for a pinhole camera (cos below this).
const MIN_AXIS_COSINE: f64 = 1e-3;

/// Directions shorter than this are treated as missing (a zero model output).
const MIN_DIRECTION_NORM: f64 = 1e-12;

/// Rotation/focal alternations after the initial estimate. On exact data the
/// first estimate is already exact; on noisy data these passes replace the
/// axis-only focal estimate by a per-axis fit that uses the full rotation.
const REFINEMENT_PASSES: usize = 2;

/// Per-pixel rays and camera centres, row-major (`v * width + u`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Raymap {
    pub width: usize,
    pub height: usize,
    /// `[dx, dy, dz, cx, cy, cz]`: unit direction, then camera centre.
    pub data: Vec<[f64; 6]>,
}

/// Camera parameters recovered from a raymap.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoveredCamera {
    /// Principal point at the image centre, focal lengths from the rays.
    pub intrinsics: Intrinsics,
    /// Pose of the camera in the raymap's reference frame.
    pub ref_from_cam: Isometry3<f64>,
}

impl Raymap {
    /// The raymap of a pinhole camera (distortion ignored) posed at
    /// `ref_from_cam` in the reference frame.
    pub fn from_camera(intrinsics: &Intrinsics, ref_from_cam: &Isometry3<f64>) -> Raymap {
        let width = intrinsics.width as usize;
        let height = intrinsics.height as usize;
        let centre = ref_from_cam.translation.vector;
        let mut data = Vec::with_capacity(width * height);
        for v in 0..intrinsics.height {
            for u in 0..intrinsics.width {
                let direction = ref_from_cam.rotation * intrinsics.pixel_ray(u, v);
                data.push([
                    direction.x,
                    direction.y,
                    direction.z,
                    centre.x,
                    centre.y,
                    centre.z,
                ]);
            }
        }
        Raymap {
            width,
            height,
            data,
        }
    }

    /// The raymap of a camera in its own frame (a rig raymap of the reference
    /// camera, or of any camera of a one-camera rig).
    pub fn identity(intrinsics: &Intrinsics) -> Raymap {
        Raymap::from_camera(intrinsics, &Isometry3::identity())
    }

    /// From a model output laid out HxWx6 (row-major, channels last). Values
    /// are kept as they are (directions need not be unit); recovery
    /// normalizes directions itself.
    pub fn from_f32(width: usize, height: usize, values: &[f32]) -> Result<Raymap, GeometryError> {
        let expected = width.checked_mul(height).and_then(|n| n.checked_mul(6));
        if expected != Some(values.len()) {
            return Err(GeometryError::LengthMismatch {
                what: "raymap from f32 (width * height * 6)",
                expected: expected.unwrap_or(usize::MAX),
                got: values.len(),
            });
        }
        let data = values
            .chunks_exact(6)
            .map(|pixel| {
                [
                    pixel[0] as f64,
                    pixel[1] as f64,
                    pixel[2] as f64,
                    pixel[3] as f64,
                    pixel[4] as f64,
                    pixel[5] as f64,
                ]
            })
            .collect();
        Ok(Raymap {
            width,
            height,
            data,
        })
    }

    /// HxWx6 f32 layout, the inverse of [`Raymap::from_f32`] (model input for
    /// rig raymap metadata).
    pub fn to_f32(&self) -> Vec<f32> {
        self.data
            .iter()
            .flat_map(|pixel| pixel.iter().map(|value| *value as f32))
            .collect()
    }

    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Ray direction stored at pixel (u, v), if inside the raymap.
    pub fn direction(&self, u: usize, v: usize) -> Option<Vector3<f64>> {
        self.pixel(u, v).map(|p| Vector3::new(p[0], p[1], p[2]))
    }

    /// Camera centre stored at pixel (u, v), if inside the raymap.
    pub fn centre(&self, u: usize, v: usize) -> Option<Vector3<f64>> {
        self.pixel(u, v).map(|p| Vector3::new(p[3], p[4], p[5]))
    }

    fn pixel(&self, u: usize, v: usize) -> Option<&[f64; 6]> {
        if u >= self.width || v >= self.height {
            return None;
        }
        self.data.get(v * self.width + u)
    }

    /// The same rays expressed in another frame: directions rotate, centres
    /// transform as points.
    pub fn transformed(&self, new_from_ref: &Isometry3<f64>) -> Raymap {
        let data = self
            .data
            .iter()
            .map(|p| {
                let direction = new_from_ref.rotation * Vector3::new(p[0], p[1], p[2]);
                let centre = new_from_ref * nalgebra::Point3::new(p[3], p[4], p[5]);
                [
                    direction.x,
                    direction.y,
                    direction.z,
                    centre.x,
                    centre.y,
                    centre.z,
                ]
            })
            .collect();
        Raymap {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

/// Focal lengths (principal point at the image centre) from a raymap, by
/// confidence-weighted linear least squares over every pixel. Pixels with
/// non-finite or zero-length directions, or non-positive / non-finite
/// confidence, are ignored.
pub fn recover_intrinsics(
    raymap: &Raymap,
    confidence: Option<&[f64]>,
) -> Result<Intrinsics, GeometryError> {
    let observations = Observations::new(raymap, confidence)?;
    let (fx, fy, _) = observations.focal_and_rotation()?;
    centred_intrinsics(raymap, fx, fy)
}

/// Rotation `ref_from_cam` of a camera with known intrinsics from its raymap:
/// the SVD solution of the weighted camera-ray / reference-ray alignment
/// (Arun et al. 1987). `intrinsics` must have the raymap's size; its
/// principal point is used as given.
pub fn recover_rotation(
    raymap: &Raymap,
    intrinsics: &Intrinsics,
    confidence: Option<&[f64]>,
) -> Result<UnitQuaternion<f64>, GeometryError> {
    if intrinsics.width as usize != raymap.width || intrinsics.height as usize != raymap.height {
        return Err(GeometryError::Degenerate {
            what: "rotation from raymap",
            why: "intrinsics image size differs from the raymap size",
        });
    }
    let observations = Observations::new(raymap, confidence)?;
    let mut camera_rays = Vec::with_capacity(raymap.len());
    for v in 0..intrinsics.height {
        for u in 0..intrinsics.width {
            camera_rays.push(intrinsics.pixel_ray(u, v));
        }
    }
    rotation_between_directions(
        &camera_rays,
        &observations.directions,
        Some(&observations.weights),
    )
}

/// Camera centre from the centre channels: the confidence-weighted mean over
/// pixels with finite centres.
pub fn recover_centre(
    raymap: &Raymap,
    confidence: Option<&[f64]>,
) -> Result<Vector3<f64>, GeometryError> {
    const WHAT: &str = "camera centre from raymap";
    check_weights(confidence, raymap.len(), WHAT)?;
    let mut weighted_sum = Vector3::zeros();
    let mut total_weight = 0.0;
    for (index, pixel) in raymap.data.iter().enumerate() {
        let centre = Vector3::new(pixel[3], pixel[4], pixel[5]);
        let weight = weight_at(confidence, index);
        if weight <= 0.0 || !all_finite(&centre) {
            continue;
        }
        weighted_sum += weight * centre;
        total_weight += weight;
    }
    if !positive_finite(total_weight) {
        return Err(GeometryError::ZeroWeight { what: WHAT });
    }
    Ok(weighted_sum / total_weight)
}

/// Intrinsics (centred principal point) and pose of the camera of a raymap.
pub fn recover_camera(
    raymap: &Raymap,
    confidence: Option<&[f64]>,
) -> Result<RecoveredCamera, GeometryError> {
    let observations = Observations::new(raymap, confidence)?;
    let (fx, fy, ref_from_cam_rotation) = observations.focal_and_rotation()?;
    let centre = recover_centre(raymap, confidence)?;
    Ok(RecoveredCamera {
        intrinsics: centred_intrinsics(raymap, fx, fy)?,
        ref_from_cam: Isometry3::from_parts(Translation3::from(centre), ref_from_cam_rotation),
    })
}

fn centred_intrinsics(raymap: &Raymap, fx: f64, fy: f64) -> Result<Intrinsics, GeometryError> {
    let too_large = GeometryError::Degenerate {
        what: "intrinsics from raymap",
        why: "image size does not fit in u32",
    };
    let width = u32::try_from(raymap.width).map_err(|_| too_large.clone())?;
    let height = u32::try_from(raymap.height).map_err(|_| too_large)?;
    Ok(Intrinsics::centered(width, height, fx, fy))
}

/// Normalized directions, weights and pixel offsets from the image centre.
struct Observations {
    width: usize,
    height: usize,
    /// Pixel centre minus image centre, (x, y) per pixel.
    offsets: Vec<(f64, f64)>,
    /// Unit directions; zero where the pixel is unusable.
    directions: Vec<Vector3<f64>>,
    /// Zero where the pixel is unusable.
    weights: Vec<f64>,
}

impl Observations {
    fn new(raymap: &Raymap, confidence: Option<&[f64]>) -> Result<Self, GeometryError> {
        const WHAT: &str = "raymap";
        let expected = raymap.width.checked_mul(raymap.height);
        if expected != Some(raymap.data.len()) {
            return Err(GeometryError::LengthMismatch {
                what: "raymap data (width * height)",
                expected: expected.unwrap_or(usize::MAX),
                got: raymap.data.len(),
            });
        }
        check_weights(confidence, raymap.len(), "raymap confidence")?;
        let half_width = raymap.width as f64 / 2.0;
        let half_height = raymap.height as f64 / 2.0;
        let mut offsets = Vec::with_capacity(raymap.len());
        let mut directions = Vec::with_capacity(raymap.len());
        let mut weights = Vec::with_capacity(raymap.len());
        for (index, pixel) in raymap.data.iter().enumerate() {
            let u = index % raymap.width;
            let v = index / raymap.width;
            offsets.push((u as f64 + 0.5 - half_width, v as f64 + 0.5 - half_height));
            let direction = Vector3::new(pixel[0], pixel[1], pixel[2]);
            let norm = direction.norm();
            let weight = weight_at(confidence, index);
            if norm.is_finite() && norm > MIN_DIRECTION_NORM && weight > 0.0 {
                directions.push(direction / norm);
                weights.push(weight);
            } else {
                directions.push(Vector3::zeros());
                weights.push(0.0);
            }
        }
        let usable = weights.iter().filter(|w| **w > 0.0).count();
        if usable < 3 {
            return Err(GeometryError::TooFew {
                what: WHAT,
                needed: 3,
                got: usable,
            });
        }
        Ok(Observations {
            width: raymap.width,
            height: raymap.height,
            offsets,
            directions,
            weights,
        })
    }

    /// Focal lengths and `ref_from_cam` rotation by alternation (see module docs).
    fn focal_and_rotation(&self) -> Result<(f64, f64, UnitQuaternion<f64>), GeometryError> {
        let axis = self.optical_axis_from_symmetry()?;
        let (mut fx, mut fy) = self.focal_from_axis(&axis)?;
        let mut rotation = self.rotation_given_focal(fx, fy)?;
        for _ in 0..REFINEMENT_PASSES {
            (fx, fy) = self.focal_given_rotation(&rotation)?;
            rotation = self.rotation_given_focal(fx, fy)?;
        }
        Ok((fx, fy, rotation))
    }

    /// The optical axis in the reference frame. Pixels mirrored through the
    /// image centre have camera rays (x, y, 1)/n and (-x, -y, 1)/n with the
    /// same norm n, so their sum points exactly along the optical axis
    /// whatever the focal lengths; summing every mirrored pair (weighted by
    /// the smaller confidence, which keeps the symmetry) averages the noise.
    fn optical_axis_from_symmetry(&self) -> Result<Vector3<f64>, GeometryError> {
        let mut sum = Vector3::zeros();
        for v in 0..self.height {
            for u in 0..self.width {
                let index = v * self.width + u;
                let mirror = (self.height - 1 - v) * self.width + (self.width - 1 - u);
                let weight = self.weights[index].min(self.weights[mirror]);
                if weight > 0.0 {
                    sum += weight * (self.directions[index] + self.directions[mirror]);
                }
            }
        }
        let norm = sum.norm();
        if !positive_finite(norm) {
            return Err(GeometryError::Degenerate {
                what: "optical axis from raymap",
                why: "no usable mirrored pixel pairs",
            });
        }
        Ok(sum / norm)
    }

    /// With the optical axis known, a pixel's ray angle θ to it satisfies
    /// tan²θ = x²/fx² + y²/fy², linear in (1/fx², 1/fy²): solve over all
    /// pixels by weighted least squares (the paper's f = |Δu| / tan θ,
    /// generalized to every pixel and both axes jointly).
    fn focal_from_axis(&self, axis: &Vector3<f64>) -> Result<(f64, f64), GeometryError> {
        const WHAT: &str = "focal lengths from ray angles";
        // Normal equations of min Σ w (x² a + y² b - tan²θ)².
        let (mut s_xxxx, mut s_xxyy, mut s_yyyy, mut s_xxt, mut s_yyt) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for ((direction, weight), (x, y)) in
            self.directions.iter().zip(&self.weights).zip(&self.offsets)
        {
            let cosine = direction.dot(axis);
            if *weight <= 0.0 || cosine <= MIN_AXIS_COSINE {
                continue;
            }
            let tan_squared = 1.0 / (cosine * cosine) - 1.0;
            let (xx, yy) = (x * x, y * y);
            s_xxxx += weight * xx * xx;
            s_xxyy += weight * xx * yy;
            s_yyyy += weight * yy * yy;
            s_xxt += weight * xx * tan_squared;
            s_yyt += weight * yy * tan_squared;
        }
        if !(s_xxxx > 0.0 && s_yyyy > 0.0) {
            return Err(GeometryError::Degenerate {
                what: WHAT,
                why: "pixels do not spread along both image axes",
            });
        }
        let determinant = s_xxxx * s_yyyy - s_xxyy * s_xxyy;
        let joint = if determinant > 1e-9 * s_xxxx * s_yyyy {
            Some((
                (s_yyyy * s_xxt - s_xxyy * s_yyt) / determinant,
                (s_xxxx * s_yyt - s_xxyy * s_xxt) / determinant,
            ))
        } else {
            None
        };
        let (inverse_fx_squared, inverse_fy_squared) = match joint {
            Some((a, b)) if a > 0.0 && b > 0.0 => (a, b),
            // Either x² and y² are proportional over the pixels (a 2x2
            // image), or noise on a narrow lens (tan²θ tiny) drove one
            // coefficient negative: start from one shared focal length; the
            // rotation-based refinement then separates fx from fy.
            _ => {
                let isotropic = (s_xxt + s_yyt) / (s_xxxx + 2.0 * s_xxyy + s_yyyy);
                (isotropic, isotropic)
            }
        };
        if !(positive_finite(inverse_fx_squared) && positive_finite(inverse_fy_squared)) {
            return Err(GeometryError::Degenerate {
                what: WHAT,
                why: "rays are not consistent with a pinhole camera",
            });
        }
        Ok((
            1.0 / inverse_fx_squared.sqrt(),
            1.0 / inverse_fy_squared.sqrt(),
        ))
    }

    /// With the rotation known, each ray in the camera frame gives
    /// x / fx = r_x / r_z and y / fy = r_y / r_z: two independent linear
    /// least-squares problems in 1/fx and 1/fy.
    fn focal_given_rotation(
        &self,
        ref_from_cam: &UnitQuaternion<f64>,
    ) -> Result<(f64, f64), GeometryError> {
        const WHAT: &str = "focal lengths given rotation";
        let cam_from_ref = ref_from_cam.inverse();
        let (mut s_xx, mut s_x_ratio, mut s_yy, mut s_y_ratio) = (0.0, 0.0, 0.0, 0.0);
        for ((direction, weight), (x, y)) in
            self.directions.iter().zip(&self.weights).zip(&self.offsets)
        {
            let camera_ray = cam_from_ref * direction;
            if *weight <= 0.0 || camera_ray.z <= MIN_AXIS_COSINE {
                continue;
            }
            let ratio_x = camera_ray.x / camera_ray.z;
            let ratio_y = camera_ray.y / camera_ray.z;
            // An angular error σ on a unit ray moves r_x = p_x / p_z by about
            // σ² (1 + r_x²)(1 + r_x² + r_y²) in variance: weight by the
            // inverse so wide-angle pixels do not dominate (Gauss-Markov).
            let spread = 1.0 + ratio_x * ratio_x + ratio_y * ratio_y;
            let weight_x = weight / ((1.0 + ratio_x * ratio_x) * spread);
            let weight_y = weight / ((1.0 + ratio_y * ratio_y) * spread);
            s_xx += weight_x * x * x;
            s_x_ratio += weight_x * x * ratio_x;
            s_yy += weight_y * y * y;
            s_y_ratio += weight_y * y * ratio_y;
        }
        let inverse_fx = s_x_ratio / s_xx;
        let inverse_fy = s_y_ratio / s_yy;
        if !(positive_finite(inverse_fx) && positive_finite(inverse_fy)) {
            return Err(GeometryError::Degenerate {
                what: WHAT,
                why: "rays are not consistent with a pinhole camera",
            });
        }
        Ok((1.0 / inverse_fx, 1.0 / inverse_fy))
    }

    /// `ref_from_cam` rotation aligning pinhole camera rays with the raymap.
    fn rotation_given_focal(&self, fx: f64, fy: f64) -> Result<UnitQuaternion<f64>, GeometryError> {
        let camera_rays: Vec<Vector3<f64>> = self
            .offsets
            .iter()
            .map(|(x, y)| Vector3::new(x / fx, y / fy, 1.0).normalize())
            .collect();
        rotation_between_directions(&camera_rays, &self.directions, Some(&self.weights))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::testing::{noisy_raymap, GaussianNoise};
    use proptest::prelude::*;

    fn pose(roll: f64, pitch: f64, yaw: f64, centre: Vector3<f64>) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(centre),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        )
    }

    fn rotation_error_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
        a.angle_to(b).to_degrees()
    }

    fn relative_error(estimate: f64, truth: f64) -> f64 {
        (estimate - truth).abs() / truth
    }

    #[test]
    fn from_camera_stores_rotated_pixel_rays_and_centre() {
        let intrinsics = Intrinsics::centered(7, 5, 6.0, 4.0);
        let ref_from_cam = pose(0.1, 0.2, -0.3, Vector3::new(1.0, -2.0, 3.0));
        let raymap = Raymap::from_camera(&intrinsics, &ref_from_cam);
        assert_eq!((raymap.width, raymap.height, raymap.len()), (7, 5, 35));
        for (u, v) in [(0, 0), (6, 4), (3, 2), (5, 1)] {
            let expected = ref_from_cam.rotation * intrinsics.pixel_ray(u as u32, v as u32);
            let direction = raymap.direction(u, v).unwrap();
            assert!((direction - expected).norm() < 1e-15);
            assert!((direction.norm() - 1.0).abs() < 1e-15);
            assert_eq!(raymap.centre(u, v).unwrap(), Vector3::new(1.0, -2.0, 3.0));
        }
        // Odd size: the centre pixel looks straight down the optical axis.
        let axis = ref_from_cam.rotation * Vector3::z();
        assert!((raymap.direction(3, 2).unwrap() - axis).norm() < 1e-15);
        assert!(raymap.direction(7, 0).is_none());
        assert!(raymap.centre(0, 5).is_none());
    }

    #[test]
    fn identity_raymap_is_camera_frame() {
        let intrinsics = Intrinsics::centered(4, 4, 3.0, 3.0);
        let raymap = Raymap::identity(&intrinsics);
        let direction = raymap.direction(0, 0).unwrap();
        assert!((direction - intrinsics.pixel_ray(0, 0)).norm() < 1e-15);
        assert!(direction.x < 0.0 && direction.y < 0.0 && direction.z > 0.0);
        assert_eq!(raymap.centre(3, 3).unwrap(), Vector3::zeros());
    }

    #[test]
    fn f32_round_trip_and_length_check() {
        let intrinsics = Intrinsics::centered(5, 3, 4.0, 4.0);
        let raymap = Raymap::from_camera(&intrinsics, &pose(0.3, 0.0, 0.1, Vector3::x()));
        let values = raymap.to_f32();
        assert_eq!(values.len(), 5 * 3 * 6);
        // Channels last: pixel 1's first channel follows pixel 0's six.
        assert_eq!(values[6], raymap.data[1][0] as f32);
        let back = Raymap::from_f32(5, 3, &values).unwrap();
        for (a, b) in back.data.iter().zip(&raymap.data) {
            for channel in 0..6 {
                assert!((a[channel] - b[channel]).abs() < 1e-7);
            }
        }
        assert!(matches!(
            Raymap::from_f32(5, 3, &values[1..]),
            Err(GeometryError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn transformed_raymap_matches_transformed_pose() {
        let intrinsics = Intrinsics::centered(6, 4, 5.0, 5.0);
        let ref_from_cam = pose(0.2, -0.1, 0.5, Vector3::new(0.5, 0.0, -1.0));
        let new_from_ref = pose(-0.4, 0.3, 0.0, Vector3::new(2.0, 1.0, 0.0));
        let direct = Raymap::from_camera(&intrinsics, &(new_from_ref * ref_from_cam));
        let moved = Raymap::from_camera(&intrinsics, &ref_from_cam).transformed(&new_from_ref);
        for (a, b) in direct.data.iter().zip(&moved.data) {
            for channel in 0..6 {
                assert!((a[channel] - b[channel]).abs() < 1e-12);
            }
        }
    }

    /// Recovery on a table of hand-picked cameras: tiny, odd, wide, narrow,
    /// non-square pixels, upside-down poses.
    #[test]
    fn recovery_is_exact_on_known_cameras() {
        let cases = [
            (2, 2, 1.5, 1.5),
            (2, 3, 1.5, 2.5),
            (3, 5, 2.0, 7.0),
            (64, 48, 50.0, 50.0),
            (33, 17, 10.0, 40.0),
            (640, 8, 500.0, 520.0),
            (40, 40, 400.0, 200.0),
            (96, 64, 20.0, 22.0),
        ];
        let poses = [
            Isometry3::identity(),
            pose(0.3, -0.7, 2.5, Vector3::new(3.0, -1.0, 0.5)),
            pose(
                std::f64::consts::PI,
                0.2,
                -1.0,
                Vector3::new(-10.0, 4.0, 100.0),
            ),
        ];
        for (width, height, fx, fy) in cases {
            let intrinsics = Intrinsics::centered(width, height, fx, fy);
            for ref_from_cam in &poses {
                let raymap = Raymap::from_camera(&intrinsics, ref_from_cam);
                let recovered = recover_camera(&raymap, None).unwrap();
                let label = format!("{width}x{height} f=({fx},{fy})");
                assert!(
                    relative_error(recovered.intrinsics.fx, fx) < 1e-9,
                    "{label}"
                );
                assert!(
                    relative_error(recovered.intrinsics.fy, fy) < 1e-9,
                    "{label}"
                );
                assert_eq!(recovered.intrinsics.cx, width as f64 / 2.0);
                assert_eq!(recovered.intrinsics.cy, height as f64 / 2.0);
                assert_eq!(
                    (recovered.intrinsics.width, recovered.intrinsics.height),
                    (width, height)
                );
                let error =
                    rotation_error_deg(&recovered.ref_from_cam.rotation, &ref_from_cam.rotation);
                assert!(error < 1e-7, "{label}: rotation error {error} deg");
                let centre_error = (recovered.ref_from_cam.translation.vector
                    - ref_from_cam.translation.vector)
                    .norm();
                assert!(centre_error < 1e-9, "{label}");
                // The stand-alone entry points agree.
                let intrinsics_only = recover_intrinsics(&raymap, None).unwrap();
                assert!(relative_error(intrinsics_only.fx, fx) < 1e-9);
            }
        }
    }

    #[test]
    fn recover_rotation_uses_given_principal_point() {
        // An off-centre principal point is not recoverable by
        // recover_intrinsics (it is fixed at the centre), but with the true
        // intrinsics given, the rotation is exact.
        let mut intrinsics = Intrinsics::centered(32, 24, 30.0, 28.0);
        intrinsics.cx = 13.0;
        intrinsics.cy = 15.5;
        let ref_from_cam = pose(1.0, 0.4, -2.0, Vector3::zeros());
        let raymap = Raymap::from_camera(&intrinsics, &ref_from_cam);
        let rotation = recover_rotation(&raymap, &intrinsics, None).unwrap();
        assert!(rotation_error_deg(&rotation, &ref_from_cam.rotation) < 1e-9);
        let other_size = Intrinsics::centered(16, 24, 30.0, 28.0);
        assert!(recover_rotation(&raymap, &other_size, None).is_err());
    }

    #[test]
    fn zero_confidence_pixels_are_ignored() {
        let intrinsics = Intrinsics::centered(40, 30, 35.0, 38.0);
        let ref_from_cam = pose(-0.5, 0.9, 0.1, Vector3::new(1.0, 2.0, 3.0));
        let mut raymap = Raymap::from_camera(&intrinsics, &ref_from_cam);
        let mut confidence = vec![1.0; raymap.len()];
        let mut noise = GaussianNoise::new(7);
        // Corrupt a third of the pixels with garbage rays and centres, and
        // some with NaN; mark them with zero (or invalid) confidence.
        for index in (0..raymap.len()).filter(|i| i % 3 == 1) {
            let garbage = noise.normal_vector();
            raymap.data[index] = [garbage.x, garbage.y, garbage.z, 50.0, 50.0, 50.0];
            confidence[index] = if index % 2 == 0 { 0.0 } else { -1.0 };
        }
        raymap.data[5] = [f64::NAN, 0.0, 1.0, f64::NAN, 0.0, 0.0];
        confidence[5] = 2.0;
        let recovered = recover_camera(&raymap, Some(&confidence)).unwrap();
        assert!(relative_error(recovered.intrinsics.fx, 35.0) < 1e-9);
        assert!(relative_error(recovered.intrinsics.fy, 38.0) < 1e-9);
        assert!(
            rotation_error_deg(&recovered.ref_from_cam.rotation, &ref_from_cam.rotation) < 1e-7
        );
        assert!(
            (recovered.ref_from_cam.translation.vector - ref_from_cam.translation.vector).norm()
                < 1e-9
        );
        // Without the confidences the garbage wrecks the estimate (or fails).
        if let Ok(unweighted) = recover_camera(&raymap, None) {
            assert!(relative_error(unweighted.intrinsics.fx, 35.0) > 1e-3);
        }
    }

    #[test]
    fn confidence_weights_the_centre() {
        let raymap = Raymap {
            width: 2,
            height: 1,
            data: vec![
                [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 4.0, 0.0, 0.0],
            ],
        };
        let centre = recover_centre(&raymap, Some(&[1.0, 3.0])).unwrap();
        assert!((centre - Vector3::new(3.0, 0.0, 0.0)).norm() < 1e-15);
        assert!(matches!(
            recover_centre(&raymap, Some(&[0.0, 0.0])),
            Err(GeometryError::ZeroWeight { .. })
        ));
        assert!(recover_centre(&raymap, Some(&[1.0])).is_err());
    }

    #[test]
    fn degenerate_raymaps_give_errors() {
        // One pixel wide: fx is not observable.
        let column = Raymap::from_camera(
            &Intrinsics::centered(1, 20, 10.0, 10.0),
            &Isometry3::identity(),
        );
        assert!(matches!(
            recover_intrinsics(&column, None),
            Err(GeometryError::Degenerate { .. })
        ));
        // Empty and mis-sized raymaps.
        let empty = Raymap {
            width: 0,
            height: 0,
            data: vec![],
        };
        assert!(recover_camera(&empty, None).is_err());
        let missized = Raymap {
            width: 3,
            height: 3,
            data: vec![[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]; 8],
        };
        assert!(matches!(
            recover_camera(&missized, None),
            Err(GeometryError::LengthMismatch { .. })
        ));
        // All rays parallel: no focal length explains that.
        let parallel = Raymap {
            width: 4,
            height: 4,
            data: vec![[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]; 16],
        };
        assert!(recover_camera(&parallel, None).is_err());
        // Zero and NaN everywhere.
        let zeros = Raymap {
            width: 4,
            height: 4,
            data: vec![[0.0; 6]; 16],
        };
        assert!(matches!(
            recover_camera(&zeros, None),
            Err(GeometryError::TooFew { .. })
        ));
        let nans = Raymap {
            width: 4,
            height: 4,
            data: vec![[f64::NAN; 6]; 16],
        };
        assert!(recover_camera(&nans, None).is_err());
        // All confidences zero, or wrong length.
        let good = Raymap::from_camera(
            &Intrinsics::centered(4, 4, 3.0, 3.0),
            &Isometry3::identity(),
        );
        assert!(recover_camera(&good, Some(&[0.0; 16])).is_err());
        assert!(recover_camera(&good, Some(&[1.0; 15])).is_err());
    }

    fn camera_strategy() -> impl Strategy<Value = (Intrinsics, Isometry3<f64>)> {
        (
            2u32..72,
            2u32..72,
            0.3f64..4.0,
            0.5f64..2.0,
            (-3.1f64..3.1, -1.5f64..1.5, -3.1f64..3.1),
            (-50.0f64..50.0, -50.0f64..50.0, -50.0f64..50.0),
        )
            .prop_map(
                |(width, height, focal_factor, aspect, (roll, pitch, yaw), (x, y, z))| {
                    let fx = focal_factor * width.max(height) as f64;
                    let intrinsics = Intrinsics::centered(width, height, fx, fx * aspect);
                    (intrinsics, pose(roll, pitch, yaw, Vector3::new(x, y, z)))
                },
            )
    }

    /// Tangent of the half field of view across the camera's wider axis.
    fn widest_half_fov_tan(intrinsics: &Intrinsics) -> f64 {
        (intrinsics.width as f64 / 2.0 / intrinsics.fx)
            .max(intrinsics.height as f64 / 2.0 / intrinsics.fy)
    }

    /// The checks of `recovery_degrades_smoothly_with_noise` for one camera,
    /// noise level and seed.
    fn noise_degradation(
        intrinsics: &Intrinsics,
        ref_from_cam: &Isometry3<f64>,
        sigma: f64,
        seed: u64,
    ) -> Result<(), TestCaseError> {
        let widest_tan = widest_half_fov_tan(intrinsics);
        let clean = Raymap::from_camera(intrinsics, ref_from_cam);
        let errors = |scale: f64, draw: u64| {
            let noisy = noisy_raymap(&clean, scale * sigma, seed.wrapping_add(draw));
            let recovered = recover_camera(&noisy, None).expect("noisy raymap recovers");
            let rotation = recovered
                .ref_from_cam
                .rotation
                .angle_to(&ref_from_cam.rotation);
            // Both focal errors as one magnitude.
            let focal = relative_error(recovered.intrinsics.fx, intrinsics.fx)
                .hypot(relative_error(recovered.intrinsics.fy, intrinsics.fy));
            (rotation, focal)
        };
        // Expected scale of the errors: noise averaged over N pixels, and
        // amplified by 1 / tan(half field of view) for narrow lenses
        // (roll about the axis and focal length are then weakly observed).
        let half_fov_tan = (intrinsics.width as f64 / 2.0 / intrinsics.fx)
            .min(intrinsics.height as f64 / 2.0 / intrinsics.fy);
        let pixels = (intrinsics.width * intrinsics.height) as f64;
        let scale = sigma * (1.0 + 1.0 / half_fov_tan) / pixels.sqrt();
        // The focal fit divides noisy ray components (errors in the
        // regressor), which adds a bias of a few σ² (1 + tan²) that does
        // not average out over pixels; allow for it explicitly.
        let focal_bias = |noise: f64| 8.0 * noise * noise * (1.0 + widest_tan * widest_tan);
        let draws = 4u64;
        let (mut focal_square_sum, mut focal_square_sum_8x) = (0.0, 0.0);
        let (mut rotation_square_sum, mut rotation_square_sum_8x) = (0.0, 0.0);
        for draw in 0..draws {
            let (rotation, focal) = errors(1.0, draw);
            let (rotation_8x, focal_8x) = errors(8.0, draw);
            prop_assert!(
                rotation < 8.0 * scale,
                "rotation {rotation} vs scale {scale}"
            );
            prop_assert!(
                focal < 20.0 * scale + focal_bias(sigma),
                "focal {focal} vs {scale}"
            );
            prop_assert!(rotation_8x < 8.0 * 8.0 * scale);
            prop_assert!(focal_8x < 8.0 * 20.0 * scale + focal_bias(8.0 * sigma));
            rotation_square_sum += rotation * rotation;
            rotation_square_sum_8x += rotation_8x * rotation_8x;
            focal_square_sum += focal * focal;
            focal_square_sum_8x += focal_8x * focal_8x;
        }
        // Rotation errors are linear in the noise level for the same draws
        // (Arun's estimate has no first-order bias): 3 to 20 times larger at
        // 8x, in RMS over draws. One draw's first-order error can all but
        // vanish (7e-6 rad, then 25 times that at 8x: the drawn case below).
        prop_assert!(
            rotation_square_sum_8x > 9.0 * rotation_square_sum
                && rotation_square_sum_8x < 400.0 * rotation_square_sum,
            "rotation RMS {rotation_square_sum} -> {rotation_square_sum_8x} (squared sums)"
        );
        // Focal errors grow with the noise in RMS over draws (a single
        // draw's linear error can cancel against the bias).
        prop_assert!(
            focal_square_sum_8x > 4.0 * focal_square_sum,
            "focal RMS {focal_square_sum} -> {focal_square_sum_8x} (squared sums)"
        );
        Ok(())
    }

    /// A case the proptest drew once (CI, 2026-12-23), when the rotation's
    /// linearity was checked per draw: one draw's error at 1x noise nearly
    /// vanished (7e-6 rad), and at 8x it was 25 times larger.
    #[test]
    fn recovery_degrades_smoothly_with_noise_on_a_drawn_case() {
        let intrinsics = Intrinsics {
            width: 51,
            height: 27,
            fx: 136.857_452_828_779_74,
            fy: 116.909_094_270_799_68,
            cx: 25.5,
            cy: 13.5,
            distortion: Default::default(),
        };
        let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            0.358_541_958_960_430_73,
            0.603_509_131_993_334_1,
            -0.650_882_658_717_147_7,
            -0.289_095_409_591_308_4,
        ));
        let ref_from_cam = Isometry3::from_parts(Translation3::identity(), rotation);
        noise_degradation(
            &intrinsics,
            &ref_from_cam,
            0.002_327_790_341_234_441,
            10_241_722_817_037_914_185,
        )
        .unwrap();
    }

    proptest! {
        // No failure persistence: a regression file would land outside this module's tree.
        #![proptest_config(ProptestConfig {
            cases: 64,
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        #[test]
        fn recovery_exact_for_random_cameras((intrinsics, ref_from_cam) in camera_strategy()) {
            let raymap = Raymap::from_camera(&intrinsics, &ref_from_cam);
            let recovered = recover_camera(&raymap, None).unwrap();
            prop_assert!(relative_error(recovered.intrinsics.fx, intrinsics.fx) < 1e-6);
            prop_assert!(relative_error(recovered.intrinsics.fy, intrinsics.fy) < 1e-6);
            prop_assert!(
                rotation_error_deg(&recovered.ref_from_cam.rotation, &ref_from_cam.rotation) < 1e-6
            );
            prop_assert!(
                (recovered.ref_from_cam.translation.vector - ref_from_cam.translation.vector).norm()
                    < 1e-9
            );
        }

        /// Direction noise of standard deviation `sigma` (per component,
        /// about `sigma` radians per axis) gives errors bounded by a small
        /// multiple of the expected error scale, growing with the noise: the
        /// same draws at 8x the noise give rotation errors about 8x larger.
        #[test]
        fn recovery_degrades_smoothly_with_noise(
            (intrinsics, ref_from_cam) in camera_strategy(),
            sigma in 1e-4f64..3e-3,
            seed in any::<u64>(),
        ) {
            // Need a few pixels for averaging; tiny images are covered above.
            prop_assume!(intrinsics.width >= 8 && intrinsics.height >= 8);
            // Up to about 110 degrees across the wider axis: beyond that the
            // edge rays are so oblique that the second-order (σ²) bias of the
            // pinhole ratios outgrows the linear error at the larger noise.
            prop_assume!(widest_half_fov_tan(&intrinsics) < 1.5);
            noise_degradation(&intrinsics, &ref_from_cam, sigma, seed)?;
        }
    }
}
