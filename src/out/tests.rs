use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use foxglove::messages as fg;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use prost::Message as _;

use super::encode::{Trajectory, POINT_STRIDE};
use super::*;
use crate::synth::{synthesize, RigPreset, SynthConfig};

/// Everything about one message that the copy must keep.
#[derive(Debug, PartialEq)]
struct MessageRecord {
    topic: String,
    channel_id: u16,
    schema: Option<(String, String, Vec<u8>)>,
    message_encoding: String,
    channel_metadata: BTreeMap<String, String>,
    sequence: u32,
    log_time: u64,
    publish_time: u64,
    data: Vec<u8>,
}

fn messages(bytes: &[u8]) -> Vec<MessageRecord> {
    mcap::MessageStream::new(bytes)
        .expect("readable mcap")
        .map(|m| {
            let m = m.expect("message");
            MessageRecord {
                topic: m.channel.topic.clone(),
                channel_id: m.channel.id,
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| (s.name.clone(), s.encoding.clone(), s.data.to_vec())),
                message_encoding: m.channel.message_encoding.clone(),
                channel_metadata: m.channel.metadata.clone(),
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data.to_vec(),
            }
        })
        .collect()
}

fn metadata_records(bytes: &[u8]) -> BTreeMap<String, BTreeMap<String, String>> {
    let summary = mcap::Summary::read(bytes)
        .expect("summary")
        .expect("has summary");
    summary
        .metadata_indexes
        .iter()
        .map(|index| {
            let m = mcap::read::metadata(bytes, index).expect("metadata");
            (m.name, m.metadata)
        })
        .collect()
}

fn synth_input(dir: &Path) -> PathBuf {
    let path = dir.join("in.mcap");
    synthesize(
        &SynthConfig {
            duration_s: 1.0,
            rig: RigPreset::Stereo,
            ..Default::default()
        },
        &path,
        |_, _| {},
    )
    .expect("synthesize");
    path
}

