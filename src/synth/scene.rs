//! Procedural street scene along a trajectory, with exact f64 ray casting.
//!
//! The road follows the trajectory's centreline: four lanes of
//! `LANE_WIDTH` (the ego starts in the inner right lane), a parking strip on
//! each side, a raised sidewalk behind the kerb, then buildings, walls and
//! parks. Street lights, signs, trees and parked cars stand along the
//! sidewalk, and a few cars drive in the other lanes (their pose is a
//! function of time). Textures are hash-based value noise, seeded, so the
//! same seed gives the same scene bit for bit.
//!
//! World frame (DESIGN.md + synth conventions): z up, x along the initial
//! road direction, y left, ground plane z = 0. Lateral road coordinate `l`
//! is left positive, `s` is arc length along the centreline.

use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;

use super::trajectory::{Trajectory, TrajectoryKind, LANE_WIDTH, START_LANE_OFFSET};

/// Lateral offset of the solid white edge line (outer edge of the lanes).
pub const LANE_EDGE: f64 = 2.0 * LANE_WIDTH;
/// Lateral offset of the kerb (road side of the sidewalk).
pub const KERB_OFFSET: f64 = 9.2;
/// Lateral offset of the back edge of the sidewalk.
pub const SIDEWALK_OUTER: f64 = 12.2;
/// Sidewalk (and kerb) height above the road.
pub const SIDEWALK_HEIGHT: f64 = 0.15;
/// Nothing is reported beyond this distance (far ground reads as sky), so
/// ground truth depth stays in a range that real sensors and the model see.
pub const MAX_RAY_DISTANCE: f64 = 1000.0;
/// Lidar returns stop at this range.
pub const LIDAR_MAX_RANGE: f64 = 60.0;
/// Lidar scan pattern.
pub const LIDAR_BEAMS: usize = 32;
pub const LIDAR_AZIMUTHS: usize = 720;
const LIDAR_ELEVATION_MIN_DEG: f64 = -25.0;
const LIDAR_ELEVATION_MAX_DEG: f64 = 15.0;

/// Grid cell edge (m) of the acceleration structure.
const CELL_SIZE: f64 = 4.0;
/// Spacing of the road centreline samples used for (s, l) look-ups.
const ROAD_SAMPLE_STEP: f64 = 1.0;
/// Cells closer than this to the centreline know their nearest road sample.
const ROAD_INFLUENCE: f64 = 40.0;
/// Ray hits closer than this to the origin are ignored (self-intersection).
const T_MIN: f64 = 1e-9;

// ---------------------------------------------------------------------------
// Deterministic randomness and noise.

/// SplitMix64 mixing function: a good 64-bit hash.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Small seeded generator (SplitMix64); everything random in synth uses it.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng {
            state: mix64(seed ^ 0x5EE_D0F5_CE4E),
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.state)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    pub fn chance(&mut self, probability: f64) -> bool {
        self.next_f64() < probability
    }

    /// Standard normal (Box-Muller).
    pub fn gaussian(&mut self) -> f64 {
        let u1 = self.next_f64().max(1e-300);
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        let index = ((self.next_f64() * items.len() as f64) as usize).min(items.len() - 1);
        &items[index]
    }
}

/// Hash of an integer lattice point to [0, 1).
fn lattice_value(ix: i64, iy: i64, iz: i64, seed: u64) -> f64 {
    let h =
        mix64(seed ^ mix64((ix as u64) ^ mix64((iy as u64) ^ mix64(iz as u64).rotate_left(17))));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

fn fade(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// 2D value noise in [0, 1], unit lattice.
pub fn value_noise2(x: f64, y: f64, seed: u64) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (fade(x - fx), fade(y - fy));
    let v00 = lattice_value(ix, iy, 0, seed);
    let v10 = lattice_value(ix + 1, iy, 0, seed);
    let v01 = lattice_value(ix, iy + 1, 0, seed);
    let v11 = lattice_value(ix + 1, iy + 1, 0, seed);
    let bottom = v00 + (v10 - v00) * tx;
    let top = v01 + (v11 - v01) * tx;
    bottom + (top - bottom) * ty
}

/// 3D value noise in [0, 1], unit lattice.
pub fn value_noise3(x: f64, y: f64, z: f64, seed: u64) -> f64 {
    let (fx, fy, fz) = (x.floor(), y.floor(), z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let (tx, ty, tz) = (fade(x - fx), fade(y - fy), fade(z - fz));
    let mut layers = [0.0; 2];
    for (dz, layer) in layers.iter_mut().enumerate() {
        let k = iz + dz as i64;
        let v00 = lattice_value(ix, iy, k, seed);
        let v10 = lattice_value(ix + 1, iy, k, seed);
        let v01 = lattice_value(ix, iy + 1, k, seed);
        let v11 = lattice_value(ix + 1, iy + 1, k, seed);
        let bottom = v00 + (v10 - v00) * tx;
        let top = v01 + (v11 - v01) * tx;
        *layer = bottom + (top - bottom) * ty;
    }
    layers[0] + (layers[1] - layers[0]) * tz
}

/// Fractal 2D noise in [0, 1] (mean ~0.5). Octaves finer than twice the
/// pixel footprint are replaced by their mean, a cheap prefilter against
/// aliasing with one ray per pixel.
pub fn fbm2(x: f64, y: f64, seed: u64, wavelength: f64, octaves: u32, footprint: f64) -> f64 {
    let mut sum = 0.0;
    let mut amplitude = 0.5;
    let mut norm = 0.0;
    let mut scale = 1.0 / wavelength;
    for octave in 0..octaves {
        let value = if 1.0 / scale > 2.0 * footprint {
            value_noise2(x * scale, y * scale, seed.wrapping_add(octave as u64))
        } else {
            0.5
        };
        sum += amplitude * value;
        norm += amplitude;
        amplitude *= 0.5;
        scale *= 2.0;
    }
    sum / norm
}

/// Fractal 3D noise, as `fbm2`.
pub fn fbm3(p: &Point3<f64>, seed: u64, wavelength: f64, octaves: u32, footprint: f64) -> f64 {
    let mut sum = 0.0;
    let mut amplitude = 0.5;
    let mut norm = 0.0;
    let mut scale = 1.0 / wavelength;
    for octave in 0..octaves {
        let value = if 1.0 / scale > 2.0 * footprint {
            value_noise3(
                p.x * scale,
                p.y * scale,
                p.z * scale,
                seed.wrapping_add(octave as u64),
            )
        } else {
            0.5
        };
        sum += amplitude * value;
        norm += amplitude;
        amplitude *= 0.5;
        scale *= 2.0;
    }
    sum / norm
}

/// Fraction of a pixel of width `footprint` centred at `x` covered by [lo, hi]
/// (box-filtered indicator, so thin stripes fade instead of aliasing).
fn band_coverage(x: f64, lo: f64, hi: f64, footprint: f64) -> f64 {
    let half = 0.5 * footprint.max(1e-6);
    let overlap = (x + half).min(hi) - (x - half).max(lo);
    (overlap / (2.0 * half)).clamp(0.0, 1.0)
}

/// As `band_coverage` for the band [lo, hi] repeated every `period`.
fn periodic_band_coverage(x: f64, period: f64, lo: f64, hi: f64, footprint: f64) -> f64 {
    if footprint >= period {
        return (hi - lo) / period;
    }
    let local = x.rem_euclid(period);
    band_coverage(local, lo, hi, footprint)
        + band_coverage(local - period, lo, hi, footprint)
        + band_coverage(local + period, lo, hi, footprint)
}

fn mix(a: [f32; 3], b: [f32; 3], weight: f64) -> [f32; 3] {
    let w = weight.clamp(0.0, 1.0) as f32;
    [
        a[0] + (b[0] - a[0]) * w,
        a[1] + (b[1] - a[1]) * w,
        a[2] + (b[2] - a[2]) * w,
    ]
}

fn scale(c: [f32; 3], factor: f64) -> [f32; 3] {
    let f = factor as f32;
    [c[0] * f, c[1] * f, c[2] * f]
}

// ---------------------------------------------------------------------------
// Shapes.

/// Result of intersecting one shape.
#[derive(Debug, Clone, Copy)]
struct ShapeHit {
    distance: f64,
    /// World-frame outward normal.
    normal: Vector3<f64>,
    /// Hit point in the shape's local frame (boxes), world frame otherwise.
    local: Point3<f64>,
    /// Local axis of the face hit (boxes: 0 x, 1 y, 2 z).
    axis: u8,
}

/// Box rotated about the vertical axis by `yaw`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    pub center: Point3<f64>,
    pub half: Vector3<f64>,
    pub cos_yaw: f64,
    pub sin_yaw: f64,
}

impl OrientedBox {
    pub fn new(center: Point3<f64>, half: Vector3<f64>, yaw: f64) -> OrientedBox {
        OrientedBox {
            center,
            half,
            cos_yaw: yaw.cos(),
            sin_yaw: yaw.sin(),
        }
    }

    fn local_from_world(&self, x: f64, y: f64, z: f64) -> [f64; 3] {
        [
            self.cos_yaw * x + self.sin_yaw * y,
            -self.sin_yaw * x + self.cos_yaw * y,
            z,
        ]
    }

    fn world_from_local(&self, v: [f64; 3]) -> Vector3<f64> {
        Vector3::new(
            self.cos_yaw * v[0] - self.sin_yaw * v[1],
            self.sin_yaw * v[0] + self.cos_yaw * v[1],
            v[2],
        )
    }

    fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        max_distance: f64,
    ) -> Option<ShapeHit> {
        let o = self.local_from_world(
            origin.x - self.center.x,
            origin.y - self.center.y,
            origin.z - self.center.z,
        );
        let d = self.local_from_world(dir.x, dir.y, dir.z);
        let half = [self.half.x, self.half.y, self.half.z];
        let mut t_near = f64::NEG_INFINITY;
        let mut t_far = f64::INFINITY;
        let mut near_axis = 0usize;
        for axis in 0..3 {
            if d[axis].abs() < 1e-15 {
                if o[axis].abs() > half[axis] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / d[axis];
            let (mut t0, mut t1) = ((-half[axis] - o[axis]) * inv, (half[axis] - o[axis]) * inv);
            if t0 > t1 {
                std::mem::swap(&mut t0, &mut t1);
            }
            if t0 > t_near {
                t_near = t0;
                near_axis = axis;
            }
            t_far = t_far.min(t1);
            if t_near > t_far {
                return None;
            }
        }
        // Origins inside a box see nothing of it: solids are seen from outside only.
        if t_near < T_MIN || t_near >= max_distance {
            return None;
        }
        let mut normal_local = [0.0; 3];
        normal_local[near_axis] = -d[near_axis].signum();
        Some(ShapeHit {
            distance: t_near,
            normal: self.world_from_local(normal_local),
            local: Point3::new(
                o[0] + t_near * d[0],
                o[1] + t_near * d[1],
                o[2] + t_near * d[2],
            ),
            axis: near_axis as u8,
        })
    }

    fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        let local = self.local_from_world(
            p.x - self.center.x,
            p.y - self.center.y,
            p.z - self.center.z,
        );
        let q = [
            local[0].abs() - self.half.x,
            local[1].abs() - self.half.y,
            local[2].abs() - self.half.z,
        ];
        let outside =
            (q[0].max(0.0).powi(2) + q[1].max(0.0).powi(2) + q[2].max(0.0).powi(2)).sqrt();
        outside + q[0].max(q[1]).max(q[2]).min(0.0)
    }

    fn aabb(&self) -> ([f64; 3], [f64; 3]) {
        let ex = self.cos_yaw.abs() * self.half.x + self.sin_yaw.abs() * self.half.y;
        let ey = self.sin_yaw.abs() * self.half.x + self.cos_yaw.abs() * self.half.y;
        let c = self.center;
        (
            [c.x - ex, c.y - ey, c.z - self.half.z],
            [c.x + ex, c.y + ey, c.z + self.half.z],
        )
    }
}

