//! Small shared helpers.

pub mod atomic_file;
pub mod progress;
pub mod stats;
