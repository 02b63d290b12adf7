//! Bad input gives a clear message (file, channel, what is wrong), never a
//! panic, and the readable frames still come out.

use std::path::Path;

use rig3r::camera::Intrinsics;
use rig3r::log::write::{MessageType, TypedWriter};
use rig3r::log::{LogReader, WireEncoding};

fn jpeg(width: u32, height: u32, shade: u8) -> Vec<u8> {
    let image = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([shade, (x * 7) as u8, (y * 5) as u8])
    });
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
        .encode_image(&image)
        .unwrap();
    bytes
}

/// A one-camera log whose frames are given as JPEG bytes, plus a calibration on `calib_frame_id`.
fn write_log(
    path: &Path,
    encoding: WireEncoding,
    frames: &[Vec<u8>],
    calib_frame_id: Option<&str>,
) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = TypedWriter::new(file, encoding).unwrap();
    let image = writer
        .channel("/camera/front/compressed", MessageType::CompressedImage)
        .unwrap();
    let calib = writer
        .channel("/camera/front/camera_info", MessageType::Calibration)
        .unwrap();
    for (i, data) in frames.iter().enumerate() {
        let t = 1_000_000_000 + i as u64 * 100_000_000;
        if let Some(frame_id) = calib_frame_id {
            writer
                .calibration(
                    calib,
                    t,
                    frame_id,
                    &Intrinsics::centered(32, 24, 30.0, 30.0),
                )
                .unwrap();
        }
        writer
            .compressed_image(image, t, "cam_front", "jpeg", data)
            .unwrap();
    }
    writer.finish().unwrap();
}

#[test]
fn jpeg_that_fails_to_decode_is_reported_and_the_rest_come_out() {
    for encoding in [WireEncoding::Protobuf, WireEncoding::Cdr] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("badjpeg.mcap");
        let mut broken = jpeg(32, 24, 9);
        broken.truncate(40);
        let frames = vec![jpeg(32, 24, 1), broken, jpeg(32, 24, 3)];
        write_log(&path, encoding, &frames, Some("cam_front"));
        let reader = LogReader::open(&path).unwrap();
        let results: Vec<_> = reader.frames().unwrap().collect();
        assert_eq!(results.len(), 3);
        assert!(results[0].is_ok() && results[2].is_ok());
        let err = results[1].as_ref().unwrap_err().to_string();
        assert!(err.contains("badjpeg.mcap"), "{err}");
        assert!(err.contains("/camera/front/compressed"), "{err}");
        assert!(
            err.contains("message 1") && err.contains("cannot decode"),
            "{err}"
        );
    }
}

#[test]
fn mismatched_image_sizes_on_one_channel_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sizes.mcap");
    let frames = vec![jpeg(32, 24, 1), jpeg(40, 24, 2), jpeg(32, 24, 3)];
    write_log(&path, WireEncoding::Protobuf, &frames, Some("cam_front"));
    let reader = LogReader::open(&path).unwrap();
    let results: Vec<_> = reader.frames().unwrap().collect();
    assert_eq!(results.iter().filter(|r| r.is_ok()).count(), 2);
    let err = results[1].as_ref().unwrap_err().to_string();
    assert!(
        err.contains("sizes.mcap") && err.contains("/camera/front/compressed"),
        "{err}"
    );
    assert!(err.contains("40x24") && err.contains("32x24"), "{err}");
}

#[test]
fn calibration_matching_no_image_channel_is_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("calib.mcap");
    write_log(
        &path,
        WireEncoding::Cdr,
        &[jpeg(32, 24, 1)],
        Some("cam_rear"),
    );
    let reader = LogReader::open(&path).unwrap();
    let warnings = reader.info.warnings.join("\n");
    assert!(warnings.contains("calib.mcap"), "{warnings}");
    assert!(
        warnings.contains("/camera/front/camera_info")
            && warnings.contains("'cam_rear' matches no image channel"),
        "{warnings}"
    );
    assert!(
        warnings.contains("/camera/front/compressed: no calibration with frame_id 'cam_front'"),
        "{warnings}"
    );
    assert!(reader.info.cameras[0].intrinsics.is_none());
    assert_eq!(reader.frames().unwrap().filter(|f| f.is_ok()).count(), 1);
}