/// Vertical cylinder with flat caps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerticalCylinder {
    pub x: f64,
    pub y: f64,
    pub radius: f64,
    pub z_min: f64,
    pub z_max: f64,
}

impl VerticalCylinder {
    fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        max_distance: f64,
    ) -> Option<ShapeHit> {
        let (ox, oy) = (origin.x - self.x, origin.y - self.y);
        let mut best: Option<(f64, Vector3<f64>)> = None;
        let a = dir.x * dir.x + dir.y * dir.y;
        if a > 1e-18 {
            let b = ox * dir.x + oy * dir.y;
            let c = ox * ox + oy * oy - self.radius * self.radius;
            let disc = b * b - a * c;
            if disc >= 0.0 {
                let t = (-b - disc.sqrt()) / a;
                let z = origin.z + t * dir.z;
                if t > T_MIN && t < max_distance && z >= self.z_min && z <= self.z_max {
                    let normal = Vector3::new(ox + t * dir.x, oy + t * dir.y, 0.0) / self.radius;
                    best = Some((t, normal));
                }
            }
        }
        let caps = [(self.z_max, 1.0), (self.z_min, -1.0)];
        for (cap_z, side) in caps {
            // A cap faces +z (top) or -z (bottom); only rays arriving from that side hit it.
            if dir.z * side >= 0.0 || (origin.z - cap_z) * side <= 0.0 {
                continue;
            }
            let t = (cap_z - origin.z) / dir.z;
            let limit = best.map_or(max_distance, |(t_best, _)| t_best);
            if t > T_MIN && t < limit {
                let (px, py) = (ox + t * dir.x, oy + t * dir.y);
                if px * px + py * py <= self.radius * self.radius {
                    best = Some((t, Vector3::new(0.0, 0.0, side)));
                }
            }
        }
        best.map(|(t, normal)| ShapeHit {
            distance: t,
            normal,
            local: origin + dir * t,
            axis: if normal.z != 0.0 { 2 } else { 0 },
        })
    }

    fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        let radial = ((p.x - self.x).powi(2) + (p.y - self.y).powi(2)).sqrt() - self.radius;
        let vertical = (self.z_min - p.z).max(p.z - self.z_max);
        let outside = (radial.max(0.0).powi(2) + vertical.max(0.0).powi(2)).sqrt();
        outside + radial.max(vertical).min(0.0)
    }

    fn aabb(&self) -> ([f64; 3], [f64; 3]) {
        let r = self.radius;
        (
            [self.x - r, self.y - r, self.z_min],
            [self.x + r, self.y + r, self.z_max],
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub center: Point3<f64>,
    pub radius: f64,
}

impl Sphere {
    fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        max_distance: f64,
    ) -> Option<ShapeHit> {
        let oc = origin - self.center;
        let b = oc.dot(dir);
        let c = oc.norm_squared() - self.radius * self.radius;
        let disc = b * b - c;
        if disc < 0.0 {
            return None;
        }
        let t = -b - disc.sqrt();
        if t <= T_MIN || t >= max_distance {
            return None;
        }
        let point = origin + dir * t;
        Some(ShapeHit {
            distance: t,
            normal: (point - self.center) / self.radius,
            local: point,
            axis: 0,
        })
    }

    fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        (p - self.center).norm() - self.radius
    }

    fn aabb(&self) -> ([f64; 3], [f64; 3]) {
        let (c, r) = (self.center, self.radius);
        ([c.x - r, c.y - r, c.z - r], [c.x + r, c.y + r, c.z + r])
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Box(OrientedBox),
    Cylinder(VerticalCylinder),
    Sphere(Sphere),
}

impl Shape {
    fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        max_distance: f64,
    ) -> Option<ShapeHit> {
        match self {
            Shape::Box(b) => b.intersect(origin, dir, max_distance),
            Shape::Cylinder(c) => c.intersect(origin, dir, max_distance),
            Shape::Sphere(s) => s.intersect(origin, dir, max_distance),
        }
    }

    /// Exact signed distance (negative inside).
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        match self {
            Shape::Box(b) => b.signed_distance(p),
            Shape::Cylinder(c) => c.signed_distance(p),
            Shape::Sphere(s) => s.signed_distance(p),
        }
    }

    /// Axis-aligned bounds (min, max).
    pub fn aabb(&self) -> ([f64; 3], [f64; 3]) {
        match self {
            Shape::Box(b) => b.aabb(),
            Shape::Cylinder(c) => c.aabb(),
            Shape::Sphere(s) => s.aabb(),
        }
    }
}

// ---------------------------------------------------------------------------
// Materials.

/// Facade textures of buildings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FacadeStyle {
    /// Coarse brick courses with mortar joints.
    Brick,
    /// Rendered wall with a grid of windows per floor and shop windows below.
    Windows,
    /// Rendered wall with soft noise only (weakly textured).
    Stucco,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    /// Raised sidewalk slab: paving tiles on top, concrete kerb faces.
    Sidewalk,
    /// Building walls in `style` over `tint`; the top face is a gravel roof.
    Facade {
        style: FacadeStyle,
        tint: [f32; 3],
        seed: u32,
    },
    /// One flat colour, no texture at all (hard case for matching).
    Plain {
        colour: [f32; 3],
    },
    /// Street light and sign poles.
    Metal,
    Bark,
    Foliage {
        tint: [f32; 3],
        seed: u32,
    },
    CarPaint {
        colour: [f32; 3],
    },
    CarGlass,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    pub material: Material,
}

/// A car driving along the road at a fixed lateral offset:
/// `s(t) = start_s + speed * t`, or, when `follows_ego`, `start_s` ahead of the ego's own
/// arc length (a lead car that brakes and stops with the ego).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovingCar {
    pub start_s: f64,
    /// Signed speed along s (negative: oncoming); unused when `follows_ego`.
    pub speed: f64,
    pub follows_ego: bool,
    pub lateral: f64,
    pub length: f64,
    pub colour: [f32; 3],
}

impl MovingCar {
    /// Arc length of the car's centre at time `t_s`.
    pub fn arc_length(&self, trajectory: &Trajectory, t_s: f64) -> f64 {
        if self.follows_ego {
            trajectory.arc_length(t_s) + self.start_s
        } else {
            self.start_s + self.speed * t_s
        }
    }
}

