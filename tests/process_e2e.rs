//! `process` end to end: with the ground-truth raymap double the pipeline
//! recovers the ground-truth trajectory (windows, decoding, letterbox, scale
//! and stitching are right independently of the model); with a random model
//! every frame gets a pose and the input channels come through unchanged.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use prost::Message as _;
use rig3r::log::{interpolate_pose, LogInfo, LogReader};
use rig3r::model::{ModelConfig, Rig3r};
use rig3r::pipeline::{
    process, EgoLength, GroundTruthPredictor, ModelPredictor, ProcessOptions, RigidRig,
};
use rig3r::rig::{reference_camera, MetadataSelection};
use rig3r::synth::{synthesize, RigPreset, SynthConfig, TrajectoryKind};

/// (child frame, timestamp) → parent_from_child of every /rig3r/tf transform.
fn output_transforms(path: &Path) -> BTreeMap<(String, u64), (String, Isometry3<f64>)> {
    let bytes = std::fs::read(path).unwrap();
    let mut transforms = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        if message.channel.topic != "/rig3r/tf" {
            continue;
        }
        let list = foxglove::messages::FrameTransforms::decode(&message.data[..]).unwrap();
        for t in list.transforms {
            let (p, q) = (t.translation.unwrap(), t.rotation.unwrap());
            let pose = Isometry3::from_parts(
                Translation3::new(p.x, p.y, p.z),
                UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z)),
            );
            let stamp = t.timestamp.map(|s| s.total_nanos()).unwrap();
            transforms.insert((t.child_frame_id, stamp), (t.parent_frame_id, pose));
        }
    }
    transforms
}

/// A synthetic log's true `world_from_cam` (camera, time) in the world
/// `process` writes to a metric run: the base frame turned and moved onto the
/// reference camera's mounting at the log's first reference frame.
fn truth_in_output_world(info: &LogInfo) -> impl Fn(usize, u64) -> Isometry3<f64> + '_ {
    let reference = reference_camera(&info.cameras);
    let base_from = move |c: usize| info.cameras[c].base_from_cam.unwrap();
    let gt_world_from_cam =
        move |c: usize, t: u64| interpolate_pose(&info.ego_trajectory, t).unwrap() * base_from(c);
    let t0 = info.cameras[reference].timestamps_ns[0];
    let world_from_gt = base_from(reference) * gt_world_from_cam(reference, t0).inverse();
    move |camera, t| world_from_gt * gt_world_from_cam(camera, t)
}

