//! Rig stage (DESIGN.md): synchronize cameras into timesteps, cut
//! overlapping `RigWindow`s of T timesteps × C cameras, attach per-frame
//! metadata (camera id, time, rig raymap) and letterbox images to the model
//! size. Everything streams: frames in, windows out, memory bounded by the
//! frames in flight.
//!
//! ```text
//! LogReader::frames() ─► Synchronizer ─► Timestep ─► Windower ─► RigWindow
//! ```

pub mod letterbox;
pub mod metadata;
pub mod sync;
pub mod window;

pub use letterbox::{Letterbox, LetterboxedImage};
pub use metadata::{default_metadata, ref_from_cam, MetadataField, MetadataSelection, RigGeometry};
pub use sync::{median_period_ns, synchronize_all, SyncConfig, SyncReport, Synchronizer, Timestep};
pub use window::{
    RigWindow, WindowConfig, WindowFrame, WindowPlan, Windower, DEFAULT_FRAME_BUDGET,
};

use crate::log::{CameraStream, Frame};

#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("metadata selection {given:?}: {why}")]
    MetadataSelection { given: String, why: String },
    #[error("rig metadata requested, but {problem}; select cam,time or none instead")]
    RigMetadataUnavailable { problem: String },
    #[error("window shape: {why}")]
    Window { why: String },
    #[error("{what}")]
    ImageSize { what: String },
    #[error("the log has no cameras")]
    NoCameras,
    #[error("reference camera {reference} is not one of the {cameras} cameras")]
    BadReference { reference: usize, cameras: usize },
}

/// The rig's reference camera: the front camera when one is recognisable
/// by name or frame id ("front_center", "ring_front_center", or "front"
/// without "left"/"right"), else the first camera.
pub fn reference_camera(cameras: &[CameraStream]) -> usize {
    let labels = |c: &CameraStream| [c.name.to_ascii_lowercase(), c.frame_id.to_ascii_lowercase()];
    let centre = cameras.iter().position(|c| {
        labels(c)
            .iter()
            .any(|l| l.contains("front_center") || l.contains("front_centre"))
    });
    let plain_front = || {
        cameras.iter().position(|c| {
            labels(c)
                .iter()
                .any(|l| l.contains("front") && !l.contains("left") && !l.contains("right"))
        })
    };
    centre.or_else(plain_front).unwrap_or(0)
}

/// Frames in, windows out: a `Synchronizer` feeding a `Windower`.
pub struct RigStream {
    pub synchronizer: Synchronizer,
    pub windower: Windower,
}

impl RigStream {
    pub fn new(synchronizer: Synchronizer, windower: Windower) -> RigStream {
        RigStream {
            synchronizer,
            windower,
        }
    }

    /// Add one frame; returns the windows it completed.
    pub fn push(&mut self, frame: Frame) -> Vec<RigWindow> {
        let mut windows = Vec::new();
        for timestep in self.synchronizer.push(frame) {
            windows.extend(self.windower.push(timestep));
        }
        windows
    }

    /// End of the frames: the remaining timesteps and windows.
    pub fn finish(&mut self) -> Vec<RigWindow> {
        let mut windows = Vec::new();
        for timestep in self.synchronizer.finish() {
            windows.extend(self.windower.push(timestep));
        }
        windows.extend(self.windower.finish());
        windows
    }
}

#[cfg(test)]
mod tests {
    use super::sync::tests::{camera, frame};
    use super::*;

    #[test]
    fn reference_is_the_front_camera_when_named() {
        let named = |names: &[&str]| -> Vec<CameraStream> {
            names.iter().map(|n| camera(n, vec![])).collect()
        };
        assert_eq!(reference_camera(&named(&["left", "front", "right"])), 1);
        assert_eq!(
            reference_camera(&named(&["front_left", "front_right", "rear", "front_wide"])),
            3
        );
        assert_eq!(
            reference_camera(&named(&[
                "ring_front_left",
                "ring_front_center",
                "ring_front_right"
            ])),
            1
        );
        assert_eq!(reference_camera(&named(&["cam_a", "cam_b"])), 0);
        assert_eq!(reference_camera(&named(&["front_left", "front_right"])), 0);
        assert_eq!(reference_camera(&[]), 0);
        // The frame id counts too.
        let mut cameras = named(&["cam0", "cam1"]);
        cameras[1].frame_id = "camera_front_optical".into();
        assert_eq!(reference_camera(&cameras), 1);
    }

