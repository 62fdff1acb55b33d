//! Pose-graph optimisation over SE(3): keyframe poses corrected by relative-pose measurements.
//!
//! **Model.** Nodes hold `world_from_camera` poses `T_i`. An edge from node `a` to node `b`
//! holds a measurement `Z = b_from_a` (the pose of camera `a` in the frame of camera `b`, named
//! `to_from_from_measured` in [`PoseGraph::add_edge`]), an information matrix `Omega` (the
//! inverse covariance of the residual, ordered `[omega; upsilon]` like every edam tangent) and
//! an optional Huber threshold. Its residual is
//!
//! ```text
//! r = log(Z^-1 * T_b^-1 * T_a)        (zero when the poses agree with the measurement)
//! chi2 = r^T Omega r
//! ```
//!
//! The optimiser minimises `sum_e rho_e(chi2_e)` with `rho(s^2) = s^2` for a plain edge and the
//! Huber loss `rho(s^2) = s^2` for `s <= k`, `2 k s - k^2` beyond, for an edge with threshold
//! `k` (in Mahalanobis units: `s = sqrt(chi2)`). For an edge with Gaussian noise of covariance
//! `Omega^-1`, `chi2` is chi-square distributed with 6 degrees of freedom (mean 6; its 95 %
//! quantile is 12.6, so `k = 3.5` down-weights roughly the worst 5 % of inliers).
//!
//! **Jacobians.** With left perturbations `T' = exp(delta) * T` (see [`super::lie`]) and
//! `A = Z^-1 * T_b^-1`, the residual is `r(delta_a, delta_b) = log(exp(Ad_A delta_a) *
//! exp(-Ad_A delta_b) * exp(r))`, so, exactly at `delta = 0`,
//!
//! ```text
//! dr/d(delta_a) = J_l(r)^-1 * Ad_A,      dr/d(delta_b) = -dr/d(delta_a).
//! ```
//!
//! **Solver.** Levenberg-Marquardt with Marquardt's diagonal scaling and Nielsen's damping
//! update; robust edges enter by iteratively reweighted least squares (the Huber weight
//! `min(1, k / s)` at the current estimate). The normal equations are kept as 6x6 blocks per
//! node and per connected node pair and are solved by a block-sparse Cholesky factorisation,
//! with a minimum-degree elimination order computed once per call to
//! [`PoseGraph::optimise`] (keyframe chains with edges to a few recent keyframes and the
//! occasional loop closure fill in little under it).
//!
//! **Cost.** A graph of 300 keyframes, each joined to the 3 before it, plus 10 loop closures
//! (904 edges, all Huber) converges from a few-centimetre perturbation in 13 iterations, about
//! 18 ms in a release build on a shared 2-core machine (about 60 ms in the dev profile); per
//! iteration roughly half is linearisation and half the block factorisation (the test
//! `three_hundred_nodes_nine_hundred_edges` prints the figure).
//!
//! **Gauge.** A pose graph only determines poses up to a common rigid motion, so each
//! connected component of the graph needs a fixed node. A component without one has its
//! lowest-id node held fixed for the optimisation (the stored flag is unchanged); these nodes
//! are listed in [`PoseGraphReport::gauge_nodes`]. Nodes without edges are left untouched.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use nalgebra::Matrix6;
use thiserror::Error;

use super::lie::{pose_is_finite, se3_adjoint, se3_exp, se3_left_jacobian_inverse, se3_log};
use super::{Pose, Vector6};

/// The identifier of a node of a [`PoseGraph`]. Identifiers increase with insertion order and
/// are never reused, so they stay valid (or become unknown) as old nodes are removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(u64);

impl NodeId {
    /// The number behind the identifier (the insertion index of the node).
    pub fn raw(self) -> u64 {
        self.0
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// The identifier of an edge of a [`PoseGraph`]; increasing, never reused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct EdgeId(u64);

impl EdgeId {
    /// The number behind the identifier (the insertion index of the edge).
    pub fn raw(self) -> u64 {
        self.0
    }
}

impl fmt::Display for EdgeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "edge {}", self.0)
    }
}

/// Errors from [`PoseGraph`].
#[derive(Debug, Clone, Error, PartialEq)]
pub enum PoseGraphError {
    /// A node id that is not (or no longer) in the graph.
    #[error("unknown {node}")]
    UnknownNode {
        /// The id asked for.
        node: NodeId,
    },
    /// An edge id that is not (or no longer) in the graph.
    #[error("unknown {edge}")]
    UnknownEdge {
        /// The id asked for.
        edge: EdgeId,
    },
    /// A node pose with a NaN or infinite component.
    #[error("pose of {} is not finite", .node.map_or_else(|| "a new node".to_string(), |n| n.to_string()))]
    NonFinitePose {
        /// The node whose pose was being set; `None` for a node being added.
        node: Option<NodeId>,
    },
    /// An edge from a node to itself.
    #[error("edge from {node} to itself")]
    SelfEdge {
        /// The node.
        node: NodeId,
    },
    /// A measurement with a NaN or infinite component.
    #[error("measurement of the edge {from} -> {to} is not finite")]
    NonFiniteMeasurement {
        /// The edge's `from` node.
        from: NodeId,
        /// The edge's `to` node.
        to: NodeId,
    },
    /// An information matrix with a NaN or infinite entry.
    #[error("information of the edge {from} -> {to} is not finite")]
    NonFiniteInformation {
        /// The edge's `from` node.
        from: NodeId,
        /// The edge's `to` node.
        to: NodeId,
    },
    /// An information matrix that is not symmetric (beyond a relative 1e-9).
    #[error(
        "information of the edge {from} -> {to} is not symmetric (max |I - I^T| = {asymmetry:e})"
    )]
    InformationNotSymmetric {
        /// The edge's `from` node.
        from: NodeId,
        /// The edge's `to` node.
        to: NodeId,
        /// The largest entry of `|I - I^T|`.
        asymmetry: f64,
    },
    /// An information matrix with a negative eigenvalue (beyond a relative 1e-9).
    #[error(
        "information of the edge {from} -> {to} is not positive semi-definite (eigenvalue {min_eigenvalue:e})"
    )]
    InformationNotPositiveSemiDefinite {
        /// The edge's `from` node.
        from: NodeId,
        /// The edge's `to` node.
        to: NodeId,
        /// The smallest eigenvalue.
        min_eigenvalue: f64,
    },
    /// A Huber threshold that is not a positive finite number.
    #[error("Huber threshold {threshold} of the edge {from} -> {to} is not positive and finite")]
    InvalidHuberThreshold {
        /// The edge's `from` node.
        from: NodeId,
        /// The edge's `to` node.
        to: NodeId,
        /// The threshold given.
        threshold: f64,
    },
    /// An option of [`PoseGraphOptions`] out of its range.
    #[error("pose-graph option {name} = {value} is out of range (must be finite and >= 0)")]
    InvalidOption {
        /// The field name.
        name: &'static str,
        /// The value given.
        value: f64,
    },
}

/// Settings of [`PoseGraph::optimise`].
#[derive(Debug, Clone, PartialEq)]
pub struct PoseGraphOptions {
    /// The most Levenberg-Marquardt iterations (accepted and rejected steps both count).
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction of it.
    pub cost_tolerance: f64,
    /// Stop when the largest component of a computed step (radians or metres) is below this.
    pub step_tolerance: f64,
    /// Stop when the largest component of the gradient is below this fraction of its value
    /// at the start.
    pub gradient_tolerance: f64,
    /// The first damping factor, relative to the diagonal of the normal equations (Marquardt
    /// scaling); small values start close to Gauss-Newton.
    pub initial_damping: f64,
}

impl Default for PoseGraphOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            cost_tolerance: 1e-12,
            step_tolerance: 1e-12,
            gradient_tolerance: 1e-12,
            initial_damping: 1e-4,
        }
    }
}

/// Why [`PoseGraph::optimise`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// No node to move: every edge joins (held) fixed nodes, or there are no edges.
    NothingToOptimise,
    /// The cost is zero or the gradient fell below [`PoseGraphOptions::gradient_tolerance`].
    GradientTolerance,
    /// The relative cost decrease fell below [`PoseGraphOptions::cost_tolerance`].
    CostTolerance,
    /// The step fell below [`PoseGraphOptions::step_tolerance`].
    StepTolerance,
    /// [`PoseGraphOptions::max_iterations`] ran out first (not converged).
    MaxIterations,
    /// The damping grew without bound: no step lowered the cost (not converged; the poses
    /// are the best found).
    NoProgress,
}

impl Termination {
    /// Whether the termination counts as convergence.
    pub fn is_converged(self) -> bool {
        matches!(
            self,
            Self::NothingToOptimise
                | Self::GradientTolerance
                | Self::CostTolerance
                | Self::StepTolerance
        )
    }
}

