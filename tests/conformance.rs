//! Every MCAP conformance file is read without a panic and gives the message
//! count its .json lists; damaged copies give a clear error or a warning.

use std::path::{Path, PathBuf};

use rig3r::log::{LogError, LogReader};

fn conformance_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/mcap-conformance");
    let mut files = Vec::new();
    for dir in std::fs::read_dir(&root).unwrap() {
        let dir = dir.unwrap().path();
        if !dir.is_dir() {
            continue;
        }
        for file in std::fs::read_dir(&dir).unwrap() {
            let file = file.unwrap().path();
            if file.extension().is_some_and(|e| e == "mcap") {
                files.push(file);
            }
        }
    }
    files.sort();
    files
}

fn expected_messages(mcap: &Path) -> usize {
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(mcap.with_extension("json")).unwrap()).unwrap();
    json["records"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["type"] == "Message")
        .count()
}

fn is_lfs_pointer(path: &Path) -> bool {
    std::fs::read(path)
        .map(|b| b.starts_with(b"version https://git-lfs"))
        .unwrap_or(false)
}

/// The shared copies of the conformance files are Git LFS pointers (the content was never
/// fetched). Real files must give the listed message count; pointers must give a clear error
/// that says what they are, never a panic.
#[test]
fn conformance_files_are_read_or_rejected_clearly() {
    let files = conformance_files();
    assert!(
        files.len() > 100,
        "conformance files missing: {}",
        files.len()
    );
    let (mut real, mut pointers) = (0, 0);
    for file in files {
        if is_lfs_pointer(&file) {
            let err = LogReader::open(&file)
                .err()
                .unwrap_or_else(|| panic!("{} opened", file.display()));
            let text = err.to_string();
            assert!(
                text.contains("Git LFS pointer") && text.contains(&*file.to_string_lossy()),
                "{text}"
            );
            pointers += 1;
            continue;
        }
        let reader = LogReader::open(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        assert_eq!(
            reader.info.total_messages as usize,
            expected_messages(&file),
            "{}",
            file.display()
        );
        assert!(
            reader.info.warnings.is_empty(),
            "{}: {:?}",
            file.display(),
            reader.info.warnings
        );
        let err = reader.require_cameras().unwrap_err().to_string();
        assert!(
            err.contains("no camera channels") && err.contains(&*file.to_string_lossy()),
            "{err}"
        );
        real += 1;
    }
    eprintln!("conformance: {real} real files read, {pointers} LFS pointers rejected");
}

/// Our own matrix of valid layouts (chunked or not, each compression, with and without the
/// summary and indexes): every message comes back.
#[test]
fn every_writer_layout_gives_every_message() {
    let dir = tempfile::tempdir().unwrap();
    let compressions = [
        None,
        Some(mcap::Compression::Lz4),
        Some(mcap::Compression::Zstd),
    ];
    let mut layouts = 0;
    for chunked in [true, false] {
        for compression in compressions {
            for summary in [true, false] {
                if !chunked && compression.is_some() {
                    continue;
                }
                let path = dir.path().join("layout.mcap");
                let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
                let mut writer = mcap::WriteOptions::new()
                    .use_chunks(chunked)
                    .compression(compression)
                    .chunk_size(Some(200))
                    .emit_summary_records(summary)
                    .emit_summary_offsets(summary)
                    .emit_statistics(summary)
                    .emit_chunk_indexes(summary)
                    .emit_message_indexes(summary)
                    .create(file)
                    .unwrap();
                let schemaless = writer
                    .add_channel(0, "/raw", "json", &Default::default())
                    .unwrap();
                for i in 0..37u64 {
                    let header = mcap::records::MessageHeader {
                        channel_id: schemaless,
                        sequence: i as u32,
                        log_time: i,
                        publish_time: i,
                    };
                    writer
                        .write_to_known_channel(&header, format!("{{\"i\": {i}}}").as_bytes())
                        .unwrap();
                }
                writer.finish().unwrap();
                drop(writer);
                let info = LogReader::open(&path).unwrap().info;
                assert_eq!(
                    info.total_messages, 37,
                    "chunked {chunked} {compression:?} summary {summary}"
                );
                assert!(info.warnings.is_empty(), "{:?}", info.warnings);
                layouts += 1;
            }
        }
    }
    assert_eq!(layouts, 8);
}

#[test]
fn damaged_logs_never_panic_and_say_what_happened() {
    use rig3r::synth::{synthesize, RigPreset, SynthConfig};
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.mcap");
    let config = SynthConfig {
        rig: RigPreset::Stereo,
        duration_s: 1.0,
        lidar_hz: 0.0,
        ..SynthConfig::default()
    };
    synthesize(&config, &good, |_, _| {}).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let total = LogReader::open(&good).unwrap().info.total_messages;
    for cut in [
        0,
        5,
        8,
        30,
        bytes.len() / 3,
        bytes.len() / 2,
        bytes.len() - 30,
        bytes.len() - 1,
    ] {
        let damaged = dir.path().join("damaged.mcap");
        std::fs::write(&damaged, &bytes[..cut]).unwrap();
        match LogReader::open(&damaged) {
            Err(LogError::NotMcap { detail, .. }) => assert!(cut < 8, "cut {cut}: {detail}"),
            Err(other) => panic!("cut {cut}: unexpected error {other}"),
            Ok(reader) => {
                let info = &reader.info;
                assert!(info.total_messages <= total);
                let warning = info
                    .warnings
                    .iter()
                    .find(|w| w.contains("damaged or truncated"));
                let warning =
                    warning.unwrap_or_else(|| panic!("cut {cut}: no warning, {:?}", info.warnings));
                assert!(
                    warning.contains("damaged.mcap") && warning.contains("bytes were skipped"),
                    "{warning}"
                );
                // The frames that were read still decode.
                let frames = reader.frames().unwrap().filter(|f| f.is_ok()).count() as u64;
                assert_eq!(
                    frames,
                    info.cameras.iter().map(|c| c.frame_count).sum::<u64>()
                );
            }
        }
    }
}

#[test]
fn not_an_mcap_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notes.txt");
    std::fs::write(&path, b"this is not a drive log at all, just text").unwrap();
    let err = LogReader::open(&path).err().unwrap().to_string();
    assert!(
        err.contains("not a readable MCAP file") && err.contains("notes.txt"),
        "{err}"
    );
    let missing = LogReader::open(dir.path().join("missing.mcap"))
        .err()
        .unwrap()
        .to_string();
    assert!(missing.contains("missing.mcap"), "{missing}");
}
