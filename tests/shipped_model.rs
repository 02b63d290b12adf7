//! The shipped models load, the default (models/default) runs the main job,
//! and `eval` on held-out logs reproduces the numbers each model card records
//! (card-check.json in the model directory, written by the same eval): the
//! default and the metadata-free model (models/metadata-free).

use std::path::Path;

use rig3r::eval::run::{evaluate, held_out_set, EvalOptions, LogRole, PredictorChoice};
use rig3r::model::Rig3r;
use rig3r::pipeline::{process, EgoGain, EgoLength, ModelPredictor, ProcessOptions};
use rig3r::synth::synthesize;

fn model_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default")
}

/// The held-out log named `file_name`, synthesized into `dir`, with its role.
fn held_out_log(dir: &Path, file_name: &str) -> (std::path::PathBuf, LogRole) {
    let log = held_out_set()
        .into_iter()
        .find(|l| l.file_name == file_name)
        .unwrap_or_else(|| panic!("{file_name} is not a held-out log"));
    let path = dir.join(&log.file_name);
    synthesize(&log.config, &path, |_, _| {}).unwrap();
    (path, log.role)
}

/// `eval` reproduces the model directory's card-check.json: mAA@30 of the
/// pose rows on one held-out log and, where recorded, rig ID accuracy on one
/// held-out discovery log (with the directory's discovery.json).
fn check_card(model: &Path) {
    let card: serde_json::Value = serde_json::from_slice(
        &std::fs::read(model.join("card-check.json")).expect("card-check.json"),
    )
    .expect("json");
    let dir = tempfile::tempdir().unwrap();
    let log = held_out_log(dir.path(), card["log"].as_str().unwrap_or_default());
    let options = EvalOptions::new(vec![log], PredictorChoice::ModelDir(model.to_path_buf()));
    let report = evaluate(&options, |_| {}).unwrap();
    for key in ["none", "none-images", "none-rigid", "all", "all-raw"] {
        let measured = report
            .pose_row(key)
            .and_then(|r| r.metrics.as_ref())
            .map(|m| m.maa30)
            .expect("row");
        let recorded = card["maa30"][key].as_f64().expect("recorded mAA");
        assert!(
            (measured - recorded).abs() < 0.05,
            "{}: {key}: mAA@30 {measured} here, {recorded} in the model card",
            model.display()
        );
    }
    if let Some(rig_id) = card.get("rig_id") {
        let log = held_out_log(dir.path(), rig_id["log"].as_str().unwrap_or_default());
        let options = EvalOptions::new(vec![log], PredictorChoice::ModelDir(model.to_path_buf()));
        let report = evaluate(&options, |_| {}).unwrap();
        let row = report.discovery.first().expect("a discovery row");
        let measured = row.rig_id_accuracy.expect("rig ID accuracy");
        let recorded = rig_id["accuracy"].as_f64().expect("recorded rig ID");
        assert!(
            (measured - recorded).abs() < 0.05,
            "{}: rig ID {measured} here, {recorded} in the model card",
            model.display()
        );
    }
}

#[test]
fn shipped_model_reproduces_its_model_card_on_one_held_out_log() {
    check_card(&model_dir());
}

#[test]
fn metadata_free_model_reproduces_its_model_card_on_held_out_logs() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/metadata-free");
    let discovery = rig3r::discovery::DiscoveryConfig::for_model_dir(&dir).expect("discovery.json");
    assert_ne!(
        discovery,
        rig3r::discovery::DiscoveryConfig::default(),
        "the metadata-free model ships its own clustering"
    );
    check_card(&dir);
}

