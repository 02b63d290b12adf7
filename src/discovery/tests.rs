use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::cluster::{cluster, weighted_median, DiscoveryConfig, RigObservation};
use crate::eval::metrics::{cluster_assignment, rig_id_accuracy, rig_maa};
use crate::geometry::testing::GaussianNoise;
use crate::synth::RigPreset;

/// Scene depth (m) the model normalizes by in these tests: observations are in model units.
const DEPTH_M: f64 = 10.0;

/// rig_from_cam (model units) and focal per width of every camera of a preset (camera 0 the
/// reference).
fn rig_of(preset: RigPreset) -> Vec<(Isometry3<f64>, f64)> {
    let cameras = preset.cameras(1.0);
    let base_from_ref = cameras[0].base_from_cam;
    cameras
        .iter()
        .map(|c| {
            let mut rig_from_cam = base_from_ref.inverse() * c.base_from_cam;
            rig_from_cam.translation.vector /= DEPTH_M;
            (rig_from_cam, c.intrinsics.fx / c.intrinsics.width as f64)
        })
        .collect()
}

/// `timesteps` noisy observations of every camera, shuffled; returns them and the true camera
/// of each. Noise: `rotation_deg` about a random axis, `centre` (model units) per axis,
/// 2% focal.
fn observations(
    rig: &[(Isometry3<f64>, f64)],
    timesteps: usize,
    rotation_deg: f64,
    centre: f64,
    seed: u64,
) -> (Vec<RigObservation>, Vec<usize>) {
    let mut noise = GaussianNoise::new(seed);
    let mut items = Vec::new();
    for _ in 0..timesteps {
        for (camera, (rig_from_cam, focal)) in rig.iter().enumerate() {
            let axis = noise.normal_vector();
            let turn = UnitQuaternion::from_scaled_axis(
                axis.normalize() * (rotation_deg * noise.normal()).to_radians(),
            );
            let shift = noise.normal_vector() * centre;
            let noisy = Isometry3::from_parts(
                Translation3::from(rig_from_cam.translation.vector + shift),
                turn * rig_from_cam.rotation,
            );
            let focal = focal * (1.0 + 0.02 * noise.normal());
            items.push((
                noise.uniform(),
                RigObservation::frame(noisy, Some(focal)),
                camera,
            ));
        }
    }
    // Shuffle by a random key: the order must not matter.
    items.sort_by(|a, b| a.0.total_cmp(&b.0));
    let truth = items.iter().map(|(_, _, c)| *c).collect();
    (items.into_iter().map(|(_, o, _)| o).collect(), truth)
}

fn check_preset(preset: RigPreset, seed: u64) {
    let rig = rig_of(preset);
    let (observations, truth) = observations(&rig, 6, 1.5, 0.003, seed);
    let clustering = cluster(&observations, &DiscoveryConfig::default());
    assert_eq!(
        clustering.cameras.len(),
        rig.len(),
        "{preset}: {} clusters for {} cameras",
        clustering.cameras.len(),
        rig.len()
    );
    let accuracy = rig_id_accuracy(&clustering.labels, &truth).unwrap();
    assert_eq!(accuracy, 100.0, "{preset}");
    // The discovered camera 0 is the reference, at the rig origin.
    assert!(clustering.cameras[0].rig_from_cam.translation.vector.norm() < 0.01);
    if rig.len() > 1 {
        let matching = cluster_assignment(&clustering.labels, &truth).unwrap();
        let predicted: Vec<Isometry3<f64>> = matching
            .iter()
            .map(|(p, _)| clustering.cameras[*p].rig_from_cam)
            .collect();
        let expected: Vec<Isometry3<f64>> = matching.iter().map(|(_, t)| rig[*t].0).collect();
        let maa = rig_maa(&predicted, &expected).unwrap();
        // Short baselines (0.3 m = 0.03 units against 0.003 noise) cost translation-direction
        // accuracy at the tight thresholds, so mAA stays below 100 for the close-set rigs.
        assert!(maa > 60.0, "{preset}: rig mAA {maa}");
        for (p, t) in &matching {
            let angle = clustering.cameras[*p]
                .rig_from_cam
                .rotation
                .angle_to(&rig[*t].0.rotation)
                .to_degrees();
            assert!(angle < 2.0, "{preset}: camera {t} off by {angle} deg");
        }
    }
}

