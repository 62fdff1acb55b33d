//! Geometry: pinhole cameras, the SO(3)/SE(3) Lie groups, rigid and similarity alignment,
//! pose-graph optimisation, and triangle meshes.
//!
//! Conventions, used everywhere in edam:
//! - Poses are rigid transforms named `b_from_a`: `world_from_camera * point_in_camera =
//!   point_in_world`. Composition reads right to left.
//! - The camera frame is optical: x right, y down, z forward (REP 103 `_optical`).
//! - Pixel centres are at integer coordinates: pixel `(u, v)` covers `[u - 0.5, u + 0.5)`.
//! - Tangent vectors of SE(3) are ordered `xi = [omega; upsilon]` (rotation first, as the
//!   original EDaM code does) and perturbations are applied on the **left**:
//!   `T' = exp(delta) * T`. See [`lie`] for the formulas.

pub mod camera;
pub mod lie;
pub mod mesh;
pub mod pose_graph;
pub mod umeyama;

pub use camera::{CameraError, PinholeCamera};
pub use lie::{Pose, Vector6};
pub use mesh::TriangleMesh;
pub use pose_graph::{PoseGraph, PoseGraphError, PoseGraphOptions, PoseGraphReport};
pub use umeyama::{AlignmentError, Sim3, umeyama};
