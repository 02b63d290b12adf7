//! Evaluation against ground truth, following the paper's protocol (§4):
//! pose RRA / RTA / mAA over frame pairs, pointmap accuracy / completeness /
//! Chamfer distance, rig ID accuracy and rig mAA.

pub mod metrics;
pub mod run;
pub mod truth;