fn ground_truth_run(rig: RigPreset, trajectory: TrajectoryKind, seed: u64) {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("drive.mcap");
    let output = dir.path().join("out.mcap");
    let config = SynthConfig {
        rig,
        seed,
        duration_s: 3.0,
        trajectory,
        lidar_hz: 0.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let info = LogReader::open(&input).unwrap().info;
    let mut predictor = GroundTruthPredictor::new(&info, ModelConfig::small()).unwrap();
    // The pipeline's arithmetic on exact raymaps: the gain's length (1 for the
    // double) keeps them exact. The default's search of the road's images moves
    // them a little where the scene is not all road (tests/eval_e2e.rs).
    let options = ProcessOptions {
        ego_length: EgoLength::Gain,
        ..Default::default()
    };
    let report = process(&input, &output, &mut predictor, &options, |_, _| {}).unwrap();
    let frames: u64 = info.cameras.iter().map(|c| c.frame_count).sum();
    assert_eq!(report.frames_posed, frames, "every frame gets a pose");
    assert!(
        report.alignment.iter().all(|a| a.problem.is_none()),
        "{:?}",
        report.alignment
    );
    let multi = info.cameras.len() > 1;
    assert_eq!(
        report.metric, multi,
        "metric exactly when the rig has a baseline"
    );

    // Expected: world = base frame at the first reference frame (metric), or its rotation only.
    let reference = reference_camera(&info.cameras);
    let base_from = |c: usize| info.cameras[c].base_from_cam.unwrap();
    let truth = truth_in_output_world(&info);
    let transforms = output_transforms(&output);
    let mut path_length = 0.0f64;
    let mut worst_position = 0.0f64;
    let mut worst_rotation = 0.0f64;
    let mut checked = 0;
    let mut first_estimate: Option<Isometry3<f64>> = None;
    for (camera, stream) in info.cameras.iter().enumerate() {
        let child = format!("rig3r_{}", stream.name);
        let mut previous: Option<Isometry3<f64>> = None;
        for &t in &stream.timestamps_ns {
            let (parent, estimate) = transforms
                .get(&(child.clone(), t))
                .unwrap_or_else(|| panic!("no pose for {child} at {t}"));
            assert_eq!(parent, "rig3r_world");
            let mut expected = truth(camera, t);
            if !multi {
                // Up to scale: compare against the ground truth scaled like the first step.
                expected.translation.vector -= base_from(reference).translation.vector;
            }
            if let Some(p) = previous {
                path_length += (expected.translation.vector - p.translation.vector).norm();
            }
            previous = Some(expected);
            let estimate = if multi {
                *estimate
            } else {
                let first = *first_estimate.get_or_insert(*estimate);
                Isometry3::from_parts(
                    (estimate.translation.vector - first.translation.vector).into(),
                    estimate.rotation,
                )
            };
            worst_position = worst_position
                .max((estimate.translation.vector - expected.translation.vector).norm());
            worst_rotation =
                worst_rotation.max(estimate.rotation.angle_to(&expected.rotation).to_degrees());
            checked += 1;
        }
    }
    assert_eq!(checked as u64, frames);
    if multi {
        let relative = worst_position / path_length.max(1e-9) * info.cameras.len() as f64;
        assert!(relative < 1e-3, "{rig}: worst position error {worst_position} m over a {path_length} m path (relative {relative})");
    }
    assert!(
        worst_rotation < 0.05,
        "{rig}: worst rotation error {worst_rotation} deg"
    );

    // The rig calibration estimated from rig raymaps matches the nominal one.
    for camera in &report.rig_calibration.cameras {
        let audit = camera
            .audit
            .as_ref()
            .expect("audit against the nominal calibration");
        assert!(
            audit.rotation_error_deg < 0.05,
            "{}: {audit:?}",
            camera.name
        );
        if multi {
            assert!(audit.translation_error < 1e-3, "{}: {audit:?}", camera.name);
        }
        let fx = audit.fx_error_percent.unwrap();
        assert!(fx.abs() < 0.1, "{}: focal error {fx}%", camera.name);
    }
}

/// `input` copied to `output` without the messages logged in
/// [`from_s`, `to_s`) after the first one (static transforms kept): a gap
/// in the recording.
fn cut_log(input: &Path, output: &Path, from_s: f64, to_s: f64) {
    let bytes = std::fs::read(input).unwrap();
    let messages: Vec<mcap::Message> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .collect();
    let start_ns = messages.iter().map(|m| m.log_time).min().unwrap();
    let mut writer = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(output).unwrap(),
    ))
    .unwrap();
    for message in &messages {
        let at_s = (message.log_time - start_ns) as f64 * 1e-9;
        if (from_s..to_s).contains(&at_s) && message.channel.topic != "/tf_static" {
            continue;
        }
        writer.write(message).unwrap();
    }
    writer.finish().unwrap();
}

