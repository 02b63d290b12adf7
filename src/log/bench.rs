//! `rig3r bench demux`: demux + decode throughput beside bare JPEG decoding
//! of the same images, measured in one run so the ratio is meaningful.
//! The variants run interleaved, best of `repeat`, so machine load hits all
//! of them alike.

use std::fmt;
use std::path::Path;
use std::time::Instant;

use rayon::prelude::*;

use super::messages::{self, ChannelKind, ImagePayload};
use super::{pixels, LogError, LogReader};

#[derive(Debug, Clone)]
pub struct DemuxBench {
    pub path: String,
    pub file_bytes: u64,
    pub images: u64,
    pub compressed_bytes: u64,
    pub repeat: usize,
    /// Best of `repeat` runs, seconds.
    pub scan_s: f64,
    pub frames_s: f64,
    pub bare_decode_s: f64,
    /// Stream + decompress + unwrap image messages, no pixel decoding (one thread).
    pub read_only_s: f64,
    /// Peak resident memory after a first full demux, before the bare decode holds every JPEG.
    pub demux_peak_rss_mb: Option<f64>,
    pub threads: usize,
}

impl DemuxBench {
    pub fn demux_s(&self) -> f64 {
        self.scan_s + self.frames_s
    }
}

/// Peak resident set size of this process in MB (Linux), from /proc/self/status.
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn time<T>(f: impl FnOnce() -> T) -> (f64, T) {
    let started = Instant::now();
    let value = f();
    (started.elapsed().as_secs_f64(), value)
}

fn image_payloads(path: &Path) -> Result<Vec<ImagePayload>, LogError> {
    let (stream, _) = super::open_stream(path)?;
    let mut payloads = Vec::new();
    for message in stream.flatten() {
        let schema = message
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("");
        if let (kind @ (ChannelKind::CompressedImage | ChannelKind::RawImage), Some(wire)) =
            messages::classify(&message.channel.message_encoding, schema)
        {
            if let Ok(payload) = messages::decode_image(kind, wire, &message.data) {
                payloads.push(payload);
            }
        }
    }
    Ok(payloads)
}

fn demux_frames(reader: &LogReader) -> Result<u64, LogError> {
    let mut count = 0;
    for frame in reader.frames()?.flatten() {
        std::hint::black_box(frame.image.as_raw().first());
        count += 1;
    }
    Ok(count)
}

pub fn bench_demux(path: &Path, repeat: usize) -> Result<DemuxBench, LogError> {
    let reader = LogReader::open(path)?;
    reader.require_cameras()?;
    let images = demux_frames(&reader)?;
    let demux_peak_rss_mb = peak_rss_mb();

    let payloads = image_payloads(path)?;
    let compressed_bytes = payloads.iter().map(|p| p.data.len() as u64).sum();
    let (mut scan_s, mut frames_s, mut bare_decode_s, mut read_only_s) =
        (f64::INFINITY, f64::INFINITY, f64::INFINITY, f64::INFINITY);
    for _ in 0..repeat {
        let (s, decoded) = time(|| {
            payloads
                .par_iter()
                .filter(|p| pixels::decode_rgb(p).is_ok())
                .count()
        });
        bare_decode_s = bare_decode_s.min(s);
        std::hint::black_box(decoded);
        let (s, unwrapped) = time(|| image_payloads(path));
        read_only_s = read_only_s.min(s);
        std::hint::black_box(unwrapped?.len());
        let (s, opened) = time(|| LogReader::open(path));
        scan_s = scan_s.min(s);
        let (s, count) = time(|| demux_frames(&opened?));
        frames_s = frames_s.min(s);
        std::hint::black_box(count?);
    }
    Ok(DemuxBench {
        path: path.display().to_string(),
        file_bytes: reader.info.file_bytes,
        images,
        compressed_bytes,
        repeat,
        scan_s,
        frames_s,
        bare_decode_s,
        read_only_s,
        demux_peak_rss_mb,
        threads: rayon::current_num_threads(),
    })
}

impl fmt::Display for DemuxBench {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let row = |f: &mut fmt::Formatter<'_>, name: &str, s: f64| {
            writeln!(
                f,
                "  {name:<30} {:>8.4} s {:>9.0} images/s {:>8.1} MB/s (file) {:>8.1} MB/s (JPEG)",
                s,
                self.images as f64 / s,
                self.file_bytes as f64 / 1e6 / s,
                self.compressed_bytes as f64 / 1e6 / s
            )
        };
        writeln!(
            f,
            "demux benchmark: {} ({:.1} MB, {} images, {:.1} MB of JPEG), best of {} interleaved runs, {} threads",
            self.path,
            self.file_bytes as f64 / 1e6,
            self.images,
            self.compressed_bytes as f64 / 1e6,
            self.repeat,
            self.threads
        )?;
        row(f, "bare JPEG decode (in memory)", self.bare_decode_s)?;
        row(f, "MCAP read + unwrap, no pixels", self.read_only_s)?;
        row(f, "demux frames pass", self.frames_s)?;
        row(f, "demux scan + frames pass", self.demux_s())?;
        writeln!(
            f,
            "  ratios to bare decode: MCAP layer alone {:.3}, frames pass {:.3}, scan + frames {:.3} (target: MCAP layer < 10% over bare decode)",
            self.read_only_s / self.bare_decode_s,
            self.frames_s / self.bare_decode_s,
            self.demux_s() / self.bare_decode_s
        )?;
        match self.demux_peak_rss_mb {
            Some(mb) => writeln!(f, "  peak RSS after a full demux: {mb:.1} MB (compare across log lengths: it must stay flat)"),
            None => writeln!(f, "  peak RSS: unavailable on this OS"),
        }
    }
}