/// Without `--model`, `eval` scores what `process` runs: the metadata-free
/// model's numbers in the metadata-none row, the default's in the others.
#[test]
fn eval_without_model_scores_each_row_with_the_model_process_picks() {
    let metadata_free = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/metadata-free");
    let card = |model: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(model.join("card-check.json")).unwrap()).unwrap()
    };
    let (default_card, free_card) = (card(&model_dir()), card(&metadata_free));
    assert_eq!(default_card["log"], free_card["log"]);
    let dir = tempfile::tempdir().unwrap();
    let log = held_out_log(dir.path(), default_card["log"].as_str().unwrap());
    let report = evaluate(
        &EvalOptions::new(vec![log], PredictorChoice::DefaultModel),
        |_| {},
    )
    .unwrap();
    for (key, model, recorded) in [
        ("none", &metadata_free, &free_card),
        ("all", &model_dir(), &default_card),
        ("all-raw", &model_dir(), &default_card),
    ] {
        let row = report.pose_row(key).expect("row");
        assert_eq!(row.model, model.display().to_string(), "{key}");
        let measured = row.metrics.as_ref().expect("metrics").maa30;
        let recorded = recorded["maa30"][key].as_f64().unwrap();
        assert!(
            (measured - recorded).abs() < 0.05,
            "{key}: mAA@30 {measured}, the card of {} records {recorded}",
            model.display()
        );
    }
    // Self-calibration: the metadata-free model's discovered rig, given to the default.
    let row = report.pose_row("discovered").expect("the discovered row");
    assert_eq!(row.model, model_dir().display().to_string());
    let measured = row.metrics.as_ref().expect("metrics").maa30;
    let recorded = default_card["shipped_models"]["discovered"]
        .as_f64()
        .unwrap();
    assert!(
        (measured - recorded).abs() < 0.05,
        "discovered: mAA@30 {measured}, the default's card-check records {recorded}"
    );
    assert!(
        report.predictor.contains("metadata-free"),
        "{}",
        report.predictor
    );
    // The discovery rows use the metadata-free model's clustering.
    assert_eq!(
        report.discovery_config,
        rig3r::discovery::DiscoveryConfig::for_model_dir(&metadata_free).unwrap()
    );
}

/// The metadata record `name` of an MCAP file.
fn mcap_metadata(path: &Path, name: &str) -> std::collections::BTreeMap<String, String> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    summary
        .metadata_indexes
        .iter()
        .map(|index| mcap::read::metadata(&bytes, index).unwrap())
        .find(|m| m.name == name)
        .unwrap_or_else(|| panic!("{name} metadata"))
        .metadata
}

/// `rig3r process INPUT -o DIR/NAME.mcap EXTRA --report DIR/NAME.json`,
/// which must succeed: the report, the output's `rig3r.run` record and stdout.
/// `config` rendered into `dir` at 2 Hz without lidar (timesteps 0.5 s
/// apart, as in the held-out set): the log's path.
fn two_hz_drive(dir: &Path, config: rig3r::synth::SynthConfig) -> std::path::PathBuf {
    let input = dir.join("drive.mcap");
    let config = rig3r::synth::SynthConfig {
        fps: 2.0,
        lidar_hz: 0.0,
        ..config
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    input
}

/// Whether one of a `process` report's warnings contains `text`.
fn warned(report: &serde_json::Value, text: &str) -> bool {
    report["warnings"]
        .as_array()
        .expect("warnings")
        .iter()
        .any(|w| w.as_str().is_some_and(|w| w.contains(text)))
}

fn process_cli(
    input: &Path,
    dir: &Path,
    extra: &[&str],
    name: &str,
) -> (
    serde_json::Value,
    std::collections::BTreeMap<String, String>,
    String,
) {
    let report_path = dir.join(format!("{name}.json"));
    let output_path = dir.join(format!("{name}.mcap"));
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_rig3r"))
        .arg("process")
        .arg(input)
        .arg("-o")
        .arg(&output_path)
        .args(extra)
        .arg("--report")
        .arg(&report_path)
        .output()
        .expect("run rig3r process");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout).to_string();
    (report, mcap_metadata(&output_path, "rig3r.run"), stdout)
}