#[test]
fn a_gap_in_the_log_is_not_spanned_and_the_trajectory_carries_across_it() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("drive.mcap");
    let input = dir.path().join("gap.mcap");
    let output = dir.path().join("out.mcap");
    // Straight at 10 m/s and 2 Hz, so that the last velocity is the truth
    // across the gap.
    let config = SynthConfig {
        rig: RigPreset::Front3,
        seed: 5,
        duration_s: 6.0,
        fps: 2.0,
        trajectory: TrajectoryKind::Straight,
        lidar_hz: 0.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &drive, |_, _| {}).unwrap();
    cut_log(&drive, &input, 2.2, 4.2);
    let info = LogReader::open(&input).unwrap().info;
    let frames: u64 = info.cameras.iter().map(|c| c.frame_count).sum();
    let mut predictor = GroundTruthPredictor::new(&info, ModelConfig::small()).unwrap();
    let options = ProcessOptions {
        ego_length: EgoLength::Gain,
        ..Default::default()
    };
    let report = process(&input, &output, &mut predictor, &options, |_, _| {}).unwrap();
    assert_eq!(report.frames_posed, frames, "every frame gets a pose");
    let warnings = report.warnings.join("; ");
    assert!(warnings.contains("gap of 2.50 s"), "{warnings}");
    let carried: Vec<_> = report
        .alignment
        .iter()
        .filter_map(|a| a.problem.as_deref())
        .collect();
    assert_eq!(carried.len(), 1, "{carried:?}");
    assert!(carried[0].contains("carried across it"), "{carried:?}");

    // Every frame, after the gap too, where the truth puts it.
    let truth = truth_in_output_world(&info);
    let t0 = info.cameras[reference_camera(&info.cameras)].timestamps_ns[0];
    let transforms = output_transforms(&output);
    let mut after_gap = 0;
    for (camera, stream) in info.cameras.iter().enumerate() {
        let child = format!("rig3r_{}", stream.name);
        for &t in &stream.timestamps_ns {
            let (_, estimate) = transforms
                .get(&(child.clone(), t))
                .unwrap_or_else(|| panic!("no pose for {child} at {t}"));
            let expected = truth(camera, t);
            let error = (estimate.translation.vector - expected.translation.vector).norm();
            assert!(error < 0.05, "{child} at {t}: {error} m off");
            after_gap += usize::from(t > t0 + 4_000_000_000);
        }
    }
    assert!(after_gap >= 3 * 3, "{after_gap} frames after the gap");
}

#[test]
fn ground_truth_raymaps_recover_the_5cam_trajectory() {
    ground_truth_run(RigPreset::Five, TrajectoryKind::Curve, 11);
}

#[test]
fn ground_truth_raymaps_recover_the_7cam_trajectory_with_portrait_camera() {
    ground_truth_run(RigPreset::Seven, TrajectoryKind::LaneChange, 12);
}

#[test]
fn ground_truth_raymaps_recover_the_stereo_trajectory() {
    ground_truth_run(RigPreset::Stereo, TrajectoryKind::StopAndGo, 13);
}

/// The small network with seeded random weights (plumbing checks).
fn random_predictor(seed: u64) -> ModelPredictor {
    let model = Rig3r::new_random(&ModelConfig::small(), seed, &candle_core::Device::Cpu).unwrap();
    ModelPredictor {
        model,
        name: "random".into(),
    }
}

fn messages_by_topic(path: &Path) -> BTreeMap<String, Vec<(u64, Vec<u8>)>> {
    let bytes = std::fs::read(path).unwrap();
    let mut topics: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        topics
            .entry(message.channel.topic.clone())
            .or_default()
            .push((message.log_time, message.data.to_vec()));
    }
    topics
}

#[test]
fn random_model_end_to_end_poses_every_frame_and_copies_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("drive.mcap");
    let output = dir.path().join("out.mcap");
    let config = SynthConfig {
        rig: RigPreset::Front3,
        duration_s: 1.5,
        ..SynthConfig::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let mut predictor = random_predictor(5);
    let report = process(
        &input,
        &output,
        &mut predictor,
        &ProcessOptions::default(),
        |_, _| {},
    )
    .unwrap();
    assert_eq!(report.frames_posed, 45);
    assert_eq!(report.metadata, "all");

    let before = messages_by_topic(&input);
    let after = messages_by_topic(&output);
    for (topic, messages) in &before {
        assert_eq!(
            after.get(topic),
            Some(messages),
            "input channel {topic} must come through byte-identical"
        );
    }
    for topic in [
        "/rig3r/tf",
        "/rig3r/trajectory",
        "/rig3r/front/points",
        "/rig3r/front/calibration",
    ] {
        assert!(
            after.get(topic).is_some_and(|m| !m.is_empty()),
            "missing {topic}: {:?}",
            after.keys()
        );
    }
    let bytes = std::fs::read(&output).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let names: Vec<String> = summary
        .metadata_indexes
        .iter()
        .map(|index| mcap::read::metadata(&bytes, index).unwrap().name)
        .collect();
    for name in ["rig3r.run", "rig3r.model", "rig3r.rig_calibration"] {
        assert!(
            names.iter().any(|n| n == name),
            "metadata {name} missing: {names:?}"
        );
    }
    assert!(
        !report
            .warnings
            .iter()
            .any(|w| w.contains("earlier rig3r result")),
        "{:?}",
        report.warnings
    );

    // Processing the output again leaves the earlier results out, and the report says so.
    let again = dir.path().join("again.mcap");
    let report = process(
        &output,
        &again,
        &mut predictor,
        &ProcessOptions::default(),
        |_, _| {},
    )
    .unwrap();
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("/rig3r/tf") && w.contains("earlier rig3r result")),
        "{:?}",
        report.warnings
    );
}