#[test]
fn clusters_1_3_5_7_camera_rigs_with_noise() {
    for (seed, preset) in [
        RigPreset::Mono,
        RigPreset::Front3,
        RigPreset::Five,
        RigPreset::Seven,
        RigPreset::Stereo,
    ]
    .into_iter()
    .enumerate()
    {
        check_preset(preset, seed as u64);
    }
}

#[test]
fn mono_identity_rig_raymaps_give_one_cluster() {
    // Exact identities and the model's small noise around them both stay one camera.
    let exact: Vec<RigObservation> = (0..24)
        .map(|_| RigObservation::frame(Isometry3::identity(), Some(0.8)))
        .collect();
    let clustering = cluster(&exact, &DiscoveryConfig::default());
    assert_eq!(clustering.cameras.len(), 1);
    assert!(clustering.labels.iter().all(|&l| l == 0));
    let (noisy, _) = observations(&[(Isometry3::identity(), 0.8)], 24, 2.0, 0.003, 7);
    assert_eq!(
        cluster(&noisy, &DiscoveryConfig::default()).cameras.len(),
        1
    );
}

#[test]
fn labels_and_cameras_do_not_depend_on_the_input_order() {
    let rig = rig_of(RigPreset::Five);
    let (observations, _) = observations(&rig, 4, 1.0, 0.003, 3);
    let forward = cluster(&observations, &DiscoveryConfig::default());
    let mut reversed_input = observations.clone();
    reversed_input.reverse();
    let reversed = cluster(&reversed_input, &DiscoveryConfig::default());
    let mut labels = reversed.labels.clone();
    labels.reverse();
    // Canonical labels: the same label for the same frame, not just the same partition.
    assert_eq!(forward.labels, labels);
    for (a, b) in forward.cameras.iter().zip(&reversed.cameras) {
        assert!(a.rig_from_cam.rotation.angle_to(&b.rig_from_cam.rotation) < 1e-9);
        assert!(
            (a.rig_from_cam.translation.vector - b.rig_from_cam.translation.vector).norm() < 1e-9
        );
    }
    // Reference first, then left to right (the optical axis azimuth grows to the right).
    let azimuths: Vec<f64> = forward
        .cameras
        .iter()
        .skip(1)
        .map(|c| {
            let axis = c.rig_from_cam.rotation * Vector3::z();
            axis.x.atan2(axis.z)
        })
        .collect();
    assert!(azimuths.windows(2).all(|w| w[0] <= w[1]), "{azimuths:?}");
}

#[test]
fn a_bad_frame_does_not_move_the_camera_estimate() {
    // Median centres: one wild frame in a cluster of ten leaves the centre where it was.
    let mut frames: Vec<RigObservation> = (0..10)
        .map(|_| RigObservation::frame(Isometry3::translation(0.5, 0.0, 0.0), Some(0.8)))
        .collect();
    frames.push(RigObservation::frame(
        Isometry3::translation(0.5, 0.0, 0.12),
        Some(0.8),
    ));
    let summary = super::cluster::summarize(&frames.iter().collect::<Vec<_>>());
    assert!((summary.rig_from_cam.translation.vector - Vector3::new(0.5, 0.0, 0.0)).norm() < 1e-12);
    assert_eq!(
        weighted_median(vec![(1.0, 1.0), (5.0, 1.0), (2.0, 3.0)]),
        Some(2.0)
    );
    assert_eq!(weighted_median(vec![]), None);
}

#[test]
fn empty_and_non_finite_input() {
    let clustering = cluster(&[], &DiscoveryConfig::default());
    assert!(clustering.labels.is_empty() && clustering.cameras.is_empty());
    let mut bad = Isometry3::identity();
    bad.translation.vector.x = f64::NAN;
    let frames = vec![
        RigObservation::frame(Isometry3::identity(), None),
        RigObservation::frame(bad, None),
    ];
    // The broken frame is its own cluster and does not poison the good one.
    let clustering = cluster(&frames, &DiscoveryConfig::default());
    assert_eq!(clustering.cameras.len(), 2);
}

/// A decoded frame with only what discovery reads.
fn decoded(
    camera: usize,
    timestep: usize,
    rig_from_cam: Option<Isometry3<f64>>,
    focal_per_width: f64,
) -> crate::pipeline::DecodedFrame {
    let intrinsics = crate::camera::Intrinsics::centered(100, 80, focal_per_width * 100.0, 80.0);
    crate::pipeline::DecodedFrame {
        camera,
        timestep,
        timestamp_ns: timestep as u64 * 100_000_000,
        ref_from_cam: Isometry3::identity(),
        intrinsics: intrinsics.clone(),
        raymap_intrinsics: Some(intrinsics.clone()),
        rig_from_cam,
        rig_intrinsics: Some(intrinsics),
        points_cam: Vec::new(),
        colors: Vec::new(),
        confidence: Vec::new(),
    }
}

