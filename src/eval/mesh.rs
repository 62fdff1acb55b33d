//! Mesh metrics against a ground-truth surface: accuracy, completeness, Chamfer distance.
//!
//! Definitions (as in the multi-view stereo benchmarks of Seitz et al., CVPR 2006, and Knapitsch
//! et al., "Tanks and Temples", SIGGRAPH 2017), with distances to *surfaces*, not to vertices:
//! - **accuracy**: for every estimated vertex, its distance to the nearest point of the
//!   ground-truth triangles; reported as mean, median and 95th percentile. A ground truth
//!   cropped to what the cameras saw has open borders; an estimated vertex whose nearest
//!   ground-truth point lies *on* such a border (an edge used by one triangle only) is beyond
//!   the ground truth, where its error cannot be measured, and is left out (and counted) unless
//!   `keep_beyond_boundary` is set;
//! - **completeness**: the ground-truth surface is sampled uniformly by area (each triangle is
//!   cut into `n^2` similar sub-triangles whose centroids are the samples, `n` chosen from the
//!   sample spacing); completeness is the area share of samples within `tolerance_m` of the
//!   estimated triangles. Optionally only samples within `seen_radius_m` of an estimated
//!   vertex count, so that the parts of the ground truth no camera saw are left out;
//! - **Chamfer distance**: the mean of the two mean distances (estimate to ground truth and
//!   ground truth to estimate).
//!
//! Distances are capped at `max_distance_m` (default 3 mm, three times the usual tolerance): a
//! sample farther than that from the other mesh counts as that far. This bounds the search
//! (and the influence of a far outlier on the means) without changing completeness.
//!
//! Point-to-triangle distances use the closest-point construction of Ericson, *Real-Time
//! Collision Detection* (2005), section 5.1.5, and a uniform grid of triangle references so each
//! query visits only nearby triangles (rings of cells, stopped once no farther cell can hold a
//! closer triangle). Everything runs on meshes in memory, in parallel over query points.

use nalgebra::Vector3;
use rayon::prelude::*;
use thiserror::Error;

use super::percentile;
use crate::geometry::TriangleMesh;

/// Errors from mesh evaluation.
#[derive(Debug, Error, PartialEq)]
pub enum MeshEvalError {
    /// A mesh without triangles.
    #[error("the {which} mesh has no triangles; expected at least one")]
    EmptyMesh {
        /// `ground truth` or `estimate`.
        which: &'static str,
    },
    /// A mesh whose indices or attribute counts are inconsistent.
    #[error("the {which} mesh is malformed: {reason}")]
    Malformed {
        /// `ground truth` or `estimate`.
        which: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A parameter out of range.
    #[error("invalid mesh evaluation parameter {name} = {value}: expected {expected}")]
    InvalidConfig {
        /// Field name.
        name: &'static str,
        /// The offending value.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
}

/// Parameters of [`evaluate_mesh`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshEvalConfig {
    /// Distance within which a ground-truth sample counts as reconstructed, metres (default
    /// 0.001).
    pub tolerance_m: f64,
    /// Spacing of the ground-truth surface samples, metres (default 0.0005).
    pub sample_spacing_m: f64,
    /// Distances are capped here, metres (default 0.003); must be at least `tolerance_m`.
    pub max_distance_m: f64,
    /// Keep in accuracy the estimated vertices whose nearest ground-truth point is on the
    /// ground truth's open border (default false: they are beyond it and left out).
    pub keep_beyond_boundary: bool,
    /// If set, ground-truth samples farther than this from every estimated vertex are treated
    /// as unseen and left out of completeness (default `None`: the whole ground truth).
    pub seen_radius_m: Option<f64>,
}

impl Default for MeshEvalConfig {
    fn default() -> Self {
        Self {
            tolerance_m: 0.001,
            sample_spacing_m: 0.0005,
            max_distance_m: 0.003,
            keep_beyond_boundary: false,
            seen_radius_m: None,
        }
    }
}

/// The metrics, in millimetres as the endoscopy literature reports them.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MeshMetrics {
    /// Mean distance of the estimated vertices to the ground-truth surface, mm.
    pub accuracy_mean_mm: f64,
    /// Median of the same, mm.
    pub accuracy_median_mm: f64,
    /// 95th percentile of the same, mm.
    pub accuracy_p95_mm: f64,
    /// Area share (0 to 1) of the ground truth within the tolerance of the estimate.
    pub completeness: f64,
    /// The tolerance used for completeness, mm.
    pub completeness_tolerance_mm: f64,
    /// Area-weighted mean distance of the ground-truth samples to the estimate, mm.
    pub completeness_mean_mm: f64,
    /// `(accuracy_mean_mm + completeness_mean_mm) / 2`, mm.
    pub chamfer_mm: f64,
    /// Estimated vertices evaluated.
    pub estimate_vertices: usize,
    /// Estimated vertices left out of accuracy: nearest ground truth on its open border.
    pub estimate_vertices_beyond_boundary: usize,
    /// Ground-truth samples counted in completeness.
    pub ground_truth_samples: usize,
    /// Ground-truth area counted in completeness, square centimetres.
    pub ground_truth_area_cm2: f64,
}