fn iso(x: f64, y: f64, z: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// A frame with points i = 0..n: point (i, 2i, 3i), colour (i, 10+i, 20+i),
/// confidence i / n.
fn frame(camera: usize, t: u64, n: usize) -> OutputFrame {
    OutputFrame {
        camera,
        timestamp_ns: t,
        world_from_cam: iso(camera as f64, 0.5, 1.5, 0.1 * camera as f64),
        intrinsics: Intrinsics::centered(64, 48, 50.0, 51.0),
        points_cam: (0..n)
            .map(|i| [i as f32, 2.0 * i as f32, 3.0 * i as f32])
            .collect(),
        colors: (0..n)
            .map(|i| [i as u8, 10 + i as u8, 20 + i as u8])
            .collect(),
        confidence: (0..n).map(|i| i as f32 / n as f32).collect(),
    }
}

fn rig_pose(t: u64, k: usize) -> RigPose {
    RigPose {
        timestamp_ns: t,
        world_from_rig: iso(k as f64, 0.2 * k as f64, 0.0, 0.05 * k as f64),
    }
}

const T0: u64 = crate::synth::write::START_NS;

fn cameras() -> Vec<OutputCamera> {
    vec![
        OutputCamera::new("left", "cam_left"),
        OutputCamera::new("right", "cam_right").with_rig_from_cam(iso(0.0, -0.5, 0.0, 0.0)),
    ]
}

fn decode_pose(p: &fg::Pose) -> Isometry3<f64> {
    let t = p.position.expect("position");
    let q = p.orientation.expect("orientation");
    Isometry3::from_parts(
        Translation3::new(t.x, t.y, t.z),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
    )
}

fn assert_close(a: &Isometry3<f64>, b: &Isometry3<f64>) {
    let d = a.inverse() * b;
    assert!(
        d.translation.vector.norm() < 1e-12 && d.rotation.angle() < 1e-9,
        "{a:?} != {b:?}"
    );
}

#[test]
fn output_copies_input_and_adds_results() {
    let dir = tempfile::tempdir().unwrap();
    let input = synth_input(dir.path());
    let output = dir.path().join("out.mcap");
    let input_before = std::fs::read(&input).unwrap();

    let mut writer =
        OutputWriter::create(&input, &output, cameras(), ConfidenceFilter::AtLeast(0.5)).unwrap();
    assert!(writer.warnings().is_empty(), "{:?}", writer.warnings());
    assert!(
        !output.exists(),
        "nothing under the real name before finish"
    );
    let poses: Vec<RigPose> = (0..3).map(|k| rig_pose(T0 + k as u64 * 100, k)).collect();
    for (k, pose) in poses.iter().enumerate() {
        writer.write_rig_pose(pose).unwrap();
        for camera in 0..2 {
            writer
                .write_frame(&frame(camera, pose.timestamp_ns + camera as u64, 10 + k))
                .unwrap();
        }
    }
    let run: BTreeMap<String, String> = [("model".to_string(), "tiny".to_string())].into();
    writer
        .finish(&[("rig3r.run".to_string(), run.clone())])
        .unwrap();

    assert_eq!(
        std::fs::read(&input).unwrap(),
        input_before,
        "input untouched"
    );
    let out_bytes = std::fs::read(&output).unwrap();
    let in_messages = messages(&input_before);
    let out_messages = messages(&out_bytes);
    assert!(!in_messages.is_empty());
    let (ours, copied): (Vec<_>, Vec<_>) = out_messages
        .into_iter()
        .partition(|m| m.topic.starts_with("/rig3r/"));
    assert_eq!(copied.len(), in_messages.len());
    for (a, b) in in_messages.iter().zip(&copied) {
        assert_eq!(a, b, "input message copied unchanged");
    }

    // Channels and schema names.
    let schema_of = |topic: &str| {
        ours.iter()
            .find(|m| m.topic == topic)
            .and_then(|m| m.schema.as_ref())
            .map(|s| s.0.clone())
            .unwrap_or_else(|| panic!("no messages on {topic}"))
    };
    assert_eq!(schema_of("/rig3r/tf"), "foxglove.FrameTransforms");
    assert_eq!(schema_of("/rig3r/trajectory"), "foxglove.PosesInFrame");
    for cam in ["left", "right"] {
        assert_eq!(
            schema_of(&format!("/rig3r/{cam}/points")),
            "foxglove.PointCloud"
        );
        assert_eq!(
            schema_of(&format!("/rig3r/{cam}/calibration")),
            "foxglove.CameraCalibration"
        );
    }
    assert!(ours.iter().all(|m| m.message_encoding == "protobuf"));

    // Transforms: world -> rig per pose; left under world, right under rig.
    let transforms: Vec<fg::FrameTransform> = ours
        .iter()
        .filter(|m| m.topic == "/rig3r/tf")
        .flat_map(|m| fg::FrameTransforms::decode(&m.data[..]).unwrap().transforms)
        .collect();
    let to_iso = |t: &fg::FrameTransform| {
        decode_pose(&fg::Pose {
            position: t.translation,
            orientation: t.rotation,
        })
    };
    let rig: Vec<_> = transforms
        .iter()
        .filter(|t| t.child_frame_id == RIG_FRAME)
        .collect();
    assert_eq!(rig.len(), 3);
    for (t, pose) in rig.iter().zip(&poses) {
        assert_eq!(t.parent_frame_id, WORLD_FRAME);
        assert_close(&to_iso(t), &pose.world_from_rig);
        let stamp = t.timestamp.unwrap();
        assert_eq!(
            stamp.sec() as u64 * 1_000_000_000 + stamp.nsec() as u64,
            pose.timestamp_ns
        );
    }
    let left: Vec<_> = transforms
        .iter()
        .filter(|t| t.child_frame_id == "rig3r_left")
        .collect();
    assert_eq!(left.len(), 3);
    assert!(left.iter().all(|t| t.parent_frame_id == WORLD_FRAME));
    assert_close(&to_iso(left[0]), &frame(0, 0, 1).world_from_cam);
    let right: Vec<_> = transforms
        .iter()
        .filter(|t| t.child_frame_id == "rig3r_right")
        .collect();
    assert_eq!(right.len(), 3);
    assert!(right.iter().all(|t| t.parent_frame_id == RIG_FRAME));
    assert_close(&to_iso(right[0]), &iso(0.0, -0.5, 0.0, 0.0));

    // Trajectory grows by one pose per rig pose.
    let trajectories: Vec<fg::PosesInFrame> = ours
        .iter()
        .filter(|m| m.topic == "/rig3r/trajectory")
        .map(|m| fg::PosesInFrame::decode(&m.data[..]).unwrap())
        .collect();
    assert_eq!(trajectories.len(), 3);
    for (k, t) in trajectories.iter().enumerate() {
        assert_eq!(t.frame_id, WORLD_FRAME);
        assert_eq!(t.poses.len(), k + 1);
        for (p, expected) in t.poses.iter().zip(&poses) {
            assert_close(&decode_pose(p), &expected.world_from_rig);
        }
    }

    // Points: confidence >= 0.5 kept, with colours and confidence.
    let clouds: Vec<(u64, fg::PointCloud)> = ours
        .iter()
        .filter(|m| m.topic == "/rig3r/left/points")
        .map(|m| (m.log_time, fg::PointCloud::decode(&m.data[..]).unwrap()))
        .collect();
    assert_eq!(clouds.len(), 3);
    for (k, (log_time, cloud)) in clouds.iter().enumerate() {
        let n = 10 + k;
        assert_eq!(*log_time, poses[k].timestamp_ns);
        assert_eq!(cloud.frame_id, "rig3r_left");
        assert_eq!(cloud.point_stride, POINT_STRIDE);
        let names: Vec<&str> = cloud.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            ["x", "y", "z", "red", "green", "blue", "alpha", "confidence"]
        );
        let expected: Vec<usize> = (0..n).filter(|&i| i as f32 / n as f32 >= 0.5).collect();
        assert_eq!(cloud.data.len(), expected.len() * POINT_STRIDE as usize);
        for (point, &i) in cloud.data.chunks(POINT_STRIDE as usize).zip(&expected) {
            let f = |o: usize| f32::from_le_bytes(point[o..o + 4].try_into().unwrap());
            assert_eq!(
                [f(0), f(4), f(8)],
                [i as f32, 2.0 * i as f32, 3.0 * i as f32]
            );
            assert_eq!(&point[12..16], &[i as u8, 10 + i as u8, 20 + i as u8, 255]);
            assert_eq!(f(16), i as f32 / n as f32);
        }
    }

    // Calibration in the same frame as the points.
    let calibration = ours
        .iter()
        .find(|m| m.topic == "/rig3r/right/calibration")
        .map(|m| fg::CameraCalibration::decode(&m.data[..]).unwrap())
        .unwrap();
    assert_eq!(calibration.frame_id, "rig3r_right");
    assert_eq!((calibration.width, calibration.height), (64, 48));
    assert_eq!(calibration.k[0], 50.0);
    assert_eq!(calibration.k[4], 51.0);

    // Metadata: ours and the caller's.
    let metadata = metadata_records(&out_bytes);
    assert_eq!(metadata.get("rig3r.run"), Some(&run));
    let own = &metadata["rig3r.output"];
    assert_eq!(own["left.source_frame_id"], "cam_left");
    assert_eq!(own["right.parent_frame"], RIG_FRAME);
    assert_eq!(own["frames"], "6");

    // No partial files left beside the output.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

/// A hand-written input with what synth logs lack: metadata, an attachment,
/// a schema-less channel, two channels of identical content and an earlier
/// rig3r result channel.
#[test]
fn copies_metadata_attachments_and_odd_channels() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("odd.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&input).unwrap());
        let mut w = mcap::WriteOptions::new()
            .profile("x-test")
            .create(file)
            .unwrap();
        let schema = w.add_schema("test.Thing", "jsonschema", b"{}").unwrap();
        let meta: BTreeMap<String, String> = [("k".to_string(), "v".to_string())].into();
        let a = w
            .add_channel_with_id(7, schema, "/a", "json", &meta)
            .unwrap();
        let b = w
            .add_channel_with_id(9, schema, "/a", "json", &meta)
            .unwrap();
        let raw = w.add_channel(0, "/raw", "bytes", &BTreeMap::new()).unwrap();
        let old = w
            .add_channel(0, "/rig3r/tf", "protobuf", &BTreeMap::new())
            .unwrap();
        for (i, channel) in [a, b, raw, old, a].into_iter().enumerate() {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: 100 + i as u32,
                log_time: 50 - i as u64,
                publish_time: 1000 + i as u64,
            };
            w.write_to_known_channel(&header, format!("{{\"i\":{i}}}").as_bytes())
                .unwrap();
        }
        w.write_metadata(&mcap::records::Metadata {
            name: "vehicle".into(),
            metadata: [("id".to_string(), "ego-1".to_string())].into(),
        })
        .unwrap();
        w.write_metadata(&mcap::records::Metadata {
            name: "rig3r.run".into(),
            metadata: BTreeMap::new(),
        })
        .unwrap();
        w.attach(&mcap::Attachment {
            log_time: 3,
            create_time: 4,
            name: "calib.yaml".into(),
            media_type: "text/yaml".into(),
            data: Cow::Borrowed(b"fx: 1"),
        })
        .unwrap();
        w.finish().unwrap();
    }
    let output = dir.path().join("out.mcap");
    let writer =
        OutputWriter::create(&input, &output, vec![], ConfidenceFilter::AtLeast(0.0)).unwrap();
    assert_eq!(writer.stats().copied.messages, 4);
    assert_eq!(writer.stats().copied.skipped_messages, 1);
    assert!(
        writer.warnings().iter().any(|w| w.contains("/rig3r/tf")),
        "{:?}",
        writer.warnings()
    );
    writer.finish(&[]).unwrap();

    let in_bytes = std::fs::read(&input).unwrap();
    let out_bytes = std::fs::read(&output).unwrap();
    let expected: Vec<MessageRecord> = messages(&in_bytes)
        .into_iter()
        .filter(|m| !m.topic.starts_with("/rig3r/"))
        .collect();
    let copied: Vec<MessageRecord> = messages(&out_bytes)
        .into_iter()
        .filter(|m| !m.topic.starts_with("/rig3r/"))
        .collect();
    assert_eq!(copied, expected);
    assert_eq!(
        copied.iter().map(|m| m.channel_id).collect::<Vec<_>>(),
        [7, 9, 1, 7],
        "channel ids kept, identical channels not merged"
    );

    let metadata = metadata_records(&out_bytes);
    assert_eq!(metadata["vehicle"]["id"], "ego-1");
    assert!(
        !metadata.contains_key("rig3r.run"),
        "an earlier run's rig3r.run is not copied"
    );
    let summary = mcap::Summary::read(&out_bytes).unwrap().unwrap();
    assert_eq!(summary.attachment_indexes.len(), 1);
    let attachment = mcap::read::attachment(&out_bytes, &summary.attachment_indexes[0]).unwrap();
    assert_eq!(
        (
            attachment.name.as_str(),
            attachment.media_type.as_str(),
            attachment.log_time,
            attachment.create_time
        ),
        ("calib.yaml", "text/yaml", 3, 4)
    );
    assert_eq!(&attachment.data[..], b"fx: 1");
}