/// One edge at the end of [`PoseGraph::optimise`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeReport {
    /// The edge.
    pub id: EdgeId,
    /// `r^T Omega r` at the final poses (without the robust loss).
    pub chi2: f64,
    /// The robust weight at the final poses: 1 for a plain edge or an inlier, `k / sqrt(chi2)`
    /// for a Huber edge beyond its threshold `k`.
    pub weight: f64,
}

/// The outcome of [`PoseGraph::optimise`].
#[derive(Debug, Clone, PartialEq)]
pub struct PoseGraphReport {
    /// Levenberg-Marquardt iterations run (accepted and rejected steps).
    pub iterations: usize,
    /// How many of them were accepted.
    pub accepted_steps: usize,
    /// The cost `sum_e rho_e(chi2_e)` at the start.
    pub initial_cost: f64,
    /// The cost at the end.
    pub final_cost: f64,
    /// Whether a convergence criterion was met ([`Termination::is_converged`]).
    pub converged: bool,
    /// Why it stopped.
    pub termination: Termination,
    /// Nodes held fixed to remove the gauge freedom of components without a fixed node.
    pub gauge_nodes: Vec<NodeId>,
    /// Every edge at the final poses, in id order.
    pub edges: Vec<EdgeReport>,
}

#[derive(Debug, Clone)]
struct Node {
    world_from_camera: Pose,
    fixed: bool,
}

#[derive(Debug, Clone)]
struct Edge {
    from: NodeId,
    to: NodeId,
    /// `from_from_to`, the inverse of the measurement.
    measured_inv: Pose,
    information: Matrix6<f64>,
    huber: Option<f64>,
}

/// A graph of `world_from_camera` poses joined by relative-pose measurements, optimised by
/// [`PoseGraph::optimise`]. See the [module documentation](self) for the model.
///
/// ```
/// use edam::geometry::{Pose, Vector6, lie::se3_exp};
/// use edam::geometry::pose_graph::{PoseGraph, PoseGraphOptions};
/// use nalgebra::Matrix6;
///
/// let mut graph = PoseGraph::new();
/// let a = graph.add_node(Pose::identity(), true)?;
/// // A poor initial guess for b: 5 cm off along x.
/// let b = graph.add_node(se3_exp(&Vector6::new(0.0, 0.0, 0.0, 0.05, 0.0, 0.0)), false)?;
/// // Measured: camera a sits 1 cm along -x of camera b (b_from_a).
/// let b_from_a = se3_exp(&Vector6::new(0.0, 0.0, 0.0, -0.01, 0.0, 0.0));
/// graph.add_edge(a, b, b_from_a, Matrix6::identity() * 1e4, None)?;
/// let report = graph.optimise(&PoseGraphOptions::default())?;
/// assert!(report.converged);
/// let b_in_world = graph.pose(b)?.translation.vector;
/// assert!((b_in_world.x - 0.01).abs() < 1e-9);
/// # Ok::<(), edam::geometry::pose_graph::PoseGraphError>(())
/// ```
#[derive(Debug, Clone, Default)]
pub struct PoseGraph {
    nodes: BTreeMap<NodeId, Node>,
    edges: BTreeMap<EdgeId, Edge>,
    next_node: u64,
    next_edge: u64,
}

impl PoseGraph {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a node at `world_from_camera`; a `fixed` node is never moved by the optimiser.
    pub fn add_node(
        &mut self,
        world_from_camera: Pose,
        fixed: bool,
    ) -> Result<NodeId, PoseGraphError> {
        if !pose_is_finite(&world_from_camera) {
            return Err(PoseGraphError::NonFinitePose { node: None });
        }
        let id = NodeId(self.next_node);
        self.next_node += 1;
        self.nodes.insert(
            id,
            Node {
                world_from_camera,
                fixed,
            },
        );
        Ok(id)
    }

    /// Adds the measurement `to_from_from_measured` (the pose of camera `from` in the frame of
    /// camera `to`) with its `information` (inverse covariance of the residual, 6x6 in the
    /// `[omega; upsilon]` order, symmetric positive semi-definite) and an optional Huber
    /// threshold `robust` in Mahalanobis units (`sqrt(chi2)`). The information is
    /// symmetrised.
    pub fn add_edge(
        &mut self,
        from: NodeId,
        to: NodeId,
        to_from_from_measured: Pose,
        information: Matrix6<f64>,
        robust: Option<f64>,
    ) -> Result<EdgeId, PoseGraphError> {
        for node in [from, to] {
            if !self.nodes.contains_key(&node) {
                return Err(PoseGraphError::UnknownNode { node });
            }
        }
        if from == to {
            return Err(PoseGraphError::SelfEdge { node: from });
        }
        if !pose_is_finite(&to_from_from_measured) {
            return Err(PoseGraphError::NonFiniteMeasurement { from, to });
        }
        let information = checked_information(&information, from, to)?;
        if let Some(threshold) = robust
            && !(threshold.is_finite() && threshold > 0.0)
        {
            return Err(PoseGraphError::InvalidHuberThreshold {
                from,
                to,
                threshold,
            });
        }
        let id = EdgeId(self.next_edge);
        self.next_edge += 1;
        self.edges.insert(
            id,
            Edge {
                from,
                to,
                measured_inv: to_from_from_measured.inverse(),
                information,
                huber: robust,
            },
        );
        Ok(id)
    }

    /// Removes an edge.
    pub fn remove_edge(&mut self, edge: EdgeId) -> Result<(), PoseGraphError> {
        self.edges
            .remove(&edge)
            .map(|_| ())
            .ok_or(PoseGraphError::UnknownEdge { edge })
    }

    /// Removes every node with an id below `first_kept`, and every edge touching one, for a
    /// sliding window; returns how many nodes went. The removed edges are dropped, not
    /// marginalised: their information is lost. Fix the oldest kept node (or rely on the
    /// gauge rule of the [module documentation](self), which holds it) to anchor the window.
    pub fn remove_nodes_before(&mut self, first_kept: NodeId) -> usize {
        let kept = self.nodes.split_off(&first_kept);
        let removed = std::mem::replace(&mut self.nodes, kept).len();
        self.edges
            .retain(|_, e| e.from >= first_kept && e.to >= first_kept);
        removed
    }

    /// Removes one node and every edge touching it; returns how many edges went. When the
    /// node was the only link between its nearest older and nearest newer neighbour (by id),
    /// a bridge edge joins those two, so that removing a node from the middle of a chain
    /// does not split the graph: its measurement is their relative pose now, its information
    /// half of the weaker of the two removed edges' (two measurements in series), without
    /// a robust loss. The removed edges are dropped, not marginalised.
    pub fn remove_node(&mut self, node: NodeId) -> Result<usize, PoseGraphError> {
        self.node(node)?;
        let incident: Vec<EdgeId> = self
            .edges
            .iter()
            .filter(|(_, e)| e.from == node || e.to == node)
            .map(|(&id, _)| id)
            .collect();
        let other = |e: &Edge| if e.from == node { e.to } else { e.from };
        let older = incident
            .iter()
            .filter_map(|id| self.edges.get(id))
            .filter(|e| other(e) < node)
            .max_by_key(|e| other(e));
        let newer = incident
            .iter()
            .filter_map(|id| self.edges.get(id))
            .filter(|e| other(e) > node)
            .min_by_key(|e| other(e));
        let bridge = match (older, newer) {
            (Some(a), Some(b)) => {
                let (a_node, b_node) = (other(a), other(b));
                let linked = self.edges.values().any(|e| {
                    (e.from == a_node && e.to == b_node) || (e.from == b_node && e.to == a_node)
                });
                // The weaker edge: the smaller information trace.
                let weaker = if a.information.trace() <= b.information.trace() {
                    a.information
                } else {
                    b.information
                };
                (!linked).then_some((a_node, b_node, weaker * 0.5))
            }
            _ => None,
        };
        for id in &incident {
            self.edges.remove(id);
        }
        self.nodes.remove(&node);
        if let Some((a_node, b_node, information)) = bridge {
            let measured = self.pose(b_node)?.inverse() * self.pose(a_node)?;
            self.add_edge(a_node, b_node, measured, information, None)?;
        }
        Ok(incident.len())
    }

    /// The `world_from_camera` pose of a node.
    pub fn pose(&self, node: NodeId) -> Result<Pose, PoseGraphError> {
        self.node(node).map(|n| n.world_from_camera)
    }

    /// Replaces the pose of a node (for example with a new tracking estimate).
    pub fn set_pose(
        &mut self,
        node: NodeId,
        world_from_camera: Pose,
    ) -> Result<(), PoseGraphError> {
        if !pose_is_finite(&world_from_camera) {
            return Err(PoseGraphError::NonFinitePose { node: Some(node) });
        }
        self.node_mut(node)?.world_from_camera = world_from_camera;
        Ok(())
    }

    /// Whether a node is fixed.
    pub fn is_fixed(&self, node: NodeId) -> Result<bool, PoseGraphError> {
        self.node(node).map(|n| n.fixed)
    }

