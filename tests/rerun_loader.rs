//! Rerun's own MCAP loader reads our output: `rerun mcap convert` then
//! `rerun rrd print`, and the `/rig3r/` channels arrive as Transform3D,
//! Points3D with colours, Pinhole and InstancePoses3D. Needs a Python with
//! `rerun-sdk` (tests/requirements.txt): $RIG3R_PYTHON, else the repository's
//! .venv; `scripts/test.sh` installs it. RIG3R_SKIP_PYTHON=1 skips the check.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rig3r::camera::Intrinsics;
use rig3r::out::{ConfidenceFilter, OutputCamera, OutputFrame, OutputWriter, RigPose};
use rig3r::synth::{synthesize, RigPreset, SynthConfig};

/// The Python with `rerun`: $RIG3R_PYTHON, else the repository's .venv.
fn python() -> Option<PathBuf> {
    if std::env::var("RIG3R_SKIP_PYTHON").is_ok_and(|v| v == "1") {
        eprintln!("RIG3R_SKIP_PYTHON=1: Rerun MCAP loader check skipped");
        return None;
    }
    let candidate = std::env::var_os("RIG3R_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    let ok = Command::new(&candidate)
        .args(["-c", "import rerun"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "{} cannot import rerun (package rerun-sdk): run scripts/test.sh (it installs tests/requirements.txt into .venv), set RIG3R_PYTHON, or RIG3R_SKIP_PYTHON=1",
        candidate.display()
    );
    Some(candidate)
}

/// Run the Rerun CLI through `python -m rerun`, so any Python with rerun-sdk works.
fn rerun(python: &Path, args: &[&str]) -> String {
    let output = Command::new(python)
        .args(["-m", "rerun"])
        .args(args)
        // No analytics and no first-run banner in test runs.
        .env("RERUN_ANALYTICS", "false")
        .output()
        .expect("run python -m rerun");
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "rerun {args:?} failed: {}\n{stdout}\n{stderr}",
        output.status
    );
    stdout
}

fn iso(x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

const POINTS: usize = 50;

/// A synthetic input and an output with three timesteps of made-up results.
fn write_output(dir: &Path) -> PathBuf {
    let input = dir.join("in.mcap");
    synthesize(
        &SynthConfig {
            duration_s: 1.0,
            rig: RigPreset::Stereo,
            ..Default::default()
        },
        &input,
        |_, _| {},
    )
    .expect("synthesize");
    let output = dir.join("out.mcap");
    let cameras = vec![
        OutputCamera::new("left", "cam_left"),
        OutputCamera::new("right", "cam_right").with_rig_from_cam(iso(0.0, -0.5, 0.0)),
    ];
    let mut writer = OutputWriter::create(&input, &output, cameras, ConfidenceFilter::AtLeast(0.5))
        .expect("create");
    let t0 = rig3r::synth::write::START_NS + 100_000_000;
    for step in 0..3u64 {
        let t = t0 + step * 100_000_000;
        writer
            .write_rig_pose(&RigPose {
                timestamp_ns: t,
                world_from_rig: iso(step as f64, 0.0, 0.1 * step as f64),
            })
            .expect("rig pose");
        for camera in 0..2 {
            writer
                .write_frame(&OutputFrame {
                    camera,
                    timestamp_ns: t,
                    world_from_cam: iso(step as f64, 0.5 - camera as f64, 0.0),
                    intrinsics: Intrinsics::centered(64, 48, 50.0, 50.0),
                    points_cam: (0..POINTS)
                        .map(|i| [i as f32 * 0.1, 0.0, 5.0 + camera as f32])
                        .collect(),
                    colors: (0..POINTS).map(|i| [200, i as u8, 50]).collect(),
                    // Every other point below the threshold.
                    confidence: (0..POINTS)
                        .map(|i| if i % 2 == 0 { 0.9 } else { 0.1 })
                        .collect(),
                })
                .expect("frame");
        }
    }
    let left_out = writer
        .write_discovered_rig(&[(0, Isometry3::identity()), (1, iso(0.0, -0.5, 0.0))])
        .expect("discovered rig");
    assert!(left_out.is_empty());
    let run: BTreeMap<String, String> = [("model".to_string(), "test".to_string())].into();
    writer
        .finish(&[("rig3r.run".to_string(), run)])
        .expect("finish");
    output
}

/// Columns of the `rrd print` line (one per chunk) of `entity`'s decoded data.
fn printed_columns(printed: &str, entity: &str) -> Vec<String> {
    let marker = format!("- {entity} - data columns: [");
    printed
        .lines()
        .filter_map(|line| line.split_once(&marker).map(|(_, rest)| rest))
        .flat_map(|rest| rest.trim_end_matches(']').split_whitespace())
        .filter(|c| !c.starts_with("McapChannel:") && !c.starts_with("McapSchema:"))
        .map(str::to_string)
        .collect()
}

/// Per-row values of one column of one entity, from tests/python/rrd_rig3r.py.
fn rows<'a>(
    loaded: &'a serde_json::Value,
    entity: &str,
    column: &str,
) -> &'a Vec<serde_json::Value> {
    loaded[entity]["values"][column]
        .as_array()
        .unwrap_or_else(|| panic!("Rerun loaded no {column} for {entity}: {loaded}"))
}

