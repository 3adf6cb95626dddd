//! Dense optical flow computed from the camera images, for users whose stack publishes no flow
//! (camera only): OpenCV's DIS ([`dis`]) and the per-stream state that pairs each image with
//! its predecessor ([`stage`]); and [`bag`], which adds the flow to a recorded bag.
//!
//! Convention (as on [`defnet_msgs::topics::FLOW`]): the flow of frame t maps frame t-1's pixels to
//! frame t, lies on frame t-1's grid, is in pixels of the image it is stored with, and is
//! stamped like frame t.

pub mod bag;
pub mod dis;
pub mod stage;

pub use dis::{DisFlow, DisOptions, FlowError, FlowField, Grey, Prepared, Preset};
pub use stage::{FlowStage, Restart, StageOutcome};

use serde::{Deserialize, Serialize};

/// Where the node and the trainer take optical flow from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum FlowSource {
    /// A flow topic (`topics.flow`), or the bag's `/camera/flow` (`exact` on the command
    /// line too: the renderer's exact flow in synthetic bags).
    #[cfg_attr(feature = "clap", value(alias = "exact"))]
    Topic,
    /// Computed here from consecutive images with DIS ([`DisOptions`]).
    Builtin,
}

/// End-point error of `est` against `truth` (both row-major du,dv pairs of one size), in
/// pixels: the mean over pixels where `mask` (if given) is true. `None` if no pixel counts.
pub fn end_point_error(est: &[f32], truth: &[f32], mask: Option<&[bool]>) -> Option<f64> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (i, (e, t)) in est.chunks_exact(2).zip(truth.chunks_exact(2)).enumerate() {
        if mask.is_some_and(|m| !m.get(i).copied().unwrap_or(false)) {
            continue;
        }
        let (dx, dy) = ((e[0] - t[0]) as f64, (e[1] - t[1]) as f64);
        if dx.is_finite() && dy.is_finite() {
            sum += (dx * dx + dy * dy).sqrt();
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn end_point_error_is_the_mean_vector_distance() {
        let truth = [0.0, 0.0, 3.0, 4.0];
        let est = [3.0, 4.0, 3.0, 4.0];
        assert_eq!(end_point_error(&est, &truth, None), Some(2.5));
        assert_eq!(
            end_point_error(&est, &truth, Some(&[true, false])),
            Some(5.0)
        );
        assert_eq!(end_point_error(&est, &truth, Some(&[false, false])), None);
    }
}