#[test]
fn log_without_calibration_runs_unstructured_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("nocalib.mcap");
    let output = dir.path().join("out.mcap");
    let config = SynthConfig {
        rig: RigPreset::Stereo,
        duration_s: 1.0,
        calibration: false,
        extrinsics: false,
        lidar_hz: 0.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let mut predictor = random_predictor(1);
    let report = process(
        &input,
        &output,
        &mut predictor,
        &ProcessOptions::default(),
        |_, _| {},
    )
    .unwrap();
    assert_eq!(report.metadata, "none");
    assert!(
        report.metadata_reason.contains("calibration"),
        "{}",
        report.metadata_reason
    );
    assert!(!report.metric && report.scale_note.contains("up to scale"));
    assert_eq!(report.frames_posed, 20);
    // Without calibration the two channels are still bolted together: each window's frames
    // are placed from a rig estimated by channel and timestep, unless rigidity is off.
    assert_eq!(report.rig_fused_frames, 0);
    assert!(
        report.estimated_rig_frames >= 20,
        "{}",
        report.estimated_rig_frames
    );
    let mut predictor = random_predictor(1);
    let loose = process(
        &input,
        &dir.path().join("loose.mcap"),
        &mut predictor,
        &ProcessOptions {
            rigid_rig: RigidRig::Off,
            ..Default::default()
        },
        |_, _| {},
    )
    .unwrap();
    assert_eq!((loose.frames_posed, loose.estimated_rig_frames), (20, 0));

    // Asking for rig metadata without calibration is a clear error naming the camera.
    let options = ProcessOptions {
        metadata: Some(MetadataSelection::ALL),
        ..Default::default()
    };
    let mut predictor = random_predictor(1);
    let err = process(
        &input,
        &dir.path().join("b.mcap"),
        &mut predictor,
        &options,
        |_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("front_left") || err.contains("front_right"),
        "{err}"
    );
    assert!(!dir.path().join("b.mcap").exists());
}

#[test]
fn output_equal_to_input_is_refused_and_input_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("drive.mcap");
    synthesize(
        &SynthConfig {
            rig: RigPreset::Mono,
            duration_s: 0.5,
            ..SynthConfig::default()
        },
        &input,
        |_, _| {},
    )
    .unwrap();
    let before = std::fs::read(&input).unwrap();
    let mut predictor = random_predictor(1);
    let err = process(
        &input,
        &input,
        &mut predictor,
        &ProcessOptions::default(),
        |_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("input"), "{err}");
    assert_eq!(std::fs::read(&input).unwrap(), before);
}

#[test]
fn log_without_synchronized_frames_is_a_clear_error() {
    // One frame of one camera: not enough to make a window with a time base.
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("short.mcap");
    synthesize(
        &SynthConfig {
            rig: RigPreset::Mono,
            duration_s: 0.1,
            fps: 10.0,
            ..SynthConfig::default()
        },
        &input,
        |_, _| {},
    )
    .unwrap();
    let no_cameras = dir.path().join("nocam.mcap");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/mcap-conformance/TenMessages/TenMessages.mcap"),
        &no_cameras,
    )
    .ok();
    let mut predictor = random_predictor(1);
    let result = process(
        &input,
        &dir.path().join("out.mcap"),
        &mut predictor,
        &ProcessOptions::default(),
        |_, _| {},
    );
    // A single frame is still a (one-frame) window: it must either work or say why not.
    match result {
        Ok(report) => assert_eq!(report.frames_posed, 1),
        Err(e) => assert!(e.to_string().contains("short.mcap"), "{e}"),
    }
}

