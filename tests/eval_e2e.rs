//! `eval` end to end on small synthetic logs: the ground-truth raymap double
//! scores 100 mAA and 100% rig ID accuracy (one cluster on a mono log), the
//! two no-image reference rows score clearly lower on a lane-change log, and
//! `process --metadata none` writes the discovered rig and each frame's
//! camera to the report and the output MCAP.

use std::path::{Path, PathBuf};

use prost::Message;
use rig3r::discovery::DiscoveryConfig;
use rig3r::eval::run::{evaluate, held_out_set, EvalOptions, LogRole, PredictorChoice};
use rig3r::log::LogReader;
use rig3r::model::ModelConfig;
use rig3r::pipeline::{process, GroundTruthPredictor, ProcessOptions};
use rig3r::rig::{reference_camera, MetadataSelection};
use rig3r::synth::{synthesize, RigPreset, SynthConfig, TrajectoryKind};

/// The held-out log of this rig and trajectory, written into `dir`.
fn held_out(dir: &Path, rig: RigPreset, trajectory: TrajectoryKind) -> (PathBuf, LogRole) {
    let log = held_out_set()
        .into_iter()
        .find(|l| l.config.rig == rig && l.config.trajectory == trajectory)
        .expect("in the held-out set");
    assert!(log.config.seed < rig3r::eval::run::TRAINING_MIN_SEED);
    let path = dir.join(&log.file_name);
    synthesize(&log.config, &path, |_, _| {}).unwrap();
    (path, log.role)
}

#[test]
fn ground_truth_double_scores_100_and_references_score_lower() {
    let dir = tempfile::tempdir().unwrap();
    let lane_change = held_out(dir.path(), RigPreset::Five, TrajectoryKind::LaneChange);
    let mono = held_out(dir.path(), RigPreset::Mono, TrajectoryKind::Curve);
    let mut options = EvalOptions::new(vec![lane_change, mono], PredictorChoice::GroundTruth);
    // The evaluation itself, on exact raymaps: the gain's length (1 for the double)
    // keeps them exact. The road's search moves them a little; that is scored below
    // (`eval_from_the_road_...`).
    options.ego_length = rig3r::pipeline::EgoLength::Gain;
    let report = evaluate(&options, |_| {}).unwrap();
    println!("{report}");

    for metadata in [
        "none",
        // The double predicts no depth: nothing to refine by, the poses stay exact.
        "none-images",
        "none-rigid",
        "discovered",
        "all",
        "all-raw",
        "cam",
        "time",
        "rig",
    ] {
        let row = report.pose_row(metadata).unwrap();
        let m = row.metrics.unwrap();
        assert!(row.windows >= 2, "{metadata}: {} windows", row.windows);
        for (name, value) in [
            ("RRA@15", m.rra15),
            ("RTA@15", m.rta15),
            ("RRA@5", m.rra5),
            ("RTA@5", m.rta5),
            ("mAA@30", m.maa30),
            (
                "RTA@15 of one timestep",
                m.rta15_one_timestep.unwrap_or(0.0),
            ),
            (
                "RTA@15 across timesteps",
                m.rta15_across_timesteps.unwrap_or(0.0),
            ),
        ] {
            assert!(value > 99.99, "metadata {metadata}: {name} {value}");
        }
        // The double's raymaps are metric through the rig calibration: its ego motion is the truth's.
        let ego = m
            .ego_motion_scale
            .expect("metric windows have an ego-motion scale");
        assert!(
            (ego - 1.0).abs() < 0.02,
            "metadata {metadata}: ego-motion scale {ego}"
        );
    }
    let standing = report.static_reference().unwrap().metrics.unwrap();
    assert!(
        standing.ego_motion_scale.unwrap() < 0.5,
        "a rig standing still covers no ego motion: {standing:?}"
    );
    assert!(
        standing.rta15_across_timesteps.unwrap() < 50.0,
        "standing still, the pairs across timesteps point the wrong way: {standing:?}"
    );
    // Without images the rig's motion is unknown: standing still fails every cross-time
    // translation, driving straight misses the lane change.
    let double = report.pose_row("none").unwrap().metrics.unwrap().maa30;
    let still = report.static_reference().unwrap().metrics.unwrap().maa30;
    let straight = report.velocity_reference().unwrap().metrics.unwrap().maa30;
    assert!(still < double - 50.0, "static reference mAA {still}");
    // The straight-ahead row drives at the mean training speed, not at the log's own.
    let speed = rig3r::eval::run::reference_speed_mps();
    let cruise = SynthConfig::default().speed_mps;
    let ego = report
        .velocity_reference()
        .unwrap()
        .metrics
        .unwrap()
        .ego_motion_scale
        .unwrap();
    assert!(
        (ego - speed / cruise).abs() < 0.05,
        "straight-ahead ego {ego} at {speed} m/s on a log driven at {cruise}"
    );
    assert!(
        straight < double - 5.0,
        "constant-velocity reference mAA {straight}"
    );

    // The whole stitched trajectory of the pose log is the truth, in metres: every
    // window was exact, so stitching added nothing (the rig estimated by channel
    // takes up a little of the trigger skew as a turn: 0.1 degrees). Driving
    // straight at the wrong speed ends metres off.
    for row in report.trajectory.iter().filter(|r| r.metadata != "-") {
        let m = row.metrics.unwrap_or_else(|| panic!("{row:?}"));
        assert_eq!((row.logs, row.metric_logs), (1, 1), "{row:?}");
        assert_eq!(row.per_log.len(), 1, "{row:?}");
        assert_eq!(
            row.per_log[0].metrics, m,
            "one log: its figures are the row's"
        );
        assert!(
            row.per_log[0].log.ends_with("-5cam-lane-change.mcap"),
            "{row:?}"
        );
        assert!(m.ate_m < 0.01 && m.ate_metric_m.unwrap() < 0.01, "{row:?}");
        assert!((m.length_ratio.unwrap() - 1.0).abs() < 1e-3, "{row:?}");
        assert!(m.rotation_median_deg < 0.2, "{row:?}");
        assert!(m.path_m > 20.0, "3 s at 10 m/s: {row:?}");
    }
    let ahead = report
        .trajectory
        .iter()
        .find(|r| r.metadata == "-")
        .and_then(|r| r.metrics)
        .unwrap();
    assert!(
        (ahead.length_ratio.unwrap() - speed / cruise).abs() < 0.05,
        "{ahead:?}"
    );
    assert!(ahead.ate_metric_m.unwrap() > 1.0, "{ahead:?}");

    // Points: scored, finite (the double's pointmap is not the scene, so no bound on the value).
    for row in &report.points {
        let m = row.metrics.unwrap();
        assert!(row.windows >= 2 && m.chamfer.is_finite(), "{row:?}");
    }

    // Rig discovery: every frame in its camera's cluster; the mono log is one cluster.
    let five = report.discovery.iter().find(|r| r.cameras == 5).unwrap();
    assert_eq!(five.rig_id_accuracy, Some(100.0));
    assert_eq!(five.mean_clusters, Some(5.0));
    assert!(five.rig_maa.unwrap() > 99.99, "{five:?}");
    assert_eq!(five.run_agreement, Some(100.0));
    let one = report.discovery.iter().find(|r| r.cameras == 1).unwrap();
    assert_eq!(one.rig_id_accuracy, Some(100.0));
    assert_eq!(one.mean_clusters, Some(1.0));
    assert_eq!(one.rig_maa, None, "no rig pose to score with one camera");

    // Machines get the same numbers.
    let json = serde_json::to_value(&report).unwrap();
    assert!(json["pose"].as_array().unwrap().len() >= 7);
    assert!(json["trajectory"][0]["metrics"]["ate_m"].is_number());
    assert!(report.time.iter().all(|t| t.total_s_per_window > 0.0));
}