    /// Fixes a node (the optimiser leaves it where it is) or frees it.
    pub fn set_fixed(&mut self, node: NodeId, fixed: bool) -> Result<(), PoseGraphError> {
        self.node_mut(node)?.fixed = fixed;
        Ok(())
    }

    /// Whether the graph holds `node`.
    pub fn contains_node(&self, node: NodeId) -> bool {
        self.nodes.contains_key(&node)
    }

    /// Every node and its pose, in id order.
    pub fn poses(&self) -> impl Iterator<Item = (NodeId, Pose)> + '_ {
        self.nodes.iter().map(|(&id, n)| (id, n.world_from_camera))
    }

    /// The number of nodes.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// The number of edges.
    pub fn edge_count(&self) -> usize {
        self.edges.len()
    }

    /// Moves the free nodes to minimise the total (robust) cost of the edges; see the
    /// [module documentation](self). The poses are updated to the best estimate found even
    /// when the report says it did not converge; on an error nothing changes.
    pub fn optimise(
        &mut self,
        options: &PoseGraphOptions,
    ) -> Result<PoseGraphReport, PoseGraphError> {
        check_options(options)?;
        let mut problem = Problem::new(self);
        let outcome = problem.run(options);
        let mut edges = Vec::with_capacity(problem.edges.len());
        let mut final_cost = 0.0;
        for e in &problem.edges {
            let (r, _) = edge_residual(
                &problem.poses[e.from],
                &problem.poses[e.to],
                &e.measured_inv,
            );
            let chi2 = r.dot(&(e.information * r));
            let (cost, weight) = robust_cost(chi2, e.huber);
            final_cost += cost;
            edges.push(EdgeReport {
                id: e.id,
                chi2,
                weight,
            });
        }
        for &local in &problem.var_local {
            if let Some(node) = self.nodes.get_mut(&problem.ids[local]) {
                node.world_from_camera = problem.poses[local];
            }
        }
        Ok(PoseGraphReport {
            iterations: outcome.iterations,
            accepted_steps: outcome.accepted_steps,
            initial_cost: outcome.initial_cost,
            final_cost,
            converged: outcome.termination.is_converged(),
            termination: outcome.termination,
            gauge_nodes: problem.gauge_nodes,
            edges,
        })
    }

    fn node(&self, node: NodeId) -> Result<&Node, PoseGraphError> {
        self.nodes
            .get(&node)
            .ok_or(PoseGraphError::UnknownNode { node })
    }

    fn node_mut(&mut self, node: NodeId) -> Result<&mut Node, PoseGraphError> {
        self.nodes
            .get_mut(&node)
            .ok_or(PoseGraphError::UnknownNode { node })
    }
}

/// Relative tolerance of the symmetry and semi-definiteness checks on information matrices.
const INFORMATION_TOLERANCE: f64 = 1e-9;
/// Marquardt's diagonal scaling is clamped to this range (as Ceres does) so that directions
/// the edges barely constrain still get damped.
const MIN_SCALING: f64 = 1e-6;
const MAX_SCALING: f64 = 1e32;
/// Beyond this damping factor no step is worth trying.
const MAX_DAMPING: f64 = 1e32;
/// A rejected step raises the damping to at least this (so a start at zero damping recovers).
const MIN_RAISED_DAMPING: f64 = 1e-9;

fn checked_information(
    information: &Matrix6<f64>,
    from: NodeId,
    to: NodeId,
) -> Result<Matrix6<f64>, PoseGraphError> {
    if !information.iter().all(|v| v.is_finite()) {
        return Err(PoseGraphError::NonFiniteInformation { from, to });
    }
    let scale = information.amax();
    let asymmetry = (information - information.transpose()).amax();
    if asymmetry > INFORMATION_TOLERANCE * scale {
        return Err(PoseGraphError::InformationNotSymmetric {
            from,
            to,
            asymmetry,
        });
    }
    let symmetric = (information + information.transpose()) * 0.5;
    let min_eigenvalue = symmetric.symmetric_eigenvalues().min();
    if min_eigenvalue < -INFORMATION_TOLERANCE * scale {
        return Err(PoseGraphError::InformationNotPositiveSemiDefinite {
            from,
            to,
            min_eigenvalue,
        });
    }
    Ok(symmetric)
}

fn check_options(options: &PoseGraphOptions) -> Result<(), PoseGraphError> {
    for (name, value) in [
        ("cost_tolerance", options.cost_tolerance),
        ("step_tolerance", options.step_tolerance),
        ("gradient_tolerance", options.gradient_tolerance),
        ("initial_damping", options.initial_damping),
    ] {
        if !(value.is_finite() && value >= 0.0) {
            return Err(PoseGraphError::InvalidOption { name, value });
        }
    }
    Ok(())
}

/// The residual `r = log(Z^-1 * T_to^-1 * T_from)` and its Jacobian with respect to a left
/// perturbation of `T_from`; the Jacobian with respect to `T_to` is its negative.
fn edge_residual(
    world_from_from: &Pose,
    world_from_to: &Pose,
    measured_inv: &Pose,
) -> (Vector6, Matrix6<f64>) {
    let a = measured_inv * world_from_to.inverse();
    let r = se3_log(&(a * world_from_from));
    let jacobian = se3_left_jacobian_inverse(&r) * se3_adjoint(&a);
    (r, jacobian)
}

/// The residual alone.
fn edge_residual_only(
    world_from_from: &Pose,
    world_from_to: &Pose,
    measured_inv: &Pose,
) -> Vector6 {
    se3_log(&(measured_inv * world_from_to.inverse() * world_from_from))
}

/// `(rho(chi2), rho'(chi2))`: the robust cost and the IRLS weight.
fn robust_cost(chi2: f64, huber: Option<f64>) -> (f64, f64) {
    match huber {
        Some(k) if chi2 > k * k => {
            let s = chi2.sqrt();
            (2.0 * k * s - k * k, k / s)
        }
        _ => (chi2, 1.0),
    }
}

/// An edge of the working problem, with local node indices.
#[derive(Debug, Clone)]
struct WorkEdge {
    id: EdgeId,
    from: usize,
    to: usize,
    measured_inv: Pose,
    information: Matrix6<f64>,
    huber: Option<f64>,
    /// The slot of the off-diagonal block when both ends are variables.
    pair: Option<usize>,
}

/// The normal equations `H delta = -g` in blocks: one diagonal block per variable, one
/// off-diagonal block per connected variable pair `(i, j)`, `i < j`, holding `H_ij`.
#[derive(Debug, Clone)]
struct NormalEquations {
    diagonal: Vec<Matrix6<f64>>,
    off_diagonal: Vec<Matrix6<f64>>,
    pairs: Vec<(usize, usize)>,
    gradient: Vec<Vector6>,
}

impl NormalEquations {
    fn new(variables: usize, pairs: Vec<(usize, usize)>) -> Self {
        Self {
            diagonal: vec![Matrix6::zeros(); variables],
            off_diagonal: vec![Matrix6::zeros(); pairs.len()],
            pairs,
            gradient: vec![Vector6::zeros(); variables],
        }
    }

    fn clear(&mut self) {
        self.diagonal.fill(Matrix6::zeros());
        self.off_diagonal.fill(Matrix6::zeros());
        self.gradient.fill(Vector6::zeros());
    }

    fn gradient_max(&self) -> f64 {
        self.gradient.iter().map(|g| g.amax()).fold(0.0, f64::max)
    }
}

/// The optimisation problem: the nodes that edges touch, in id order, and which of them move.
#[derive(Debug, Clone)]
struct Problem {
    ids: Vec<NodeId>,
    poses: Vec<Pose>,
    /// Local node index -> variable index, `None` for fixed and held nodes.
    var_of: Vec<Option<usize>>,
    /// Variable index -> local node index.
    var_local: Vec<usize>,
    edges: Vec<WorkEdge>,
    gauge_nodes: Vec<NodeId>,
    normal: NormalEquations,
}