#[test]
fn run_discovery_joins_windows_of_different_scale() {
    // Three overlapping unscaled windows, each normalized by a different scene depth: the run
    // still finds three cameras, in rig units, and gives every frame its camera.
    let rig = rig_of(RigPreset::Front3);
    let mut discovery = super::RigDiscovery::new(DiscoveryConfig::default());
    let mut noise = GaussianNoise::new(5);
    for (window, depth_scale) in [0.8, 1.0, 1.3].into_iter().enumerate() {
        let mut frames = Vec::new();
        for timestep in 2 * window..2 * window + 4 {
            for (camera, (rig_from_cam, focal)) in rig.iter().enumerate() {
                let mut noisy = *rig_from_cam;
                noisy.translation.vector =
                    noisy.translation.vector * depth_scale + noise.normal_vector() * 0.0003;
                // One frame of the middle window has no usable rig raymap.
                let usable = !(window == 1 && timestep == 3 && camera == 2);
                frames.push(decoded(camera, timestep, usable.then_some(noisy), *focal));
            }
        }
        let clustering = discovery
            .add(&crate::pipeline::WindowCameras::unscaled(window, frames))
            .clustering;
        assert_eq!(clustering.cameras.len(), 3, "window {window}");
    }
    let found = discovery.finish(&front3_names());
    assert!(!found.metric);
    assert_eq!(found.windows, 3);
    assert_eq!(found.cameras.len(), 3, "{:?}", found.cameras);
    assert_eq!(found.cameras[0].log_camera.as_deref(), Some("front"));
    // 8 timesteps x 3 cameras, each frame once (windows overlap by two timesteps).
    assert_eq!(found.frames.len(), 24);
    // Timestep 3 was first seen by window 0, where camera 2 had a rig raymap.
    assert!(found.frames.iter().all(|f| f.camera.is_some()));
    assert_eq!(found.channel_agreement_percent, Some(100.0));
    // Rig units: the other cameras' mean distance from camera 0 is 1, directions as mounted.
    let others: Vec<Isometry3<f64>> = found.cameras[1..]
        .iter()
        .map(|c| c.rig_from_cam())
        .collect();
    let mean = others
        .iter()
        .map(|p| p.translation.vector.norm())
        .sum::<f64>()
        / 2.0;
    assert!((mean - 1.0).abs() < 1e-9, "mean distance {mean}");
    for camera in &found.cameras[1..] {
        let truth = match camera.log_camera.as_deref() {
            Some("front_left") => rig[1].0,
            Some("front_right") => rig[2].0,
            other => panic!("unexpected camera {other:?}"),
        };
        let estimate = camera.rig_from_cam();
        let direction = estimate
            .translation
            .vector
            .normalize()
            .angle(&truth.translation.vector.normalize())
            .to_degrees();
        assert!(direction < 1.0, "{:?}: {direction} deg", camera.log_camera);
        assert!(estimate.rotation.angle_to(&truth.rotation).to_degrees() < 0.5);
    }
}

/// Channel names of the Front3 preset, in camera order.
fn front3_names() -> Vec<String> {
    ["front", "front_left", "front_right"]
        .iter()
        .map(|s| s.to_string())
        .collect()
}

/// The discovered camera whose frames came mostly from channel `name`, and its rotation
/// error (deg) against `truth`.
fn camera_from<'a>(
    found: &'a super::DiscoveredRig,
    name: &str,
    truth: &Isometry3<f64>,
) -> (&'a super::DiscoveredCamera, f64) {
    let camera = found
        .cameras
        .iter()
        .find(|c| c.log_camera.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("{name} not found: {:?}", found.cameras));
    let error = camera
        .rig_from_cam()
        .rotation
        .angle_to(&truth.rotation)
        .to_degrees();
    (camera, error)
}

