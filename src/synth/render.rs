//! Ray-cast renderer for synthetic camera views: one ray per pixel through
//! the pixel centre, Lambertian shading with a fixed sun (with cast shadows)
//! plus sky ambient, distance haze, and exact z-depth.

use image::RgbImage;
use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;

use super::scene::{fbm2, Hit, Scene, SceneAt, MAX_RAY_DISTANCE};
use crate::camera::Intrinsics;

/// One rendered camera image with its ground-truth depth.
#[derive(Debug, Clone)]
pub struct RenderedView {
    pub rgb: RgbImage,
    /// Depth along the camera z axis (metres), row-major, `f32::INFINITY` for sky.
    pub depth: Vec<f32>,
}

/// Unit vector towards the sun (world frame, z up): high in the south-west-ish sky.
pub fn sun_direction() -> Vector3<f64> {
    Vector3::new(0.35, 0.45, 0.82).normalize()
}

const SKY_ZENITH: [f32; 3] = [0.32, 0.52, 0.85];
const SKY_HORIZON: [f32; 3] = [0.76, 0.83, 0.92];
/// Haze reaches 1/e at this distance, hiding the far end of the scene.
const HAZE_DISTANCE: f64 = 700.0;
/// Shadow rays only look this far for occluders.
const SHADOW_DISTANCE: f64 = 120.0;

fn mix(a: [f32; 3], b: [f32; 3], weight: f64) -> [f32; 3] {
    let w = weight.clamp(0.0, 1.0) as f32;
    [
        a[0] + (b[0] - a[0]) * w,
        a[1] + (b[1] - a[1]) * w,
        a[2] + (b[2] - a[2]) * w,
    ]
}

/// Sky colour for a world direction: gradient plus clouds, a function of
/// direction only (the sky is at infinity, the same in every camera).
pub fn sky_colour(dir: &Vector3<f64>) -> [f32; 3] {
    let elevation = dir.z.max(0.0);
    let mut colour = mix(SKY_HORIZON, SKY_ZENITH, elevation.powf(0.6));
    if dir.z > 0.02 {
        // Cloud layer 1 km up, projected along the direction.
        let (px, py) = (dir.x / dir.z * 1000.0, dir.y / dir.z * 1000.0);
        let footprint = 1000.0 / dir.z.powi(2) * 0.01;
        let density = fbm2(px, py, 0xC10D, 900.0, 4, footprint);
        let cover = ((density - 0.52) / 0.18).clamp(0.0, 1.0) * (dir.z / 0.15).min(1.0);
        colour = mix(colour, [0.94, 0.94, 0.96], cover);
    }
    colour
}

/// Lit colour of a hit seen along `dir`; `footprint` is the pixel size (m) at the hit.
fn shade(snapshot: &SceneAt, hit: &Hit, dir: &Vector3<f64>, footprint: f64) -> [f32; 3] {
    let albedo = snapshot.albedo(hit, footprint);
    let sun = sun_direction();
    let facing = hit.normal.dot(&sun);
    let direct = if facing > 0.0 {
        let start = hit.point + hit.normal * 1e-6 * (1.0 + hit.distance);
        let start = Point3::new(start.x, start.y, start.z.max(1e-9));
        if snapshot.cast(&start, &sun, SHADOW_DISTANCE).is_some() {
            0.0
        } else {
            facing
        }
    } else {
        0.0
    };
    // Sky ambient is brighter on upward-facing surfaces.
    let light = (0.38 + 0.12 * hit.normal.z + 0.62 * direct) as f32;
    let lit = [albedo[0] * light, albedo[1] * light, albedo[2] * light];
    let haze = 1.0 - (-hit.distance / HAZE_DISTANCE).exp();
    mix(lit, sky_colour(&Vector3::new(dir.x, dir.y, 0.0)), haze)
}

