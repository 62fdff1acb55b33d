//! Evaluation against ground truth: trajectories (ATE, RPE), meshes (accuracy, completeness)
//! and, later, depth (Eigen metrics). Pure computation on values in memory.

pub mod consistency;
pub mod depth;
pub mod mesh;
pub mod perturb;
pub mod trajectory;