#[test]
fn run_discovery_leaves_out_a_cluster_whose_frames_were_all_assigned_earlier() {
    // Window 1 sees the same frames as window 0, but puts camera 2 somewhere else: that
    // cluster is a run cluster of its own, yet each of its frames was already assigned in
    // window 0. The rig has the three cameras that hold frames, numbered without a gap.
    let rig = rig_of(RigPreset::Front3);
    let mut discovery = super::RigDiscovery::new(DiscoveryConfig::default());
    // Same centre (the window's rig scale, and so the other cameras, stay as in window 0),
    // turned to face backwards.
    let elsewhere = Isometry3::from_parts(
        rig[2].0.translation,
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 2.5),
    );
    for window in 0..2 {
        let mut frames = Vec::new();
        for timestep in 0..3 {
            for (camera, (rig_from_cam, focal)) in rig.iter().enumerate() {
                let pose = if window == 1 && camera == 2 {
                    elsewhere
                } else {
                    *rig_from_cam
                };
                frames.push(decoded(camera, timestep, Some(pose), *focal));
            }
        }
        let cameras = crate::pipeline::WindowCameras::unscaled(window, frames);
        assert_eq!(discovery.add(&cameras).clustering.cameras.len(), 3);
    }
    let found = discovery.finish(&front3_names());
    assert_eq!(found.dropped_cameras, 1);
    assert_eq!(found.absorbed_cameras, 0);
    assert_eq!(found.cameras.len(), 3, "{:?}", found.cameras);
    for (id, camera) in found.cameras.iter().enumerate() {
        assert_eq!(camera.id, id);
        assert_eq!(camera.frames, 3, "{camera:?}");
    }
    assert_eq!(found.frames.len(), 9);
    assert!(found
        .frames
        .iter()
        .all(|f| f.camera.is_some_and(|c| c < found.cameras.len())));
    assert_eq!(found.channel_agreement_percent, Some(100.0));
    // Nothing of the stray cluster leaks into the cameras that stay.
    let (front_right, error_deg) = camera_from(&found, "front_right", &rig[2].0);
    assert_eq!(front_right.log_camera_share_percent, Some(100.0));
    assert!(error_deg < 0.5, "{error_deg} deg");
}

/// Discovery over `windows` windows of two timesteps each (no overlap) of `rig`, with
/// camera 2 turned by 25 degrees (away from camera 0) in window `split_window`.
fn run_with_a_split(
    rig: &[(Isometry3<f64>, f64)],
    windows: usize,
    split_window: usize,
    config: DiscoveryConfig,
) -> super::DiscoveredRig {
    let axis = rig[2].0.rotation * Vector3::z();
    let turn = UnitQuaternion::from_axis_angle(
        &Vector3::y_axis(),
        axis.x.atan2(axis.z).signum() * 25f64.to_radians(),
    );
    let mut split = rig[2].0;
    split.rotation *= turn;
    let mut discovery = super::RigDiscovery::new(config);
    for window in 0..windows {
        let mut frames = Vec::new();
        for timestep in 2 * window..2 * window + 2 {
            for (camera, (rig_from_cam, focal)) in rig.iter().enumerate() {
                let pose = if window == split_window && camera == 2 {
                    split
                } else {
                    *rig_from_cam
                };
                frames.push(decoded(camera, timestep, Some(pose), *focal));
            }
        }
        discovery.add(&crate::pipeline::WindowCameras::unscaled(window, frames));
    }
    discovery.finish(&front3_names())
}

#[test]
fn run_discovery_gives_a_camera_seen_in_few_windows_to_the_nearest_camera() {
    let rig = rig_of(RigPreset::Front3);
    // Seen in 1 of 8 windows, under the default quarter: its frames join camera 2's.
    let found = run_with_a_split(&rig, 8, 3, DiscoveryConfig::default());
    assert_eq!(found.absorbed_cameras, 1);
    assert_eq!(found.dropped_cameras, 0);
    assert_eq!(found.cameras.len(), 3, "{:?}", found.cameras);
    assert_eq!(found.frames.len(), 48);
    assert_eq!(found.channel_agreement_percent, Some(100.0));
    let (front_right, error_deg) = camera_from(&found, "front_right", &rig[2].0);
    assert_eq!(front_right.frames, 16);
    // Its pose comes from its own windows, not from the split.
    assert!(error_deg < 0.5, "{error_deg} deg");
    // With the share at 0 every cluster stays a camera.
    let every = DiscoveryConfig {
        min_window_share: 0.0,
        ..DiscoveryConfig::default()
    };
    let found = run_with_a_split(&rig, 8, 3, every);
    assert_eq!(found.absorbed_cameras, 0);
    assert_eq!(found.cameras.len(), 4, "{:?}", found.cameras);
    // Seen in 1 of 4 windows, exactly a quarter: it stays; a share of a half absorbs it.
    let found = run_with_a_split(&rig, 4, 3, DiscoveryConfig::default());
    assert_eq!(found.cameras.len(), 4, "{:?}", found.cameras);
    let half = DiscoveryConfig {
        min_window_share: 0.5,
        ..DiscoveryConfig::default()
    };
    assert_eq!(run_with_a_split(&rig, 4, 3, half).cameras.len(), 3);
}