const CAR_WIDTH: f64 = 1.8;
const CAR_COLOURS: [[f32; 3]; 8] = [
    [0.75, 0.1, 0.08],
    [0.1, 0.2, 0.55],
    [0.85, 0.85, 0.85],
    [0.12, 0.12, 0.13],
    [0.55, 0.56, 0.58],
    [0.1, 0.4, 0.2],
    [0.85, 0.7, 0.15],
    [0.35, 0.2, 0.12],
];
const FACADE_TINTS: [[f32; 3]; 7] = [
    [0.72, 0.66, 0.56],
    [0.62, 0.36, 0.28],
    [0.8, 0.78, 0.72],
    [0.5, 0.52, 0.56],
    [0.78, 0.62, 0.45],
    [0.55, 0.6, 0.5],
    [0.68, 0.5, 0.42],
];
const PLAIN_COLOURS: [[f32; 3]; 5] = [
    [0.82, 0.8, 0.76],
    [0.6, 0.62, 0.66],
    [0.7, 0.55, 0.45],
    [0.45, 0.5, 0.42],
    [0.9, 0.88, 0.82],
];

/// Car body, cabin and dark underbody as boxes for a car centred at (x, y) with heading `yaw`.
fn car_primitives(x: f64, y: f64, yaw: f64, length: f64, colour: [f32; 3]) -> [Primitive; 3] {
    let (c, s) = (yaw.cos(), yaw.sin());
    let cabin_shift = -0.05 * length;
    [
        Primitive {
            shape: Shape::Box(OrientedBox::new(
                Point3::new(x, y, 0.62),
                Vector3::new(0.5 * length, 0.5 * CAR_WIDTH, 0.38),
                yaw,
            )),
            material: Material::CarPaint { colour },
        },
        Primitive {
            shape: Shape::Box(OrientedBox::new(
                Point3::new(x + c * cabin_shift, y + s * cabin_shift, 1.22),
                Vector3::new(0.28 * length, 0.45 * CAR_WIDTH, 0.22),
                yaw,
            )),
            material: Material::CarGlass,
        },
        Primitive {
            shape: Shape::Box(OrientedBox::new(
                Point3::new(x, y, 0.12),
                Vector3::new(0.5 * length - 0.25, 0.5 * CAR_WIDTH - 0.05, 0.12),
                yaw,
            )),
            material: Material::Plain {
                colour: [0.05, 0.05, 0.05],
            },
        },
    ]
}

// ---------------------------------------------------------------------------
// Acceleration grid.

/// Uniform 2D grid over the scene's footprint; each cell lists the static
/// primitives whose bounds overlap it. Rays walk it with a 2D DDA.
#[derive(Debug, Clone)]
struct Grid {
    x0: f64,
    y0: f64,
    nx: usize,
    ny: usize,
    cell_start: Vec<u32>,
    cell_items: Vec<u32>,
    /// Highest point of anything in each cell, to skip cells a ray passes above.
    cell_z_max: Vec<f64>,
    /// Index of the road sample nearest each cell centre (u32::MAX: far from the road).
    nearest_road: Vec<u32>,
    z_top: f64,
}

impl Grid {
    fn build(primitives: &[Primitive], road: &[RoadSample]) -> Grid {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        let mut z_top: f64 = 0.0;
        let bounds: Vec<([f64; 3], [f64; 3])> = primitives.iter().map(|p| p.shape.aabb()).collect();
        for (min, max) in &bounds {
            for k in 0..2 {
                lo[k] = lo[k].min(min[k]);
                hi[k] = hi[k].max(max[k]);
            }
            z_top = z_top.max(max[2]);
        }
        for sample in road {
            lo[0] = lo[0].min(sample.x - ROAD_INFLUENCE);
            lo[1] = lo[1].min(sample.y - ROAD_INFLUENCE);
            hi[0] = hi[0].max(sample.x + ROAD_INFLUENCE);
            hi[1] = hi[1].max(sample.y + ROAD_INFLUENCE);
        }
        if !lo[0].is_finite() {
            lo = [-1.0, -1.0];
            hi = [1.0, 1.0];
        }
        let nx = (((hi[0] - lo[0]) / CELL_SIZE).ceil() as usize).max(1);
        let ny = (((hi[1] - lo[1]) / CELL_SIZE).ceil() as usize).max(1);
        let cell_range = |min: &[f64; 3], max: &[f64; 3]| {
            let ix0 = (((min[0] - lo[0]) / CELL_SIZE).floor().max(0.0) as usize).min(nx - 1);
            let ix1 = (((max[0] - lo[0]) / CELL_SIZE).floor().max(0.0) as usize).min(nx - 1);
            let iy0 = (((min[1] - lo[1]) / CELL_SIZE).floor().max(0.0) as usize).min(ny - 1);
            let iy1 = (((max[1] - lo[1]) / CELL_SIZE).floor().max(0.0) as usize).min(ny - 1);
            (ix0, ix1, iy0, iy1)
        };
        let mut counts = vec![0u32; nx * ny];
        for (min, max) in &bounds {
            let (ix0, ix1, iy0, iy1) = cell_range(min, max);
            for iy in iy0..=iy1 {
                for ix in ix0..=ix1 {
                    counts[iy * nx + ix] += 1;
                }
            }
        }
        let mut cell_start = vec![0u32; nx * ny + 1];
        for cell in 0..nx * ny {
            cell_start[cell + 1] = cell_start[cell] + counts[cell];
        }
        let mut fill = cell_start.clone();
        let mut cell_items = vec![0u32; cell_start[nx * ny] as usize];
        let mut cell_z_max = vec![f64::NEG_INFINITY; nx * ny];
        for (index, (min, max)) in bounds.iter().enumerate() {
            let (ix0, ix1, iy0, iy1) = cell_range(min, max);
            for iy in iy0..=iy1 {
                for ix in ix0..=ix1 {
                    let cell = iy * nx + ix;
                    cell_items[fill[cell] as usize] = index as u32;
                    fill[cell] += 1;
                    cell_z_max[cell] = cell_z_max[cell].max(max[2]);
                }
            }
        }

        let mut nearest_road = vec![u32::MAX; nx * ny];
        let mut nearest_distance = vec![f64::INFINITY; nx * ny];
        let reach = (ROAD_INFLUENCE / CELL_SIZE).ceil() as i64;
        for (index, sample) in road.iter().enumerate() {
            let cx = ((sample.x - lo[0]) / CELL_SIZE).floor() as i64;
            let cy = ((sample.y - lo[1]) / CELL_SIZE).floor() as i64;
            for iy in (cy - reach).max(0)..=(cy + reach).min(ny as i64 - 1) {
                for ix in (cx - reach).max(0)..=(cx + reach).min(nx as i64 - 1) {
                    let centre_x = lo[0] + (ix as f64 + 0.5) * CELL_SIZE;
                    let centre_y = lo[1] + (iy as f64 + 0.5) * CELL_SIZE;
                    let distance = (centre_x - sample.x).powi(2) + (centre_y - sample.y).powi(2);
                    let cell = iy as usize * nx + ix as usize;
                    if distance < nearest_distance[cell]
                        && distance < ROAD_INFLUENCE * ROAD_INFLUENCE
                    {
                        nearest_distance[cell] = distance;
                        nearest_road[cell] = index as u32;
                    }
                }
            }
        }

        Grid {
            x0: lo[0],
            y0: lo[1],
            nx,
            ny,
            cell_start,
            cell_items,
            cell_z_max,
            nearest_road,
            z_top: z_top + 1e-6,
        }
    }

    fn cell_of(&self, x: f64, y: f64) -> Option<usize> {
        let fx = (x - self.x0) / CELL_SIZE;
        let fy = (y - self.y0) / CELL_SIZE;
        if !(fx >= 0.0 && fy >= 0.0 && fx < self.nx as f64 && fy < self.ny as f64) {
            return None;
        }
        Some(fy as usize * self.nx + fx as usize)
    }

    fn items(&self, cell: usize) -> &[u32] {
        &self.cell_items[self.cell_start[cell] as usize..self.cell_start[cell + 1] as usize]
    }

