//! Which predicted points go into the output point clouds.
//!
//! The model's confidence is `1 + exp(x)` on a scale that depends on the
//! model and how well it fits the data, so an absolute threshold that suits
//! one model keeps nothing of another's points. The default is therefore
//! relative, per frame, like VGGT's viewer: drop the least confident half
//! (and every point at the frame's floor confidence, see
//! [`ConfidenceFilter::DropLeastConfident`]).

use std::fmt;
use std::str::FromStr;

/// A per-frame rule for keeping points by confidence. Non-finite points and
/// NaN confidences are always dropped by the writers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConfidenceFilter {
    /// Keep points with confidence at least this.
    AtLeast(f32),
    /// Drop this percent (0 to 100) of each frame's least confident points;
    /// points tied with the cut-off confidence are kept, unless the cut-off
    /// is the frame's lowest confidence and some points lie above it: then
    /// every point at that floor is dropped. A model whose confidence logits
    /// sit far below 0 gives `1 + exp(x) = 1` exactly in f32 for many points,
    /// which says nothing about them except that they are the least confident.
    DropLeastConfident(f32),
}

impl Default for ConfidenceFilter {
    fn default() -> Self {
        ConfidenceFilter::DropLeastConfident(50.0)
    }
}

impl ConfidenceFilter {
    /// The confidence a point of this frame needs to be kept (`>=`).
    pub fn frame_threshold(&self, confidences: &[f32]) -> f32 {
        match *self {
            ConfidenceFilter::AtLeast(threshold) => threshold,
            ConfidenceFilter::DropLeastConfident(percent) => {
                let mut finite: Vec<f32> = confidences
                    .iter()
                    .copied()
                    .filter(|c| c.is_finite())
                    .collect();
                if finite.is_empty() {
                    return f32::INFINITY;
                }
                let drop = ((percent as f64 / 100.0) * finite.len() as f64).floor() as usize;
                if drop == 0 {
                    return f32::NEG_INFINITY;
                }
                if drop >= finite.len() {
                    return f32::INFINITY;
                }
                let (_, cut, _) = finite.select_nth_unstable_by(drop, f32::total_cmp);
                let cut = *cut;
                let floor = finite.iter().copied().fold(f32::INFINITY, f32::min);
                if cut > floor {
                    return cut;
                }
                // The cut falls on the floor: keep what lies above it, or the
                // whole frame when it all ties.
                finite
                    .iter()
                    .copied()
                    .filter(|c| *c > floor)
                    .reduce(f32::min)
                    .unwrap_or(floor)
            }
        }
    }
}

impl fmt::Display for ConfidenceFilter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConfidenceFilter::AtLeast(threshold) => write!(f, "{threshold}"),
            ConfidenceFilter::DropLeastConfident(percent) => write!(f, "{percent}%"),
        }
    }
}

impl FromStr for ConfidenceFilter {
    type Err = String;

    /// `50%` drops each frame's least confident half; `1.5` keeps points
    /// with confidence >= 1.5.
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let text = text.trim();
        if let Some(percent) = text.strip_suffix('%') {
            let percent: f32 = percent
                .trim()
                .parse()
                .map_err(|_| format!("{text:?}: expected a percent such as 50%"))?;
            if !(0.0..=100.0).contains(&percent) {
                return Err(format!("{text:?}: the percent must be in 0..100"));
            }
            return Ok(ConfidenceFilter::DropLeastConfident(percent));
        }
        let threshold: f32 = text.parse().map_err(|_| {
            format!("{text:?}: expected a confidence such as 1.5, or a percent such as 50%")
        })?;
        if !threshold.is_finite() {
            return Err(format!("{text:?}: the confidence must be finite"));
        }
        Ok(ConfidenceFilter::AtLeast(threshold))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kept(filter: ConfidenceFilter, confidences: &[f32]) -> usize {
        let threshold = filter.frame_threshold(confidences);
        confidences.iter().filter(|&&c| c >= threshold).count()
    }

    #[test]
    fn parses_numbers_and_percents() {
        assert_eq!("1.5".parse(), Ok(ConfidenceFilter::AtLeast(1.5)));
        assert_eq!(
            " 25% ".parse(),
            Ok(ConfidenceFilter::DropLeastConfident(25.0))
        );
        for bad in ["", "abc", "120%", "-1%", "x%", "inf", "NaN"] {
            assert!(bad.parse::<ConfidenceFilter>().is_err(), "{bad:?}");
        }
        for filter in [
            ConfidenceFilter::AtLeast(2.25),
            ConfidenceFilter::DropLeastConfident(50.0),
        ] {
            assert_eq!(filter.to_string().parse(), Ok(filter));
        }
    }

    #[test]
    fn percent_drops_that_share_of_each_frame() {
        // A model whose confidences all sit just above 1: an absolute 1.5 keeps
        // nothing, the relative default keeps the more confident half.
        let confidences: Vec<f32> = (0..100).map(|i| 1.0 + i as f32 * 1e-4).collect();
        assert_eq!(kept(ConfidenceFilter::AtLeast(1.5), &confidences), 0);
        assert_eq!(kept(ConfidenceFilter::default(), &confidences), 50);
        assert_eq!(
            kept(ConfidenceFilter::DropLeastConfident(10.0), &confidences),
            90
        );
        assert_eq!(
            kept(ConfidenceFilter::DropLeastConfident(0.0), &confidences),
            100
        );
        assert_eq!(
            kept(ConfidenceFilter::DropLeastConfident(100.0), &confidences),
            0
        );
        // The kept ones are the most confident.
        let threshold = ConfidenceFilter::default().frame_threshold(&confidences);
        assert_eq!(threshold, confidences[50]);
    }

    #[test]
    fn percent_drops_points_tied_at_the_frame_floor() {
        // 60 points saturated at exactly 1 and 40 just above: the 50% cut falls
        // on the floor, so the floor goes and the 40 stay.
        let mut confidences = vec![1.0f32; 60];
        confidences.extend((1..=40).map(|i| 1.0 + i as f32 * 1e-3));
        assert_eq!(kept(ConfidenceFilter::default(), &confidences), 40);
        assert_eq!(
            kept(ConfidenceFilter::DropLeastConfident(0.0), &confidences),
            100
        );
        // A frame that ties everywhere has nothing to rank by: all of it stays.
        assert_eq!(kept(ConfidenceFilter::default(), &[1.0f32; 10]), 10);
        // A cut above the floor keeps its ties as before.
        let mut above = vec![1.0f32; 2];
        above.extend([3.0f32; 8]);
        assert_eq!(kept(ConfidenceFilter::default(), &above), 8);
    }

    #[test]
    fn percent_ignores_non_finite_confidences_and_keeps_ties() {
        let mut confidences = vec![2.0f32; 10];
        confidences.extend([f32::NAN, f32::INFINITY, 1.0, 1.0]);
        // 12 finite values; dropping 50% cuts at the 7th smallest, a 2.0: all ties stay.
        let threshold = ConfidenceFilter::default().frame_threshold(&confidences);
        assert_eq!(threshold, 2.0);
        let finite_kept = confidences
            .iter()
            .filter(|c| c.is_finite() && **c >= threshold)
            .count();
        assert_eq!(finite_kept, 10);
        assert_eq!(
            ConfidenceFilter::default().frame_threshold(&[f32::NAN]),
            f32::INFINITY
        );
    }
}