fn to_u8(value: f32) -> u8 {
    (value.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Render the view of a camera with `intrinsics` at `world_from_cam` (OpenCV
/// camera frame) at scene time `t_s`. Rows render in parallel.
pub fn render_view(
    scene: &Scene,
    intrinsics: &Intrinsics,
    world_from_cam: &Isometry3<f64>,
    t_s: f64,
) -> RenderedView {
    let snapshot = scene.at(t_s);
    let (width, height) = (intrinsics.width as usize, intrinsics.height as usize);
    let origin = Point3::from(world_from_cam.translation.vector);
    let world_rotation = world_from_cam.rotation.to_rotation_matrix();
    let focal = 0.5 * (intrinsics.fx.abs() + intrinsics.fy.abs()).max(1e-9);
    let mut pixels = vec![0u8; width * height * 3];
    let mut depth = vec![f32::INFINITY; width * height];
    if width > 0 {
        pixels
            .par_chunks_mut(width * 3)
            .zip(depth.par_chunks_mut(width))
            .enumerate()
            .for_each(|(v, (pixel_row, depth_row))| {
                for u in 0..width {
                    let ray_cam = intrinsics.pixel_ray(u as u32, v as u32);
                    let dir = world_rotation * ray_cam;
                    let colour = match snapshot.cast(&origin, &dir, MAX_RAY_DISTANCE) {
                        Some(hit) => {
                            depth_row[u] = (hit.distance * ray_cam.z) as f32;
                            shade(&snapshot, &hit, &dir, hit.distance / focal)
                        }
                        None => sky_colour(&dir),
                    };
                    pixel_row[3 * u] = to_u8(colour[0]);
                    pixel_row[3 * u + 1] = to_u8(colour[1]);
                    pixel_row[3 * u + 2] = to_u8(colour[2]);
                }
            });
    }
    let rgb = RgbImage::from_raw(intrinsics.width, intrinsics.height, pixels)
        .expect("pixel buffer is width * height * 3 bytes");
    RenderedView { rgb, depth }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rigs::RigPreset;
    use crate::synth::scene::Rng;
    use crate::synth::trajectory::{Trajectory, TrajectoryKind};
    use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion};

    fn scene(kind: TrajectoryKind, seed: u64) -> Scene {
        Scene::generate(seed, &Trajectory::new(kind, 10.0, seed), 10.0)
    }

    fn front_view(scene: &Scene, t_s: f64) -> (RenderedView, Isometry3<f64>, Intrinsics) {
        let camera = RigPreset::Mono.cameras(1.0).remove(0);
        let world_from_cam = scene.trajectory().world_from_base(t_s) * camera.base_from_cam;
        (
            render_view(scene, &camera.intrinsics, &world_from_cam, t_s),
            world_from_cam,
            camera.intrinsics,
        )
    }

    #[test]
    fn same_seed_same_image_different_seed_differs() {
        let a = front_view(&scene(TrajectoryKind::Straight, 1), 2.0).0;
        let b = front_view(&scene(TrajectoryKind::Straight, 1), 2.0).0;
        let c = front_view(&scene(TrajectoryKind::Straight, 2), 2.0).0;
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.depth, b.depth);
        assert_ne!(a.rgb, c.rgb);
    }

    #[test]
    fn camera_looking_down_sees_its_height() {
        let scene = scene(TrajectoryKind::Straight, 4);
        let height = 2.75;
        // Camera z -> world -z (down), camera x -> world -y, camera y -> world -x.
        let down = Matrix3::new(0.0, -1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
        let world_from_cam = Isometry3::from_parts(
            Translation3::new(5.0, -1.75, height),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(down)),
        );
        let intrinsics = Intrinsics::centered(33, 31, 200.0, 200.0);
        let view = render_view(&scene, &intrinsics, &world_from_cam, 0.0);
        let centre = (15 * 33 + 16) as usize;
        assert!(
            (view.depth[centre] as f64 - height).abs() < 1e-6,
            "{}",
            view.depth[centre]
        );
        // A plane parallel to the image has the same z-depth everywhere.
        assert!(view.depth.iter().all(|d| (*d as f64 - height).abs() < 1e-6));
    }

    #[test]
    fn depth_points_lie_on_scene_surfaces() {
        for (kind, seed) in [
            (TrajectoryKind::Curve, 5),
            (TrajectoryKind::LaneChange, 6),
            (TrajectoryKind::StopAndGo, 7),
        ] {
            let scene = scene(kind, seed);
            let mut rng = Rng::new(seed);
            for camera in RigPreset::Five.cameras(1.0) {
                let t_s = rng.range(0.0, 10.0);
                let world_from_cam = scene.trajectory().world_from_base(t_s) * camera.base_from_cam;
                let view = render_view(&scene, &camera.intrinsics, &world_from_cam, t_s);
                let snapshot = scene.at(t_s);
                let width = camera.intrinsics.width;
                let mut checked = 0;
                for (index, depth) in view.depth.iter().enumerate().step_by(23) {
                    if !depth.is_finite() {
                        continue;
                    }
                    let (u, v) = (index as u32 % width, index as u32 / width);
                    let ray = camera.intrinsics.pixel_ray(u, v);
                    let point = world_from_cam * Point3::from(ray / ray.z * *depth as f64);
                    let distance = snapshot.surface_distance(&point);
                    assert!(
                        distance.abs() < 1e-5 * *depth as f64 + 1e-6,
                        "{kind} {} pixel ({u}, {v}) depth {depth}: {distance} off any surface",
                        camera.name
                    );
                    checked += 1;
                }
                assert!(checked > 100, "{}: {checked}", camera.name);
            }
        }
    }

    #[test]
    fn front_view_has_sky_ground_and_texture() {
        for kind in TrajectoryKind::ALL {
            let scene = scene(kind, 9);
            let (view, world_from_cam, intrinsics) = front_view(&scene, 1.5);
            let sky = view.depth.iter().filter(|d| d.is_infinite()).count();
            let ground = view
                .depth
                .iter()
                .enumerate()
                .filter(|(index, depth)| {
                    depth.is_finite() && {
                        let ray = intrinsics.pixel_ray(
                            *index as u32 % intrinsics.width,
                            *index as u32 / intrinsics.width,
                        );
                        (world_from_cam * Point3::from(ray / ray.z * **depth as f64))
                            .z
                            .abs()
                            < 1e-3
                    }
                })
                .count();
            let total = view.depth.len();
            assert!(sky > total / 50, "{kind}: sky pixels {sky}");
            assert!(ground > total / 5, "{kind}: ground pixels {ground}");
            let luminance: Vec<f64> = view
                .rgb
                .pixels()
                .map(|p| (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0)
                .collect();
            let mean = luminance.iter().sum::<f64>() / luminance.len() as f64;
            let variance =
                luminance.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / luminance.len() as f64;
            assert!(variance > 200.0, "{kind}: luminance variance {variance}");
            // Neighbouring pixels differ somewhere in most rows (texture, not flat fills).
            let gradients = view
                .rgb
                .enumerate_pixels()
                .filter(|(u, v, p)| {
                    *u + 1 < intrinsics.width && {
                        let q = view.rgb.get_pixel(u + 1, *v);
                        (p[1] as i32 - q[1] as i32).abs() > 2
                    }
                })
                .count();
            assert!(
                gradients > total / 10,
                "{kind}: {gradients} textured pixels"
            );
        }
    }

    /// Rendering time per view; run with `cargo test --lib synth::render -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn timing_per_view() {
        let scene = scene(TrajectoryKind::Curve, 1);
        let cameras = RigPreset::Five.cameras(1.0);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("thread pool");
        let started = std::time::Instant::now();
        let frames = 10;
        pool.install(|| {
            for frame in 0..frames {
                let t_s = frame as f64 * 0.1;
                for camera in &cameras {
                    let world_from_cam =
                        scene.trajectory().world_from_base(t_s) * camera.base_from_cam;
                    std::hint::black_box(render_view(
                        &scene,
                        &camera.intrinsics,
                        &world_from_cam,
                        t_s,
                    ));
                }
            }
        });
        let per_view = started.elapsed().as_secs_f64() * 1e3 / (frames * cameras.len()) as f64;
        println!("one core: {per_view:.2} ms per 5cam view");
    }
}