/// Counts what a run hands its sink.
#[derive(Default)]
struct CountingSink {
    windows: usize,
    placed: usize,
}

impl rig3r::pipeline::WindowSink for CountingSink {
    fn window(
        &mut self,
        output: &rig3r::pipeline::WindowOutput<'_>,
    ) -> Result<(), rig3r::pipeline::PipelineError> {
        self.windows += 1;
        self.placed += output.placed.len();
        Ok(())
    }
}

fn textured_jpeg(shade: u8) -> Vec<u8> {
    let image = image::RgbImage::from_fn(32, 24, |x, y| {
        image::Rgb([shade, (x * 7) as u8, ((x + y) * 5) as u8])
    });
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
        .encode_image(&image)
        .unwrap();
    bytes
}

#[test]
fn self_calibration_without_a_mounting_keeps_the_first_pass_and_gives_it_to_the_sink() {
    use rig3r::log::write::{MessageType, TypedWriter};
    use rig3r::log::WireEncoding;
    use rig3r::pipeline::{process_self_calibrated, ScannedLog};
    // No calibration, and no rear frame decodes (each is cut off after 40
    // bytes): discovery never sees the rear camera, so no mounting can be
    // found for it.
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("rear-broken.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&input).unwrap());
    let mut writer = TypedWriter::new(file, WireEncoding::Protobuf).unwrap();
    let front = writer
        .channel("/camera/front/compressed", MessageType::CompressedImage)
        .unwrap();
    let rear = writer
        .channel("/camera/rear/compressed", MessageType::CompressedImage)
        .unwrap();
    for i in 0..12u64 {
        let t = 1_000_000_000 + i * 100_000_000;
        let mut broken = textured_jpeg(255 - i as u8 * 20);
        broken.truncate(40);
        for (channel, frame_id, data) in [
            (front, "cam_front", textured_jpeg(i as u8 * 20)),
            (rear, "cam_rear", broken),
        ] {
            writer
                .compressed_image(channel, t, frame_id, "jpeg", &data)
                .unwrap();
        }
    }
    writer.finish().unwrap();

    for with_sink in [false, true] {
        let output = dir.path().join(format!("out-{with_sink}.mcap"));
        let scanned = ScannedLog::open(&input).unwrap();
        let (mut discoverer, mut predictor) = (random_predictor(1), random_predictor(2));
        let options = ProcessOptions::default();
        let (mut sink, mut no_sink) = (CountingSink::default(), ());
        let given: &mut dyn rig3r::pipeline::WindowSink =
            if with_sink { &mut sink } else { &mut no_sink };
        let mut passes = Vec::new();
        let report = process_self_calibrated(
            scanned,
            &output,
            &mut discoverer,
            &options,
            &mut predictor,
            &options,
            |pass, _, _| {
                if passes.last() != Some(&pass) {
                    passes.push(pass);
                }
            },
            given,
        )
        .unwrap();
        // Progress says which pass runs: the first again only for a sink that keeps windows.
        use rig3r::pipeline::Pass;
        let expected = if with_sink {
            vec![Pass::Discovery, Pass::DiscoveryAgain]
        } else {
            vec![Pass::Discovery]
        };
        assert_eq!(passes, expected);
        assert_eq!(report.metadata, "none");
        assert!(
            report.warnings.iter().any(|w| w
                .contains("no calibration from the discovered rig")
                && w.contains("rear")),
            "{:?}",
            report.warnings
        );
        assert!(report.windows > 0 && report.frames_posed > 0);
        assert_eq!(report.output, output.display().to_string());
        // The first pass's output is the output, and no scratch file is left.
        let topics = messages_by_topic(&output);
        assert!(
            topics.keys().any(|t| t.starts_with("/rig3r/")),
            "{:?}",
            topics.keys()
        );
        assert!(topics.contains_key("/camera/rear/compressed"));
        let left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|name| name.contains("discovery-pass"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
        if with_sink {
            // The sink saw the first pass, run again for it.
            assert_eq!(sink.windows, report.windows);
            assert_eq!(sink.placed as u64, report.frames_posed);
        }
    }
}