/// Accuracy, completeness and Chamfer distance of `estimate` against `ground_truth` (same
/// frame, metres).
pub fn evaluate_mesh(
    ground_truth: &TriangleMesh,
    estimate: &TriangleMesh,
    config: &MeshEvalConfig,
) -> Result<MeshMetrics, MeshEvalError> {
    for (name, value) in [
        ("tolerance_m", config.tolerance_m),
        ("sample_spacing_m", config.sample_spacing_m),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(MeshEvalError::InvalidConfig {
                name,
                value,
                expected: "a finite distance > 0 m",
            });
        }
    }
    if !(config.max_distance_m.is_finite() && config.max_distance_m >= config.tolerance_m) {
        return Err(MeshEvalError::InvalidConfig {
            name: "max_distance_m",
            value: config.max_distance_m,
            expected: "a finite distance >= tolerance_m",
        });
    }
    if let Some(r) = config.seen_radius_m
        && !(r.is_finite() && r > 0.0)
    {
        return Err(MeshEvalError::InvalidConfig {
            name: "seen_radius_m",
            value: r,
            expected: "a finite distance > 0 m",
        });
    }
    for (which, mesh) in [("ground truth", ground_truth), ("estimate", estimate)] {
        mesh.validate()
            .map_err(|reason| MeshEvalError::Malformed { which, reason })?;
        if mesh.triangles.is_empty() {
            return Err(MeshEvalError::EmptyMesh { which });
        }
        if let Some(i) = mesh
            .vertices
            .iter()
            .position(|v| v.iter().any(|c| !c.is_finite()))
        {
            return Err(MeshEvalError::Malformed {
                which,
                reason: format!("vertex {i} is not finite: {:?}", mesh.vertices[i]),
            });
        }
    }
    let gt_grid = TriangleGrid::new(ground_truth);
    let est_grid = TriangleGrid::new(estimate);

    let boundary = boundary_edge_masks(ground_truth);
    let per_vertex: Vec<Option<f64>> = estimate
        .vertices
        .par_iter()
        .map(|v| {
            let p = to_v(*v);
            match gt_grid.closest(&p, config.max_distance_m) {
                Some((d, tri, q)) => {
                    let beyond = !config.keep_beyond_boundary
                        && beyond_boundary(ground_truth, &boundary, tri, &q, &p);
                    (!beyond).then_some(d)
                }
                None => Some(config.max_distance_m),
            }
        })
        .collect();
    let beyond = per_vertex.iter().filter(|d| d.is_none()).count();
    let mut accuracy: Vec<f64> = per_vertex.into_iter().flatten().collect();
    let accuracy_mean = accuracy.iter().sum::<f64>() / accuracy.len().max(1) as f64;
    accuracy.sort_unstable_by(f64::total_cmp);

    let samples = sample_surface(ground_truth, config.sample_spacing_m);
    let seen_grid = config
        .seen_radius_m
        .map(|_| PointGrid::new(&estimate.vertices));
    let per_sample: Vec<Option<(f64, f64)>> = samples
        .par_iter()
        .map(|(p, area)| {
            if let (Some(grid), Some(r)) = (&seen_grid, config.seen_radius_m)
                && !grid.any_within(p, r)
            {
                return None;
            }
            Some((est_grid.distance(p, config.max_distance_m), *area))
        })
        .collect();
    let (mut area_in, mut area_total, mut dist_sum, mut count) = (0.0, 0.0, 0.0, 0usize);
    for (d, a) in per_sample.into_iter().flatten() {
        area_total += a;
        dist_sum += d * a;
        count += 1;
        if d <= config.tolerance_m {
            area_in += a;
        }
    }
    let completeness = if area_total > 0.0 {
        area_in / area_total
    } else {
        0.0
    };
    let completeness_mean = if area_total > 0.0 {
        dist_sum / area_total
    } else {
        f64::NAN
    };
    Ok(MeshMetrics {
        accuracy_mean_mm: accuracy_mean * 1e3,
        accuracy_median_mm: percentile(&accuracy, 0.5) * 1e3,
        accuracy_p95_mm: percentile(&accuracy, 0.95) * 1e3,
        completeness,
        completeness_tolerance_mm: config.tolerance_m * 1e3,
        completeness_mean_mm: completeness_mean * 1e3,
        chamfer_mm: 0.5 * (accuracy_mean + completeness_mean) * 1e3,
        estimate_vertices: accuracy.len(),
        estimate_vertices_beyond_boundary: beyond,
        ground_truth_samples: count,
        ground_truth_area_cm2: area_total * 1e4,
    })
}

