//! Evaluation against ground truth, following the paper's protocol (§4):
//! pose RRA / RTA / mAA over frame pairs, pointmap accuracy / completeness /
//! Chamfer distance, rig ID accuracy and rig mAA; and beyond the paper, the
//! accuracy of the whole stitched trajectory `process` writes.

pub mod metrics;
pub mod run;
pub mod trajectory;
pub mod truth;
