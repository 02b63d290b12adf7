//! rig3r: Rig3R multi-camera reconstruction for MCAP drive logs.
//!
//! The data flow and conventions are fixed in DESIGN.md; each module below is
//! one stage with plain data types between stages.

pub mod camera;
pub mod discovery;
pub mod eval;
pub mod geometry;
pub mod log;
pub mod model;
pub mod out;
pub mod pipeline;
pub mod rig;
pub mod stitch;
pub mod synth;
pub mod train;
pub mod util;