/// Per triangle, bit `k` set when its edge `k -> k + 1` is used by no other triangle.
fn boundary_edge_masks(mesh: &TriangleMesh) -> Vec<u8> {
    let mut uses: std::collections::HashMap<(u32, u32), u32> =
        std::collections::HashMap::with_capacity(mesh.triangles.len() * 2);
    let key = |a: u32, b: u32| (a.min(b), a.max(b));
    for t in &mesh.triangles {
        for k in 0..3 {
            *uses.entry(key(t[k], t[(k + 1) % 3])).or_default() += 1;
        }
    }
    mesh.triangles
        .iter()
        .map(|t| {
            (0..3).fold(0u8, |m, k| {
                if uses.get(&key(t[k], t[(k + 1) % 3])) == Some(&1) {
                    m | (1 << k)
                } else {
                    m
                }
            })
        })
        .collect()
}

/// Whether `p`, whose closest point on triangle `tri` is `q`, lies beyond the mesh: `q` is on
/// one of the triangle's open-border edges and `p - q` leaves the triangle's plane sideways
/// (more than 1 um; a point straight above or below the border is not beyond it).
fn beyond_boundary(
    mesh: &TriangleMesh,
    masks: &[u8],
    tri: usize,
    q: &Vector3<f64>,
    p: &Vector3<f64>,
) -> bool {
    let mask = masks[tri];
    if mask == 0 {
        return false;
    }
    let t = mesh.triangles[tri];
    let [a, b, c] = t.map(|i| to_v(mesh.vertices[i as usize]));
    let n = (b - a).cross(&(c - a));
    let offset = p - q;
    let tangential = if n.norm() > 0.0 {
        let n = n.normalize();
        offset - n * offset.dot(&n)
    } else {
        offset
    };
    if tangential.norm() <= 1e-6 {
        return false;
    }
    (0..3).any(|k| {
        if mask & (1 << k) == 0 {
            return false;
        }
        let a = to_v(mesh.vertices[t[k] as usize]);
        let b = to_v(mesh.vertices[t[(k + 1) % 3] as usize]);
        let ab = b - a;
        let s = ((q - a).dot(&ab) / ab.norm_squared().max(f64::MIN_POSITIVE)).clamp(0.0, 1.0);
        // The closest point is computed on the edge itself: exact to rounding.
        (a + ab * s - q).norm() < 1e-9
    })
}