#[test]
fn log_without_camera_channels_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nocams.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut writer = TypedWriter::new(file, WireEncoding::Protobuf).unwrap();
    let calib = writer
        .channel("/camera/front/camera_info", MessageType::Calibration)
        .unwrap();
    writer
        .calibration(
            calib,
            5,
            "cam_front",
            &Intrinsics::centered(32, 24, 30.0, 30.0),
        )
        .unwrap();
    writer.finish().unwrap();
    let reader = LogReader::open(&path).unwrap();
    let err = reader.require_cameras().unwrap_err().to_string();
    assert!(
        err.contains("nocams.mcap") && err.contains("no camera channels"),
        "{err}"
    );
    assert!(
        err.contains("/camera/front/camera_info [foxglove.CameraCalibration]"),
        "{err}"
    );
}

#[test]
fn truncated_camera_log_yields_the_complete_frames_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.mcap");
    // Long enough to span several chunks, so part of the log survives the cut.
    let config = rig3r::synth::SynthConfig {
        duration_s: 4.0,
        lidar_hz: 0.0,
        ..Default::default()
    };
    let manifest = rig3r::synth::synthesize(&config, &path, |_, _| {}).unwrap();
    let total = manifest.frames.len();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let reader = LogReader::open(&cut).unwrap();
    let warning = reader
        .info
        .warnings
        .iter()
        .find(|w| w.contains("damaged or truncated"))
        .expect("warning");
    assert!(
        warning.contains("cut.mcap") && warning.contains("bytes were skipped"),
        "{warning}"
    );
    let read = reader.frames().unwrap().filter(|f| f.is_ok()).count();
    assert!(read > 0 && read < total, "read {read} of {total} frames");
    assert_eq!(
        read as u64,
        reader
            .info
            .cameras
            .iter()
            .map(|c| c.frame_count)
            .sum::<u64>()
    );
}

#[test]
fn cli_reports_errors_without_panicking() {
    let binary = env!("CARGO_BIN_EXE_rig3r");
    let output = std::process::Command::new(binary)
        .args(["inspect", "/nonexistent/drive.mcap"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("/nonexistent/drive.mcap") && !stderr.contains("panicked"),
        "{stderr}"
    );

    let dir = tempfile::tempdir().unwrap();
    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, b"not a log").unwrap();
    let output = std::process::Command::new(binary)
        .arg("inspect")
        .arg(&text)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("not a readable MCAP file") && !stderr.contains("panicked"),
        "{stderr}"
    );
}

#[test]
fn model_dir_with_a_bad_discovery_config_is_a_clear_error() {
    let binary = env!("CARGO_BIN_EXE_rig3r");
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    std::fs::create_dir(&model).unwrap();
    for file in ["config.json", "model.safetensors"] {
        std::fs::copy(shipped.join(file), model.join(file)).unwrap();
    }
    std::fs::write(model.join("discovery.json"), r#"{"threshold": -1}"#).unwrap();
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample-logs/5cam-15s.mcap");
    for command in ["process", "eval"] {
        let mut run = std::process::Command::new(binary);
        run.arg(command).arg(&sample).arg("--model").arg(&model);
        if command == "process" {
            run.arg("-o").arg(dir.path().join("out.mcap"));
        }
        let output = run.output().unwrap();
        assert!(!output.status.success(), "{command}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            stderr.contains("discovery.json")
                && stderr.contains("threshold must be a positive number")
                && !stderr.contains("panicked"),
            "{command}: {stderr}"
        );
    }
}

#[test]
fn a_missing_model_is_reported_before_the_log_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let missing_model = dir.path().join("no-such-model");
    // A model directory whose weights are not a safetensors file.
    let corrupt_model = dir.path().join("corrupt-model");
    std::fs::create_dir(&corrupt_model).unwrap();
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    std::fs::copy(
        shipped.join("config.json"),
        corrupt_model.join("config.json"),
    )
    .unwrap();
    std::fs::write(corrupt_model.join("model.safetensors"), b"not weights").unwrap();
    // Runs rig3r with `args` and `--model <model>`; it must fail, name the model and say `why`.
    let model_error = |model: &std::path::Path, why: &str, args: &[&std::ffi::OsStr]| {
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_rig3r"))
            .args(args)
            .arg("--model")
            .arg(model)
            .output()
            .unwrap();
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr).to_string();
        let name = model.file_name().unwrap().to_string_lossy();
        assert!(
            stderr.contains(why) && stderr.contains(name.as_ref()) && !stderr.contains("panicked"),
            "{stderr}"
        );
        stderr
    };
    // The log does not exist either: the model error comes first, so nothing was read.
    let out = dir.path().join("out.mcap");
    let process = [
        "process".as_ref(),
        "/nonexistent/drive.mcap".as_ref(),
        "-o".as_ref(),
        out.as_os_str(),
    ];
    for (model, why) in [(&missing_model, "no model at"), (&corrupt_model, "loading")] {
        let stderr = model_error(model, why, &process);
        assert!(!stderr.contains("drive.mcap"), "{stderr}");

        // eval loads the model before it synthesizes a missing held-out set.
        let held_out = dir.path().join("held-out");
        model_error(
            model,
            why,
            &["eval".as_ref(), "--held-out".as_ref(), held_out.as_os_str()],
        );
        assert!(
            !held_out.exists(),
            "the held-out set was synthesized before the model check"
        );
    }
}