#[test]
fn eval_from_the_road_scores_the_discovered_row_by_the_gain() {
    // A discovered rig has no road frame: its windows keep the gain's length
    // (and no turn), so the double's poses stay exact there. The log's own
    // rig gets the road's search, which moves the exact poses a little where
    // the scene is not all road: one step of this curve comes out at about
    // half its length (97.6; 99.9 and more on the straighter logs).
    let dir = tempfile::tempdir().unwrap();
    let log = held_out(dir.path(), RigPreset::Five, TrajectoryKind::Curve);
    let options = EvalOptions::new(vec![log], PredictorChoice::GroundTruth);
    assert_eq!(
        options.ego_length,
        rig3r::pipeline::EgoLength::Ground,
        "the default"
    );
    let report = evaluate(&options, |_| {}).unwrap();
    let calib = report
        .pose_row("all")
        .and_then(|r| r.metrics)
        .expect("Calib row");
    assert!(calib.maa30 > 97.0 && calib.rra5 > 99.9, "{calib:?}");
    let discovered = report
        .pose_row("discovered")
        .and_then(|r| r.metrics)
        .expect("discovered row");
    assert!(discovered.maa30 > 99.9, "{discovered:?}");
    assert!(
        report.notes.iter().all(|n| !n.contains("skipped")),
        "{:?}",
        report.notes
    );
}