#[test]
fn refuses_output_equal_to_input() {
    let dir = tempfile::tempdir().unwrap();
    let input = synth_input(dir.path());
    let before = std::fs::read(&input).unwrap();
    let same = dir.path().join(".").join("in.mcap");
    let err = OutputWriter::create(&input, &same, cameras(), ConfidenceFilter::AtLeast(0.5))
        .err()
        .expect("refused");
    let message = err.to_string();
    assert!(message.contains("is the input file"), "{message}");
    assert!(message.contains("in.mcap"), "{message}");
    assert_eq!(std::fs::read(&input).unwrap(), before);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn failed_write_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let input = synth_input(dir.path());
    let output = dir.path().join("out.mcap");

    // A bad frame is an error; dropping the writer afterwards removes the partial file.
    {
        let mut writer =
            OutputWriter::create(&input, &output, cameras(), ConfidenceFilter::AtLeast(0.5))
                .unwrap();
        writer.write_rig_pose(&rig_pose(T0, 0)).unwrap();
        let err = writer.write_frame(&frame(5, T0, 3)).unwrap_err();
        assert!(err.to_string().contains("no such camera"), "{err}");
        let mut short = frame(0, T0, 3);
        short.colors.pop();
        let err = writer.write_frame(&short).unwrap_err();
        assert!(err.to_string().contains("colours"), "{err}");
        let mut nan = frame(0, T0, 3);
        nan.world_from_cam.translation.vector.x = f64::NAN;
        assert!(writer.write_frame(&nan).is_err());
    }
    assert!(!output.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    // An input that is not MCAP.
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    let err = OutputWriter::create(&junk, &output, cameras(), ConfidenceFilter::AtLeast(0.5))
        .err()
        .expect("junk refused");
    assert!(err.to_string().contains("not a readable MCAP"), "{err}");
    assert!(!output.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);

    // Duplicate camera names.
    let twins = vec![OutputCamera::new("a b", "x"), OutputCamera::new("a_b", "y")];
    assert!(OutputWriter::create(&input, &output, twins, ConfidenceFilter::AtLeast(0.5)).is_err());
}

#[test]
fn damaged_input_is_copied_up_to_the_damage() {
    let dir = tempfile::tempdir().unwrap();
    let input = synth_input(dir.path());
    let bytes = std::fs::read(&input).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let output = dir.path().join("out.mcap");
    let writer =
        OutputWriter::create(&cut, &output, cameras(), ConfidenceFilter::AtLeast(0.5)).unwrap();
    assert!(
        writer.warnings().iter().any(|w| w.contains("damage")),
        "{:?}",
        writer.warnings()
    );
    let copied = writer.stats().copied.messages;
    writer.finish(&[]).unwrap();
    let out = messages(&std::fs::read(&output).unwrap());
    assert_eq!(out.len() as u64, copied);
    assert!(copied > 0 && (copied as usize) < messages(&bytes).len());
}

#[test]
fn trajectory_thins_and_stays_bounded() {
    let max = 16;
    let mut trajectory = Trajectory::new(max);
    let mut messages = 0;
    let n = 1000;
    for k in 0..n {
        if trajectory.push(rig_pose(k as u64, k)) {
            messages += 1;
            trajectory.mark_written();
        }
        let poses = trajectory.poses();
        assert!(poses.len() <= max + 1);
        assert_eq!(poses[0].timestamp_ns, 0, "first pose always kept");
        assert_eq!(poses.last().unwrap().timestamp_ns, k as u64, "latest last");
        assert!(poses
            .windows(2)
            .all(|w| w[0].timestamp_ns < w[1].timestamp_ns));
    }
    // Every pose while short, then about max/2 per doubling.
    assert!(messages < max + (max / 2 + 1) * 7, "{messages}");
    assert!(trajectory.pending());
}

#[test]
fn names_are_sanitised() {
    assert_eq!(sanitize_name("front left/1"), "front_left_1");
    assert_eq!(camera_frame("rear-cam"), "rig3r_rear-cam");
    assert_eq!(sanitize_name(""), "camera");
}