#[test]
fn an_error_says_each_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"junk").unwrap();
    let cases: [(Vec<&std::ffi::OsStr>, &str); 3] = [
        (
            vec!["process".as_ref(), "/nonexistent/drive.mcap".as_ref()],
            "No such file",
        ),
        (
            vec!["process".as_ref(), junk.as_os_str()],
            "not a readable MCAP file",
        ),
        (
            vec![
                "synth".as_ref(),
                "--rig".as_ref(),
                "mono".as_ref(),
                "--duration".as_ref(),
                "0.2".as_ref(),
            ],
            "No such file",
        ),
    ];
    let inside = dir.path().join("out.mcap");
    for (args, cause) in cases {
        // synth's output directory does not exist.
        let out = if args[0] == "synth" {
            Path::new("/nonexistent/dir/out.mcap")
        } else {
            inside.as_path()
        };
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_rig3r"))
            .args(&args)
            .arg("-o")
            .arg(out)
            .output()
            .unwrap();
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.matches(cause).count(), 1, "{args:?}: {stderr}");
    }
}

#[test]
fn an_output_that_names_the_log_or_another_output_is_refused_before_the_run() {
    let binary = env!("CARGO_BIN_EXE_rig3r");
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("drive.mcap");
    write_log(
        &log,
        WireEncoding::Protobuf,
        &[jpeg(32, 24, 1), jpeg(32, 24, 2)],
        None,
    );
    let before = std::fs::read(&log).unwrap();
    let out = dir.path().join("out.mcap");
    let dotted_out = dir.path().join(".").join("out.mcap");
    // A report that cannot be written and an output that is a directory fail before the run too.
    let missing_dir = dir.path().join("no-such-dir").join("report.json");
    let refusing = ["refusing to overwrite"];
    let cases: [(&[&std::ffi::OsStr], &[&str]); 5] = [
        (
            &[out.as_os_str(), "--report".as_ref(), log.as_os_str()],
            &["--report", refusing[0]],
        ),
        (
            &[out.as_os_str(), "--report".as_ref(), dotted_out.as_os_str()],
            &["--report", refusing[0]],
        ),
        (
            &[out.as_os_str(), "--rrd".as_ref(), log.as_os_str()],
            &["--rrd", refusing[0]],
        ),
        (
            &[
                out.as_os_str(),
                "--report".as_ref(),
                missing_dir.as_os_str(),
            ],
            &["the report"],
        ),
        (&[dir.path().as_os_str()], &["is a directory"]),
    ];
    for (args, expected) in cases {
        let output = std::process::Command::new(binary)
            .args(["process", "--random-weights"])
            .arg(&log)
            .arg("-o")
            .args(args)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?}: {stderr}");
        assert!(
            expected.iter().all(|e| stderr.contains(e)) && !stderr.contains("panicked"),
            "{args:?}: {stderr}"
        );
        // Refused before the run: no window was processed, nothing was written.
        assert!(
            !stderr.contains("windows"),
            "{args:?}: the run started: {stderr}"
        );
        assert_eq!(
            std::fs::read(&log).unwrap(),
            before,
            "{args:?}: the log changed"
        );
        assert!(!out.exists(), "{args:?}: an output was written");
    }
}