#[test]
fn process_without_metadata_writes_the_discovered_rig() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("3cam.mcap");
    let output = dir.path().join("out.mcap");
    let config = SynthConfig {
        rig: RigPreset::Front3,
        seed: 11,
        duration_s: 2.0,
        trajectory: TrajectoryKind::Curve,
        lidar_hz: 0.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let info = LogReader::open(&input).unwrap().info;
    let mut predictor = GroundTruthPredictor::new(&info, ModelConfig::small()).unwrap();
    let options = ProcessOptions {
        metadata: Some(MetadataSelection::NONE),
        ..Default::default()
    };
    let report = process(&input, &output, &mut predictor, &options, |_, _| {}).unwrap();
    let rig = report.discovered_rig.as_ref().expect("a discovered rig");
    assert_eq!(rig.cameras.len(), 3, "{:?}", rig.cameras);
    assert_eq!(rig.channel_agreement_percent, Some(100.0));
    let frames: u64 = info.cameras.iter().map(|c| c.frame_count).sum();
    assert_eq!(rig.frames.len() as u64, frames, "every frame gets a camera");
    assert!(rig.frames.iter().all(|f| f.camera.is_some()));
    // Each channel maps to one discovered camera, and the poses are the nominal mounting.
    let reference = reference_camera(&info.cameras);
    let base_from_ref = info.cameras[reference].base_from_cam.unwrap();
    assert!(rig.metric, "the log's rig calibration gives metres");
    for camera in &rig.cameras {
        let name = camera.log_camera.as_ref().unwrap();
        assert_eq!(camera.log_camera_share_percent, Some(100.0));
        let stream = info.cameras.iter().find(|c| &c.name == name).unwrap();
        let expected = base_from_ref.inverse() * stream.base_from_cam.unwrap();
        let estimate = camera.rig_from_cam();
        let angle = estimate.rotation.angle_to(&expected.rotation).to_degrees();
        let offset = (estimate.translation.vector - expected.translation.vector).norm();
        assert!(
            angle < 0.05 && offset < 1e-3,
            "{name}: {angle} deg, {offset} m"
        );
        assert!(rig
            .frames
            .iter()
            .filter(|f| &f.log_camera == name)
            .all(|f| f.camera == Some(camera.id)));
    }
    assert_eq!(rig.cameras[0].log_camera.as_deref(), Some("front"));

    // The clustering comes from the options: tolerances wider than the rig's
    // spread (tens of degrees) merge its cameras into one; a config that
    // cannot work is refused.
    let wide = DiscoveryConfig {
        rotation_tolerance_deg: 1000.0,
        centre_tolerance: 1000.0,
        focal_tolerance: 1000.0,
        ..DiscoveryConfig::default()
    };
    let merged = process(
        &input,
        &dir.path().join("merged.mcap"),
        &mut predictor,
        &ProcessOptions {
            discovery: wide,
            ..options.clone()
        },
        |_, _| {},
    )
    .unwrap();
    let merged_rig = merged.discovered_rig.as_ref().expect("a discovered rig");
    assert_eq!(merged_rig.cameras.len(), 1, "{:?}", merged_rig.cameras);
    assert_eq!(merged_rig.clustering.rotation_tolerance_deg, 1000.0);
    assert_eq!(rig.clustering, DiscoveryConfig::default());
    let refused = process(
        &input,
        &dir.path().join("refused.mcap"),
        &mut predictor,
        &ProcessOptions {
            discovery: DiscoveryConfig {
                threshold: 0.0,
                ..DiscoveryConfig::default()
            },
            ..options.clone()
        },
        |_, _| {},
    );
    match refused {
        Err(e) => assert!(
            e.to_string()
                .contains("threshold must be a positive number"),
            "{e}"
        ),
        Ok(_) => panic!("a zero threshold must be refused"),
    }

    // The output carries it as MCAP metadata.
    let bytes = std::fs::read(&output).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let record = summary
        .metadata_indexes
        .iter()
        .map(|index| mcap::read::metadata(&bytes, index).unwrap())
        .find(|m| m.name == "rig3r.discovered_rig")
        .expect("rig3r.discovered_rig metadata");
    let cameras: serde_json::Value = serde_json::from_str(&record.metadata["cameras"]).unwrap();
    assert_eq!(cameras.as_array().unwrap().len(), 3);
    let assigned: serde_json::Value = serde_json::from_str(&record.metadata["frames"]).unwrap();
    assert_eq!(assigned.as_array().unwrap().len() as u64, frames);
    let clustering: DiscoveryConfig = serde_json::from_str(&record.metadata["clustering"]).unwrap();
    assert_eq!(clustering, DiscoveryConfig::default());
    assert_eq!(record.metadata["dropped_cameras"], "0");
    assert_eq!(record.metadata["absorbed_cameras"], "0");

    // And as transforms a viewer draws: one message at the first rig pose, a frame per
    // discovered camera under the rig, at its discovered pose.
    let mut messages = Vec::new();
    let mut first_rig_pose = None;
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        match message.channel.topic.as_str() {
            "/rig3r/discovered_rig" => messages.push(message),
            "/rig3r/tf" => {
                let list = foxglove::messages::FrameTransforms::decode(&message.data[..]).unwrap();
                if list
                    .transforms
                    .iter()
                    .any(|t| t.child_frame_id == "rig3r_rig")
                {
                    let t = message.log_time;
                    first_rig_pose = Some(first_rig_pose.map_or(t, |first: u64| first.min(t)));
                }
            }
            _ => {}
        }
    }
    assert_eq!(messages.len(), 1);
    assert_eq!(Some(messages[0].log_time), first_rig_pose);
    let list = foxglove::messages::FrameTransforms::decode(&messages[0].data[..]).unwrap();
    assert_eq!(list.transforms.len(), rig.cameras.len());
    for (t, camera) in list.transforms.iter().zip(&rig.cameras) {
        assert_eq!(t.parent_frame_id, "rig3r_rig");
        assert_eq!(t.child_frame_id, format!("rig3r-discovered-{}", camera.id));
        let p = t.translation.as_ref().unwrap();
        let expected = camera.rig_from_cam().translation.vector;
        assert!(
            (p.x - expected.x).abs() + (p.y - expected.y).abs() + (p.z - expected.z).abs() < 1e-9
        );
    }

    // With the rig given to the model there is nothing to discover.
    let with_rig = process(
        &input,
        &dir.path().join("out2.mcap"),
        &mut predictor,
        &ProcessOptions::default(),
        |_, _| {},
    )
    .unwrap();
    assert!(with_rig.discovered_rig.is_none());
}

