//! A model's ego gain: how far its fused rig trajectory is stretched.
//!
//! The small models shrink the rig's motion between timesteps against the
//! rest of their geometry (a regression towards zero where the motion is
//! uncertain). `examples/raymap_scale` measures the shrink on samples of the
//! training distribution, and the model directory's `ego_gain.json` records
//! the factors that divide it out:
//! - `calibrated`: windows placed from the rig calibration
//!   (`rigid::fuse_rig_timesteps`), whose metres come from the rig raymap's
//!   baselines: rig-raymap centres over the distances between frames of
//!   different timesteps, both against their targets;
//! - `calibrated_by_cameras`: the same per number of cameras in the window,
//!   where measured (the shrink differs by rig: 1.86 with 5 cameras, 3.32
//!   with 7 for `models/default`); other counts take `calibrated`;
//! - `estimated`: windows placed from a rig estimated by channel
//!   (`estimated_rig`), whose mounting comes from the pose raymap: the
//!   distances between frames of one timestep over those of different
//!   timesteps.
//!
//! Without the file both are 1 (the model's trajectory as it is).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// The file in a model directory.
pub const EGO_GAIN_FILE: &str = "ego_gain.json";

/// Gains beyond this are refused as a mistake, not a measurement.
const MAX_GAIN: f64 = 10.0;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoGain {
    #[serde(default = "unit")]
    pub calibrated: f64,
    /// `calibrated` per number of cameras in a window (JSON keys "3", "5", ...).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub calibrated_by_cameras: BTreeMap<usize, f64>,
    #[serde(default = "unit")]
    pub estimated: f64,
    /// How the gains were measured (free text, for the record).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measured: Option<String>,
}

fn unit() -> f64 {
    1.0
}

impl Default for EgoGain {
    fn default() -> Self {
        EgoGain {
            calibrated: 1.0,
            calibrated_by_cameras: BTreeMap::new(),
            estimated: 1.0,
            measured: None,
        }
    }
}

impl EgoGain {
    /// The directory's `ego_gain.json`, validated; 1 and 1 without it.
    pub fn for_model_dir(dir: &Path) -> Result<Self, String> {
        let path = dir.join(EGO_GAIN_FILE);
        if !path.exists() {
            return Ok(Self::default());
        }
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let gain: EgoGain =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        gain.validate()
            .map_err(|reason| format!("{}: {reason}", path.display()))?;
        Ok(gain)
    }

    /// The calibrated gain of a window with this many cameras.
    pub fn calibrated_for(&self, cameras: usize) -> f64 {
        self.calibrated_by_cameras
            .get(&cameras)
            .copied()
            .unwrap_or(self.calibrated)
    }

    /// Each gain is finite and in (0, 10].
    pub fn validate(&self) -> Result<(), String> {
        let by_cameras = self
            .calibrated_by_cameras
            .iter()
            .map(|(cameras, gain)| (format!("calibrated_by_cameras {cameras}"), *gain));
        for (name, gain) in [
            ("calibrated".to_string(), self.calibrated),
            ("estimated".to_string(), self.estimated),
        ]
        .into_iter()
        .chain(by_cameras)
        {
            if !(gain.is_finite() && gain > 0.0 && gain <= MAX_GAIN) {
                return Err(format!("{name} gain {gain} is not in (0, {MAX_GAIN}]"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_without_the_file_keeps_its_trajectory_and_a_bad_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(
            EgoGain::for_model_dir(dir.path()).unwrap(),
            EgoGain::default()
        );
        let path = dir.path().join(EGO_GAIN_FILE);
        std::fs::write(&path, r#"{"calibrated": 1.8}"#).unwrap();
        let gain = EgoGain::for_model_dir(dir.path()).unwrap();
        assert_eq!((gain.calibrated, gain.estimated), (1.8, 1.0));
        assert_eq!(gain.calibrated_for(5), 1.8);
        std::fs::write(
            &path,
            r#"{"calibrated": 1.8, "calibrated_by_cameras": {"5": 1.5, "7": 3.0}}"#,
        )
        .unwrap();
        let gain = EgoGain::for_model_dir(dir.path()).unwrap();
        assert_eq!(
            (
                gain.calibrated_for(5),
                gain.calibrated_for(7),
                gain.calibrated_for(3)
            ),
            (1.5, 3.0, 1.8)
        );
        for bad in [
            r#"{"calibrated_by_cameras": {"5": 0}}"#,
            r#"{"calibrated_by_cameras": {"five": 2}}"#,
            r#"{"calibrated": 0}"#,
            r#"{"estimated": 50}"#,
            r#"{"gain": 2}"#,
            "[1",
        ] {
            std::fs::write(&path, bad).unwrap();
            let err = EgoGain::for_model_dir(dir.path()).unwrap_err();
            assert!(err.contains(EGO_GAIN_FILE), "{bad}: {err}");
        }
    }
}