impl Problem {
    fn new(graph: &PoseGraph) -> Self {
        let mut local_of = BTreeMap::new();
        for e in graph.edges.values() {
            local_of.insert(e.from, 0usize);
            local_of.insert(e.to, 0usize);
        }
        let mut ids = Vec::with_capacity(local_of.len());
        let mut poses = Vec::with_capacity(local_of.len());
        let mut fixed = Vec::with_capacity(local_of.len());
        for (index, (id, local)) in local_of.iter_mut().enumerate() {
            *local = index;
            ids.push(*id);
            // Edges only name nodes of the graph (add_edge checks, remove_nodes_before prunes).
            let node = graph.nodes.get(id);
            poses.push(node.map_or(Pose::identity(), |n| n.world_from_camera));
            fixed.push(node.is_none_or(|n| n.fixed));
        }
        let local = |id: &NodeId| local_of.get(id).copied().unwrap_or(0);

        // Gauge: a component without a fixed node holds its lowest node.
        let mut components = UnionFind::new(ids.len());
        for e in graph.edges.values() {
            components.union(local(&e.from), local(&e.to));
        }
        let mut anchored = vec![false; ids.len()];
        for i in 0..ids.len() {
            if fixed[i] {
                let root = components.find(i);
                anchored[root] = true;
            }
        }
        let mut gauge_nodes = Vec::new();
        for i in 0..ids.len() {
            let root = components.find(i);
            if !anchored[root] {
                anchored[root] = true;
                fixed[i] = true;
                gauge_nodes.push(ids[i]);
            }
        }

        let mut var_of = vec![None; ids.len()];
        let mut var_local = Vec::new();
        for i in 0..ids.len() {
            if !fixed[i] {
                var_of[i] = Some(var_local.len());
                var_local.push(i);
            }
        }

        let mut pair_slot = BTreeMap::new();
        let mut edges = Vec::with_capacity(graph.edges.len());
        for (&id, e) in &graph.edges {
            let (from, to) = (local(&e.from), local(&e.to));
            let pair = match (var_of[from], var_of[to]) {
                (Some(a), Some(b)) => {
                    let key = (a.min(b), a.max(b));
                    let next = pair_slot.len();
                    Some(*pair_slot.entry(key).or_insert(next))
                }
                _ => None,
            };
            edges.push(WorkEdge {
                id,
                from,
                to,
                measured_inv: e.measured_inv,
                information: e.information,
                huber: e.huber,
                pair,
            });
        }
        let mut pairs = vec![(0, 0); pair_slot.len()];
        for (&key, &slot) in &pair_slot {
            pairs[slot] = key;
        }
        let normal = NormalEquations::new(var_local.len(), pairs);
        Self {
            ids,
            poses,
            var_of,
            var_local,
            edges,
            gauge_nodes,
            normal,
        }
    }

    /// The total robust cost at `poses`.
    fn cost(&self, poses: &[Pose]) -> f64 {
        self.edges
            .iter()
            .map(|e| {
                let r = edge_residual_only(&poses[e.from], &poses[e.to], &e.measured_inv);
                robust_cost(r.dot(&(e.information * r)), e.huber).0
            })
            .sum()
    }

    /// Builds the (IRLS-weighted) normal equations at the current poses; returns the cost.
    fn linearise(&mut self) -> f64 {
        self.normal.clear();
        let mut total = 0.0;
        for e in &self.edges {
            let (r, j) = edge_residual(&self.poses[e.from], &self.poses[e.to], &e.measured_inv);
            let omega_r = e.information * r;
            let (cost, weight) = robust_cost(r.dot(&omega_r), e.huber);
            total += cost;
            let (vf, vt) = (self.var_of[e.from], self.var_of[e.to]);
            if vf.is_none() && vt.is_none() {
                continue;
            }
            let jt = j.transpose() * weight;
            let block = jt * e.information * j;
            let b = jt * omega_r;
            if let Some(v) = vf {
                self.normal.diagonal[v] += block;
                self.normal.gradient[v] += b;
            }
            if let Some(v) = vt {
                self.normal.diagonal[v] += block;
                self.normal.gradient[v] -= b;
            }
            // H_ft = J_f^T W J_t = -block, symmetric, so the slot's orientation does not matter.
            if let Some(slot) = e.pair {
                self.normal.off_diagonal[slot] -= block;
            }
        }
        total
    }

    /// Levenberg-Marquardt from the current poses.
    fn run(&mut self, options: &PoseGraphOptions) -> Outcome {
        let mut cost = self.linearise();
        let mut outcome = Outcome {
            termination: Termination::MaxIterations,
            iterations: 0,
            accepted_steps: 0,
            initial_cost: cost,
        };
        if self.var_local.is_empty() {
            outcome.termination = Termination::NothingToOptimise;
            return outcome;
        }
        let mut solver = BlockCholesky::new(self.var_local.len(), &self.normal.pairs);
        let gradient_0 = self.normal.gradient_max();
        let mut damping = options.initial_damping;
        let mut nu = 2.0;
        let mut trial = self.poses.clone();
        // Raises the damping after a failed step; false once it is beyond any use.
        fn damp_harder(damping: &mut f64, nu: &mut f64) -> bool {
            *damping = (*damping * *nu).max(MIN_RAISED_DAMPING);
            *nu *= 2.0;
            *damping <= MAX_DAMPING
        }
        while outcome.iterations < options.max_iterations {
            let gradient = self.normal.gradient_max();
            if cost == 0.0 || gradient <= options.gradient_tolerance * gradient_0 {
                outcome.termination = Termination::GradientTolerance;
                return outcome;
            }
            outcome.iterations += 1;
            let scaling: Vec<Vector6> = self
                .normal
                .diagonal
                .iter()
                .map(|d| d.diagonal().map(|v| v.clamp(MIN_SCALING, MAX_SCALING)))
                .collect();
            let Some(step) = solver.solve(&self.normal, &scaling, damping) else {
                // Not positive definite at this damping (rounding): damp harder.
                if !damp_harder(&mut damping, &mut nu) {
                    outcome.termination = Termination::NoProgress;
                    return outcome;
                }
                continue;
            };
            let step_max = step.iter().map(|s| s.amax()).fold(0.0, f64::max);
            if step_max <= options.step_tolerance {
                outcome.termination = Termination::StepTolerance;
                return outcome;
            }
            trial.copy_from_slice(&self.poses);
            let mut predicted = 0.0;
            for (v, s) in step.iter().enumerate() {
                let local = self.var_local[v];
                let mut pose = se3_exp(s) * self.poses[local];
                pose.rotation.renormalize();
                trial[local] = pose;
                // The model's decrease -(2 g.d + d.H.d) equals -g.d + lambda d.D.d because
                // (H + lambda D) d = -g.
                predicted +=
                    -self.normal.gradient[v].dot(s) + damping * s.component_mul(&scaling[v]).dot(s);
            }
            let trial_cost = self.cost(&trial);
            let ratio = (cost - trial_cost) / predicted;
            if trial_cost.is_finite() && trial_cost < cost && ratio > 0.0 {
                std::mem::swap(&mut self.poses, &mut trial);
                outcome.accepted_steps += 1;
                let previous = cost;
                cost = self.linearise();
                damping *= (1.0 - (2.0 * ratio - 1.0).powi(3)).max(1.0 / 3.0);
                nu = 2.0;
                if previous - cost <= options.cost_tolerance * previous {
                    outcome.termination = Termination::CostTolerance;
                    return outcome;
                }
            } else if !damp_harder(&mut damping, &mut nu) {
                outcome.termination = Termination::NoProgress;
                return outcome;
            }
        }
        outcome
    }
}

/// How a run of [`Problem::run`] ended.
#[derive(Debug, Clone, Copy)]
struct Outcome {
    termination: Termination,
    iterations: usize,
    accepted_steps: usize,
    initial_cost: f64,
}

/// Disjoint sets over `0..n` (path halving, union by lower index so roots are deterministic).
struct UnionFind {
    parent: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        Self {
            parent: (0..n).collect(),
        }
    }

    fn find(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }

    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        let (lo, hi) = (ra.min(rb), ra.max(rb));
        self.parent[hi] = lo;
    }
}

/// A block-sparse Cholesky factorisation `P (H + lambda D) P^T = L L^T` with 6x6 blocks.
///
/// The symbolic part (elimination order and the block structure of `L`) is computed once from
/// the variable pairs; each [`BlockCholesky::solve`] refactors numerically.
#[derive(Debug, Clone)]
struct BlockCholesky {
    /// Variable -> position in the elimination order.
    position: Vec<usize>,
    /// For each column (position) of `L`, the rows (positions, ascending) of its
    /// below-diagonal blocks.
    rows: Vec<Vec<usize>>,
    /// Offset of each column's blocks in `blocks`.
    column_start: Vec<usize>,
    /// For each variable pair slot, the index in `blocks` of its lower-triangle block and
    /// whether that block is `H_ij^T` (the pair's first variable comes later in the order).
    pair_target: Vec<(usize, bool)>,
    /// The inverses of the diagonal blocks of `L`.
    diagonal_inv: Vec<Matrix6<f64>>,
    /// Below-diagonal blocks of `L`, column by column.
    blocks: Vec<Matrix6<f64>>,
}