#[test]
fn shipped_model_runs_the_main_job_on_the_sample_log_prefix() {
    let model =
        Rig3r::load_dir(&model_dir(), &candle_core::Device::Cpu).expect("shipped model loads");
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("drive.mcap");
    let config = rig3r::synth::SynthConfig {
        duration_s: 1.0,
        ..Default::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let mut predictor = ModelPredictor {
        model,
        name: "models/default".into(),
    };
    let report = process(
        &input,
        &dir.path().join("out.mcap"),
        &mut predictor,
        &ProcessOptions::default(),
        |_, _| {},
    )
    .unwrap();
    assert_eq!(
        report.frames_posed, report.frames_in_log,
        "every frame gets a pose"
    );
    assert!(report.metric);
    // The default point filter is relative, so the shipped model's clouds are
    // not empty whatever its confidence scale: about half of every frame's points.
    let output = mcap_metadata(&dir.path().join("out.mcap"), "rig3r.output");
    let count = |key: &str| -> f64 { output[key].parse().unwrap() };
    let (kept, dropped) = (count("points"), count("points_dropped"));
    let share = kept / (kept + dropped);
    assert!(
        (0.4..=0.75).contains(&share),
        "{kept} points kept, {dropped} dropped"
    );
    assert_eq!(output["point_confidence_filter"], "50%");
}

/// `--ego-length images` chooses each calibrated window's stretch from its
/// images (within the candidates around the gain) and says so; `ground`, the
/// default, from the road's, then each step's length; `gain` uses the gain.
#[test]
fn ego_length_from_the_images_or_the_road_stretches_calibrated_windows_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("drive.mcap");
    let config = rig3r::synth::SynthConfig {
        duration_s: 2.0,
        lidar_hz: 0.0,
        ..Default::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let run = |ego_length: EgoLength, road_z_m: f64| {
        let mut predictor = ModelPredictor {
            model: Rig3r::load_dir(&model_dir(), &candle_core::Device::Cpu).expect("loads"),
            name: "models/default".into(),
        };
        let options = ProcessOptions {
            ego_gain: EgoGain::for_model_dir(&model_dir()).expect("ego_gain.json"),
            ego_length,
            road_z_m,
            ..Default::default()
        };
        let output = dir.path().join("out.mcap");
        let report = process(&input, &output, &mut predictor, &options, |_, _| {}).unwrap();
        (report, mcap_metadata(&output, "rig3r.run"))
    };
    let (images, images_record) = run(EgoLength::Images, 0.0);
    let gain = images.ego_gain.calibrated;
    assert!(images.metric && images.windows > 0);
    assert!(
        images.photometric_windows > 0 && images.photometric_windows <= images.windows,
        "{} of {} windows",
        images.photometric_windows,
        images.windows
    );
    let median = images.photometric_stretch_median.expect("a median stretch");
    assert!(
        median >= gain / 4.0 && median <= gain * 8.0,
        "stretch {median}, gain {gain}"
    );
    assert_eq!(images_record["ego_length"], "images");
    assert_eq!(
        images_record["photometric_windows"],
        images.photometric_windows.to_string()
    );
    assert_eq!(images.ground_scaled_windows, 0);
    let (by_gain, gain_record) = run(EgoLength::Gain, 0.0);
    assert_eq!(by_gain.photometric_windows, 0);
    assert_eq!(by_gain.photometric_stretch_median, None);
    assert_eq!(gain_record["ego_length"], "gain");

    // The road: the synthetic base frame is on it.
    let (ground, ground_record) = run(EgoLength::Ground, 0.0);
    assert!(ground.photometric_windows > 0 && ground.photometric_windows <= ground.windows);
    let median = ground.photometric_stretch_median.expect("a median stretch");
    assert!(
        median >= gain / 4.0 && median <= gain * 8.0,
        "stretch {median}, gain {gain}"
    );
    assert_eq!(ground.ground_scaled_windows, ground.windows);
    let scale = ground.ground_depth_scale_median.expect("a depth scale");
    assert!(scale > 0.2 && scale < 5.0, "depth scale {scale}");
    assert_eq!(ground_record["ego_length"], "ground");
    assert_eq!(
        ground_record["ground_scaled_windows"],
        ground.windows.to_string()
    );
    // Each window's steps between timesteps are searched, and most are set.
    assert!(
        ground.road_steps >= ground.windows,
        "{} steps",
        ground.road_steps
    );
    assert!(
        2 * ground.road_steps_set >= ground.road_steps,
        "{} of {} steps set",
        ground.road_steps_set,
        ground.road_steps
    );
    assert_eq!(
        ground_record["road_steps_set"],
        format!("{}/{}", ground.road_steps_set, ground.road_steps)
    );
    // A 10 Hz log's steps are too short for each one's own turn
    // (`photometric::MIN_TURN_STEP_S`): the window's one rate serves them.
    for (report, record) in [(&ground, &ground_record), (&by_gain, &gain_record)] {
        assert!(report.turned_windows > 0);
        assert_eq!(report.turn_steps, 0);
        assert_eq!(record["turn_steps_set"], "0/0");
    }
    assert_eq!(images.road_steps, 0, "the model's depth does not set steps");
    assert_eq!(by_gain.road_steps, 0);
    // A road 5 m above the base frame puts every camera under it: no road
    // to compare, so the gain is used and the points are left as they are.
    let (buried, _) = run(EgoLength::Ground, 5.0);
    assert_eq!(buried.photometric_windows, 0);
    assert_eq!(buried.ground_scaled_windows, 0);
}

/// `--metadata none` refines the metadata-free windows' poses by their
/// images by default, says so in the report and the run record, and
/// `--pose-refinement off` leaves the model's poses.
#[test]
fn metadata_free_windows_are_refined_by_their_images_unless_turned_off() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("drive.mcap");
    let config = rig3r::synth::SynthConfig {
        duration_s: 2.0,
        lidar_hz: 0.0,
        ..Default::default()
    };
    synthesize(&config, &input, |_, _| {}).unwrap();
    let run = |extra: &[&str], name: &str| process_cli(&input, dir.path(), extra, name);
    let (refined, refined_record, stdout) = run(&["--metadata", "none"], "refined");
    let windows = refined["windows"].as_u64().unwrap();
    assert!(windows > 0);
    assert_eq!(refined["pose_refinement"], "images");
    assert_eq!(refined["refined_windows"].as_u64(), Some(windows));
    assert!(refined["refined_frames"].as_u64().unwrap() > 0, "{refined}");
    assert_eq!(refined_record["pose_refinement"], "images");
    assert_eq!(refined_record["refined_windows"], windows.to_string());
    assert!(stdout.contains("refined by their images"), "{stdout}");
    assert!(refined["times"]["refine_s"].as_f64().unwrap() > 0.0);

    let (off, off_record, stdout) = run(&["--metadata", "none", "--pose-refinement", "off"], "off");
    assert_eq!(off["pose_refinement"], "off");
    assert_eq!(off["refined_windows"].as_u64(), Some(0));
    assert_eq!(off_record["pose_refinement"], "off");
    assert!(!stdout.contains("refined by their images"), "{stdout}");

    // With calibration the model gets metadata: nothing is refined.
    let (calibrated, _, _) = run(&[], "calibrated");
    assert_eq!(calibrated["refined_windows"].as_u64(), Some(0));
}

