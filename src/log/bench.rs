//! `rig3r bench demux`: demux + decode throughput beside bare JPEG decoding
//! of the same images, measured in one run so the ratio is meaningful.

use std::fmt;
use std::path::Path;
use std::time::Instant;

use rayon::prelude::*;

use super::messages::{self, ChannelKind};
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
    /// Peak resident memory after the demux runs (before the bare decode holds every JPEG).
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

pub fn bench_demux(path: &Path, repeat: usize) -> Result<DemuxBench, LogError> {
    let mut scan_s = f64::INFINITY;
    let mut frames_s = f64::INFINITY;
    let mut images = 0u64;
    let mut reader = None;
    for _ in 0..repeat {
        let started = Instant::now();
        let opened = LogReader::open(path)?;
        scan_s = scan_s.min(started.elapsed().as_secs_f64());
        opened.require_cameras()?;
        let started = Instant::now();
        let mut count = 0u64;
        for frame in opened.frames()? {
            if let Ok(frame) = frame {
                // Touch the pixels so nothing is optimized away.
                count += frame
                    .image
                    .as_raw()
                    .first()
                    .map(|&b| b as u64 & 0)
                    .unwrap_or(0)
                    + 1;
            }
        }
        frames_s = frames_s.min(started.elapsed().as_secs_f64());
        images = count;
        reader = Some(opened);
    }
    let demux_peak_rss_mb = peak_rss_mb();
    let Some(reader) = reader else {
        return Err(LogError::NotMcap {
            path: path.into(),
            detail: "no benchmark run".into(),
        });
    };

    // The same compressed images, held in memory, decoded by the same thread pool.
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
    let compressed_bytes = payloads.iter().map(|p| p.data.len() as u64).sum();
    let mut bare_decode_s = f64::INFINITY;
    for _ in 0..repeat {
        let started = Instant::now();
        let decoded: usize = payloads
            .par_iter()
            .map(|p| pixels::decode_rgb(p).map(|_| 1).unwrap_or(0))
            .sum();
        bare_decode_s = bare_decode_s.min(started.elapsed().as_secs_f64());
        images = images.max(decoded as u64);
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
        demux_peak_rss_mb,
        threads: rayon::current_num_threads(),
    })
}

impl fmt::Display for DemuxBench {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let row = |f: &mut fmt::Formatter<'_>, name: &str, s: f64| {
            writeln!(
                f,
                "  {name:<28} {:>8.3} s {:>9.1} images/s {:>8.1} MB/s (file) {:>8.1} MB/s (JPEG)",
                s,
                self.images as f64 / s,
                self.file_bytes as f64 / 1e6 / s,
                self.compressed_bytes as f64 / 1e6 / s
            )
        };
        writeln!(
            f,
            "demux benchmark: {} ({:.1} MB, {} images, {:.1} MB of JPEG), best of {}, {} threads",
            self.path,
            self.file_bytes as f64 / 1e6,
            self.images,
            self.compressed_bytes as f64 / 1e6,
            self.repeat,
            self.threads
        )?;
        row(f, "bare JPEG decode", self.bare_decode_s)?;
        row(f, "demux frames pass", self.frames_s)?;
        row(f, "demux scan + frames", self.demux_s())?;
        writeln!(f, "  MCAP layer overhead over bare decode: frames pass {:+.1}%, scan + frames {:+.1}% (target < 10%)", (self.frames_s / self.bare_decode_s - 1.0) * 100.0, (self.demux_s() / self.bare_decode_s - 1.0) * 100.0)?;
        match self.demux_peak_rss_mb {
            Some(mb) => writeln!(f, "  peak RSS during demux: {mb:.1} MB (compare across log lengths: it must stay flat)"),
            None => writeln!(f, "  peak RSS during demux: unavailable on this OS"),
        }
    }
}