#[test]
fn two_channels_of_one_camera_get_distinct_names_and_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("twins.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut writer = TypedWriter::new(file, WireEncoding::Protobuf).unwrap();
    let topics = [
        "/camera/front/image_raw/compressed",
        "/camera/front/compressed",
    ];
    let channels: Vec<u16> = topics
        .iter()
        .map(|t| writer.channel(t, MessageType::CompressedImage).unwrap())
        .collect();
    for i in 0..3u64 {
        for &channel in &channels {
            let t = 1_000_000_000 + i * 100_000_000;
            writer
                .compressed_image(channel, t, "cam_front", "jpeg", &jpeg(32, 24, i as u8))
                .unwrap();
        }
    }
    writer.finish().unwrap();
    let reader = LogReader::open(&path).unwrap();
    let names: Vec<&str> = reader
        .info
        .cameras
        .iter()
        .map(|c| c.name.as_str())
        .collect();
    assert_eq!(names, ["front", "front_2"]);
    assert!(
        reader
            .info
            .warnings
            .iter()
            .any(|w| w.contains("share the frame_id 'cam_front'")),
        "{:?}",
        reader.info.warnings
    );
    // And the log processes: the output topics of the two cameras do not collide.
    let out = dir.path().join("out.mcap");
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_rig3r"))
        .args(["process", "--random-weights"])
        .arg(&path)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn a_corrupt_record_length_is_damage_not_an_allocation() {
    let binary = env!("CARGO_BIN_EXE_rig3r");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("biglen.mcap");
    let frames: Vec<Vec<u8>> = (0..4).map(|i| jpeg(32, 24, i)).collect();
    write_log(&path, WireEncoding::Protobuf, &frames, Some("cam_front"));
    let mut bytes = std::fs::read(&path).unwrap();
    // Walk the records (opcode, u64 length, body) after the 8 magic bytes; give the last
    // record before the data end (opcode 0x0F) a length of 2^62.
    let mut at = 8;
    let mut last = None;
    while at + 9 <= bytes.len() && bytes[at] != 0x0F {
        let length = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        last = Some(at);
        at += 9 + length;
    }
    let last = last.expect("a record");
    bytes[last + 1..last + 9].copy_from_slice(&(1u64 << 62).to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let output = std::process::Command::new(binary)
        .arg("inspect")
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    let stdout = String::from_utf8_lossy(&output.stdout);
    // Killed by an abort (no exit code) or a panic (101) is the defect.
    assert!(
        matches!(output.status.code(), Some(0 | 1)),
        "{:?}: {stderr}",
        output.status
    );
    assert!(
        !stderr.contains("memory allocation") && !stderr.contains("panicked"),
        "{stderr}"
    );
    assert!(
        format!("{stdout}{stderr}").contains("exceeds limit"),
        "{stdout}{stderr}"
    );
}

#[test]
fn an_interrupted_process_leaves_no_partial_output() {
    let dir = tempfile::tempdir().unwrap();
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample-logs/5cam-15s.mcap");
    let out = dir.path().join("out.mcap");
    let report = dir.path().join("report.json");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rig3r"))
        .args(["process", "--random-weights"])
        .arg(&sample)
        .arg("-o")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let partials = || -> Vec<String> {
        std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .filter(|name| name.ends_with(".partial"))
            .collect()
    };
    // Wait until the output is being written (the input is copied first), then interrupt.
    let started = std::time::Instant::now();
    while partials().len() < 2 && started.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert_eq!(
        partials().len(),
        2,
        "the output and the report are being written"
    );
    // SAFETY: sends a signal to our own child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "{status:?}");
    assert!(partials().is_empty(), "{:?}", partials());
    assert!(!out.exists() && !report.exists());
}

#[test]
fn a_cdr_string_length_past_the_message_costs_one_frame() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ros2.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut writer = TypedWriter::new(file, WireEncoding::Cdr).unwrap();
    let channel = writer
        .channel("/camera/front/compressed", MessageType::CompressedImage)
        .unwrap();
    for i in 0..4u64 {
        let t = 1_000_000_000 + i * 100_000_000;
        let mut bytes = rig3r::log::ros2::encode(&rig3r::log::ros2::CompressedImage {
            header: rig3r::log::ros2::Header {
                stamp: rig3r::log::ros2::Time::from_ns(t),
                frame_id: "cam_front".into(),
            },
            format: "jpeg".into(),
            data: jpeg(32, 24, i as u8),
        });
        if i == 2 {
            // The frame_id's length prefix (after the encapsulation header and the
            // stamp) claims nearly 4 GiB: the cdr crate allocated and zero-filled that
            // (4.2 GB resident for `inspect`) before its error.
            assert_eq!(&bytes[12..16], &10u32.to_le_bytes());
            bytes[12..16].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
        }
        writer.write(channel, t, &bytes).unwrap();
    }
    writer.finish().unwrap();
    let reader = LogReader::open(&path).unwrap();
    assert_eq!(reader.info.cameras.len(), 1);
    let frames: Vec<_> = reader.frames().unwrap().collect();
    let good = frames.iter().filter(|f| f.is_ok()).count();
    assert_eq!(good, 3, "the other frames are read");
    let said = format!("{:?}", reader.info.warnings);
    assert!(said.contains("runs past the message"), "{said}");
}