fn to_v(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// Area-uniform samples of a mesh surface with their area, about `spacing_m` apart.
pub fn sample_surface(mesh: &TriangleMesh, spacing_m: f64) -> Vec<(Vector3<f64>, f64)> {
    let mut out = Vec::new();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| to_v(mesh.vertices[i as usize]));
        let area = 0.5 * (b - a).cross(&(c - a)).norm();
        if area.is_nan() || area <= 0.0 {
            continue;
        }
        // n^2 sub-triangles of area area / n^2 ~ spacing^2 / 2.
        let n = ((2.0 * area).sqrt() / spacing_m).ceil().clamp(1.0, 1000.0) as usize;
        let sub_area = area / (n * n) as f64;
        let e1 = (b - a) / n as f64;
        let e2 = (c - a) / n as f64;
        for i in 0..n {
            for j in 0..n - i {
                // Upright sub-triangle (i, j), (i+1, j), (i, j+1): centroid at +1/3, +1/3.
                let base = a + e1 * i as f64 + e2 * j as f64;
                out.push((base + (e1 + e2) / 3.0, sub_area));
                if i + j + 1 < n {
                    // Inverted one (i+1, j), (i, j+1), (i+1, j+1): centroid at +2/3, +2/3.
                    out.push((base + (e1 + e2) * (2.0 / 3.0), sub_area));
                }
            }
        }
    }
    out
}

/// The closest point of triangle `abc` to `p` (Ericson 2005, 5.1.5).
pub fn closest_point_on_triangle(
    p: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    c: &Vector3<f64>,
) -> Vector3<f64> {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return a + ab * v;
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return a + ac * w;
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return b + (c - b) * w;
    }
    let denom = 1.0 / (va + vb + vc);
    let v = vb * denom;
    let w = vc * denom;
    a + ab * v + ac * w
}