#[test]
fn model_dir_discovery_config_reads_defaults_overrides_and_refuses_bad_files() {
    use super::cluster::{DiscoveryConfigError, DISCOVERY_FILE};
    let dir = tempfile::tempdir().expect("tempdir");
    // No file: the defaults.
    let config = DiscoveryConfig::for_model_dir(dir.path()).expect("no file");
    assert_eq!(config, DiscoveryConfig::default());
    // Fields left out keep their defaults.
    std::fs::write(dir.path().join(DISCOVERY_FILE), r#"{"threshold": 3.0}"#).expect("write");
    let config = DiscoveryConfig::for_model_dir(dir.path()).expect("partial file");
    assert_eq!(
        config,
        DiscoveryConfig {
            threshold: 3.0,
            ..DiscoveryConfig::default()
        }
    );
    // A written config reads back as it was.
    let written = DiscoveryConfig {
        rotation_tolerance_deg: 25.0,
        centre_tolerance: 1.5,
        ..DiscoveryConfig::default()
    };
    std::fs::write(
        dir.path().join(DISCOVERY_FILE),
        serde_json::to_string(&written).expect("json"),
    )
    .expect("write");
    assert_eq!(
        DiscoveryConfig::for_model_dir(dir.path()).expect("round trip"),
        written
    );
    // Misspelt fields, bad JSON and values that cannot work are refused, naming the file.
    for (text, expected) in [
        (r#"{"treshold": 3.0}"#, "unknown field"),
        ("{threshold: 3", "key must be a string"),
        (
            r#"{"threshold": 0.0}"#,
            "threshold must be a positive number",
        ),
        (
            r#"{"min_window_share": 1.5}"#,
            "min_window_share must be in [0, 1]",
        ),
        (
            r#"{"rotation_tolerance_deg": -10.0}"#,
            "rotation_tolerance_deg must be a positive number",
        ),
        (
            r#"{"size_merge_threshold": -1.0}"#,
            "size_merge_threshold must be 0 (off) or a positive number",
        ),
    ] {
        std::fs::write(dir.path().join(DISCOVERY_FILE), text).expect("write");
        match DiscoveryConfig::for_model_dir(dir.path()) {
            Err(e @ DiscoveryConfigError::Invalid { .. }) => {
                let message = e.to_string();
                assert!(message.contains(DISCOVERY_FILE), "{message}");
                assert!(message.contains(expected), "{text}: {message}");
            }
            other => panic!("{text}: expected an invalid-config error, got {other:?}"),
        }
    }
}

/// Six cameras at the rig origin, 60 degrees of yaw apart, four frames each
/// (a little yaw jitter); frame `index` of camera `camera` at yaw `yaw_deg`
/// instead. The centre term is nil (all at the origin), so only rotations count.
fn six_yaws_with(moved: &[(usize, usize, f64)]) -> (Vec<RigObservation>, Vec<usize>) {
    let mut observations = Vec::new();
    let mut truth = Vec::new();
    for index in 0..4 {
        for camera in 0..6 {
            let mut yaw = 60.0 * camera as f64 + 0.4 * (index as f64 - 1.5);
            if let Some((_, _, moved_yaw)) =
                moved.iter().find(|(c, i, _)| *c == camera && *i == index)
            {
                yaw = *moved_yaw;
            }
            let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw.to_radians());
            observations.push(RigObservation::frame(
                Isometry3::from_parts(Translation3::identity(), rotation),
                None,
            ));
            truth.push(camera);
        }
    }
    (observations, truth)
}

#[test]
fn size_refinement_joins_a_split_off_frame_and_moves_a_stray_one() {
    use super::cluster::cluster_window;
    // Camera 4's frame 0 is 15 degrees off its camera: the cut (threshold 1 =
    // 10 degrees) leaves it alone. Camera 2's frame 1 sits 5 degrees from
    // camera 3: the cut puts it in camera 3's cluster.
    let (observations, truth) = six_yaws_with(&[(4, 0, 255.0), (2, 1, 175.0)]);
    let cut_only = DiscoveryConfig::default();
    let cut = cluster_window(&observations, &cut_only);
    assert_eq!(cut.cameras.len(), 7);
    let cut_accuracy = rig_id_accuracy(&cut.labels, &truth).unwrap();
    assert!(cut_accuracy < 95.0, "{cut_accuracy}");
    // Refined: the split-off frame joins its camera (4 frames together, the
    // window's camera size); the stray one moves out of the five-frame cluster.
    let refined = DiscoveryConfig {
        size_merge_threshold: 3.0,
        ..DiscoveryConfig::default()
    };
    let clustering = cluster_window(&observations, &refined);
    assert_eq!(clustering.cameras.len(), 6);
    assert_eq!(rig_id_accuracy(&clustering.labels, &truth).unwrap(), 100.0);
    assert!(clustering.cameras.iter().all(|c| c.frames == 4.0));
    // Below the split-off frame's 1.5 units it stays apart; the stray one still moves.
    let tight = DiscoveryConfig {
        size_merge_threshold: 1.2,
        ..DiscoveryConfig::default()
    };
    let clustering = cluster_window(&observations, &tight);
    assert_eq!(clustering.cameras.len(), 7);
    let sizes: Vec<f64> = clustering.cameras.iter().map(|c| c.frames).collect();
    assert_eq!(sizes.iter().filter(|&&s| s == 4.0).count(), 5, "{sizes:?}");
}

#[test]
fn size_refinement_keeps_two_cameras_apart_and_a_single_camera_whole() {
    use super::cluster::cluster_window;
    let refined = DiscoveryConfig {
        size_merge_threshold: 3.0,
        ..DiscoveryConfig::default()
    };
    // Cameras 4 and 5 at half rate, two frames each: together they would
    // fit the camera size of 4, but they are 60 degrees apart, past the threshold.
    let (all, all_truth) = six_yaws_with(&[]);
    let (observations, truth): (Vec<RigObservation>, Vec<usize>) = all
        .into_iter()
        .zip(all_truth)
        .enumerate()
        .filter(|(i, (_, camera))| *camera < 4 || i / 6 < 2)
        .map(|(_, pair)| pair)
        .unzip();
    assert_eq!(observations.len(), 20);
    let clustering = cluster_window(&observations, &refined);
    assert_eq!(clustering.cameras.len(), 6);
    assert_eq!(rig_id_accuracy(&clustering.labels, &truth).unwrap(), 100.0);
    // A monocular window (every frame at the identity) stays one cluster.
    let mono: Vec<RigObservation> = (0..12)
        .map(|_| RigObservation::frame(Isometry3::identity(), None))
        .collect();
    assert_eq!(cluster_window(&mono, &refined).cameras.len(), 1);
    // Empty input gives no clusters.
    assert!(cluster_window(&[], &refined).cameras.is_empty());
}

#[test]
fn size_refinement_applies_only_to_windows_with_as_many_frames_per_channel() {
    use super::{discover_window, same_frames_per_channel};
    assert!(same_frames_per_channel(&[0, 1, 2, 0, 1, 2]));
    assert!(same_frames_per_channel(&[3, 3]));
    assert!(same_frames_per_channel(&[]));
    assert!(!same_frames_per_channel(&[0, 1, 0]));
    let refined = DiscoveryConfig {
        size_merge_threshold: 3.0,
        ..DiscoveryConfig::default()
    };
    // The window of the split-off frame test, as decoded frames of six channels.
    let (observations, truth) = six_yaws_with(&[(4, 0, 255.0), (2, 1, 175.0)]);
    let frames: Vec<crate::pipeline::DecodedFrame> = observations
        .iter()
        .zip(&truth)
        .enumerate()
        .map(|(i, (o, &camera))| decoded(camera, i / 6, Some(o.rig_from_cam), 0.8))
        .collect();
    let window = crate::pipeline::WindowCameras::unscaled(0, frames.clone());
    assert_eq!(
        discover_window(&window, &refined).clustering.cameras.len(),
        6
    );
    // Channel 0 with a fifth frame (another rate): the cut alone.
    let mut uneven = frames;
    uneven.push(decoded(0, 4, Some(observations[0].rig_from_cam), 0.8));
    let window = crate::pipeline::WindowCameras::unscaled(0, uneven);
    assert_eq!(
        discover_window(&window, &refined).clustering.cameras.len(),
        7
    );
}