    #[test]
    fn stream_turns_frames_into_windows() {
        const MS: u64 = 1_000_000;
        let times: Vec<u64> = (0..8).map(|i| i * 100 * MS).collect();
        let cameras = vec![
            camera("front", times.clone()),
            camera("rear", times.clone()),
        ];
        let synchronizer = Synchronizer::new(&cameras, 0, SyncConfig::default());
        let config = WindowConfig {
            timesteps: Some(3),
            stride: Some(2),
            frame_budget: 6,
        };
        let windower =
            Windower::new(&cameras, 0, &config, 8, 8, MetadataSelection::NONE).expect("windower");
        let mut stream = RigStream::new(synchronizer, windower);
        let mut windows = Vec::new();
        for &t in &times {
            windows.extend(stream.push(frame(1, t + 3 * MS)));
            windows.extend(stream.push(frame(0, t)));
        }
        let streamed_before_end = windows.len();
        windows.extend(stream.finish());
        assert!(streamed_before_end >= 2);
        let spans: Vec<Vec<usize>> = windows.iter().map(|w| w.timesteps.clone()).collect();
        assert_eq!(
            spans,
            vec![vec![0, 1, 2], vec![2, 3, 4], vec![4, 5, 6], vec![5, 6, 7]]
        );
        assert!(windows
            .iter()
            .all(|w| w.frames.len() == 6 && w.frames[0].camera == 0));
    }

    #[test]
    fn sample_log_streams_into_complete_windows() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("sample-logs/5cam-15s.mcap");
        let reader = crate::log::LogReader::open(&path).expect("sample log opens");
        let cameras = &reader.info.cameras;
        assert_eq!(cameras.len(), 5);
        let reference = reference_camera(cameras);
        assert_eq!(cameras[reference].name, "front");
        let (selection, reason) = default_metadata(cameras, reference);
        assert_eq!(selection, MetadataSelection::ALL, "{reason}");

        let synchronizer = Synchronizer::new(cameras, reference, SyncConfig::default());
        let windower = Windower::new(
            cameras,
            reference,
            &WindowConfig::default(),
            64,
            64,
            selection,
        )
        .expect("windower");
        assert_eq!((windower.plan().timesteps, windower.plan().stride), (4, 2));
        let mut stream = RigStream::new(synchronizer, windower);
        let mut windows = Vec::new();
        let mut most_in_flight = 0;
        for frame in reader.frames().expect("frames") {
            windows.extend(stream.push(frame.expect("readable frame")));
            most_in_flight = most_in_flight.max(stream.synchronizer.frames_in_flight());
        }
        windows.extend(stream.finish());
        let report = stream.synchronizer.report();
        assert_eq!(report.timesteps, 150);
        assert_eq!(
            report.complete_timesteps,
            150,
            "{:?}",
            report.summary(cameras)
        );
        assert_eq!(report.dropped_frames(), 0);
        // Within a timestep every frame is within one tolerance of the reference.
        assert!(report.max_skew_ns <= 2 * report.tolerance_ns);
        assert_eq!(Some(report.max_skew_ns), reader.info.max_camera_skew_ns());
        // Streaming: only a few timesteps' frames are held at once.
        assert!(most_in_flight <= 5 * 5, "{most_in_flight}");

        assert_eq!(windows.len(), 74);
        assert_eq!(windows.last().and_then(|w| w.timesteps.last()), Some(&149));
        for window in &windows {
            assert_eq!(window.frames.len(), 20);
            assert_eq!(window.frames[0].camera, reference);
        }
        // Rig raymap centres of one window's first timestep: mean distance 1
        // from the reference, and the scale turns them back into metres.
        let rig = stream.windower.rig();
        let first = &windows[0];
        let centres: Vec<f64> = first.frames[..5]
            .iter()
            .filter(|f| f.camera != reference)
            .map(|f| {
                let raymap = f.metadata.rig_raymap.as_ref().expect("rig raymap");
                let c = &raymap[3..6];
                ((c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) as f64).sqrt()
            })
            .collect();
        let mean = centres.iter().sum::<f64>() / centres.len() as f64;
        assert!((mean - 1.0).abs() < 1e-5, "{mean}");
        for frame in &first.frames[..5] {
            let metric = frame.ref_from_cam_rig.expect("extrinsics");
            let normalized = rig.ref_from_cam_normalized[frame.camera].expect("pose");
            let restored = normalized.translation.vector * stream.windower.rig_scale_m_per_unit();
            assert!((restored - metric.translation.vector).norm() < 1e-9);
        }
    }
}