/// Uniform grid of cells over a bounding box, in compressed rows (offsets + items).
struct Grid {
    origin: Vector3<f64>,
    cell_m: f64,
    dims: [usize; 3],
    offsets: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    /// Builds the grid; `boxes` gives each item's bounding box.
    fn build(boxes: &[(Vector3<f64>, Vector3<f64>)], cell_hint_m: f64) -> Self {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for (a, b) in boxes {
            lo = lo.inf(a);
            hi = hi.sup(b);
        }
        if boxes.is_empty() {
            lo = Vector3::zeros();
            hi = Vector3::zeros();
        }
        let extent = hi - lo;
        // At most ~2M cells: enlarge the cells for huge boxes.
        let max_cells = 2_000_000f64;
        let mut cell = cell_hint_m.max(1e-9);
        let cells_for = |c: f64| {
            (0..3)
                .map(|i| (extent[i] / c).floor() + 1.0)
                .product::<f64>()
        };
        // Bounded: non-finite extents (refused by the callers) must not loop forever.
        for _ in 0..4096 {
            if cells_for(cell) <= max_cells {
                break;
            }
            cell *= 1.5;
        }
        let dims = [0, 1, 2].map(|i| ((extent[i] / cell).floor() as usize + 1).max(1));
        let n_cells = dims[0] * dims[1] * dims[2];
        let mut counts = vec![0u32; n_cells + 1];
        let cell_range = |a: &Vector3<f64>, b: &Vector3<f64>| {
            let f = |p: &Vector3<f64>, i: usize| {
                (((p[i] - lo[i]) / cell).floor().max(0.0) as usize).min(dims[i] - 1)
            };
            ([f(a, 0), f(a, 1), f(a, 2)], [f(b, 0), f(b, 1), f(b, 2)])
        };
        let index = |x: usize, y: usize, z: usize| x + dims[0] * (y + dims[1] * z);
        for (a, b) in boxes {
            let (c0, c1) = cell_range(a, b);
            for z in c0[2]..=c1[2] {
                for y in c0[1]..=c1[1] {
                    for x in c0[0]..=c1[0] {
                        counts[index(x, y, z) + 1] += 1;
                    }
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; counts[n_cells] as usize];
        for (item, (a, b)) in boxes.iter().enumerate() {
            let (c0, c1) = cell_range(a, b);
            for z in c0[2]..=c1[2] {
                for y in c0[1]..=c1[1] {
                    for x in c0[0]..=c1[0] {
                        let slot = &mut fill[index(x, y, z)];
                        items[*slot as usize] = item as u32;
                        *slot += 1;
                    }
                }
            }
        }
        Self {
            origin: lo,
            cell_m: cell,
            dims,
            offsets: counts,
            items,
        }
    }

    /// Visits the items of the cells in rings of growing Chebyshev radius around `p`;
    /// `visit` returns the best distance so far, and the search stops when no cell of the next
    /// ring can hold anything closer, or nothing closer than `max_m` (then `max_m` is returned
    /// if nothing nearer was found).
    fn search(&self, p: &Vector3<f64>, max_m: f64, mut visit: impl FnMut(u32) -> f64) -> f64 {
        let mut best = f64::INFINITY;
        let rel = (p - self.origin) / self.cell_m;
        let mut centre = [0i64; 3];
        let mut outside = 0.0f64;
        for i in 0..3 {
            let c = rel[i].floor();
            let clamped = c.clamp(0.0, (self.dims[i] - 1) as f64);
            centre[i] = clamped as i64;
            // Distance from p to the clamped cell along this axis, for the lower bound.
            let d = if c < 0.0 {
                -rel[i]
            } else if c > clamped {
                rel[i] - (clamped + 1.0)
            } else {
                0.0
            };
            outside = outside.max(d);
        }
        let max_ring = self.dims.iter().copied().max().unwrap_or(1) as i64;
        for r in 0..=max_ring {
            for z in (centre[2] - r)..=(centre[2] + r) {
                if z < 0 || z >= self.dims[2] as i64 {
                    continue;
                }
                for y in (centre[1] - r)..=(centre[1] + r) {
                    if y < 0 || y >= self.dims[1] as i64 {
                        continue;
                    }
                    let on_shell_yz = (z - centre[2]).abs() == r || (y - centre[1]).abs() == r;
                    let mut x = centre[0] - r;
                    while x <= centre[0] + r {
                        if x >= 0 && x < self.dims[0] as i64 {
                            let cell = x as usize
                                + self.dims[0] * (y as usize + self.dims[1] * z as usize);
                            let (s, e) = (self.offsets[cell], self.offsets[cell + 1]);
                            for &item in &self.items[s as usize..e as usize] {
                                best = best.min(visit(item));
                            }
                        }
                        // Inside the ring only its two x ends are new cells.
                        x += if on_shell_yz || x == centre[0] + r {
                            1
                        } else {
                            2 * r
                        };
                    }
                }
            }
            // Every cell of ring r + 1 is at least r cells (minus the offset of p from the
            // clamped cell) away from p.
            let next_ring_m = (r as f64 - outside) * self.cell_m;
            if best <= next_ring_m || next_ring_m >= max_m {
                break;
            }
        }
        best.min(max_m)
    }
}

/// Triangles of a mesh in a uniform grid, for nearest-surface queries.
pub struct TriangleGrid<'a> {
    mesh: &'a TriangleMesh,
    grid: Grid,
}

impl<'a> TriangleGrid<'a> {
    /// Indexes the triangles of `mesh` (whose indices must be valid, see
    /// [`TriangleMesh::validate`]). Cells are about twice the mean triangle size.
    pub fn new(mesh: &'a TriangleMesh) -> Self {
        let boxes: Vec<(Vector3<f64>, Vector3<f64>)> = mesh
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| to_v(mesh.vertices[i as usize]));
                (a.inf(&b).inf(&c), a.sup(&b).sup(&c))
            })
            .collect();
        let mean_size =
            boxes.iter().map(|(a, b)| (b - a).max()).sum::<f64>() / boxes.len().max(1) as f64;
        Self {
            mesh,
            grid: Grid::build(&boxes, 2.0 * mean_size),
        }
    }

    /// The nearest triangle within `max_m` of `p`: distance (metres), triangle index and the
    /// closest point on it; `None` if nothing is that close.
    pub fn closest(&self, p: &Vector3<f64>, max_m: f64) -> Option<(f64, usize, Vector3<f64>)> {
        let mut best: Option<(f64, usize, Vector3<f64>)> = None;
        self.grid.search(p, max_m, |item| {
            let t = self.mesh.triangles[item as usize];
            let [a, b, c] = t.map(|i| to_v(self.mesh.vertices[i as usize]));
            let q = closest_point_on_triangle(p, &a, &b, &c);
            let d = (q - p).norm();
            if best.is_none_or(|(bd, _, _)| d < bd) {
                best = Some((d, item as usize, q));
            }
            best.map_or(f64::INFINITY, |(bd, _, _)| bd)
        });
        best.filter(|(d, _, _)| *d <= max_m)
    }

    /// Distance from `p` to the nearest triangle, metres, capped at `max_m` (`max_m` for a
    /// mesh without triangles).
    pub fn distance(&self, p: &Vector3<f64>, max_m: f64) -> f64 {
        let mut best = f64::INFINITY;
        self.grid.search(p, max_m, |item| {
            let t = self.mesh.triangles[item as usize];
            let [a, b, c] = t.map(|i| to_v(self.mesh.vertices[i as usize]));
            best = best.min((closest_point_on_triangle(p, &a, &b, &c) - p).norm());
            best
        })
    }
}