#[test]
fn process_without_model_picks_the_shipped_models_and_self_calibrates_a_log_without_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let calibrated = dir.path().join("calibrated.mcap");
    let bare = dir.path().join("bare.mcap");
    let config = rig3r::synth::SynthConfig {
        rig: rig3r::synth::RigPreset::Stereo,
        duration_s: 1.0,
        lidar_hz: 0.0,
        ..Default::default()
    };
    synthesize(&config, &calibrated, |_, _| {}).unwrap();
    let without_calibration = rig3r::synth::SynthConfig {
        calibration: false,
        extrinsics: false,
        ..config
    };
    synthesize(&without_calibration, &bare, |_, _| {}).unwrap();
    let mono_bare = dir.path().join("mono-bare.mcap");
    let mono = rig3r::synth::SynthConfig {
        rig: rig3r::synth::RigPreset::Mono,
        ..without_calibration
    };
    synthesize(&mono, &mono_bare, |_, _| {}).unwrap();
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    // (log, extra arguments, the model that must run, the metadata it gets)
    // Without calibration `process` discovers the rig with the metadata-free model, then
    // runs the default given it ("self_calibration"); --metadata none is the first pass alone.
    let cases: [(&Path, &[&str], &str, &str); 6] = [
        (&calibrated, &[], "default", "all"),
        (
            &calibrated,
            &["--metadata", "none"],
            "metadata-free",
            "none",
        ),
        (&bare, &[], "default", "all"),
        (&bare, &["--metadata", "none"], "metadata-free", "none"),
        (&calibrated, &["--self-calibrate"], "default", "all"),
        (&mono_bare, &[], "default", "all"),
    ];
    for (index, (log, extra, expected_model, expected_metadata)) in cases.into_iter().enumerate() {
        let (report, _, stdout) = process_cli(log, dir.path(), extra, &format!("out-{index}"));
        let expected = models.join(expected_model).display().to_string();
        assert_eq!(report["model"], expected.as_str(), "case {index}");
        assert_eq!(report["metadata"], expected_metadata, "case {index}");
        let two_pass =
            (log != calibrated.as_path() && extra.is_empty()) || extra == ["--self-calibrate"];
        let calibration = &report["self_calibration"];
        assert_eq!(
            !calibration.is_null(),
            two_pass,
            "case {index}: {calibration}"
        );
        if two_pass {
            let channels = calibration["channels"].as_array().expect("channels");
            let cameras = if log == mono_bare.as_path() { 1 } else { 2 };
            assert_eq!(channels.len(), cameras, "case {index}");
            assert!(calibration["first_pass_s"].as_f64().unwrap() > 0.0);
            // The first pass's rig goes into the output, and its scratch file is gone.
            assert!(
                report["discovered_rig"]["cameras"].is_array(),
                "case {index}"
            );
            let leftovers: Vec<_> = std::fs::read_dir(dir.path())
                .unwrap()
                .filter_map(|e| e.ok())
                .filter(|e| e.file_name().to_string_lossy().contains("discovery-pass"))
                .collect();
            assert!(leftovers.is_empty(), "case {index}: {leftovers:?}");
        }
        // Only a rig discovered by a first pass lacks the vehicle's base frame (its
        // windows, where fused, keep the gain's length: tests/eval_e2e.rs).
        let no_road = warned(&report, "a discovered rig has no base frame");
        assert!(!no_road || two_pass, "case {index}: {}", report["warnings"]);
        // Without a base frame a discovered rig is turned about its cameras' shared up
        // (`rigid::level_cameras_up`), and the warning says whether it was.
        if no_road {
            let turned = report["turned_windows"].as_u64().expect("turned_windows");
            let says_turned = warned(&report, "about its cameras' shared up");
            assert_eq!(
                says_turned,
                turned > 0,
                "case {index}: {}",
                report["warnings"]
            );
        }
        // The calibration audit is printed per camera where the log has a calibration (with
        // --self-calibrate it is the discovery pass's estimate that is audited).
        let audited = stdout.contains("rig calibration from the images against the log's");
        assert_eq!(
            audited,
            log == calibrated.as_path(),
            "case {index}: {stdout}"
        );
        if audited {
            for name in ["front_left", "front_right"] {
                assert!(
                    stdout
                        .lines()
                        .any(|l| l.trim_start().starts_with(name) && l.contains("deg")),
                    "case {index}: no audit row for {name}: {stdout}"
                );
            }
        }
    }
}