impl BlockCholesky {
    fn new(n: usize, pairs: &[(usize, usize)]) -> Self {
        // Minimum-degree elimination on the block graph: each eliminated variable's remaining
        // neighbours form the structure of its column of L, and become a clique.
        let mut adjacency = vec![BTreeSet::new(); n];
        for &(i, j) in pairs {
            adjacency[i].insert(j);
            adjacency[j].insert(i);
        }
        let mut eliminated = vec![false; n];
        let mut order = Vec::with_capacity(n);
        let mut neighbours_at_elimination = Vec::with_capacity(n);
        for _ in 0..n {
            let mut best = usize::MAX;
            let mut best_degree = usize::MAX;
            for v in 0..n {
                if !eliminated[v] && adjacency[v].len() < best_degree {
                    best = v;
                    best_degree = adjacency[v].len();
                }
            }
            let neighbours: Vec<usize> = std::mem::take(&mut adjacency[best]).into_iter().collect();
            for &a in &neighbours {
                adjacency[a].remove(&best);
                for &b in &neighbours {
                    if a != b {
                        adjacency[a].insert(b);
                    }
                }
            }
            eliminated[best] = true;
            order.push(best);
            neighbours_at_elimination.push(neighbours);
        }
        let mut position = vec![0; n];
        for (p, &v) in order.iter().enumerate() {
            position[v] = p;
        }
        let rows: Vec<Vec<usize>> = neighbours_at_elimination
            .into_iter()
            .map(|ns| {
                let mut r: Vec<usize> = ns.into_iter().map(|v| position[v]).collect();
                r.sort_unstable();
                r
            })
            .collect();
        let mut column_start = Vec::with_capacity(n);
        let mut total = 0;
        for r in &rows {
            column_start.push(total);
            total += r.len();
        }
        let mut solver = Self {
            position,
            rows,
            column_start,
            pair_target: Vec::with_capacity(pairs.len()),
            diagonal_inv: vec![Matrix6::zeros(); n],
            blocks: vec![Matrix6::zeros(); total],
        };
        for &(i, j) in pairs {
            let (pi, pj) = (solver.position[i], solver.position[j]);
            let (row, column) = (pi.max(pj), pi.min(pj));
            // Every pair is an edge of the elimination graph, so the block exists.
            let index = solver.block_index(row, column).unwrap_or(0);
            solver.pair_target.push((index, pi < pj));
        }
        solver
    }

    /// The index in `blocks` of `L[row, column]`, `row > column`, if it is structurally nonzero.
    fn block_index(&self, row: usize, column: usize) -> Option<usize> {
        self.rows[column]
            .binary_search(&row)
            .ok()
            .map(|k| self.column_start[column] + k)
    }