    /// Closest static hit closer than `best.0`; updates `best` in place.
    fn cast(
        &self,
        primitives: &[Primitive],
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        best: &mut (f64, Option<(Surface, ShapeHit)>),
    ) {
        let mut t_enter: f64 = 0.0;
        let mut t_exit = best.0;
        let o = [origin.x, origin.y, origin.z];
        let d = [dir.x, dir.y, dir.z];
        let slabs = [
            (self.x0, self.x0 + self.nx as f64 * CELL_SIZE),
            (self.y0, self.y0 + self.ny as f64 * CELL_SIZE),
            (0.0, self.z_top),
        ];
        for (axis, (lo, hi)) in slabs.iter().enumerate() {
            if d[axis].abs() < 1e-15 {
                if o[axis] < *lo || o[axis] > *hi {
                    return;
                }
                continue;
            }
            let (ta, tb) = ((lo - o[axis]) / d[axis], (hi - o[axis]) / d[axis]);
            t_enter = t_enter.max(ta.min(tb));
            t_exit = t_exit.min(ta.max(tb));
        }
        if t_enter >= t_exit {
            return;
        }
        let start_x = o[0] + d[0] * t_enter;
        let start_y = o[1] + d[1] * t_enter;
        let mut ix =
            (((start_x - self.x0) / CELL_SIZE).floor().max(0.0) as usize).min(self.nx - 1) as i64;
        let mut iy =
            (((start_y - self.y0) / CELL_SIZE).floor().max(0.0) as usize).min(self.ny - 1) as i64;
        let axis_setup = |i: i64, origin0: f64, o: f64, d: f64| -> (i64, f64, f64) {
            if d > 1e-15 {
                (
                    1,
                    (origin0 + (i + 1) as f64 * CELL_SIZE - o) / d,
                    CELL_SIZE / d,
                )
            } else if d < -1e-15 {
                (-1, (origin0 + i as f64 * CELL_SIZE - o) / d, -CELL_SIZE / d)
            } else {
                (0, f64::INFINITY, f64::INFINITY)
            }
        };
        let (step_x, mut next_x, delta_x) = axis_setup(ix, self.x0, o[0], d[0]);
        let (step_y, mut next_y, delta_y) = axis_setup(iy, self.y0, o[1], d[1]);
        let mut t_cell_enter = t_enter;
        loop {
            let t_cell_exit = next_x.min(next_y).min(t_exit);
            let cell = iy as usize * self.nx + ix as usize;
            let z_lowest = (o[2] + d[2] * t_cell_enter).min(o[2] + d[2] * t_cell_exit);
            if z_lowest <= self.cell_z_max[cell] {
                for &index in self.items(cell) {
                    if let Some(hit) = primitives[index as usize]
                        .shape
                        .intersect(origin, dir, best.0)
                    {
                        *best = (hit.distance, Some((Surface::Static(index), hit)));
                    }
                }
            }
            // Hits inside this cell cannot be beaten by later cells.
            if best.0 <= t_cell_exit || t_cell_exit >= t_exit.min(best.0) {
                return;
            }
            if next_x < next_y {
                ix += step_x;
                if ix < 0 || ix >= self.nx as i64 {
                    return;
                }
                t_cell_enter = next_x;
                next_x += delta_x;
            } else {
                iy += step_y;
                if iy < 0 || iy >= self.ny as i64 {
                    return;
                }
                t_cell_enter = next_y;
                next_y += delta_y;
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Scene.

#[derive(Debug, Clone, Copy)]
struct RoadSample {
    s: f64,
    x: f64,
    y: f64,
    cos: f64,
    sin: f64,
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Ground,
    /// Index into `Scene::primitives()`.
    Static(u32),
    /// Index into `SceneAt::moving_primitives()`.
    Moving(u32),
}

/// Closest intersection of a ray with the scene.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Distance along the (unit) ray.
    pub distance: f64,
    pub point: Point3<f64>,
    /// Unit normal, facing the ray.
    pub normal: Vector3<f64>,
    pub surface: Surface,
    local: Point3<f64>,
    axis: u8,
}

/// Procedural street scene; see the module docs.
#[derive(Debug, Clone)]
pub struct Scene {
    seed: u64,
    trajectory: Trajectory,
    s_range: (f64, f64),
    primitives: Vec<Primitive>,
    moving_cars: Vec<MovingCar>,
    crosswalks: Vec<f64>,
    road: Vec<RoadSample>,
    grid: Grid,
}

/// Helper turning road coordinates into world placements during generation.
struct Placer<'a> {
    trajectory: &'a Trajectory,
}

impl Placer<'_> {
    /// World (x, y) and road heading at road coordinates (s, l).
    fn at(&self, s: f64, l: f64) -> (f64, f64, f64) {
        let (centre, heading) = self.trajectory.road_pose(s);
        (
            centre[0] - l * heading.sin(),
            centre[1] + l * heading.cos(),
            heading,
        )
    }

    /// Largest |curvature| over [s0, s1].
    fn max_curvature(&self, s0: f64, s1: f64) -> f64 {
        (0..=4)
            .map(|k| {
                self.trajectory
                    .curvature(s0 + (s1 - s0) * k as f64 / 4.0)
                    .abs()
            })
            .fold(0.0, f64::max)
    }
}

impl Scene {
    /// Scene along `trajectory` covering the ego's first `duration_s` seconds
    /// (plus margins behind and ahead for every camera's view).
    pub fn generate(seed: u64, trajectory: &Trajectory, duration_s: f64) -> Scene {
        let mut rng = Rng::new(seed ^ 0x5CE4_E000);
        let duration_s = if duration_s.is_finite() {
            duration_s.max(0.0)
        } else {
            0.0
        };
        let s_end = trajectory.arc_length(duration_s).max(0.0);
        let s_lo = -80.0;
        let s_hi = s_end + 160.0;
        let placer = Placer { trajectory };
        let mut primitives: Vec<Primitive> = Vec::new();

        let road_s0 = s_lo - 60.0;
        let road_count = ((s_hi + 60.0 - road_s0) / ROAD_SAMPLE_STEP).ceil() as usize + 1;
        let road: Vec<RoadSample> = (0..road_count)
            .map(|i| {
                let s = road_s0 + i as f64 * ROAD_SAMPLE_STEP;
                let (centre, heading) = trajectory.road_pose(s);
                RoadSample {
                    s,
                    x: centre[0],
                    y: centre[1],
                    cos: heading.cos(),
                    sin: heading.sin(),
                }
            })
            .collect();

        // Sidewalk slabs; longer than their spacing so bends leave no gaps.
        let slab = 4.0;
        for side in [-1.0, 1.0] {
            let mut s = s_lo - 50.0;
            while s < s_hi + 50.0 {
                let centre_s = s + 0.5 * slab;
                let overlap = 0.05 + SIDEWALK_OUTER * slab * placer.max_curvature(s, s + slab);
                let lateral = side * 0.5 * (KERB_OFFSET + SIDEWALK_OUTER);
                let (x, y, heading) = placer.at(centre_s, lateral);
                primitives.push(Primitive {
                    shape: Shape::Box(OrientedBox::new(
                        Point3::new(x, y, 0.5 * SIDEWALK_HEIGHT),
                        Vector3::new(
                            0.5 * slab + overlap,
                            0.5 * (SIDEWALK_OUTER - KERB_OFFSET),
                            0.5 * SIDEWALK_HEIGHT,
                        ),
                        heading,
                    )),
                    material: Material::Sidewalk,
                });
                s += slab;
            }
        }

        let mut frontage = Vec::new();
        let mut roadside = Vec::new();
        for side in [-1.0, 1.0] {
            Self::generate_frontage(
                &mut rng,
                &placer,
                side,
                s_lo - 40.0,
                s_hi + 60.0,
                &mut frontage,
            );
            Self::generate_street_furniture(
                &mut rng,
                &placer,
                side,
                s_lo - 20.0,
                s_hi + 40.0,
                &mut roadside,
            );
            Self::generate_parked_cars(
                &mut rng,
                &placer,
                side,
                s_lo - 20.0,
                s_hi + 40.0,
                &mut roadside,
            );
        }
        // Objects placed beside one stretch of road can land on another
        // stretch after a bend; keep only those clear of the whole road.
        primitives.extend(keep_clear_of_road(frontage, &road, SIDEWALK_OUTER - 0.01));
        primitives.extend(keep_clear_of_road(roadside, &road, LANE_EDGE + 0.1));

        let mut crosswalks = Vec::new();
        let mut s = rng.range(30.0, 90.0);
        while s < s_hi {
            crosswalks.push(s);
            s += rng.range(90.0, 180.0);
        }

        // Oncoming cars meet the ego at random times within the clip; one car
        // in the outer right lane unless the ego changes into that lane.
        let mut moving_cars = Vec::new();
        // One speed per oncoming lane and spaced meeting times, so cars in
        // the same lane never drive through each other.
        let lane_speeds = [rng.range(8.0, 14.0), rng.range(6.0, 11.0)];
        let spacing = (duration_s / 6.0).max(1.5);
        let mut meet_time = rng.range(-1.0, 1.0);
        while meet_time < duration_s + 2.0 {
            let lane = usize::from(rng.chance(0.4));
            let speed = lane_speeds[lane];
            let meet_s = trajectory.arc_length(meet_time.max(0.0))
                + trajectory.cruise_speed() * meet_time.min(0.0);
            moving_cars.push(MovingCar {
                start_s: meet_s + speed * meet_time,
                speed: -speed,
                follows_ego: false,
                lateral: (0.5 + lane as f64) * LANE_WIDTH,
                length: rng.range(4.0, 4.9),
                colour: *rng.pick(&CAR_COLOURS),
            });
            meet_time += rng.range(spacing, spacing + 3.5);
        }
        if trajectory.kind() != TrajectoryKind::LaneChange {
            moving_cars.push(MovingCar {
                start_s: rng.range(-25.0, 35.0),
                speed: trajectory.cruise_speed() * rng.range(0.7, 1.3) + 1.0,
                follows_ego: false,
                lateral: -1.5 * LANE_WIDTH,
                length: rng.range(4.0, 4.9),
                colour: *rng.pick(&CAR_COLOURS),
            });
        }
        // A lead car in the ego's start lane keeping a constant gap: moving,
        // yet static relative to the ego (a classic hard case).
        if rng.chance(0.6) {
            moving_cars.push(MovingCar {
                start_s: rng.range(14.0, 25.0),
                speed: 0.0,
                follows_ego: true,
                lateral: START_LANE_OFFSET,
                length: rng.range(4.0, 4.9),
                colour: *rng.pick(&CAR_COLOURS),
            });
        }

        let grid = Grid::build(&primitives, &road);
        Scene {
            seed,
            trajectory: trajectory.clone(),
            s_range: (s_lo, s_hi),
            primitives,
            moving_cars,
            crosswalks,
            road,
            grid,
        }
    }