/// Points in a uniform grid, for "is any point within r" queries.
struct PointGrid<'a> {
    points: &'a [[f32; 3]],
    grid: Grid,
}

impl<'a> PointGrid<'a> {
    fn new(points: &'a [[f32; 3]]) -> Self {
        let boxes: Vec<(Vector3<f64>, Vector3<f64>)> =
            points.iter().map(|p| (to_v(*p), to_v(*p))).collect();
        let (mut lo, mut hi) = (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        );
        for (a, _) in &boxes {
            lo = lo.inf(a);
            hi = hi.sup(a);
        }
        let extent = (hi - lo).max().max(1e-6);
        let cell = extent / (points.len().max(1) as f64).cbrt();
        Self {
            points,
            grid: Grid::build(&boxes, cell),
        }
    }

    fn any_within(&self, p: &Vector3<f64>, r: f64) -> bool {
        let mut best = f64::INFINITY;
        self.grid.search(p, r, |i| {
            best = best.min((to_v(self.points[i as usize]) - p).norm());
            // Stop as soon as one point is close enough.
            if best <= r { 0.0 } else { best }
        });
        best <= r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A flat square `[0, size]^2` at height `z`, cut into `n x n` quads.
    fn grid_mesh(size: f64, n: usize, z: f64) -> TriangleMesh {
        rect_mesh(size, size, n, n, z)
    }

    /// A flat rectangle `[0, sx] x [0, sy]` at height `z`, cut into `nx x ny` quads.
    fn rect_mesh(sx: f64, sy: f64, nx: usize, ny: usize, z: f64) -> TriangleMesh {
        let mut mesh = TriangleMesh::default();
        for j in 0..=ny {
            for i in 0..=nx {
                let x = i as f64 * sx / nx as f64;
                let y = j as f64 * sy / ny as f64;
                mesh.vertices.push([x as f32, y as f32, z as f32]);
            }
        }
        let id = |i: usize, j: usize| (i + (nx + 1) * j) as u32;
        for j in 0..ny {
            for i in 0..nx {
                mesh.triangles
                    .push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                mesh.triangles
                    .push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        mesh
    }

    fn brute_force(mesh: &TriangleMesh, p: &Vector3<f64>) -> f64 {
        mesh.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| to_v(mesh.vertices[i as usize]));
                (closest_point_on_triangle(p, &a, &b, &c) - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn closest_point_regions() {
        let a = Vector3::new(0.0, 0.0, 0.0);
        let b = Vector3::new(1.0, 0.0, 0.0);
        let c = Vector3::new(0.0, 1.0, 0.0);
        let q = |x, y, z| closest_point_on_triangle(&Vector3::new(x, y, z), &a, &b, &c);
        let close = |p: Vector3<f64>, x, y| (p - Vector3::new(x, y, 0.0)).norm() < 1e-12;
        assert!(close(q(0.2, 0.2, 3.0), 0.2, 0.2), "face");
        assert!(close(q(-1.0, -1.0, 0.0), 0.0, 0.0), "vertex a");
        assert!(close(q(2.0, -0.5, 0.0), 1.0, 0.0), "vertex b");
        assert!(close(q(0.5, -1.0, 1.0), 0.5, 0.0), "edge ab");
        assert!(close(q(1.0, 1.0, 0.0), 0.5, 0.5), "edge bc");
    }

    #[test]
    fn shifted_mesh_has_the_shift_as_accuracy() {
        // 20 mm square, shifted 0.3 mm along its normal: every distance is exactly 0.3 mm.
        let gt = grid_mesh(0.02, 10, 0.0);
        let est = grid_mesh(0.02, 7, 0.0003);
        let m = evaluate_mesh(&gt, &est, &MeshEvalConfig::default()).expect("evaluates");
        // f32 vertex coordinates: 1e-9 m relative rounding at 2 cm.
        assert!((m.accuracy_mean_mm - 0.3).abs() < 1e-4, "{m:?}");
        assert!((m.accuracy_p95_mm - 0.3).abs() < 1e-4);
        assert!((m.completeness_mean_mm - 0.3).abs() < 1e-4);
        assert!((m.chamfer_mm - 0.3).abs() < 1e-4);
        assert_eq!(m.completeness, 1.0);
        let strict = MeshEvalConfig {
            tolerance_m: 0.0002,
            ..MeshEvalConfig::default()
        };
        let m = evaluate_mesh(&gt, &est, &strict).expect("evaluates");
        assert_eq!(m.completeness, 0.0);
        assert_eq!(m.estimate_vertices_beyond_boundary, 0);
        assert!((m.ground_truth_area_cm2 - 4.0).abs() < 1e-6);
    }

    #[test]
    fn half_mesh_is_half_complete() {
        // The estimate covers x in [0, 10] mm of a 20 mm square: completeness is the covered
        // area share plus the 1 mm tolerance strip beyond the edge: (10 + 1) / 20.
        let gt = grid_mesh(0.02, 20, 0.0);
        let half = rect_mesh(0.01, 0.02, 10, 20, 0.0);
        let fine = MeshEvalConfig {
            sample_spacing_m: 0.0002,
            ..MeshEvalConfig::default()
        };
        let m = evaluate_mesh(&gt, &half, &fine).expect("evaluates");
        // Sample spacing 0.2 mm: the strip edge is resolved to about one sample row.
        assert!((m.completeness - 0.55).abs() < 0.01, "{}", m.completeness);
        assert!(m.accuracy_mean_mm < 1e-6);
        // Seen radius 0.75 mm (beyond the 0.71 mm half diagonal of the 1 mm vertex grid): the
        // covered half and a scalloped strip of at most 0.75 mm count, all within 1 mm.
        let seen = MeshEvalConfig {
            seen_radius_m: Some(0.00075),
            ..MeshEvalConfig::default()
        };
        let m = evaluate_mesh(&gt, &half, &seen).expect("evaluates");
        assert!((m.completeness - 1.0).abs() < 1e-12);
        assert!(
            m.ground_truth_area_cm2 > 2.0 && m.ground_truth_area_cm2 < 2.15,
            "{}",
            m.ground_truth_area_cm2
        );
    }

    #[test]
    fn vertices_beyond_the_gt_border_are_left_out() {
        // The estimate is 30 mm wide, the GT 20 mm: the third beyond x = 20 mm is unmeasurable.
        let gt = grid_mesh(0.02, 10, 0.0);
        let est = rect_mesh(0.03, 0.02, 15, 10, 0.0001);
        let far = MeshEvalConfig {
            max_distance_m: 0.02,
            ..MeshEvalConfig::default()
        };
        let m = evaluate_mesh(&gt, &est, &far).expect("evaluates");
        assert_eq!(m.estimate_vertices_beyond_boundary, 5 * 11);
        assert!((m.accuracy_mean_mm - 0.1).abs() < 1e-4, "{m:?}");
        let keep = MeshEvalConfig {
            keep_beyond_boundary: true,
            ..far
        };
        let m = evaluate_mesh(&gt, &est, &keep).expect("evaluates");
        assert_eq!(m.estimate_vertices_beyond_boundary, 0);
        assert!(m.accuracy_mean_mm > 1.0, "{m:?}");
    }

    #[test]
    fn samples_cover_the_area_uniformly() {
        let mesh = grid_mesh(0.01, 3, 0.0);
        let samples = sample_surface(&mesh, 0.0005);
        let area: f64 = samples.iter().map(|(_, a)| a).sum();
        // f32 vertices: relative rounding 1e-7.
        assert!((area / 1e-4 - 1.0).abs() < 1e-6);
        let left = samples.iter().filter(|(p, _)| p.x < 0.005).count() as f64;
        assert!((left / samples.len() as f64 - 0.5).abs() < 0.03);
    }

    #[test]
    fn bad_input_is_refused() {
        let gt = grid_mesh(0.01, 2, 0.0);
        let empty = TriangleMesh::default();
        assert_eq!(
            evaluate_mesh(&gt, &empty, &MeshEvalConfig::default()),
            Err(MeshEvalError::EmptyMesh { which: "estimate" })
        );
        let mut broken = gt.clone();
        broken.triangles.push([0, 1, 99]);
        assert!(matches!(
            evaluate_mesh(&broken, &gt, &MeshEvalConfig::default()),
            Err(MeshEvalError::Malformed {
                which: "ground truth",
                ..
            })
        ));
        let mut nan = gt.clone();
        nan.vertices[0][1] = f32::NAN;
        assert!(matches!(
            evaluate_mesh(&gt, &nan, &MeshEvalConfig::default()),
            Err(MeshEvalError::Malformed {
                which: "estimate",
                ..
            })
        ));
        let zero = MeshEvalConfig {
            tolerance_m: 0.0,
            ..MeshEvalConfig::default()
        };
        assert!(matches!(
            evaluate_mesh(&gt, &gt, &zero),
            Err(MeshEvalError::InvalidConfig {
                name: "tolerance_m",
                ..
            })
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn grid_search_equals_brute_force(
            x in -0.03f64..0.05, y in -0.03f64..0.05, z in -0.02f64..0.02,
        ) {
            // A bumpy surface so that the nearest triangle is not trivially below the point.
            let mut mesh = grid_mesh(0.02, 8, 0.0);
            for (k, v) in mesh.vertices.iter_mut().enumerate() {
                v[2] = 0.002 * ((k * 7919) % 13) as f32 / 13.0;
            }
            let grid = TriangleGrid::new(&mesh);
            let p = Vector3::new(x, y, z);
            let fast = grid.distance(&p, 1.0);
            let slow = brute_force(&mesh, &p);
            prop_assert!((grid.distance(&p, 0.003) - slow.min(0.003)).abs() < 1e-12);
            prop_assert!((fast - slow).abs() < 1e-12, "{} vs {}", fast, slow);
        }
    }
}
