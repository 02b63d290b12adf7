//! synth → demux round trip: every frame, timestamp, intrinsic and extrinsic
//! comes back equal to what was rendered, for both encodings.

use rig3r::log::{LogReader, WireEncoding};
use rig3r::synth::{synthesize, RigPreset, SynthConfig, TrajectoryKind};

fn roundtrip(encoding: WireEncoding, rig: RigPreset, trajectory: TrajectoryKind) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("drive.mcap");
    let config = SynthConfig {
        rig,
        seed: 7,
        duration_s: 1.0,
        trajectory,
        encoding,
        keep_images: true,
        ..SynthConfig::default()
    };
    let manifest = synthesize(&config, &path, |_, _| {}).unwrap();
    let reader = LogReader::open(&path).unwrap();
    let info = &reader.info;
    assert!(info.warnings.is_empty(), "warnings: {:?}", info.warnings);
    assert!(info.has_summary);
    assert_eq!(info.cameras.len(), manifest.cameras.len());

    // Cameras: names, frame ids, intrinsics and extrinsics exactly as written.
    for (stream, spec) in info.cameras.iter().zip(&manifest.cameras) {
        assert_eq!(stream.name, spec.name);
        assert_eq!(stream.frame_id, spec.frame_id);
        assert_eq!(stream.intrinsics.as_ref(), Some(&spec.intrinsics));
        assert_eq!(
            (stream.width, stream.height),
            (spec.intrinsics.width, spec.intrinsics.height)
        );
        assert_eq!(stream.base_frame.as_deref(), Some("base_link"));
        let base_from_cam = stream.base_from_cam.unwrap();
        let error = (base_from_cam.to_homogeneous() - spec.base_from_cam.to_homogeneous())
            .abs()
            .max();
        assert!(error < 1e-12, "{}: extrinsics differ by {error}", spec.name);
        assert_eq!(stream.frame_count, 10);
    }

    // Frames: same order, timestamps, and pixels equal to decoding the JPEG we wrote.
    let frames: Vec<_> = reader.frames().unwrap().collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), manifest.frames.len());
    for (frame, written) in frames.iter().zip(&manifest.frames) {
        assert_eq!(frame.camera, written.camera);
        assert_eq!(frame.timestamp_ns, written.timestamp_ns);
        assert_eq!(frame.frame_id, manifest.cameras[written.camera].frame_id);
        let jpeg = written.jpeg.as_ref().unwrap();
        let expected = image::load_from_memory(jpeg).unwrap().into_rgb8();
        assert_eq!(
            frame.image, expected,
            "pixels of frame {} of camera {}",
            frame.index, frame.camera
        );
        // And the JPEG is the render, up to compression loss.
        let rendered = written.rendered.as_ref().unwrap();
        let mse: f64 = rendered
            .as_raw()
            .iter()
            .zip(frame.image.as_raw())
            .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
            .sum::<f64>()
            / rendered.as_raw().len() as f64;
        let psnr = 10.0 * (255.0f64 * 255.0 / mse.max(1e-9)).log10();
        assert!(psnr > 28.0, "JPEG PSNR {psnr:.1} dB against the render");
    }

    // Ground-truth ego trajectory: every pose that was written.
    assert_eq!(info.world_frame.as_deref(), Some("world"));
    assert_eq!(info.ego_trajectory.len(), manifest.ego.len());
    for (read, (t_ns, world_from_base)) in info.ego_trajectory.iter().zip(&manifest.ego) {
        assert_eq!(read.timestamp_ns, *t_ns);
        let error = (read.pose.to_homogeneous() - world_from_base.to_homogeneous())
            .abs()
            .max();
        assert!(error < 1e-9, "ego pose differs by {error}");
    }
    // Ground-truth lidar.
    assert_eq!(info.point_clouds.len(), 1);
    assert_eq!(info.point_clouds[0].clouds as usize, manifest.lidar_clouds);
    assert_eq!(info.point_clouds[0].points as usize, manifest.lidar_points);
}

#[test]
fn foxglove_protobuf_5cam_roundtrip() {
    roundtrip(
        WireEncoding::Protobuf,
        RigPreset::Five,
        TrajectoryKind::Curve,
    );
}

#[test]
fn ros2_cdr_5cam_roundtrip() {
    roundtrip(
        WireEncoding::Cdr,
        RigPreset::Five,
        TrajectoryKind::LaneChange,
    );
}

#[test]
fn ros2_cdr_7cam_roundtrip() {
    roundtrip(
        WireEncoding::Cdr,
        RigPreset::Seven,
        TrajectoryKind::StopAndGo,
    );
}

#[test]
fn foxglove_mono_roundtrip() {
    roundtrip(
        WireEncoding::Protobuf,
        RigPreset::Mono,
        TrajectoryKind::Straight,
    );
}

#[test]
fn synth_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig {
        rig: RigPreset::Stereo,
        seed: 3,
        duration_s: 0.5,
        ..SynthConfig::default()
    };
    let a = dir.path().join("a.mcap");
    let b = dir.path().join("b.mcap");
    synthesize(&config, &a, |_, _| {}).unwrap();
    synthesize(&config, &b, |_, _| {}).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let other = dir.path().join("c.mcap");
    synthesize(&SynthConfig { seed: 4, ..config }, &other, |_, _| {}).unwrap();
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&other).unwrap());
}

#[test]
fn trigger_skew_is_configurable_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("skew.mcap");
    let config = SynthConfig {
        rig: RigPreset::Five,
        duration_s: 0.5,
        max_trigger_skew_ms: Some(8.0),
        lidar_hz: 0.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &path, |_, _| {}).unwrap();
    let info = LogReader::open(&path).unwrap().info;
    // Sides at +-8 ms: the spread within one trigger is 16 ms.
    assert_eq!(info.max_camera_skew_ns(), Some(16_000_000));
    assert!(info.point_clouds.is_empty());
}