    /// Buildings, walls, parks and empty lots behind the sidewalk on one side (+1 left, -1 right).
    fn generate_frontage(
        rng: &mut Rng,
        placer: &Placer,
        side: f64,
        s_start: f64,
        s_end: f64,
        out: &mut Vec<Primitive>,
    ) {
        let mut s = s_start;
        while s < s_end {
            let width = rng.range(8.0, 22.0);
            let kind = rng.next_f64();
            let centre_s = s + 0.5 * width;
            // Tangent-aligned boxes on the inside of a bend reach towards the road at their ends.
            let bend_margin = 1.2 * (0.5 * width).powi(2) * placer.max_curvature(s, s + width);
            let setback = SIDEWALK_OUTER + rng.range(0.3, 3.0) + bend_margin;
            if kind < 0.62 {
                let depth = rng.range(8.0, 16.0);
                let height = if rng.chance(0.3) {
                    rng.range(14.0, 28.0)
                } else {
                    rng.range(5.0, 14.0)
                };
                let roll = rng.next_f64();
                let material = if roll < 0.18 {
                    Material::Plain {
                        colour: *rng.pick(&PLAIN_COLOURS),
                    }
                } else {
                    let style = if roll < 0.45 {
                        FacadeStyle::Brick
                    } else if roll < 0.85 {
                        FacadeStyle::Windows
                    } else {
                        FacadeStyle::Stucco
                    };
                    Material::Facade {
                        style,
                        tint: *rng.pick(&FACADE_TINTS),
                        seed: rng.next_u64() as u32,
                    }
                };
                let (x, y, heading) = placer.at(centre_s, side * (setback + 0.5 * depth));
                out.push(Primitive {
                    shape: Shape::Box(OrientedBox::new(
                        Point3::new(x, y, 0.5 * height),
                        Vector3::new(0.5 * width, 0.5 * depth, 0.5 * height),
                        heading,
                    )),
                    material,
                });
                if rng.chance(0.35) {
                    // Rooftop plant room, untextured.
                    let box_height = rng.range(1.5, 3.0);
                    out.push(Primitive {
                        shape: Shape::Box(OrientedBox::new(
                            Point3::new(x, y, height + 0.5 * box_height),
                            Vector3::new(0.25 * width, 0.25 * depth, 0.5 * box_height),
                            heading,
                        )),
                        material: Material::Plain {
                            colour: *rng.pick(&PLAIN_COLOURS),
                        },
                    });
                }
            } else if kind < 0.74 {
                // Long untextured wall.
                let height = rng.range(2.0, 3.5);
                let (x, y, heading) = placer.at(centre_s, side * (setback + 0.2));
                out.push(Primitive {
                    shape: Shape::Box(OrientedBox::new(
                        Point3::new(x, y, 0.5 * height),
                        Vector3::new(0.5 * width, 0.2, 0.5 * height),
                        heading,
                    )),
                    material: Material::Plain {
                        colour: *rng.pick(&PLAIN_COLOURS),
                    },
                });
            } else if kind < 0.9 {
                // Park: a few trees.
                let trees = 2 + (rng.next_u64() % 4) as usize;
                for _ in 0..trees {
                    let tree_s = rng.range(s, s + width);
                    let lateral = side * rng.range(setback + 2.0, setback + 14.0);
                    let (x, y, _) = placer.at(tree_s, lateral);
                    push_tree(rng, x, y, 0.0, 1.0, out);
                }
            }
            // Background row: taller blocks further back fill the skyline.
            if rng.chance(0.5) {
                let depth = rng.range(10.0, 20.0);
                let height = rng.range(15.0, 40.0);
                let back = setback + rng.range(22.0, 35.0) + bend_margin;
                let (x, y, heading) = placer.at(centre_s, side * (back + 0.5 * depth));
                let style = if rng.chance(0.6) {
                    FacadeStyle::Windows
                } else {
                    FacadeStyle::Stucco
                };
                out.push(Primitive {
                    shape: Shape::Box(OrientedBox::new(
                        Point3::new(x, y, 0.5 * height),
                        Vector3::new(0.5 * width, 0.5 * depth, 0.5 * height),
                        heading,
                    )),
                    material: Material::Facade {
                        style,
                        tint: *rng.pick(&FACADE_TINTS),
                        seed: rng.next_u64() as u32,
                    },
                });
            }
            s += width + rng.range(0.5, 4.0);
        }
    }

    /// Street lights, signs and sidewalk trees on one side.
    fn generate_street_furniture(
        rng: &mut Rng,
        placer: &Placer,
        side: f64,
        s_start: f64,
        s_end: f64,
        out: &mut Vec<Primitive>,
    ) {
        let pole_lateral = KERB_OFFSET + 0.4;
        let mut s = s_start + rng.range(0.0, 20.0);
        while s < s_end {
            let (x, y, heading) = placer.at(s, side * pole_lateral);
            let height = rng.range(6.5, 8.0);
            out.push(Primitive {
                shape: Shape::Cylinder(VerticalCylinder {
                    x,
                    y,
                    radius: 0.1,
                    z_min: 0.0,
                    z_max: height,
                }),
                material: Material::Metal,
            });
            // Arm over the parking strip with the lamp head at its end.
            let (arm_x, arm_y, _) = placer.at(s, side * (pole_lateral - 0.8));
            out.push(Primitive {
                shape: Shape::Box(OrientedBox::new(
                    Point3::new(arm_x, arm_y, height - 0.1),
                    Vector3::new(0.06, 0.8, 0.05),
                    heading,
                )),
                material: Material::Metal,
            });
            let (lamp_x, lamp_y, _) = placer.at(s, side * (pole_lateral - 1.6));
            out.push(Primitive {
                shape: Shape::Box(OrientedBox::new(
                    Point3::new(lamp_x, lamp_y, height - 0.15),
                    Vector3::new(0.3, 0.15, 0.07),
                    heading,
                )),
                material: Material::Plain {
                    colour: [0.3, 0.3, 0.32],
                },
            });
            if rng.chance(0.35) {
                let sign_s = s + rng.range(4.0, 10.0);
                let (sx, sy, sign_heading) = placer.at(sign_s, side * (KERB_OFFSET + 0.3));
                out.push(Primitive {
                    shape: Shape::Cylinder(VerticalCylinder {
                        x: sx,
                        y: sy,
                        radius: 0.04,
                        z_min: 0.0,
                        z_max: 2.6,
                    }),
                    material: Material::Metal,
                });
                let colour = *rng.pick(&[
                    [0.75, 0.08, 0.08],
                    [0.1, 0.25, 0.7],
                    [0.9, 0.9, 0.9],
                    [0.9, 0.75, 0.1],
                ]);
                out.push(Primitive {
                    shape: Shape::Box(OrientedBox::new(
                        Point3::new(sx, sy, 2.6),
                        Vector3::new(0.03, 0.35, 0.35),
                        sign_heading,
                    )),
                    material: Material::Plain { colour },
                });
            }
            s += rng.range(25.0, 35.0);
        }
        let mut s = s_start + rng.range(0.0, 10.0);
        while s < s_end {
            if rng.chance(0.65) {
                let (x, y, _) = placer.at(s, side * (KERB_OFFSET + 2.1));
                push_tree(rng, x, y, SIDEWALK_HEIGHT, 0.8, out);
            }
            s += rng.range(9.0, 16.0);
        }
    }

    /// Parked cars in the parking strip on one side.
    fn generate_parked_cars(
        rng: &mut Rng,
        placer: &Placer,
        side: f64,
        s_start: f64,
        s_end: f64,
        out: &mut Vec<Primitive>,
    ) {
        let lateral = side * 0.5 * (LANE_EDGE + KERB_OFFSET);
        let mut s = s_start;
        while s < s_end {
            if rng.chance(0.3) {
                s += rng.range(5.0, 25.0);
                continue;
            }
            let length = rng.range(4.0, 4.9);
            let (x, y, heading) = placer.at(s + 0.5 * length, lateral);
            out.extend(car_primitives(
                x,
                y,
                heading,
                length,
                *rng.pick(&CAR_COLOURS),
            ));
            s += length + rng.range(0.8, 3.0);
        }
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    /// Arc-length range along the road that is populated.
    pub fn s_range(&self) -> (f64, f64) {
        self.s_range
    }

    pub fn primitives(&self) -> &[Primitive] {
        &self.primitives
    }

    pub fn moving_cars(&self) -> &[MovingCar] {
        &self.moving_cars
    }

    /// The scene frozen at time `t_s` (moving cars placed), ready for ray casts.
    pub fn at(&self, t_s: f64) -> SceneAt<'_> {
        let moving = self
            .moving_cars
            .iter()
            .flat_map(|car| {
                let (centre, heading) = self
                    .trajectory
                    .road_pose(car.arc_length(&self.trajectory, t_s));
                let x = centre[0] - car.lateral * heading.sin();
                let y = centre[1] + car.lateral * heading.cos();
                car_primitives(x, y, heading, car.length, car.colour)
            })
            .collect();
        SceneAt {
            scene: self,
            t_s,
            moving,
        }
    }