/// One string per row (a single-instance component).
fn strings(loaded: &serde_json::Value, entity: &str, column: &str) -> Vec<String> {
    rows(loaded, entity, column)
        .iter()
        .map(|row| row[0].as_str().unwrap_or_default().to_string())
        .collect()
}

#[test]
fn rerun_reads_rig3r_channels() {
    let Some(python) = python() else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let mcap = write_output(dir.path());
    let rrd = dir.path().join("out.rrd");
    let (mcap_s, rrd_s) = (mcap.to_string_lossy(), rrd.to_string_lossy());
    rerun(&python, &["mcap", "convert", &mcap_s, "-o", &rrd_s]);

    // `mcap convert` exits 0 even on files it cannot read: check what arrived.
    let printed = rerun(&python, &["rrd", "print", &rrd_s]);
    let expected: [(&str, &[&str]); 6] = [
        (
            "/rig3r/tf",
            &[
                "Transform3D:parent_frame",
                "Transform3D:child_frame",
                "Transform3D:translation",
                "Transform3D:quaternion",
            ],
        ),
        (
            "/rig3r/trajectory",
            &[
                "CoordinateFrame:frame",
                "InstancePoses3D:translations",
                "InstancePoses3D:quaternions",
            ],
        ),
        (
            "/rig3r/left/points",
            &[
                "CoordinateFrame:frame",
                "Points3D:positions",
                "Points3D:colors",
            ],
        ),
        (
            "/rig3r/right/points",
            &[
                "CoordinateFrame:frame",
                "Points3D:positions",
                "Points3D:colors",
            ],
        ),
        (
            "/rig3r/left/calibration",
            &[
                "Pinhole:image_from_camera",
                "Pinhole:resolution",
                "Pinhole:parent_frame",
                "Pinhole:child_frame",
            ],
        ),
        (
            "/rig3r/right/calibration",
            &["Pinhole:image_from_camera", "Pinhole:parent_frame"],
        ),
    ];
    for (entity, columns) in expected {
        let found = printed_columns(&printed, entity);
        for column in columns {
            assert!(
                found.iter().any(|c| c == column),
                "Rerun's MCAP loader gave {entity} no {column} (found {found:?}):\n{printed}"
            );
        }
    }

    // The values, through Rerun's Python reader of the same .rrd.
    let helper = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/rrd_rig3r.py");
    let output = Command::new(&python)
        .arg(&helper)
        .arg(&rrd)
        .output()
        .expect("run rrd_rig3r.py");
    assert!(
        output.status.success(),
        "rrd_rig3r.py failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let loaded: serde_json::Value =
        serde_json::from_slice(&output.stdout).expect("rrd_rig3r.py prints JSON");

    // Frame tree: world -> rig -> right; world -> left.
    let parents = strings(&loaded, "/rig3r/tf", "Transform3D:parent_frame");
    let children = strings(&loaded, "/rig3r/tf", "Transform3D:child_frame");
    assert_eq!(children.len(), 9, "3 rig poses and 6 camera frames");
    let tree: BTreeMap<&str, &str> = children
        .iter()
        .map(String::as_str)
        .zip(parents.iter().map(String::as_str))
        .collect();
    assert_eq!(
        tree,
        BTreeMap::from([
            ("rig3r_rig", "rig3r_world"),
            ("rig3r_left", "rig3r_world"),
            ("rig3r_right", "rig3r_rig"),
        ])
    );

    // Rig discovery's cameras hang under the rig, once, at the first rig pose.
    assert_eq!(
        strings(&loaded, "/rig3r/discovered_rig", "Transform3D:parent_frame"),
        ["rig3r_rig", "rig3r_rig"]
    );
    assert_eq!(
        strings(&loaded, "/rig3r/discovered_rig", "Transform3D:child_frame"),
        ["rig3r-discovered-0", "rig3r-discovered-1"]
    );
    let translations = rows(&loaded, "/rig3r/discovered_rig", "Transform3D:translation");
    assert_eq!(
        translations[1][0][1].as_f64(),
        Some(-0.5),
        "{translations:?}"
    );

    // The trajectory grows by a pose per rig pose.
    let trajectory = rows(&loaded, "/rig3r/trajectory", "InstancePoses3D:translations");
    let lengths: Vec<usize> = trajectory
        .iter()
        .map(|row| row.as_array().map_or(0, Vec::len))
        .collect();
    assert_eq!(lengths, [1, 2, 3]);
    assert_eq!(trajectory[2][2][0].as_f64(), Some(2.0));
    assert_eq!(
        strings(&loaded, "/rig3r/trajectory", "CoordinateFrame:frame"),
        ["rig3r_world"; 3]
    );

    for (camera, name) in ["left", "right"].into_iter().enumerate() {
        let frame = format!("rig3r_{name}");
        let points = format!("/rig3r/{name}/points");
        assert_eq!(
            strings(&loaded, &points, "CoordinateFrame:frame"),
            [frame.as_str(); 3]
        );
        // Half the points are under the threshold; colours are RGBA packed in a u32.
        let expected_colors: Vec<u64> = (0..POINTS)
            .filter(|i| i % 2 == 0)
            .map(|i| u32::from_be_bytes([200, i as u8, 50, 255]) as u64)
            .collect();
        for (positions, colors) in rows(&loaded, &points, "Points3D:positions")
            .iter()
            .zip(rows(&loaded, &points, "Points3D:colors"))
        {
            let positions = positions.as_array().expect("positions");
            assert_eq!(positions.len(), POINTS / 2);
            assert_eq!(positions[1][2].as_f64(), Some(5.0 + camera as f64));
            let colors: Vec<u64> = colors
                .as_array()
                .expect("colours")
                .iter()
                .filter_map(|c| c.as_u64())
                .collect();
            assert_eq!(colors, expected_colors, "{points}: colours");
        }

        // Pinhole on the points' frame, so Rerun draws the points in that camera.
        let calibration = format!("/rig3r/{name}/calibration");
        assert_eq!(
            strings(&loaded, &calibration, "Pinhole:parent_frame"),
            [frame.as_str(); 3]
        );
        let resolution = &rows(&loaded, &calibration, "Pinhole:resolution")[0][0];
        assert_eq!(resolution, &serde_json::json!([64.0, 48.0]));
        let k = &rows(&loaded, &calibration, "Pinhole:image_from_camera")[0][0];
        // Column-major 3x3: fx, cx, cy.
        assert_eq!(
            (k[0].as_f64(), k[6].as_f64(), k[7].as_f64()),
            (Some(50.0), Some(32.0), Some(24.0))
        );
    }
}

/// The same check on what `rig3r process` writes for a real (synthetic) log.
#[test]
fn rerun_reads_a_process_output() {
    let Some(python) = python() else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("drive.mcap");
    let config = SynthConfig {
        rig: RigPreset::Stereo,
        duration_s: 1.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &input, |_, _| {}).expect("synth");
    let info = rig3r::log::LogReader::open(&input).expect("open").info;
    let mut predictor =
        rig3r::pipeline::GroundTruthPredictor::new(&info, rig3r::model::ModelConfig::small())
            .expect("double");
    let mcap = dir.path().join("out.mcap");
    rig3r::pipeline::process(
        &input,
        &mcap,
        &mut predictor,
        &Default::default(),
        |_, _| {},
    )
    .expect("process");
    let rrd = dir.path().join("out.rrd");
    let (mcap_s, rrd_s) = (mcap.to_string_lossy(), rrd.to_string_lossy());
    rerun(&python, &["mcap", "convert", &mcap_s, "-o", &rrd_s]);
    let printed = rerun(&python, &["rrd", "print", &rrd_s]);
    let expected: [(&str, &[&str]); 4] = [
        (
            "/rig3r/tf",
            &[
                "Transform3D:parent_frame",
                "Transform3D:child_frame",
                "Transform3D:translation",
            ],
        ),
        (
            "/rig3r/trajectory",
            &[
                "InstancePoses3D:translations",
                "InstancePoses3D:quaternions",
            ],
        ),
        (
            "/rig3r/front_left/points",
            &["Points3D:positions", "Points3D:colors"],
        ),
        (
            "/rig3r/front_right/calibration",
            &["Pinhole:image_from_camera", "Pinhole:resolution"],
        ),
    ];
    for (entity, columns) in expected {
        let found = printed_columns(&printed, entity);
        for column in columns {
            assert!(
                found.iter().any(|c| c == column),
                "{entity}: no {column} in {found:?}"
            );
        }
    }
}