/// With calibration and timesteps 0.5 s apart, `process` turns each step
/// between timesteps on its own (`photometric::best_step_turns`), says so,
/// and records it; `--pose-refinement off` does not.
#[test]
fn calibrated_windows_of_a_2_hz_log_get_each_steps_turn_unless_refinement_is_off() {
    let dir = tempfile::tempdir().unwrap();
    let config = rig3r::synth::SynthConfig {
        duration_s: 3.0,
        trajectory: rig3r::synth::TrajectoryKind::LaneChange,
        ..Default::default()
    };
    let input = two_hz_drive(dir.path(), config);
    let run = |extra: &[&str], name: &str| process_cli(&input, dir.path(), extra, name);
    let (turned, record, stdout) = run(&[], "turned");
    let windows = turned["windows"].as_u64().unwrap();
    let (steps, set) = (
        turned["turn_steps"].as_u64().unwrap(),
        turned["turn_steps_set"].as_u64().unwrap(),
    );
    // Every window has at least two timesteps; most headings settle.
    assert!(windows > 0 && steps >= windows, "{turned}");
    assert!(2 * set >= steps, "{set} of {steps} turns set");
    assert_eq!(record["turn_steps_set"], format!("{set}/{steps}"));
    assert!(stdout.contains("turns between timesteps"), "{stdout}");
    let (off, off_record, stdout) = run(&["--pose-refinement", "off"], "off");
    assert_eq!(off["turn_steps"].as_u64(), Some(0));
    assert_eq!(off_record["turn_steps_set"], "0/0");
    assert!(!stdout.contains("turns between timesteps"), "{stdout}");
}

/// (log time, position) of each `child` transform on `topic` (FrameTransforms).
fn positions(path: &Path, topic: &str, child: &str) -> Vec<(u64, nalgebra::Vector3<f64>)> {
    use prost::Message as _;
    let bytes = std::fs::read(path).unwrap();
    let mut found = Vec::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        if message.channel.topic != topic {
            continue;
        }
        let list = foxglove::messages::FrameTransforms::decode(&message.data[..]).unwrap();
        for t in list
            .transforms
            .into_iter()
            .filter(|t| t.child_frame_id == child)
        {
            let p = t.translation.unwrap();
            found.push((message.log_time, nalgebra::Vector3::new(p.x, p.y, p.z)));
        }
    }
    found
}