    /// Road coordinates (s, l) of a world point (x, y): arc length of the
    /// nearest centreline point and signed lateral offset (left positive).
    /// None far (> ~40 m) from the road.
    pub fn road_coords(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let cell = self.grid.cell_of(x, y)?;
        let start = self.grid.nearest_road[cell];
        if start == u32::MAX {
            return None;
        }
        let distance2 = |i: usize| {
            let sample = &self.road[i];
            (x - sample.x).powi(2) + (y - sample.y).powi(2)
        };
        // Hill-climb from the cell's nearest sample to the point's nearest sample.
        let mut index = start as usize;
        let mut best = distance2(index);
        for _ in 0..64 {
            if index + 1 < self.road.len() && distance2(index + 1) < best {
                index += 1;
            } else if index > 0 && distance2(index - 1) < best {
                index -= 1;
            } else {
                break;
            }
            best = distance2(index);
        }
        let sample = &self.road[index];
        let (dx, dy) = (x - sample.x, y - sample.y);
        let along = dx * sample.cos + dy * sample.sin;
        let lateral = -dx * sample.sin + dy * sample.cos;
        // Offsets along the tangent shrink by (1 - kappa l) away from the
        // centreline; one Newton step on the exact centreline fixes that.
        let s_guess =
            sample.s + along / (1.0 - self.trajectory.curvature(sample.s) * lateral).max(0.2);
        let (centre, heading) = self.trajectory.road_pose(s_guess);
        let (cos, sin) = (heading.cos(), heading.sin());
        let (dx, dy) = (x - centre[0], y - centre[1]);
        let along = dx * cos + dy * sin;
        let lateral = -dx * sin + dy * cos;
        let s = s_guess + along / (1.0 - self.trajectory.curvature(s_guess) * lateral).max(0.2);
        Some((s, lateral))
    }

    /// Lidar scan from a sensor at `world_from_sensor` (x forward, y left, z up) at time `t_s`:
    /// `LIDAR_BEAMS` x `LIDAR_AZIMUTHS` rays, points in the sensor frame, range noise
    /// (1 cm sigma) and 2 % dropouts drawn from `rng_seed`.
    pub fn lidar_points(
        &self,
        world_from_sensor: &Isometry3<f64>,
        t_s: f64,
        rng_seed: u64,
    ) -> Vec<[f32; 3]> {
        let snapshot = self.at(t_s);
        let origin = Point3::from(world_from_sensor.translation.vector);
        let beams: Vec<Vec<[f32; 3]>> = (0..LIDAR_BEAMS)
            .into_par_iter()
            .map(|beam| {
                let mut rng = Rng::new(mix64(rng_seed) ^ beam as u64);
                let fraction = beam as f64 / (LIDAR_BEAMS - 1) as f64;
                let elevation = (LIDAR_ELEVATION_MIN_DEG
                    + (LIDAR_ELEVATION_MAX_DEG - LIDAR_ELEVATION_MIN_DEG) * fraction)
                    .to_radians();
                let mut points = Vec::with_capacity(LIDAR_AZIMUTHS);
                for step in 0..LIDAR_AZIMUTHS {
                    let azimuth = 2.0 * std::f64::consts::PI * step as f64 / LIDAR_AZIMUTHS as f64;
                    let dir_sensor = Vector3::new(
                        elevation.cos() * azimuth.cos(),
                        elevation.cos() * azimuth.sin(),
                        elevation.sin(),
                    );
                    let dir_world = world_from_sensor.rotation * dir_sensor;
                    let noise = 0.01 * rng.gaussian();
                    let dropped = rng.chance(0.02);
                    if let Some(hit) = snapshot.cast(&origin, &dir_world, LIDAR_MAX_RANGE) {
                        if !dropped {
                            let range = hit.distance + noise;
                            points.push([
                                (dir_sensor.x * range) as f32,
                                (dir_sensor.y * range) as f32,
                                (dir_sensor.z * range) as f32,
                            ]);
                        }
                    }
                }
                points
            })
            .collect();
        beams.concat()
    }

    fn ground_albedo(&self, point: &Point3<f64>, footprint: f64) -> [f32; 3] {
        let (x, y) = (point.x, point.y);
        let grass = || {
            let n = fbm2(x, y, self.seed ^ 0x6A55, 3.0, 4, footprint);
            mix([0.22, 0.32, 0.12], [0.42, 0.38, 0.22], n)
        };
        let Some((s, l)) = self.road_coords(x, y) else {
            return grass();
        };
        let a = l.abs();
        if a > SIDEWALK_OUTER {
            return grass();
        }
        if a > KERB_OFFSET {
            // Under the sidewalk slabs; only visible through tiny bend gaps.
            return [0.55, 0.55, 0.53];
        }
        let grain = fbm2(x, y, self.seed ^ 0xA5F, 0.7, 4, footprint);
        let patches = fbm2(x, y, self.seed ^ 0xBA7C, 9.0, 2, footprint);
        let mut colour = scale([0.3, 0.3, 0.31], 0.8 + 0.3 * grain + 0.25 * (patches - 0.5));
        if a > LANE_EDGE {
            colour = scale(colour, 1.08);
        }
        // Worn, darker wheel tracks in the middle of each lane.
        let lane_local = a.rem_euclid(LANE_WIDTH) - 0.5 * LANE_WIDTH;
        if a < LANE_EDGE {
            let tracks = band_coverage(lane_local.abs(), 0.55, 1.1, footprint);
            colour = scale(colour, 1.0 - 0.12 * tracks);
        }
        let white = [0.88, 0.88, 0.86];
        let yellow = [0.85, 0.7, 0.2];
        // Double yellow centre line, dashed lane dividers, solid edge lines.
        let centre_line = band_coverage(a, 0.08, 0.2, footprint);
        colour = mix(colour, yellow, centre_line);
        let divider = band_coverage(a, LANE_WIDTH - 0.075, LANE_WIDTH + 0.075, footprint)
            * periodic_band_coverage(s, 12.0, 0.0, 4.0, footprint);
        let edge = band_coverage(a, LANE_EDGE - 0.1, LANE_EDGE + 0.05, footprint);
        colour = mix(colour, white, divider + edge);
        for &crossing in &self.crosswalks {
            if a < LANE_EDGE && (s - crossing).abs() < 3.0 {
                let along = band_coverage(s, crossing, crossing + 3.0, footprint);
                let stripes = periodic_band_coverage(l, 1.2, 0.0, 0.6, footprint);
                colour = mix(colour, white, along * stripes);
            }
        }
        colour
    }