    /// Solves `(H + damping * diag(scaling)) x = -g`; `None` if the matrix is not
    /// (numerically) positive definite.
    fn solve(
        &mut self,
        normal: &NormalEquations,
        scaling: &[Vector6],
        damping: f64,
    ) -> Option<Vec<Vector6>> {
        let n = self.position.len();
        // Scatter the permuted lower triangle into the factor's storage.
        let mut diagonal = vec![Matrix6::zeros(); n];
        for (v, block) in normal.diagonal.iter().enumerate() {
            let mut d = *block;
            for k in 0..6 {
                d[(k, k)] += damping * scaling[v][k];
            }
            diagonal[self.position[v]] = d;
        }
        self.blocks.fill(Matrix6::zeros());
        for (slot, &(index, transpose)) in self.pair_target.iter().enumerate() {
            let h = normal.off_diagonal[slot];
            self.blocks[index] = if transpose { h.transpose() } else { h };
        }
        // Right-looking factorisation, column by column.
        for k in 0..n {
            let l_kk = diagonal[k].cholesky()?.l();
            let l_inv = l_kk.solve_lower_triangular(&Matrix6::identity())?;
            self.diagonal_inv[k] = l_inv;
            let start = self.column_start[k];
            let count = self.rows[k].len();
            for b in &mut self.blocks[start..start + count] {
                *b *= l_inv.transpose();
            }
            for a in 0..count {
                let i = self.rows[k][a];
                let l_ik = self.blocks[start + a];
                diagonal[i] -= l_ik * l_ik.transpose();
                for c in 0..a {
                    let j = self.rows[k][c];
                    let index = self.block_index(i, j)?;
                    let update = l_ik * self.blocks[start + c].transpose();
                    self.blocks[index] -= update;
                }
            }
        }
        // Forward substitution L y = -P g, then back substitution L^T x = y.
        let mut y = vec![Vector6::zeros(); n];
        for (v, g) in normal.gradient.iter().enumerate() {
            y[self.position[v]] = -g;
        }
        for k in 0..n {
            let yk = self.diagonal_inv[k] * y[k];
            y[k] = yk;
            let start = self.column_start[k];
            for (a, &i) in self.rows[k].iter().enumerate() {
                y[i] -= self.blocks[start + a] * yk;
            }
        }
        for k in (0..n).rev() {
            let start = self.column_start[k];
            let mut xk = y[k];
            for (a, &i) in self.rows[k].iter().enumerate() {
                xk -= self.blocks[start + a].transpose() * y[i];
            }
            y[k] = self.diagonal_inv[k].transpose() * xk;
        }
        let solution: Vec<Vector6> = self.position.iter().map(|&p| y[p]).collect();
        solution
            .iter()
            .all(|s| s.iter().all(|v| v.is_finite()))
            .then_some(solution)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rng::SplitMix64;
    use nalgebra::{DMatrix, DVector};

    fn tangent(rng: &mut SplitMix64, rotation: f64, translation: f64) -> Vector6 {
        Vector6::from_fn(|i, _| {
            let scale = if i < 3 { rotation } else { translation };
            scale * rng.normal()
        })
    }

    fn information(sigma_rotation: f64, sigma_translation: f64) -> Matrix6<f64> {
        Matrix6::from_diagonal(&Vector6::from_fn(|i, _| {
            let s = if i < 3 {
                sigma_rotation
            } else {
                sigma_translation
            };
            1.0 / (s * s)
        }))
    }

    /// A random symmetric positive definite information matrix.
    fn random_information(rng: &mut SplitMix64) -> Matrix6<f64> {
        let a = Matrix6::from_fn(|_, _| rng.uniform(-1.0, 1.0));
        (a * a.transpose() + Matrix6::identity() * 0.2) * 50.0
    }

    /// `|log(a^-1 b)|`, rotation and translation together.
    fn pose_error(a: &Pose, b: &Pose) -> f64 {
        se3_log(&(a.inverse() * b)).norm()
    }

    /// A chain 0-1-2-3 (odometry only): removing node 1 drops its two edges and bridges 0 and
    /// 2 at their relative pose, so the graph stays one component and optimises to the same
    /// poses; removing a node whose neighbours are already linked adds no bridge.
    #[test]
    fn removing_a_middle_node_bridges_its_neighbours() {
        let mut g = PoseGraph::new();
        let step = se3_exp(&Vector6::new(0.0, 0.02, 0.0, 0.01, 0.0, 0.0));
        let mut pose = Pose::identity();
        let mut ids = Vec::new();
        for i in 0..4 {
            ids.push(g.add_node(pose, i == 0).unwrap());
            pose *= step;
        }
        for w in ids.windows(2) {
            g.add_edge(w[0], w[1], step.inverse(), information(0.01, 0.001), None)
                .unwrap();
        }
        // A loop edge 0-3, so that node 3 has an older neighbour other than 2.
        let world_from_3 = g.pose(ids[3]).unwrap();
        g.add_edge(
            ids[0],
            ids[3],
            world_from_3.inverse(),
            information(0.01, 0.001),
            None,
        )
        .unwrap();
        assert_eq!(g.remove_node(ids[1]).unwrap(), 2);
        assert_eq!((g.node_count(), g.edge_count()), (3, 3), "0-2 bridged");
        assert!(!g.contains_node(ids[1]));
        assert!(matches!(
            g.remove_node(ids[1]),
            Err(PoseGraphError::UnknownNode { .. })
        ));
        // Perturb node 2: the bridge and the others pull it back.
        let truth_2 = g.pose(ids[2]).unwrap();
        g.set_pose(ids[2], truth_2 * step).unwrap();
        let report = g.optimise(&PoseGraphOptions::default()).unwrap();
        assert!(report.converged);
        assert!(
            report.gauge_nodes.is_empty(),
            "one component, held by node 0"
        );
        assert!(pose_error(&g.pose(ids[2]).unwrap(), &truth_2) < 1e-6);
        // Node 2's neighbours 0 and 3 share the loop edge: no bridge.
        assert_eq!(g.remove_node(ids[2]).unwrap(), 2);
        assert_eq!((g.node_count(), g.edge_count()), (2, 1));
    }

    #[test]
    fn jacobians_match_central_differences() {
        let mut rng = SplitMix64::new(11);
        let h = 1e-6;
        for _ in 0..50 {
            let from = se3_exp(&tangent(&mut rng, 1.0, 1.0));
            let to = se3_exp(&tangent(&mut rng, 1.0, 1.0));
            // Residual rotations up to ~2 rad, well inside log's smooth range.
            let measured = to.inverse() * from * se3_exp(&tangent(&mut rng, 0.7, 0.5));
            let measured_inv = measured.inverse();
            let (r, j) = edge_residual(&from, &to, &measured_inv);
            assert!((r - edge_residual_only(&from, &to, &measured_inv)).norm() < 1e-15);
            for i in 0..6 {
                let mut e = Vector6::zeros();
                e[i] = h;
                let d_from = (edge_residual_only(&(se3_exp(&e) * from), &to, &measured_inv)
                    - edge_residual_only(&(se3_exp(&-e) * from), &to, &measured_inv))
                    / (2.0 * h);
                let d_to = (edge_residual_only(&from, &(se3_exp(&e) * to), &measured_inv)
                    - edge_residual_only(&from, &(se3_exp(&-e) * to), &measured_inv))
                    / (2.0 * h);
                assert!(
                    (d_from - j.column(i)).amax() < 1e-7,
                    "from, column {i}: {d_from} vs {}",
                    j.column(i)
                );
                assert!(
                    (d_to + j.column(i)).amax() < 1e-7,
                    "to, column {i}: {d_to} vs {}",
                    -j.column(i)
                );
            }
        }
    }

    /// A random graph: a chain, random extra edges (some robust), a second component without
    /// a fixed node, and a perturbed start.
    fn random_graph(seed: u64) -> (PoseGraph, Vec<NodeId>) {
        let mut rng = SplitMix64::new(seed);
        let n = 10 + (rng.next_u64() % 25) as usize;
        let split = n - 4;
        let mut truth = vec![Pose::identity()];
        for i in 1..n {
            truth.push(truth[i - 1] * se3_exp(&tangent(&mut rng, 0.2, 0.3)));
        }
        let mut graph = PoseGraph::new();
        let ids: Vec<NodeId> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let start = se3_exp(&tangent(&mut rng, 0.05, 0.05)) * t;
                graph
                    .add_node(start, i == 0 || i == split / 2)
                    .expect("finite")
            })
            .collect();
        let add = |graph: &mut PoseGraph, rng: &mut SplitMix64, a: usize, b: usize| {
            let measured = truth[b].inverse() * truth[a] * se3_exp(&tangent(rng, 0.02, 0.02));
            let robust = (rng.next_f64() < 0.3).then_some(2.0);
            graph
                .add_edge(ids[a], ids[b], measured, random_information(rng), robust)
                .expect("valid edge");
        };
        for i in 1..n {
            if i != split {
                add(&mut graph, &mut rng, i - 1, i);
            }
        }
        for _ in 0..n {
            let a = (rng.next_u64() % split as u64) as usize;
            let b = (rng.next_u64() % split as u64) as usize;
            if a != b {
                add(&mut graph, &mut rng, a, b);
            }
        }
        add(&mut graph, &mut rng, split, n - 1);
        (graph, ids)
    }

    /// The normal equations assembled densely from full-width edge Jacobians.
    fn dense_normal_equations(problem: &Problem) -> (DMatrix<f64>, DVector<f64>) {
        let size = 6 * problem.var_local.len();
        let mut hessian = DMatrix::zeros(size, size);
        let mut gradient = DVector::zeros(size);
        for e in &problem.edges {
            let (r, j) = edge_residual(
                &problem.poses[e.from],
                &problem.poses[e.to],
                &e.measured_inv,
            );
            let weight = robust_cost(r.dot(&(e.information * r)), e.huber).1;
            let mut jacobian = DMatrix::zeros(6, size);
            if let Some(v) = problem.var_of[e.from] {
                jacobian.view_mut((0, 6 * v), (6, 6)).copy_from(&j);
            }
            if let Some(v) = problem.var_of[e.to] {
                jacobian.view_mut((0, 6 * v), (6, 6)).copy_from(&-j);
            }
            let omega = DMatrix::from_fn(6, 6, |a, b| e.information[(a, b)]) * weight;
            let residual = DVector::from_fn(6, |a, _| r[a]);
            hessian += jacobian.transpose() * &omega * &jacobian;
            gradient += jacobian.transpose() * &omega * residual;
        }
        (hessian, gradient)
    }

    fn dense_step(problem: &Problem, damping: f64) -> DVector<f64> {
        let (mut hessian, gradient) = dense_normal_equations(problem);
        for k in 0..hessian.nrows() {
            hessian[(k, k)] += damping * hessian[(k, k)].clamp(MIN_SCALING, MAX_SCALING);
        }
        hessian
            .cholesky()
            .expect("positive definite")
            .solve(&-gradient)
    }

    fn sparse_step(problem: &mut Problem, damping: f64) -> DVector<f64> {
        problem.linearise();
        let mut solver = BlockCholesky::new(problem.var_local.len(), &problem.normal.pairs);
        let scaling: Vec<Vector6> = problem
            .normal
            .diagonal
            .iter()
            .map(|d| d.diagonal().map(|v| v.clamp(MIN_SCALING, MAX_SCALING)))
            .collect();
        let step = solver
            .solve(&problem.normal, &scaling, damping)
            .expect("positive definite");
        DVector::from_iterator(step.len() * 6, step.iter().flat_map(|s| s.iter().copied()))
    }

    #[test]
    fn sparse_step_equals_dense_step() {
        for seed in 0..20 {
            let (graph, _) = random_graph(seed);
            let mut problem = Problem::new(&graph);
            assert_eq!(problem.gauge_nodes.len(), 1, "the second component is held");
            for damping in [0.0, 1e-4, 1.0, 1e3] {
                let dense = dense_step(&problem, damping);
                let sparse = sparse_step(&mut problem, damping);
                let difference = (&dense - &sparse).amax();
                assert!(
                    difference <= 1e-9 * dense.amax().max(1.0),
                    "seed {seed}, damping {damping}: |dense - sparse| = {difference:e}"
                );
            }
        }
    }

    #[test]
    fn sparse_optimum_equals_dense_gauss_newton_optimum() {
        // Tolerances at the rounding floor, so that the comparison is about the optimum and not
        // about where each method stops (IRLS converges only linearly on Huber edges).
        let tight = PoseGraphOptions {
            cost_tolerance: 0.0,
            step_tolerance: 1e-14,
            max_iterations: 500,
            ..PoseGraphOptions::default()
        };
        for seed in 100..110 {
            let (graph, _) = random_graph(seed);
            // Brute force: dense Gauss-Newton (IRLS weights) from the same start.
            let mut problem = Problem::new(&graph);
            let (_, initial_gradient) = dense_normal_equations(&problem);
            for _ in 0..200 {
                let (hessian, gradient) = dense_normal_equations(&problem);
                let step = hessian
                    .cholesky()
                    .expect("positive definite")
                    .solve(&-gradient);
                for (v, &local) in problem.var_local.iter().enumerate() {
                    let s = Vector6::from_fn(|i, _| step[6 * v + i]);
                    problem.poses[local] = se3_exp(&s) * problem.poses[local];
                }
                if step.amax() < 1e-14 {
                    break;
                }
            }
            for (options, tolerance) in [(&tight, 1e-9), (&PoseGraphOptions::default(), 1e-6)] {
                let mut graph = graph.clone();
                let report = graph.optimise(options).expect("valid");
                assert!(report.converged, "seed {seed}: {report:?}");
                assert!(report.final_cost < report.initial_cost);
                for (local, id) in problem.ids.iter().enumerate() {
                    let error = pose_error(&graph.pose(*id).expect("node"), &problem.poses[local]);
                    assert!(error < tolerance, "seed {seed}, {id}: {error:e}");
                }
                // The gradient at the optimum vanishes.
                let (_, gradient) = dense_normal_equations(&Problem::new(&graph));
                assert!(
                    gradient.amax() < tolerance * initial_gradient.amax(),
                    "seed {seed}: gradient {:e} from {:e}",
                    gradient.amax(),
                    initial_gradient.amax()
                );
            }
        }
    }

    /// Thirty poses around a wavy circle of radius 1 m, looking along it.
    fn circle(n: usize) -> Vec<Pose> {
        (0..n)
            .map(|i| {
                let theta = std::f64::consts::TAU * i as f64 / n as f64;
                let mut xi = Vector6::zeros();
                xi[2] = theta;
                xi[0] = 0.1 * (2.0 * theta).sin();
                let rotation = se3_exp(&xi).rotation;
                let t = nalgebra::Vector3::new(theta.cos(), theta.sin(), 0.1 * (3.0 * theta).sin());
                Pose::from_parts(nalgebra::Translation3::from(t), rotation)
            })
            .collect()
    }

    /// A loop graph: odometry `i -> i+1` (measured with `noise`) and a loop edge `n-1 -> 0`;
    /// nodes start at the dead-reckoned odometry, node 0 is fixed at the truth.
    fn loop_graph(
        truth: &[Pose],
        rng: &mut SplitMix64,
        odometry_sigma: f64,
        loop_sigma: f64,
        odometry_bias: &Vector6,
    ) -> (PoseGraph, Vec<NodeId>) {
        let n = truth.len();
        let mut graph = PoseGraph::new();
        let mut ids = vec![graph.add_node(truth[0], true).expect("finite")];
        let mut dead_reckoning = truth[0];
        let mut odometry = Vec::new();
        for i in 1..n {
            let noise = if odometry_sigma > 0.0 {
                tangent(rng, odometry_sigma, odometry_sigma)
            } else {
                Vector6::zeros()
            };
            let measured = truth[i].inverse() * truth[i - 1] * se3_exp(&noise);
            // T_i = T_{i-1} Z^-1, with the (possibly biased) odometry.
            dead_reckoning *= (measured * se3_exp(odometry_bias)).inverse();
            ids.push(graph.add_node(dead_reckoning, false).expect("finite"));
            odometry.push(measured);
        }
        let odometry_information = if odometry_sigma > 0.0 {
            information(odometry_sigma, odometry_sigma)
        } else {
            information(0.01, 0.01)
        };
        for i in 1..n {
            graph
                .add_edge(
                    ids[i - 1],
                    ids[i],
                    odometry[i - 1],
                    odometry_information,
                    None,
                )
                .expect("valid");
        }
        let noise = if loop_sigma > 0.0 {
            tangent(rng, loop_sigma, loop_sigma)
        } else {
            Vector6::zeros()
        };
        let closure = truth[0].inverse() * truth[n - 1] * se3_exp(&noise);
        let loop_information = if loop_sigma > 0.0 {
            information(loop_sigma, loop_sigma)
        } else {
            information(0.01, 0.01)
        };
        graph
            .add_edge(ids[n - 1], ids[0], closure, loop_information, None)
            .expect("valid");
        (graph, ids)
    }

    #[test]
    fn noiseless_loop_converges_to_the_truth() {
        let truth = circle(30);
        let mut rng = SplitMix64::new(3);
        let bias = Vector6::new(0.01, -0.02, 0.03, 0.02, -0.01, 0.01);
        let (mut graph, ids) = loop_graph(&truth, &mut rng, 0.0, 0.0, &bias);
        let start_error = pose_error(&truth[29], &graph.pose(ids[29]).expect("node"));
        assert!(start_error > 0.5, "the start is drifted: {start_error}");
        let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
        assert!(report.converged, "{report:?}");
        assert!(report.gauge_nodes.is_empty());
        assert!(report.final_cost < 1e-15, "{report:?}");
        for (i, id) in ids.iter().enumerate() {
            let error = pose_error(&truth[i], &graph.pose(*id).expect("node"));
            assert!(error < 1e-9, "node {i}: {error:e}");
        }
    }

    #[test]
    fn loop_closure_removes_most_of_the_odometry_drift() {
        let truth = circle(30);
        let (mut drift_sum, mut corrected_sum) = (0.0, 0.0);
        let (mut mean_before_sum, mut mean_after_sum) = (0.0, 0.0);
        for seed in 0..8 {
            let mut rng = SplitMix64::new(seed);
            let (mut graph, ids) = loop_graph(&truth, &mut rng, 0.01, 0.001, &Vector6::zeros());
            let end = ids[29];
            let drift = pose_error(&truth[29], &graph.pose(end).expect("node"));
            let mean_before: f64 = ids
                .iter()
                .enumerate()
                .map(|(i, id)| pose_error(&truth[i], &graph.pose(*id).expect("node")))
                .sum::<f64>()
                / 30.0;
            let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
            assert!(report.converged, "{report:?}");
            let corrected = pose_error(&truth[29], &graph.pose(end).expect("node"));
            let mean_after: f64 = ids
                .iter()
                .enumerate()
                .map(|(i, id)| pose_error(&truth[i], &graph.pose(*id).expect("node")))
                .sum::<f64>()
                / 30.0;
            // The end pose is pinned to the start by the precise loop edge (sigma 1 mm/mrad).
            assert!(corrected < 0.01, "seed {seed}: end error {corrected}");
            assert!(
                corrected < drift / 5.0,
                "seed {seed}: {corrected} vs {drift}"
            );
            drift_sum += drift;
            corrected_sum += corrected;
            mean_before_sum += mean_before;
            mean_after_sum += mean_after;
        }
        // Along the loop the error becomes a random-walk bridge instead of a random walk:
        // smaller, not zero.
        assert!(
            mean_after_sum < mean_before_sum / 1.5,
            "mean error {mean_after_sum} vs {mean_before_sum} before, over 8 seeds"
        );
        assert!(
            corrected_sum < drift_sum / 20.0,
            "end-pose error {corrected_sum} vs drift {drift_sum} over 8 seeds"
        );
    }

    #[test]
    fn huber_down_weights_a_grossly_wrong_loop_edge() {
        let truth = circle(30);
        let mut rng = SplitMix64::new(42);
        let (clean, ids) = loop_graph(&truth, &mut rng, 0.01, 0.005, &Vector6::zeros());
        // A false loop closure between nodes 5 and 20, claiming the odometry's precision.
        let wrong =
            truth[20].inverse() * truth[5] * se3_exp(&Vector6::new(1.2, -0.6, 0.9, 0.6, 0.4, -0.4));
        let solve = |graph: &PoseGraph, robust: Option<f64>| {
            let mut graph = graph.clone();
            let edge = graph
                .add_edge(ids[5], ids[20], wrong, information(0.01, 0.01), robust)
                .expect("valid");
            let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
            assert!(report.converged, "{report:?}");
            (graph, report, edge)
        };
        let mut reference = clean.clone();
        assert!(
            reference
                .optimise(&PoseGraphOptions::default())
                .expect("valid")
                .converged
        );
        let deviation = |graph: &PoseGraph| {
            ids.iter()
                .map(|id| {
                    pose_error(
                        &reference.pose(*id).expect("node"),
                        &graph.pose(*id).expect("node"),
                    )
                })
                .fold(0.0, f64::max)
        };
        let (mut robust_graph, robust_report, edge) = solve(&clean, Some(3.5));
        let (plain_graph, _, _) = solve(&clean, None);
        let robust_deviation = deviation(&robust_graph);
        let plain_deviation = deviation(&plain_graph);
        let wrong_edge = robust_report
            .edges
            .iter()
            .find(|e| e.id == edge)
            .expect("reported");
        // Huber bounds the pull of the edge (to k / sigma) instead of ignoring it, so the
        // robust result still sits a little off the clean one, but much closer than without.
        assert!(wrong_edge.weight < 0.05, "{wrong_edge:?}");
        assert!(
            robust_deviation < plain_deviation / 5.0,
            "with Huber {robust_deviation} vs without {plain_deviation}"
        );
        // The correct edges stay inliers, so gating on the weight finds the wrong one; without
        // it the graph returns to the clean optimum.
        let outliers: Vec<EdgeId> = robust_report
            .edges
            .iter()
            .filter(|e| e.weight < 1.0)
            .map(|e| e.id)
            .collect();
        assert_eq!(outliers, vec![edge]);
        robust_graph.remove_edge(edge).expect("present");
        assert!(
            robust_graph
                .optimise(&PoseGraphOptions::default())
                .expect("valid")
                .converged
        );
        let gated_deviation = deviation(&robust_graph);
        assert!(gated_deviation < 1e-6, "after gating {gated_deviation:e}");
    }

    #[test]
    fn bad_input_gives_typed_errors() {
        let mut graph = PoseGraph::new();
        let a = graph.add_node(Pose::identity(), true).expect("finite");
        let b = graph.add_node(Pose::identity(), false).expect("finite");
        let mut nan_pose = Pose::identity();
        nan_pose.translation.vector.x = f64::NAN;
        assert_eq!(
            graph.add_node(nan_pose, false),
            Err(PoseGraphError::NonFinitePose { node: None })
        );
        assert_eq!(
            graph.set_pose(b, nan_pose),
            Err(PoseGraphError::NonFinitePose { node: Some(b) })
        );
        let info = Matrix6::identity();
        let missing = NodeId(99);
        assert_eq!(
            graph.add_edge(a, missing, Pose::identity(), info, None),
            Err(PoseGraphError::UnknownNode { node: missing })
        );
        assert_eq!(
            graph.pose(missing),
            Err(PoseGraphError::UnknownNode { node: missing })
        );
        assert_eq!(
            graph.set_fixed(missing, true),
            Err(PoseGraphError::UnknownNode { node: missing })
        );
        assert_eq!(
            graph.add_edge(a, a, Pose::identity(), info, None),
            Err(PoseGraphError::SelfEdge { node: a })
        );
        assert_eq!(
            graph.add_edge(a, b, nan_pose, info, None),
            Err(PoseGraphError::NonFiniteMeasurement { from: a, to: b })
        );
        let mut nan_info = info;
        nan_info[(2, 3)] = f64::INFINITY;
        assert_eq!(
            graph.add_edge(a, b, Pose::identity(), nan_info, None),
            Err(PoseGraphError::NonFiniteInformation { from: a, to: b })
        );
        let mut asymmetric = info;
        asymmetric[(0, 5)] = 0.5;
        assert!(matches!(
            graph.add_edge(a, b, Pose::identity(), asymmetric, None),
            Err(PoseGraphError::InformationNotSymmetric { asymmetry, .. }) if asymmetry == 0.5
        ));
        let mut indefinite = info;
        indefinite[(4, 4)] = -0.1;
        assert!(matches!(
            graph.add_edge(a, b, Pose::identity(), indefinite, None),
            Err(PoseGraphError::InformationNotPositiveSemiDefinite { min_eigenvalue, .. })
                if (min_eigenvalue + 0.1).abs() < 1e-12
        ));
        for threshold in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                graph.add_edge(a, b, Pose::identity(), info, Some(threshold)),
                Err(PoseGraphError::InvalidHuberThreshold { .. })
            ));
        }
        assert_eq!(graph.edge_count(), 0, "no failed edge was added");
        // A semi-definite information (translation only) is fine.
        let translation_only = Matrix6::from_diagonal(&Vector6::new(0.0, 0.0, 0.0, 1.0, 1.0, 1.0));
        let edge = graph
            .add_edge(a, b, Pose::identity(), translation_only, None)
            .expect("semi-definite is allowed");
        let options = PoseGraphOptions {
            step_tolerance: -1.0,
            ..PoseGraphOptions::default()
        };
        assert_eq!(
            graph.optimise(&options),
            Err(PoseGraphError::InvalidOption {
                name: "step_tolerance",
                value: -1.0
            })
        );
        graph.remove_edge(edge).expect("present");
        assert_eq!(
            graph.remove_edge(edge),
            Err(PoseGraphError::UnknownEdge { edge })
        );
        // Errors print their context.
        let message = PoseGraphError::NonFinitePose { node: Some(b) }.to_string();
        assert!(message.contains("node 1"), "{message}");
    }

    #[test]
    fn semi_definite_edges_still_optimise() {
        // b is constrained in translation by one edge and in rotation by another.
        let mut graph = PoseGraph::new();
        let a = graph.add_node(Pose::identity(), true).expect("finite");
        let b = graph
            .add_node(se3_exp(&Vector6::new(0.1, 0.0, 0.0, 0.1, 0.0, 0.0)), false)
            .expect("finite");
        let rotation = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 0.0, 0.0, 0.0));
        let translation = Matrix6::from_diagonal(&Vector6::new(0.0, 0.0, 0.0, 1.0, 1.0, 1.0));
        graph
            .add_edge(a, b, Pose::identity(), rotation, None)
            .expect("valid");
        graph
            .add_edge(a, b, Pose::identity(), translation, None)
            .expect("valid");
        let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
        assert!(report.converged, "{report:?}");
        assert!(pose_error(&Pose::identity(), &graph.pose(b).expect("node")) < 1e-9);
    }

    #[test]
    fn gauge_is_held_and_the_window_slides() {
        let truth = circle(12);
        let mut rng = SplitMix64::new(5);
        let mut graph = PoseGraph::new();
        let ids: Vec<NodeId> = truth
            .iter()
            .map(|t| {
                let start = se3_exp(&tangent(&mut rng, 0.05, 0.05)) * t;
                graph.add_node(start, false).expect("finite")
            })
            .collect();
        let lonely = graph.add_node(Pose::identity(), false).expect("finite");
        for i in 1..12 {
            let measured = truth[i].inverse() * truth[i - 1];
            graph
                .add_edge(ids[i - 1], ids[i], measured, Matrix6::identity(), None)
                .expect("valid");
            if i >= 2 {
                let measured = truth[i].inverse() * truth[i - 2];
                graph
                    .add_edge(ids[i - 2], ids[i], measured, Matrix6::identity(), None)
                    .expect("valid");
            }
        }
        let first = graph.pose(ids[0]).expect("node");
        let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
        assert!(report.converged, "{report:?}");
        assert_eq!(report.gauge_nodes, vec![ids[0]]);
        assert_eq!(
            graph.pose(ids[0]).expect("node"),
            first,
            "the held node did not move"
        );
        assert!(
            !graph.is_fixed(ids[0]).expect("node"),
            "the stored flag is unchanged"
        );
        assert_eq!(graph.pose(lonely).expect("node"), Pose::identity());
        for i in 1..12 {
            let relative =
                graph.pose(ids[i]).expect("node").inverse() * graph.pose(ids[0]).expect("node");
            let expected = truth[i].inverse() * truth[0];
            assert!(pose_error(&relative, &expected) < 1e-9, "node {i}");
        }

        assert_eq!(graph.remove_nodes_before(ids[4]), 4);
        assert_eq!(graph.node_count(), 9);
        assert_eq!(graph.edge_count(), 7 + 6);
        assert_eq!(
            graph.pose(ids[0]),
            Err(PoseGraphError::UnknownNode { node: ids[0] })
        );
        graph.set_fixed(ids[4], true).expect("node");
        let moved = se3_exp(&Vector6::new(0.0, 0.1, 0.0, 0.0, 0.0, 0.2)) * truth[11];
        graph.set_pose(ids[11], moved).expect("finite");
        let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
        assert!(
            report.converged && report.gauge_nodes.is_empty(),
            "{report:?}"
        );
        assert!(report.final_cost < 1e-18, "{report:?}");
        assert_eq!(graph.poses().count(), 9);
    }

    #[test]
    fn nothing_to_optimise() {
        let mut graph = PoseGraph::new();
        let a = graph.add_node(Pose::identity(), true).expect("finite");
        let b = graph.add_node(Pose::identity(), true).expect("finite");
        let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
        assert_eq!(report.termination, Termination::NothingToOptimise);
        let offset = se3_exp(&Vector6::new(0.0, 0.0, 0.0, 1.0, 0.0, 0.0));
        graph
            .add_edge(a, b, offset, Matrix6::identity(), None)
            .expect("valid");
        let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
        assert!(report.converged);
        assert!((report.final_cost - 1.0).abs() < 1e-12, "{report:?}");
        assert_eq!(report.edges.len(), 1);
    }

    /// Timing of a keyframe-sized problem (printed, not asserted): 300 nodes, each joined to
    /// the 3 before it, plus a loop closure every 25 nodes.
    #[test]
    fn three_hundred_nodes_nine_hundred_edges() {
        let n = 300;
        let mut rng = SplitMix64::new(300);
        let mut truth = vec![Pose::identity()];
        for i in 1..n {
            truth.push(truth[i - 1] * se3_exp(&tangent(&mut rng, 0.05, 0.02)));
        }
        let mut graph = PoseGraph::new();
        let ids: Vec<NodeId> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let start = se3_exp(&tangent(&mut rng, 0.02, 0.02)) * t;
                graph.add_node(start, i == 0).expect("finite")
            })
            .collect();
        let info = information(0.005, 0.002);
        let edge = |graph: &mut PoseGraph, rng: &mut SplitMix64, a: usize, b: usize| {
            let measured = truth[b].inverse() * truth[a] * se3_exp(&tangent(rng, 0.005, 0.002));
            graph
                .add_edge(ids[a], ids[b], measured, info, Some(3.5))
                .expect("valid");
        };
        for i in 1..n {
            for back in 1..=3 {
                if i >= back {
                    edge(&mut graph, &mut rng, i - back, i);
                }
            }
            if i % 25 == 0 && i >= 50 {
                let earlier = (rng.next_u64() % (i as u64 - 30)) as usize;
                edge(&mut graph, &mut rng, earlier, i);
            }
        }
        let edges = graph.edge_count();
        let started = std::time::Instant::now();
        let report = graph.optimise(&PoseGraphOptions::default()).expect("valid");
        let elapsed = started.elapsed();
        assert!(report.converged, "{report:?}");
        // The default tolerances stop close to the optimum the tight ones reach.
        let mut tight = graph.clone();
        let tight_report = tight
            .optimise(&PoseGraphOptions {
                cost_tolerance: 0.0,
                step_tolerance: 1e-14,
                max_iterations: 500,
                ..PoseGraphOptions::default()
            })
            .expect("valid");
        assert!(tight_report.converged, "{tight_report:?}");
        let gap = ids
            .iter()
            .map(|id| {
                pose_error(
                    &graph.pose(*id).expect("node"),
                    &tight.pose(*id).expect("node"),
                )
            })
            .fold(0.0, f64::max);
        assert!(
            gap < 1e-6,
            "default tolerances stop {gap:e} from the optimum"
        );
        println!(
            "pose graph: {n} nodes, {edges} edges: {} iterations ({} accepted), cost {:.1} -> {:.1}, {:.2} ms; {gap:.1e} from the optimum",
            report.iterations,
            report.accepted_steps,
            report.initial_cost,
            report.final_cost,
            elapsed.as_secs_f64() * 1e3
        );
    }
}
