//! Geometry stage: raymaps, closed-form camera recovery from raymaps
//! (paper appendix "Estimating Camera Parameters from Raymaps"), Sim(3) /
//! SE(3) point-set alignment and rotation averaging. Everything is f64 and
//! uses the conventions of DESIGN.md (OpenCV camera frame, pixel centres at
//! u + 0.5, poses named `a_from_b`).
//!
//! Degenerate input (too few points, collinear points, zero weights,
//! non-finite values) gives a [`GeometryError`], never a panic.
//!
//! Only 3x3 SVDs and 2x2 least squares occur here, so nalgebra does them;
//! `faer` (DESIGN.md's choice for dense decompositions) would add build time
//! for no gain until a large dense problem appears.

pub mod align;
pub mod raymap;
pub mod rotation;
#[cfg(test)]
pub(crate) mod testing;

pub use align::{umeyama_se3, umeyama_sim3, Sim3};
pub use raymap::{
    recover_camera, recover_centre, recover_intrinsics, recover_rotation, Raymap, RecoveredCamera,
};
pub use rotation::chordal_mean;

/// Why a geometric estimate could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// Two inputs that must have the same length do not.
    #[error("{what}: expected {expected} values, got {got}")]
    LengthMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// Fewer usable (finite, positively weighted) elements than the estimate needs.
    #[error("{what}: needs at least {needed} usable elements, got {got}")]
    TooFew {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    /// The weights sum to zero (or are all invalid).
    #[error("{what}: total weight is zero")]
    ZeroWeight { what: &'static str },
    /// The input does not determine the estimate (collinear points, parallel rays, ...).
    #[error("{what}: degenerate input ({why})")]
    Degenerate {
        what: &'static str,
        why: &'static str,
    },
    /// An SVD did not converge (only on pathological input).
    #[error("{what}: SVD did not converge")]
    SvdFailed { what: &'static str },
}