    fn static_albedo(&self, primitive: &Primitive, hit: &Hit, footprint: f64) -> [f32; 3] {
        let p = &hit.point;
        match primitive.material {
            Material::Sidewalk => {
                if hit.normal.z > 0.5 {
                    let (s, l) = self.road_coords(p.x, p.y).unwrap_or((p.x, p.y));
                    let joints = 1.0
                        - (1.0 - periodic_band_coverage(s, 1.0, 0.0, 0.04, footprint))
                            * (1.0 - periodic_band_coverage(l, 1.0, 0.0, 0.04, footprint));
                    let tile = lattice_value(s.floor() as i64, l.floor() as i64, 7, self.seed);
                    let tile = if footprint < 0.5 { tile } else { 0.5 };
                    let base = scale([0.62, 0.6, 0.57], 0.9 + 0.2 * tile);
                    mix(base, [0.4, 0.4, 0.38], joints)
                } else {
                    let n = fbm2(p.x + p.y, p.z, self.seed ^ 0xC0B, 0.5, 3, footprint);
                    scale([0.7, 0.7, 0.68], 0.85 + 0.2 * n)
                }
            }
            Material::Facade { style, tint, seed } => {
                if hit.axis == 2 {
                    let n = fbm2(p.x, p.y, seed as u64, 0.8, 3, footprint);
                    return scale([0.35, 0.34, 0.33], 0.8 + 0.4 * n);
                }
                let half = match primitive.shape {
                    Shape::Box(b) => b.half,
                    _ => Vector3::zeros(),
                };
                // Horizontal facade coordinate from the box corner, height from the ground.
                let u = if hit.axis == 0 {
                    hit.local.y + half.y
                } else {
                    hit.local.x + half.x
                };
                let v = p.z;
                facade_albedo(style, tint, seed as u64, u, v, footprint)
            }
            Material::Plain { colour } => colour,
            Material::Metal => [0.45, 0.47, 0.5],
            Material::Bark => {
                let n = fbm2(
                    p.x * 7.0 + p.y * 5.0,
                    p.z,
                    self.seed ^ 0xBA4,
                    0.3,
                    2,
                    footprint,
                );
                scale([0.33, 0.24, 0.16], 0.8 + 0.4 * n)
            }
            Material::Foliage { tint, seed } => {
                let n = fbm3(p, seed as u64, 0.5, 3, footprint);
                scale(tint, 0.55 + 0.8 * n)
            }
            Material::CarPaint { colour } => colour,
            Material::CarGlass => [0.08, 0.1, 0.13],
        }
    }
}

fn facade_albedo(
    style: FacadeStyle,
    tint: [f32; 3],
    seed: u64,
    u: f64,
    v: f64,
    footprint: f64,
) -> [f32; 3] {
    match style {
        FacadeStyle::Brick => {
            // Coarse courses (0.6 x 0.3 m) so the pattern survives at street distances.
            let row = (v / 0.3).floor();
            let offset = if (row as i64) % 2 == 0 { 0.0 } else { 0.3 };
            let column = ((u + offset) / 0.6).floor();
            let brick = lattice_value(column as i64, row as i64, 3, seed);
            let brick = if footprint < 0.3 { brick } else { 0.5 };
            let mortar = 1.0
                - (1.0 - periodic_band_coverage(v, 0.3, 0.0, 0.04, footprint))
                    * (1.0 - periodic_band_coverage(u + offset, 0.6, 0.0, 0.04, footprint));
            let base = scale(tint, 0.8 + 0.35 * brick);
            mix(base, [0.78, 0.76, 0.72], mortar)
        }
        FacadeStyle::Windows => {
            let n = fbm2(u, v, seed, 3.0, 3, footprint);
            let wall = scale(tint, 0.85 + 0.25 * n);
            let floor_height = 3.2;
            let spacing = 2.6;
            let column = (u / spacing).floor();
            let floor = (v / floor_height).floor();
            let glass_tone = lattice_value(column as i64, floor as i64, 11, seed);
            let glass = mix([0.12, 0.15, 0.2], [0.45, 0.55, 0.65], glass_tone);
            let coverage = if floor < 1.0 {
                // Shop windows on the ground floor.
                periodic_band_coverage(u, spacing, 0.2, 2.4, footprint)
                    * band_coverage(v, 0.4, 2.6, footprint)
            } else {
                periodic_band_coverage(u, spacing, 0.7, 1.9, footprint)
                    * periodic_band_coverage(v, floor_height, 0.9, 2.5, footprint)
            };
            let ledge = periodic_band_coverage(v, floor_height, 0.0, 0.2, footprint);
            let wall = mix(wall, scale(tint, 0.7), ledge);
            mix(wall, glass, coverage)
        }
        FacadeStyle::Stucco => {
            let n = fbm2(u, v, seed, 2.5, 3, footprint);
            scale(tint, 0.88 + 0.24 * n)
        }
    }
}

/// The primitives whose footprint stays at least `clearance` (horizontally)
/// from every centreline sample.
fn keep_clear_of_road(
    primitives: Vec<Primitive>,
    road: &[RoadSample],
    clearance: f64,
) -> Vec<Primitive> {
    primitives
        .into_iter()
        .filter(|primitive| {
            let (min, max) = primitive.shape.aabb();
            let centre = [0.5 * (min[0] + max[0]), 0.5 * (min[1] + max[1])];
            let reach = 0.5 * ((max[0] - min[0]).hypot(max[1] - min[1])) + clearance;
            let mid_z = 0.5 * (min[2] + max[2]);
            road.iter().all(|sample| {
                let (dx, dy) = (sample.x - centre[0], sample.y - centre[1]);
                dx * dx + dy * dy > reach * reach
                    || primitive
                        .shape
                        .signed_distance(&Point3::new(sample.x, sample.y, mid_z))
                        >= clearance
            })
        })
        .collect()
}

/// Trunk plus spherical crown; `size` scales the tree.
fn push_tree(rng: &mut Rng, x: f64, y: f64, base_z: f64, size: f64, out: &mut Vec<Primitive>) {
    let trunk_height = size * rng.range(2.4, 3.6);
    let crown_radius = size * rng.range(1.4, 2.5);
    out.push(Primitive {
        shape: Shape::Cylinder(VerticalCylinder {
            x,
            y,
            radius: size * rng.range(0.15, 0.25),
            z_min: 0.0,
            z_max: base_z + trunk_height,
        }),
        material: Material::Bark,
    });
    let tint = *rng.pick(&[
        [0.2, 0.38, 0.12],
        [0.26, 0.42, 0.15],
        [0.16, 0.3, 0.1],
        [0.3, 0.4, 0.14],
    ]);
    out.push(Primitive {
        shape: Shape::Sphere(Sphere {
            center: Point3::new(x, y, base_z + trunk_height + 0.6 * crown_radius),
            radius: crown_radius,
        }),
        material: Material::Foliage {
            tint,
            seed: rng.next_u64() as u32,
        },
    });
}

/// The scene at one instant: static primitives plus the moving cars placed at `t_s`.
#[derive(Debug, Clone)]
pub struct SceneAt<'a> {
    scene: &'a Scene,
    t_s: f64,
    moving: Vec<Primitive>,
}