#[test]
fn eval_without_ground_truth_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("no-extrinsics.mcap");
    let config = SynthConfig {
        rig: RigPreset::Stereo,
        duration_s: 1.0,
        extrinsics: false,
        lidar_hz: 0.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let options = EvalOptions::new(
        vec![(input.clone(), LogRole::EVERY)],
        PredictorChoice::GroundTruth,
    );
    let error = evaluate(&options, |_| {}).unwrap_err().to_string();
    assert!(
        error.contains("no-extrinsics.mcap") && error.contains("ground"),
        "{error}"
    );
}

/// A finished command must have succeeded; its stderr says why not.
fn assert_success(output: &std::process::Output) {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn cli_discovery_file_overrides_the_clustering_of_process_and_eval() {
    let binary = env!("CARGO_BIN_EXE_rig3r");
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("3cam.mcap");
    let status = std::process::Command::new(binary)
        .args([
            "synth",
            "--rig",
            "3cam",
            "--duration",
            "2",
            "--trajectory",
            "curve",
            "-o",
        ])
        .arg(&log)
        .status()
        .unwrap();
    assert!(status.success());
    // Tolerances far wider than the rig's tens of degrees: one camera.
    let wide = dir.path().join("wide.json");
    std::fs::write(
        &wide,
        r#"{"rotation_tolerance_deg": 1000, "centre_tolerance": 1000, "focal_tolerance": 1000}"#,
    )
    .unwrap();
    let report = dir.path().join("report.json");
    let output = std::process::Command::new(binary)
        .arg("process")
        .arg(&log)
        .arg("-o")
        .arg(dir.path().join("out.mcap"))
        .args([
            "--ground-truth-raymaps",
            "--metadata",
            "none",
            "--discovery",
        ])
        .arg(&wide)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert_success(&output);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let rig = &report["discovered_rig"];
    assert_eq!(rig["cameras"].as_array().map(Vec::len), Some(1), "{rig}");
    assert_eq!(rig["clustering"]["rotation_tolerance_deg"], 1000.0);

    let output = std::process::Command::new(binary)
        .arg("eval")
        .arg(&log)
        .args(["--ground-truth-raymaps", "--json", "--discovery"])
        .arg(&wide)
        .output()
        .unwrap();
    assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["discovery_config"]["centre_tolerance"], 1000.0);
    let row = &report["discovery"][0];
    assert_eq!(row["cameras"], 3);
    assert_eq!(row["mean_clusters"], 1.0, "{row}");
    // One cluster for three equally used cameras: a third of the frames right.
    let accuracy = row["rig_id_accuracy"].as_f64().unwrap();
    assert!((accuracy - 100.0 / 3.0).abs() < 1.0, "{row}");

    // A file that is not there is a clear error.
    let output = std::process::Command::new(binary)
        .arg("eval")
        .arg(&log)
        .args([
            "--ground-truth-raymaps",
            "--discovery",
            "/nonexistent/discovery.json",
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("/nonexistent/discovery.json") && !stderr.contains("panicked"),
        "{stderr}"
    );
}
