//! An independent reader: the MCAP project's Python packages (`mcap`,
//! `mcap-protobuf-support`, `mcap-ros2-support`) decode every message of our
//! synthetic logs, and the counts match ours. `scripts/test.sh` installs them.

use std::path::{Path, PathBuf};
use std::process::Command;

use rig3r::log::{LogReader, WireEncoding};
use rig3r::synth::{synthesize, RigPreset, SynthConfig};

/// The Python with the MCAP packages: $RIG3R_PYTHON, else the repository's .venv.
fn python() -> Option<PathBuf> {
    if std::env::var("RIG3R_SKIP_PYTHON").is_ok_and(|v| v == "1") {
        eprintln!("RIG3R_SKIP_PYTHON=1: independent Python reader check skipped");
        return None;
    }
    let candidate = std::env::var_os("RIG3R_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    let ok = Command::new(&candidate)
        .args(["-c", "import mcap, mcap_protobuf, mcap_ros2"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "{} cannot import mcap, mcap_protobuf, mcap_ros2: run scripts/test.sh (it installs tests/requirements.txt into .venv), set RIG3R_PYTHON, or RIG3R_SKIP_PYTHON=1",
        candidate.display()
    );
    Some(candidate)
}

fn check(encoding: WireEncoding, rig: RigPreset) {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("drive.mcap");
    let config = SynthConfig {
        rig,
        encoding,
        duration_s: 1.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &path, |_, _| {}).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/decode_all.py");
    let output = Command::new(python)
        .arg(script)
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "python decoder failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["errors"].as_array().unwrap().len(), 0, "{report}");
    let info = LogReader::open(&path).unwrap().info;
    assert!(!info.channels.is_empty());
    for channel in &info.channels {
        assert_eq!(
            report["counts"][&channel.topic].as_u64(),
            Some(channel.message_count),
            "{}: python decoded a different count ({report})",
            channel.topic
        );
        assert_eq!(
            report["statistics"][&channel.topic].as_u64(),
            Some(channel.message_count)
        );
    }
    let python_total: u64 = report["counts"]
        .as_object()
        .unwrap()
        .values()
        .filter_map(|v| v.as_u64())
        .sum();
    assert_eq!(python_total, info.total_messages);
}

#[test]
fn python_decodes_foxglove_protobuf_logs() {
    check(WireEncoding::Protobuf, RigPreset::Five);
}

#[test]
fn python_decodes_ros2_cdr_logs() {
    check(WireEncoding::Cdr, RigPreset::Seven);
}