/// A car that waits at a light: the model moves the rig between timesteps
/// as far as a moving one, and no stretch of its steps reaches 0, so the
/// steps whose images show a standstill are placed at length 0
/// (`photometric::step_motion`), says so, and records it; steps driven are
/// not.
#[test]
fn a_2_hz_log_that_stops_is_written_standing_where_the_car_stood() {
    written_standing_where_the_car_stood(&[]);
}

/// The same where the ego gain sets the length: the standstill needs the
/// images only, not the road.
#[test]
fn a_standstill_is_written_standing_with_the_ego_gain_too() {
    written_standing_where_the_car_stood(&["--ego-length", "gain"]);
}

/// Processes a synthetic 2 Hz stop-and-go log with `args` and checks that
/// its standstill is written standing and its driven steps are not.
fn written_standing_where_the_car_stood(args: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let config = rig3r::synth::SynthConfig {
        duration_s: 7.0,
        trajectory: rig3r::synth::TrajectoryKind::StopAndGo,
        speed_mps: 8.0,
        seed: 121,
        ..Default::default()
    };
    let input = two_hz_drive(dir.path(), config);
    let (report, record, stdout) = process_cli(&input, dir.path(), args, "still");
    let still = report["still_steps"].as_u64().unwrap();
    assert!(still > 0, "{report}");
    assert_eq!(record["still_steps"], still.to_string());
    assert!(stdout.contains("standstills:"), "{stdout}");
    let truth = positions(&input, "/tf", "base_link");
    let truth_at = |t: u64| {
        truth
            .iter()
            .min_by_key(|(s, _)| s.abs_diff(t))
            .map(|(_, p)| *p)
            .unwrap()
    };
    let written = positions(&dir.path().join("still.mcap"), "/rig3r/tf", "rig3r_rig");
    let (mut standing, mut standing_written_still, mut driven) = (0, 0, 0);
    for pair in written.windows(2) {
        let ((t0, p0), (t1, p1)) = (pair[0], pair[1]);
        let (true_step, step) = ((truth_at(t1) - truth_at(t0)).norm(), (p1 - p0).norm());
        if true_step < 0.02 {
            standing += 1;
            standing_written_still += usize::from(step < 0.05);
        } else if true_step > 1.0 {
            driven += 1;
            assert!(step > 0.3, "a step of {true_step:.2} m written {step:.2} m");
        }
    }
    assert!(
        standing > 0 && driven > 0,
        "{standing} standing, {driven} driven"
    );
    assert!(
        2 * standing_written_still >= standing,
        "{standing_written_still} of {standing} standing steps written still"
    );
}

/// A rig discovered by a first pass has no vehicle frame, so no vertical of
/// the vehicle's: it is turned about its cameras' shared up
/// (`rigid::level_cameras_up`), and the warning says so; with
/// `--pose-refinement off` it is not turned, and the warning says that.
#[test]
fn a_self_calibrated_rig_is_turned_about_its_cameras_shared_up() {
    let dir = tempfile::tempdir().unwrap();
    let config = rig3r::synth::SynthConfig {
        duration_s: 3.0,
        trajectory: rig3r::synth::TrajectoryKind::Curve,
        seed: 7,
        ..Default::default()
    };
    let input = two_hz_drive(dir.path(), config);
    let (turned, _, _) = process_cli(&input, dir.path(), &["--self-calibrate"], "turned");
    assert!(!turned["self_calibration"].is_null(), "{turned}");
    assert!(turned["turned_windows"].as_u64().unwrap() > 0, "{turned}");
    assert!(
        turned["yaw_rate_median_deg_s"].as_f64().is_some(),
        "{turned}"
    );
    assert!(warned(&turned, "about its cameras' shared up"), "{turned}");
    let (off, _, _) = process_cli(
        &input,
        dir.path(),
        &["--self-calibrate", "--pose-refinement", "off"],
        "off",
    );
    assert_eq!(off["turned_windows"].as_u64(), Some(0), "{off}");
    assert!(warned(&off, "and the rig was not turned"), "{off}");
}