impl SceneAt<'_> {
    pub fn time(&self) -> f64 {
        self.t_s
    }

    pub fn scene(&self) -> &Scene {
        self.scene
    }

    pub fn moving_primitives(&self) -> &[Primitive] {
        &self.moving
    }

    /// Closest hit of the ray `origin + t dir` (dir unit length) with t < max_distance
    /// (capped at MAX_RAY_DISTANCE); None means sky.
    pub fn cast(&self, origin: &Point3<f64>, dir: &Vector3<f64>, max_distance: f64) -> Option<Hit> {
        let mut best: (f64, Option<(Surface, ShapeHit)>) =
            (max_distance.min(MAX_RAY_DISTANCE), None);
        if dir.z < -1e-15 && origin.z > 0.0 {
            let t = -origin.z / dir.z;
            if t < best.0 {
                let ground = ShapeHit {
                    distance: t,
                    normal: Vector3::z(),
                    local: origin + dir * t,
                    axis: 2,
                };
                best = (t, Some((Surface::Ground, ground)));
            }
        }
        for (index, primitive) in self.moving.iter().enumerate() {
            if let Some(hit) = primitive.shape.intersect(origin, dir, best.0) {
                best = (hit.distance, Some((Surface::Moving(index as u32), hit)));
            }
        }
        self.scene
            .grid
            .cast(&self.scene.primitives, origin, dir, &mut best);
        let (surface, hit) = best.1?;
        let point = if surface == Surface::Ground {
            // Exactly on the plane, whatever the rounding of origin + t dir.
            Point3::new(
                origin.x + dir.x * hit.distance,
                origin.y + dir.y * hit.distance,
                0.0,
            )
        } else {
            origin + dir * hit.distance
        };
        let normal = if hit.normal.dot(dir) > 0.0 {
            -hit.normal
        } else {
            hit.normal
        };
        Some(Hit {
            distance: hit.distance,
            point,
            normal,
            surface,
            local: hit.local,
            axis: hit.axis,
        })
    }

    /// Surface colour (linear-ish RGB in [0, 1]) at a hit; `footprint` is the
    /// pixel size in metres at the hit, used to prefilter textures.
    pub fn albedo(&self, hit: &Hit, footprint: f64) -> [f32; 3] {
        match hit.surface {
            Surface::Ground => self.scene.ground_albedo(&hit.point, footprint),
            Surface::Static(index) => {
                self.scene
                    .static_albedo(&self.scene.primitives[index as usize], hit, footprint)
            }
            Surface::Moving(index) => {
                self.scene
                    .static_albedo(&self.moving[index as usize], hit, footprint)
            }
        }
    }

    /// Signed distance from `p` to the nearest surface (ground, static or
    /// moving primitive); negative inside an object. Brute force, for checks.
    pub fn surface_distance(&self, p: &Point3<f64>) -> f64 {
        self.scene
            .primitives
            .iter()
            .chain(self.moving.iter())
            .map(|primitive| primitive.shape.signed_distance(p))
            .fold(p.z, f64::min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rigs::RigPreset;

    fn test_scene(kind: TrajectoryKind, seed: u64) -> Scene {
        let trajectory = Trajectory::new(kind, 10.0, seed);
        Scene::generate(seed, &trajectory, 12.0)
    }

    #[test]
    fn rng_is_deterministic_and_uniform() {
        let mut a = Rng::new(42);
        let mut b = Rng::new(42);
        let draws: Vec<f64> = (0..1000).map(|_| a.next_f64()).collect();
        assert!(draws.iter().all(|x| (0.0..1.0).contains(x)));
        assert_eq!(draws, (0..1000).map(|_| b.next_f64()).collect::<Vec<_>>());
        let mean = draws.iter().sum::<f64>() / 1000.0;
        assert!((mean - 0.5).abs() < 0.05);
        let mut c = Rng::new(43);
        assert_ne!(draws[0], c.next_f64());
    }

    #[test]
    fn noise_is_continuous_and_bounded() {
        for i in 0..200 {
            let x = i as f64 * 0.137 - 7.0;
            let y = i as f64 * 0.071 + 3.0;
            let v = value_noise2(x, y, 9);
            assert!((0.0..=1.0).contains(&v));
            assert!((v - value_noise2(x + 1e-6, y, 9)).abs() < 1e-4);
            let w = fbm3(&Point3::new(x, y, 0.3 * x), 5, 1.0, 3, 0.0);
            assert!((0.0..=1.0).contains(&w));
        }
    }

    #[test]
    fn shapes_hit_where_their_distance_is_zero() {
        let shapes = [
            Shape::Box(OrientedBox::new(
                Point3::new(10.0, 2.0, 1.0),
                Vector3::new(2.0, 1.0, 1.0),
                0.4,
            )),
            Shape::Cylinder(VerticalCylinder {
                x: 8.0,
                y: -1.0,
                radius: 0.5,
                z_min: 0.0,
                z_max: 3.0,
            }),
            Shape::Sphere(Sphere {
                center: Point3::new(9.0, 0.0, 2.0),
                radius: 1.5,
            }),
        ];
        let origin = Point3::new(0.0, 0.0, 1.5);
        let mut rng = Rng::new(1);
        for shape in &shapes {
            let mut hits = 0;
            for _ in 0..500 {
                let (min, max) = shape.aabb();
                let target = Point3::new(
                    rng.range(min[0], max[0]),
                    rng.range(min[1], max[1]),
                    rng.range(min[2], max[2]),
                );
                let dir = (target - origin).normalize();
                if let Some(hit) = shape.intersect(&origin, &dir, 1e9) {
                    hits += 1;
                    let point = origin + dir * hit.distance;
                    assert!(shape.signed_distance(&point).abs() < 1e-9, "{shape:?}");
                    assert!((hit.normal.norm() - 1.0).abs() < 1e-9);
                    // The point just before the hit is outside.
                    assert!(shape.signed_distance(&(origin + dir * (hit.distance - 1e-3))) > 0.0);
                }
            }
            assert!(hits > 100, "{shape:?}: {hits}");
        }
    }

    #[test]
    fn same_seed_same_scene_different_seed_differs() {
        let a = test_scene(TrajectoryKind::Curve, 3);
        let b = test_scene(TrajectoryKind::Curve, 3);
        let c = Scene::generate(4, &Trajectory::new(TrajectoryKind::Curve, 10.0, 3), 12.0);
        assert_eq!(a.primitives(), b.primitives());
        assert_eq!(a.moving_cars(), b.moving_cars());
        assert_ne!(a.primitives(), c.primitives());
    }

    #[test]
    fn grid_cast_matches_brute_force() {
        let scene = test_scene(TrajectoryKind::Curve, 11);
        let snapshot = scene.at(2.0);
        let mut rng = Rng::new(5);
        for _ in 0..3000 {
            let t = rng.range(0.0, 12.0);
            let base = scene.trajectory().world_from_base(t);
            let origin = base * Point3::new(1.5, rng.range(-0.5, 0.5), rng.range(1.0, 2.0));
            let dir =
                Vector3::new(rng.gaussian(), rng.gaussian(), 0.3 * rng.gaussian()).normalize();
            let fast = snapshot.cast(&origin, &dir, 200.0);
            let mut brute = 200.0_f64;
            if dir.z < 0.0 {
                brute = brute.min(-origin.z / dir.z);
            }
            for primitive in scene
                .primitives()
                .iter()
                .chain(snapshot.moving_primitives())
            {
                if let Some(hit) = primitive.shape.intersect(&origin, &dir, brute) {
                    brute = hit.distance;
                }
            }
            match fast {
                Some(hit) => assert!(
                    (hit.distance - brute).abs() < 1e-9,
                    "{} vs {brute}",
                    hit.distance
                ),
                None => assert!(brute >= 200.0 - 1e-9, "missed a hit at {brute}"),
            }
        }
    }

    #[test]
    fn road_coords_invert_placement() {
        let scene = test_scene(TrajectoryKind::Curve, 2);
        for i in 0..200 {
            let s = i as f64 * 0.9 + 0.3;
            let l = (i as f64 * 0.37).sin() * 20.0;
            let (centre, heading) = scene.trajectory().road_pose(s);
            let (x, y) = (centre[0] - l * heading.sin(), centre[1] + l * heading.cos());
            let (s_back, l_back) = scene.road_coords(x, y).expect("near the road");
            assert!(
                (s_back - s).abs() < 0.05 && (l_back - l).abs() < 0.01,
                "({s}, {l}) -> ({s_back}, {l_back})"
            );
        }
        assert!(scene.road_coords(1e5, 1e5).is_none());
    }

    fn assert_cameras_clear(kind: TrajectoryKind, seed: u64, speed: f64, duration: f64, step: f64) {
        let trajectory = Trajectory::new(kind, speed, seed);
        let scene = Scene::generate(seed, &trajectory, duration);
        let cameras = RigPreset::Seven
            .cameras(1.0)
            .into_iter()
            .chain(RigPreset::Five.cameras(1.0))
            .chain(RigPreset::Stereo.cameras(1.0))
            .collect::<Vec<_>>();
        let mut t = 0.0;
        while t <= duration {
            let snapshot = scene.at(t);
            let world_from_base = trajectory.world_from_base(t);
            for camera in &cameras {
                let position =
                    Point3::from((world_from_base * camera.base_from_cam).translation.vector);
                let (_, l) = scene
                    .road_coords(position.x, position.y)
                    .expect("on the road");
                assert!(
                    l.abs() < LANE_EDGE,
                    "{kind} seed {seed} t {t} {}: l = {l}",
                    camera.name
                );
                let clearance = snapshot.surface_distance(&position);
                assert!(
                    clearance > 0.5,
                    "{kind} seed {seed} t {t} {}: clearance {clearance}",
                    camera.name
                );
            }
            t += step;
        }
    }

    #[test]
    fn cameras_stay_on_the_road_and_outside_objects() {
        for kind in TrajectoryKind::ALL {
            for seed in 0..3 {
                assert_cameras_clear(kind, seed, 10.0, 12.0, 0.25);
            }
        }
        // Long drives through many bends, fast.
        for seed in 10..13 {
            assert_cameras_clear(TrajectoryKind::Curve, seed, 16.0, 60.0, 0.5);
        }
    }

    #[test]
    fn lanes_are_free_of_static_objects() {
        for seed in 0..6 {
            let trajectory = Trajectory::new(TrajectoryKind::Curve, 15.0, seed);
            let scene = Scene::generate(seed, &trajectory, 60.0);
            let (s_lo, s_hi) = scene.s_range();
            let mut s = s_lo;
            while s < s_hi {
                let (centre, heading) = trajectory.road_pose(s);
                for step in -14..=14 {
                    let l = step as f64 * 0.5;
                    let point = Point3::new(
                        centre[0] - l * heading.sin(),
                        centre[1] + l * heading.cos(),
                        1.0,
                    );
                    let distance = scene
                        .primitives()
                        .iter()
                        .map(|p| p.shape.signed_distance(&point))
                        .fold(f64::INFINITY, f64::min);
                    assert!(
                        distance > 0.0,
                        "seed {seed}: object on the road at s {s}, l {l}"
                    );
                }
                s += 2.0;
            }
        }
    }

    #[test]
    fn moving_cars_move_and_lead_car_keeps_its_gap() {
        let mut lead_cars = 0;
        for seed in 0..6 {
            let scene = test_scene(TrajectoryKind::StopAndGo, seed);
            let (early, late) = (scene.at(0.0), scene.at(3.0));
            assert!(early.moving_primitives().len() >= 3 * 3);
            assert_ne!(early.moving_primitives(), late.moving_primitives());
            let trajectory = scene.trajectory();
            for car in scene.moving_cars().iter().filter(|car| car.follows_ego) {
                lead_cars += 1;
                for t in [0.0, 2.5, 5.0, 7.5] {
                    let gap = car.arc_length(trajectory, t) - trajectory.arc_length(t);
                    assert!((gap - car.start_s).abs() < 1e-9);
                }
            }
        }
        assert!(lead_cars > 0);
    }

    #[test]
    fn lidar_returns_plausible_ranges() {
        let scene = test_scene(TrajectoryKind::Straight, 1);
        let world_from_base = scene.trajectory().world_from_base(1.0);
        let base_from_lidar = Isometry3::translation(1.2, 0.0, 1.9);
        let world_from_lidar = world_from_base * base_from_lidar;
        let points = scene.lidar_points(&world_from_lidar, 1.0, 7);
        assert!(
            points.len() > LIDAR_BEAMS * LIDAR_AZIMUTHS / 3,
            "{} points",
            points.len()
        );
        let mut near_ground = 0;
        for p in &points {
            let range = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            assert!(
                range > 1.0 && range < LIDAR_MAX_RANGE as f32 + 0.1,
                "range {range}"
            );
            // Sensor 1.9 m above the ground: nothing below the ground plane.
            assert!(p[2] > -1.9 - 0.1, "{p:?}");
            if (p[2] + 1.9).abs() < 0.05 {
                near_ground += 1;
            }
        }
        assert!(near_ground > 1000, "ground returns: {near_ground}");
        assert_eq!(points, scene.lidar_points(&world_from_lidar, 1.0, 7));
        assert_ne!(points, scene.lidar_points(&world_from_lidar, 1.0, 8));
        // Returns lie on surfaces of the scene (up to the range noise).
        let snapshot = scene.at(1.0);
        for p in points.iter().step_by(97) {
            let world = world_from_lidar * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            assert!(snapshot.surface_distance(&world).abs() < 0.08, "{p:?}");
        }
    }
}
