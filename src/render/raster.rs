//! The triangle rasteriser: z-buffer, triangle ids and perspective-correct barycentrics.
//!
//! # Maths
//!
//! A vertex `p_w` in the world frame goes to the camera frame as `p_c = camera_from_world * p_w`
//! and to the pixel `(x, y) = (fx * X / Z + cx, fy * Y / Z + cy)`, with pixel centres at
//! integer coordinates: pixel `(u, v)` is sampled at exactly `(u, v)`.
//!
//! For a triangle with screen vertices `s0, s1, s2` the *screen-space* barycentrics
//! `l_i(x, y) = E_i(x, y) / E_0(s_0)` are affine in `(x, y)`, where `E_i` is the edge function of
//! the edge opposite vertex `i`. Because the triangle is planar, `1 / Z` is affine in screen
//! space too (Heckbert and Moreton, *Interpolation for polygon texture mapping and shading*,
//! 1991), so `1 / Z(x, y) = sum_i l_i / Z_i` and the depth `Z = 1 / (sum_i l_i / Z_i)` is the
//! exact z of the plane through the three vertices along the pixel's ray (up to rounding).
//! Any attribute `a` of the vertices interpolates perspective-correctly as
//! `a = sum_i b_i a_i` with `b_i = (l_i / Z_i) / (1 / Z)`; the output stores `b_1, b_2`
//! (`b_0 = 1 - b_1 - b_2`).
//!
//! # Coverage
//!
//! A pixel is inside when all three `l_i >= -EPS`. The tiny tolerance `EPS` makes neighbouring
//! triangles overlap by far less than a pixel instead of leaving rounding holes along shared
//! edges (the z-test picks one of the two; both give the same depth there). Edge functions are
//! stepped incrementally along each row in `f64`.
//!
//! # Clipping and culling
//!
//! Triangles with a vertex in front of the near plane (`Z < near_m`, including behind the
//! camera) are **skipped, not clipped**: scene meshes are finely tessellated (about 1 mm
//! edges) and the near plane is a few millimetres at most, so a skipped triangle is never in
//! view of an endoscope. Pixels whose depth lies outside `[near_m, far_m]` are not written.
//! With [`CullMode::Back`] a triangle is drawn only if it is counter-clockwise seen from the
//! camera, i.e. its normal `(v1 - v0) x (v2 - v0)` points towards the camera (right-handed
//! world). In pixel coordinates (y down) that is a *negative* signed area. edam's synthetic
//! meshes wind their triangles so that normals point into the cavity, where the endoscope is.
//!
//! # Parallelism
//!
//! All vertices are projected once per frame (in parallel), the triangles are binned into
//! horizontal bands of [`BAND_ROWS`] rows, and the bands are rasterised in parallel, each
//! owning its slice of the output buffers (no locks). Within a band triangles are drawn in
//! index order with a strict depth test, so the output is bit-identical for any number of
//! threads.

use nalgebra::Point3;
use rayon::prelude::*;
use thiserror::Error;

use crate::geometry::lie::pose_is_finite;
use crate::geometry::{PinholeCamera, Pose, TriangleMesh};
use crate::image::{DepthImage, Image};

/// The triangle id of a pixel that no triangle covers.
pub const NO_TRIANGLE: u32 = u32::MAX;

/// Rows per band of the parallel rasteriser. Small bands balance the load of a scene that is
/// dense in some rows only; 8 rows keeps the per-band triangle setup cost negligible.
pub const BAND_ROWS: usize = 8;

/// Barycentric tolerance of the coverage test (see the module docs). Rounding errors of the
/// `f64` edge functions are around `1e-13` for image-sized coordinates, far below it; the
/// overlap it allows is a millionth of a pixel for a 10-pixel triangle.
const EPS: f64 = 1e-9;

/// Errors of the rasteriser.
#[derive(Debug, Error, PartialEq)]
pub enum RenderError {
    /// A triangle refers to a vertex that does not exist.
    #[error("triangle {triangle} refers to vertex {index}, but the mesh has {vertices} vertices")]
    IndexOutOfRange {
        /// Triangle index.
        triangle: usize,
        /// The offending vertex index.
        index: u32,
        /// Number of vertices.
        vertices: usize,
    },
    /// The camera pose has a non-finite component.
    #[error("world_from_camera is not finite: {pose:?}")]
    InvalidPose {
        /// The pose.
        pose: Box<Pose>,
    },
    /// Near and far planes are not `0 < near_m < far_m`, finite.
    #[error(
        "clip planes must satisfy 0 < near_m < far_m (finite), got near_m = {near_m}, far_m = {far_m}"
    )]
    InvalidClip {
        /// Near plane, metres.
        near_m: f64,
        /// Far plane, metres.
        far_m: f64,
    },
    /// A mesh has attribute arrays of the wrong length or another structural problem.
    #[error("invalid mesh: {reason}")]
    InvalidMesh {
        /// What is wrong.
        reason: String,
    },
    /// A requested image size is zero or too large.
    #[error("invalid image size {width}x{height}: expected both in 1..=16384")]
    InvalidSize {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
}

/// Which triangles the rasteriser skips by orientation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CullMode {
    /// Draw both sides.
    None,
    /// Skip triangles whose normal points away from the camera (clockwise seen from it).
    Back,
    /// Skip triangles whose normal points towards the camera (for meshes wound the other way).
    Front,
}

/// Per-frame options of [`Rasterizer::render`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RasterOptions {
    /// Near plane, metres: triangles with a vertex closer than this are skipped.
    pub near_m: f64,
    /// Far plane, metres: pixels beyond it are not written.
    pub far_m: f64,
    /// Orientation culling.
    pub cull: CullMode,
    /// Use rayon (true) or run on the calling thread only (false). The output is identical.
    pub parallel: bool,
}

impl Default for RasterOptions {
    /// `near_m = 1 mm`, `far_m = 10 m`, back-face culling, parallel.
    fn default() -> Self {
        Self {
            near_m: 1e-3,
            far_m: 10.0,
            cull: CullMode::Back,
            parallel: true,
        }
    }
}

/// What the rasteriser writes: one value per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct RasterOutput {
    /// Z-depth (along the optical axis), metres; NaN where no triangle is seen.
    pub depth_m: DepthImage,
    /// Index of the visible triangle, [`NO_TRIANGLE`] where none.
    pub triangle_id: Image<u32>,
    /// Perspective-correct barycentric weights `[b1, b2]` of the triangle's second and third
    /// vertex (`b0 = 1 - b1 - b2`); `[0, 0]` where no triangle is seen.
    pub barycentric: Image<[f32; 2]>,
}

impl RasterOutput {
    /// Buffers for `width x height` pixels.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            depth_m: Image::new(width, height, f32::NAN),
            triangle_id: Image::new(width, height, NO_TRIANGLE),
            barycentric: Image::new(width, height, [0.0; 2]),
        }
    }

    fn reset(&mut self, width: u32, height: u32) {
        self.depth_m.reset(width, height, f32::INFINITY);
        self.triangle_id.reset(width, height, NO_TRIANGLE);
        self.barycentric.reset(width, height, [0.0; 2]);
    }

    /// Interpolates a per-vertex attribute at pixel `(x, y)` of a rendered mesh, `None` where no
    /// triangle is seen.
    pub fn interpolate<const N: usize>(
        &self,
        triangles: &[[u32; 3]],
        attribute: &[[f32; N]],
        x: u32,
        y: u32,
    ) -> Option<[f32; N]> {
        let id = self.triangle_id.get(x, y);
        let tri = triangles.get(id as usize)?;
        let [b1, b2] = self.barycentric.get(x, y);
        let b0 = 1.0 - b1 - b2;
        let a = attribute.get(tri[0] as usize)?;
        let b = attribute.get(tri[1] as usize)?;
        let c = attribute.get(tri[2] as usize)?;
        Some(std::array::from_fn(|k| b0 * a[k] + b1 * b[k] + b2 * c[k]))
    }
}

/// Counts of one rendered frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RasterStats {
    /// Triangles that passed the near-plane, orientation and screen tests.
    pub triangles_drawn: usize,
    /// Pixels covered by some triangle.
    pub pixels_covered: usize,
}

/// One band's slices of the output buffers (depth, ids, barycentrics) and its bin.
type BandSlices<'a> = (
    ((&'a mut [f32], &'a mut [u32]), &'a mut [[f32; 2]]),
    &'a Vec<u32>,
);

/// A vertex in screen space. `inv_z == 0` marks a vertex in front of the near plane.
#[derive(Debug, Clone, Copy, Default)]
struct ScreenVertex {
    x: f64,
    y: f64,
    inv_z: f64,
}

/// A triangle prepared for scan conversion: `l_i(x, y) = edge[i][0] x + edge[i][1] y +
/// edge[i][2]` and the pixel bounding box (inclusive, clipped to the image).
#[derive(Debug, Clone, Copy)]
struct TriangleSetup {
    edge: [[f64; 3]; 3],
    inv_z: [f64; 3],
    x_lo: u32,
    x_hi: u32,
    y_lo: u32,
    y_hi: u32,
    id: u32,
}

/// Bounding spheres of runs of consecutive triangles, for skipping whole parts of a large
/// mesh that are outside the view frustum. Build once per mesh (rest state); `margin_m`
/// inflates every sphere, e.g. by the largest deformation.
#[derive(Debug, Clone, Default)]
pub struct TriangleClusters {
    clusters: Vec<Cluster>,
}

#[derive(Debug, Clone, Copy)]
struct Cluster {
    triangles: (usize, usize),
    vertices: (usize, usize),
    centre: [f64; 3],
    radius_m: f64,
}

impl TriangleClusters {
    /// Groups `triangles` into runs of `per_cluster` consecutive triangles. Culling works
    /// well when consecutive triangles are close in space (a mesh built strip by strip or tile
    /// by tile). Returns an error for out-of-range indices.
    pub fn build(
        vertices: &[[f32; 3]],
        triangles: &[[u32; 3]],
        per_cluster: usize,
        margin_m: f64,
    ) -> Result<Self, RenderError> {
        let n = vertices.len();
        let per = per_cluster.max(1);
        let mut clusters = Vec::with_capacity(triangles.len().div_ceil(per));
        for (c, chunk) in triangles.chunks(per).enumerate() {
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            let (mut v_lo, mut v_hi) = (usize::MAX, 0usize);
            for (k, tri) in chunk.iter().enumerate() {
                for &i in tri {
                    let Some(v) = vertices.get(i as usize) else {
                        return Err(RenderError::IndexOutOfRange {
                            triangle: c * per + k,
                            index: i,
                            vertices: n,
                        });
                    };
                    v_lo = v_lo.min(i as usize);
                    v_hi = v_hi.max(i as usize + 1);
                    for d in 0..3 {
                        lo[d] = lo[d].min(v[d] as f64);
                        hi[d] = hi[d].max(v[d] as f64);
                    }
                }
            }
            let centre = [0, 1, 2].map(|d| 0.5 * (lo[d] + hi[d]));
            let mut r2 = 0.0f64;
            for tri in chunk {
                for &i in tri {
                    let v = vertices[i as usize];
                    let d2: f64 = (0..3).map(|d| (v[d] as f64 - centre[d]).powi(2)).sum();
                    r2 = r2.max(d2);
                }
            }
            clusters.push(Cluster {
                triangles: (c * per, c * per + chunk.len()),
                vertices: (v_lo, v_hi),
                centre,
                radius_m: r2.sqrt() + margin_m.max(0.0),
            });
        }
        Ok(Self { clusters })
    }

    /// Number of clusters.
    pub fn len(&self) -> usize {
        self.clusters.len()
    }

    /// Whether there are no clusters.
    pub fn is_empty(&self) -> bool {
        self.clusters.is_empty()
    }
}

/// The software rasteriser. It owns its scratch buffers (projected vertices, triangle setups,
/// band bins) so rendering a frame allocates nothing once the buffers have grown.
#[derive(Debug, Default)]
pub struct Rasterizer {
    screen: Vec<ScreenVertex>,
    setups: Vec<TriangleSetup>,
    bins: Vec<Vec<u32>>,
    ranges: Vec<(usize, usize)>,
    triangle_ranges: Vec<(usize, usize)>,
}

/// `floor(x)` for `x` already clamped to a small range around the image (the `f64` method is
/// a libm call on baseline x86-64).
#[inline]
fn floor_small(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

#[inline]
fn ceil_small(x: f64) -> i64 {
    -floor_small(-x)
}

impl Rasterizer {
    /// A rasteriser with empty scratch buffers.
    pub fn new() -> Self {
        Self::default()
    }

    /// Renders a [`TriangleMesh`] (vertices in the world frame, metres); see
    /// [`Rasterizer::render`].
    pub fn render_mesh(
        &mut self,
        mesh: &TriangleMesh,
        camera: &PinholeCamera,
        world_from_camera: &Pose,
        options: &RasterOptions,
        out: &mut RasterOutput,
    ) -> Result<RasterStats, RenderError> {
        self.render(
            &mesh.vertices,
            &mesh.triangles,
            None,
            camera,
            world_from_camera,
            options,
            out,
        )
    }

    /// Renders triangles over `vertices` (world frame, metres) seen by `camera` at
    /// `world_from_camera` into `out`, which is resized to the camera's image. With
    /// `clusters` (built for these triangles), clusters outside the view frustum are skipped
    /// without looking at their triangles; the image is the same.
    pub fn render(
        &mut self,
        vertices: &[[f32; 3]],
        triangles: &[[u32; 3]],
        clusters: Option<&TriangleClusters>,
        camera: &PinholeCamera,
        world_from_camera: &Pose,
        options: &RasterOptions,
        out: &mut RasterOutput,
    ) -> Result<RasterStats, RenderError> {
        let (near_m, far_m) = (options.near_m, options.far_m);
        if !(near_m.is_finite() && far_m.is_finite() && near_m > 0.0 && near_m < far_m) {
            return Err(RenderError::InvalidClip { near_m, far_m });
        }
        if !pose_is_finite(world_from_camera) {
            return Err(RenderError::InvalidPose {
                pose: Box::new(*world_from_camera),
            });
        }
        let (width, height) = (camera.width, camera.height);
        if width == 0 || height == 0 || width > 16384 || height > 16384 {
            return Err(RenderError::InvalidSize { width, height });
        }
        if let Some(c) = clusters {
            let covered = c.clusters.last().map_or(0, |l| l.triangles.1);
            let max_vertex = c.clusters.iter().map(|k| k.vertices.1).max().unwrap_or(0);
            if covered != triangles.len() || max_vertex > vertices.len() {
                return Err(RenderError::InvalidMesh {
                    reason: format!(
                        "clusters cover {covered} triangles and {max_vertex} vertices, the mesh has {} and {}",
                        triangles.len(),
                        vertices.len()
                    ),
                });
            }
        }
        out.reset(width, height);
        let camera_from_world = world_from_camera.inverse();
        self.select(
            clusters,
            vertices.len(),
            triangles.len(),
            camera,
            &camera_from_world,
            options,
        );
        self.project(
            vertices,
            camera,
            &camera_from_world,
            near_m,
            options.parallel,
        );
        let drawn = self.bin(triangles, width, height, far_m, options.cull)?;

        let (w, h) = (width as usize, height as usize);
        let band_px = BAND_ROWS * w;
        let setups = &self.setups;
        let clip = (near_m, far_m);
        let band = |(i, (((depth, ids), bary), bin)): (usize, BandSlices<'_>)| {
            let y0 = i * BAND_ROWS;
            let y1 = (y0 + BAND_ROWS).min(h);
            raster_band(setups, bin, w, y0, y1, clip, depth, ids, bary)
        };
        let depth = out.depth_m.data_mut();
        let ids = out.triangle_id.data_mut();
        let bary = out.barycentric.data_mut();
        let covered: usize = if options.parallel {
            depth
                .par_chunks_mut(band_px)
                .zip(ids.par_chunks_mut(band_px))
                .zip(bary.par_chunks_mut(band_px))
                .zip(self.bins.par_iter())
                .enumerate()
                .map(band)
                .sum()
        } else {
            depth
                .chunks_mut(band_px)
                .zip(ids.chunks_mut(band_px))
                .zip(bary.chunks_mut(band_px))
                .zip(self.bins.iter())
                .enumerate()
                .map(band)
                .sum()
        };
        Ok(RasterStats {
            triangles_drawn: drawn,
            pixels_covered: covered,
        })
    }

    /// Chooses the vertex and triangle ranges to process: everything, or the clusters whose
    /// bounding sphere intersects the view frustum (merged into sorted disjoint ranges).
    fn select(
        &mut self,
        clusters: Option<&TriangleClusters>,
        n_vertices: usize,
        n_triangles: usize,
        camera: &PinholeCamera,
        camera_from_world: &Pose,
        options: &RasterOptions,
    ) {
        self.ranges.clear();
        self.triangle_ranges.clear();
        let Some(clusters) = clusters else {
            self.ranges.push((0, n_vertices));
            self.triangle_ranges.push((0, n_triangles));
            return;
        };
        // Side planes of the frustum through the outer pixel edges, as x / z >= a etc.
        let a_l = (-0.5 - camera.cx) / camera.fx;
        let a_r = (camera.width as f64 - 0.5 - camera.cx) / camera.fx;
        let a_t = (-0.5 - camera.cy) / camera.fy;
        let a_b = (camera.height as f64 - 0.5 - camera.cy) / camera.fy;
        let norm = |a: f64| (1.0 + a * a).sqrt();
        let (n_l, n_r, n_t, n_b) = (norm(a_l), norm(a_r), norm(a_t), norm(a_b));
        for c in &clusters.clusters {
            let p = camera_from_world * Point3::from(c.centre);
            let r = c.radius_m;
            let outside = p.z + r < options.near_m
                || p.z - r > options.far_m
                || (p.x - a_l * p.z) / n_l < -r
                || (a_r * p.z - p.x) / n_r < -r
                || (p.y - a_t * p.z) / n_t < -r
                || (a_b * p.z - p.y) / n_b < -r;
            if outside {
                continue;
            }
            self.ranges.push(c.vertices);
            match self.triangle_ranges.last_mut() {
                Some(last) if last.1 == c.triangles.0 => last.1 = c.triangles.1,
                _ => self.triangle_ranges.push(c.triangles),
            }
        }
        self.ranges.sort_unstable();
        let mut merged = 0usize;
        for i in 0..self.ranges.len() {
            let r = self.ranges[i];
            if merged > 0 && r.0 <= self.ranges[merged - 1].1 {
                let last = &mut self.ranges[merged - 1];
                last.1 = last.1.max(r.1);
            } else {
                self.ranges[merged] = r;
                merged += 1;
            }
        }
        self.ranges.truncate(merged);
    }

    fn project(
        &mut self,
        vertices: &[[f32; 3]],
        camera: &PinholeCamera,
        camera_from_world: &Pose,
        near_m: f64,
        parallel: bool,
    ) {
        // A rotation matrix is cheaper to apply than the isometry's quaternion.
        let r = camera_from_world.rotation.to_rotation_matrix().into_inner();
        let t = camera_from_world.translation.vector;
        let cam = *camera;
        let f = |(s, v): (&mut ScreenVertex, &[f32; 3])| {
            let (x, y, z) = (v[0] as f64, v[1] as f64, v[2] as f64);
            let px = r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x;
            let py = r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y;
            let pz = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
            *s = if pz >= near_m && px.is_finite() && py.is_finite() && pz.is_finite() {
                let inv_z = 1.0 / pz;
                ScreenVertex {
                    x: cam.fx * px * inv_z + cam.cx,
                    y: cam.fy * py * inv_z + cam.cy,
                    inv_z,
                }
            } else {
                ScreenVertex::default()
            };
        };
        self.screen.resize(vertices.len(), ScreenVertex::default());
        for &(lo, hi) in &self.ranges {
            let (screen, verts) = (&mut self.screen[lo..hi], &vertices[lo..hi]);
            if parallel {
                screen
                    .par_iter_mut()
                    .zip(verts.par_iter())
                    .with_min_len(4096)
                    .for_each(f);
            } else {
                screen.iter_mut().zip(verts.iter()).for_each(f);
            }
        }
    }

    /// Prepares every drawable triangle and puts it into the bins of the bands its bounding
    /// box touches.
    fn bin(
        &mut self,
        triangles: &[[u32; 3]],
        width: u32,
        height: u32,
        far_m: f64,
        cull: CullMode,
    ) -> Result<usize, RenderError> {
        let bands = (height as usize).div_ceil(BAND_ROWS);
        self.bins.resize_with(bands, Vec::new);
        self.bins.truncate(bands);
        for b in &mut self.bins {
            b.clear();
        }
        self.setups.clear();
        let n = self.screen.len();
        let (max_x, max_y) = ((width - 1) as f64, (height - 1) as f64);
        let inv_far = 1.0 / far_m;
        for &(t_lo, t_hi) in &self.triangle_ranges {
            for (k, tri) in triangles[t_lo..t_hi].iter().enumerate() {
                let t = t_lo + k;
                if let Some(&index) = tri.iter().find(|&&i| i as usize >= n) {
                    return Err(RenderError::IndexOutOfRange {
                        triangle: t,
                        index,
                        vertices: n,
                    });
                }
                let [a, b, c] = tri.map(|i| self.screen[i as usize]);
                if a.inv_z == 0.0 || b.inv_z == 0.0 || c.inv_z == 0.0 {
                    continue;
                }
                if a.inv_z < inv_far && b.inv_z < inv_far && c.inv_z < inv_far {
                    continue;
                }
                let area2 = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
                let keep = match cull {
                    CullMode::None => area2 != 0.0,
                    CullMode::Back => area2 < 0.0,
                    CullMode::Front => area2 > 0.0,
                };
                if !keep || !area2.is_finite() {
                    continue;
                }
                // Clamp before rounding so that far off-screen vertices cannot overflow.
                let x_lo = ceil_small(a.x.min(b.x).min(c.x).max(-1.0)).max(0);
                let x_hi = floor_small(a.x.max(b.x).max(c.x).min(max_x + 1.0)).min(max_x as i64);
                let y_lo = ceil_small(a.y.min(b.y).min(c.y).max(-1.0)).max(0);
                let y_hi = floor_small(a.y.max(b.y).max(c.y).min(max_y + 1.0)).min(max_y as i64);
                if x_lo > x_hi || y_lo > y_hi {
                    continue;
                }
                let inv_area = 1.0 / area2;
                // l_i = E_i / area with E_i the edge function of the edge (p, q) opposite vertex i.
                let edge = |p: ScreenVertex, q: ScreenVertex| {
                    [
                        -(q.y - p.y) * inv_area,
                        (q.x - p.x) * inv_area,
                        ((q.y - p.y) * p.x - (q.x - p.x) * p.y) * inv_area,
                    ]
                };
                let s = self.setups.len() as u32;
                self.setups.push(TriangleSetup {
                    edge: [edge(b, c), edge(c, a), edge(a, b)],
                    inv_z: [a.inv_z, b.inv_z, c.inv_z],
                    x_lo: x_lo as u32,
                    x_hi: x_hi as u32,
                    y_lo: y_lo as u32,
                    y_hi: y_hi as u32,
                    id: t as u32,
                });
                let (band_lo, band_hi) = (y_lo as usize / BAND_ROWS, y_hi as usize / BAND_ROWS);
                for bin in &mut self.bins[band_lo..=band_hi] {
                    bin.push(s);
                }
            }
        }
        Ok(self.setups.len())
    }
}

/// Rasterises the triangles of one band (rows `y0..y1`) into the band's slices and finishes
/// the band (infinite depth becomes NaN). Returns the number of covered pixels.
fn raster_band(
    setups: &[TriangleSetup],
    bin: &[u32],
    w: usize,
    y0: usize,
    y1: usize,
    (near_m, far_m): (f64, f64),
    depth: &mut [f32],
    ids: &mut [u32],
    bary: &mut [[f32; 2]],
) -> usize {
    for &s in bin {
        let t = &setups[s as usize];
        let [e0, e1, e2] = t.edge;
        let [w0, w1, w2] = t.inv_z;
        let y_lo = (t.y_lo as usize).max(y0);
        let y_hi = (t.y_hi as usize).min(y1 - 1);
        let (xs, xe) = (t.x_lo as usize, t.x_hi as usize);
        let xf = xs as f64;
        for y in y_lo..=y_hi {
            let yf = y as f64;
            let mut l0 = e0[0] * xf + e0[1] * yf + e0[2];
            let mut l1 = e1[0] * xf + e1[1] * yf + e1[2];
            let mut l2 = e2[0] * xf + e2[1] * yf + e2[2];
            let row = (y - y0) * w;
            let mut entered = false;
            for x in xs..=xe {
                if l0 >= -EPS && l1 >= -EPS && l2 >= -EPS {
                    entered = true;
                    let inv_z = l0 * w0 + l1 * w1 + l2 * w2;
                    let z = 1.0 / inv_z;
                    let i = row + x;
                    let zf = z as f32;
                    if z >= near_m && z <= far_m && zf < depth[i] {
                        depth[i] = zf;
                        ids[i] = t.id;
                        bary[i] = [(l1 * w1 * z) as f32, (l2 * w2 * z) as f32];
                    }
                } else if entered {
                    // A triangle is convex: once a row leaves it, it does not come back.
                    break;
                }
                l0 += e0[0];
                l1 += e1[0];
                l2 += e2[0];
            }
        }
    }
    let mut covered = 0usize;
    for d in depth.iter_mut() {
        if d.is_infinite() {
            *d = f32::NAN;
        } else {
            covered += 1;
        }
    }
    covered
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn camera() -> PinholeCamera {
        PinholeCamera::new(60.0, 55.0, 47.5, 39.5, 96, 80).expect("valid")
    }

    /// A plane `n . p = d` in the camera frame, made of two large triangles facing the camera.
    fn plane_mesh(normal: Vector3<f64>, d: f64) -> TriangleMesh {
        let n = normal.normalize();
        let centre = n * d;
        let t1 = n.cross(&Vector3::new(0.3, 1.0, 0.1)).normalize();
        let t2 = n.cross(&t1);
        let s = 1.5 * d;
        let corner = |a: f64, b: f64| {
            let p = centre + t1 * a * s + t2 * b * s;
            [p.x as f32, p.y as f32, p.z as f32]
        };
        let mut mesh = TriangleMesh {
            vertices: vec![
                corner(-1.0, -1.0),
                corner(1.0, -1.0),
                corner(1.0, 1.0),
                corner(-1.0, 1.0),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        };
        // Wind towards the camera (normal pointing to the origin).
        let v = |i: usize| {
            Vector3::new(
                mesh.vertices[i][0] as f64,
                mesh.vertices[i][1] as f64,
                mesh.vertices[i][2] as f64,
            )
        };
        let face = (v(1) - v(0)).cross(&(v(2) - v(0)));
        if face.dot(&v(0)) > 0.0 {
            mesh.triangles = vec![[0, 2, 1], [0, 3, 2]];
        }
        mesh
    }

    #[test]
    fn plane_depth_is_exact() {
        let cam = camera();
        let normal = Vector3::new(0.2, -0.3, -1.0);
        let d = -0.05; // plane n.p = d with n pointing back to the camera
        let mesh = plane_mesh(normal, d);
        let pose = Pose::identity();
        let mut r = Rasterizer::new();
        let mut out = RasterOutput::new(1, 1);
        let stats = r
            .render_mesh(&mesh, &cam, &pose, &RasterOptions::default(), &mut out)
            .expect("renders");
        assert!(
            stats.pixels_covered > 7000,
            "the plane fills most of the view"
        );
        let n = normal.normalize();
        let mut worst = 0.0f64;
        for y in 0..80 {
            for x in 0..96 {
                // The ray through pixel (x, y) is r = (xn, yn, 1) z; the plane gives z = d / (n.r).
                let ray = Vector3::new(
                    (x as f64 - cam.cx) / cam.fx,
                    (y as f64 - cam.cy) / cam.fy,
                    1.0,
                );
                let z = d / n.dot(&ray);
                let got = out.depth_m.get(x, y) as f64;
                if got.is_nan() {
                    continue;
                }
                worst = worst.max((got - z).abs() / z);
            }
        }
        // f32 storage rounds to 6e-8 relative; the f64 arithmetic adds far less.
        assert!(worst < 1e-6, "worst relative depth error {worst}");
    }

    #[test]
    fn triangle_coverage_and_barycentrics() {
        let cam = camera();
        // A triangle at z = 1 with vertices exactly on pixel centres (10, 10), (50, 10), (10, 60).
        let p = |u: f64, v: f64, z: f64| {
            let q = cam.unproject(u, v, z);
            [q.x as f32, q.y as f32, q.z as f32]
        };
        let mesh = TriangleMesh {
            vertices: vec![p(10.0, 10.0, 1.0), p(10.0, 60.0, 2.0), p(50.0, 10.0, 1.5)],
            triangles: vec![[0, 1, 2]],
            ..Default::default()
        };
        let mut r = Rasterizer::new();
        let mut out = RasterOutput::new(1, 1);
        let opts = RasterOptions::default();
        r.render_mesh(&mesh, &cam, &Pose::identity(), &opts, &mut out)
            .expect("renders");
        assert_eq!(out.triangle_id.get(10, 10), 0, "vertex pixels are covered");
        assert_eq!(out.triangle_id.get(20, 20), 0);
        assert_eq!(out.triangle_id.get(49, 50), NO_TRIANGLE);
        assert!(out.depth_m.get(60, 70).is_nan());
        assert!((out.depth_m.get(10, 10) - 1.0).abs() < 1e-6);
        // Interpolating the vertex positions gives back the unprojected pixel.
        for (x, y) in [(12u32, 14u32), (20, 30), (30, 15)] {
            let q = out
                .interpolate(&mesh.triangles, &mesh.vertices, x, y)
                .expect("covered");
            let z = out.depth_m.get(x, y);
            let expect = cam.unproject(x as f64, y as f64, z as f64);
            for k in 0..3 {
                assert!(
                    (q[k] as f64 - expect[k]).abs() < 1e-5,
                    "{q:?} vs {expect:?}"
                );
            }
        }
        // The reversed winding is culled as a back face, drawn without culling.
        let mut flipped = mesh.clone();
        flipped.triangles = vec![[0, 2, 1]];
        let s = r
            .render_mesh(&flipped, &cam, &Pose::identity(), &opts, &mut out)
            .expect("renders");
        assert_eq!(s.pixels_covered, 0);
        let none = RasterOptions {
            cull: CullMode::None,
            ..opts
        };
        let s = r
            .render_mesh(&flipped, &cam, &Pose::identity(), &none, &mut out)
            .expect("renders");
        assert!(s.pixels_covered > 900);
    }

    #[test]
    fn shared_edges_leave_no_holes_and_threads_agree() {
        // A fan of thin triangles around a centre: every pixel strictly inside the fan's
        // polygon must be covered exactly once by the z-test winner.
        let cam = camera();
        let mut mesh = TriangleMesh::default();
        let z = 0.7;
        let c = cam.unproject(47.3, 39.1, z);
        mesh.vertices.push([c.x as f32, c.y as f32, c.z as f32]);
        let k = 37;
        for i in 0..k {
            let a = i as f64 / k as f64 * std::f64::consts::TAU;
            let q = cam.unproject(47.3 + 200.0 * a.cos(), 39.1 + 200.0 * a.sin(), z);
            mesh.vertices.push([q.x as f32, q.y as f32, q.z as f32]);
        }
        for i in 0..k {
            mesh.triangles
                .push([0, 1 + ((i + 1) % k) as u32, 1 + i as u32]);
        }
        let mut r = Rasterizer::new();
        let mut par = RasterOutput::new(1, 1);
        let mut seq = RasterOutput::new(1, 1);
        let opts = RasterOptions {
            cull: CullMode::None,
            ..Default::default()
        };
        let s = r
            .render_mesh(&mesh, &cam, &Pose::identity(), &opts, &mut par)
            .expect("renders");
        assert_eq!(s.pixels_covered, 96 * 80, "no holes along the shared edges");
        let single = RasterOptions {
            parallel: false,
            ..opts
        };
        r.render_mesh(&mesh, &cam, &Pose::identity(), &single, &mut seq)
            .expect("renders");
        assert_eq!(par, seq);
    }

    #[test]
    fn near_plane_and_errors() {
        let cam = camera();
        let mesh = plane_mesh(Vector3::new(0.0, 0.0, -1.0), -0.05);
        let mut r = Rasterizer::new();
        let mut out = RasterOutput::new(1, 1);
        // Moving the camera behind the plane: every triangle has vertices behind it.
        let pose = Pose::from_parts(Translation3::new(0.0, 0.0, 0.2), UnitQuaternion::identity());
        let s = r
            .render_mesh(&mesh, &cam, &pose, &RasterOptions::default(), &mut out)
            .expect("renders");
        assert_eq!(s.pixels_covered, 0);
        let bad = RasterOptions {
            near_m: 0.0,
            ..Default::default()
        };
        assert!(matches!(
            r.render_mesh(&mesh, &cam, &Pose::identity(), &bad, &mut out),
            Err(RenderError::InvalidClip { .. })
        ));
        let mut broken = mesh.clone();
        broken.triangles.push([0, 1, 7]);
        assert!(matches!(
            r.render_mesh(
                &broken,
                &cam,
                &Pose::identity(),
                &RasterOptions::default(),
                &mut out
            ),
            Err(RenderError::IndexOutOfRange {
                triangle: 2,
                index: 7,
                ..
            })
        ));
        let nan_pose = Pose::from_parts(
            Translation3::new(f64::NAN, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        assert!(matches!(
            r.render_mesh(&mesh, &cam, &nan_pose, &RasterOptions::default(), &mut out),
            Err(RenderError::InvalidPose { .. })
        ));
    }

    proptest::proptest! {
        #![proptest_config(proptest::test_runner::Config { cases: 48, ..Default::default() })]
        /// Any triangle in front of the camera: every covered pixel's depth is the exact ray /
        /// plane intersection, and interpolating the vertex positions with the stored
        /// barycentrics gives the point seen at that pixel.
        #[test]
        fn random_triangles_are_exact(
            a in (-0.6f64..0.6, -0.6f64..0.6, 0.05f64..2.0),
            b in (-0.6f64..0.6, -0.6f64..0.6, 0.05f64..2.0),
            c in (-0.6f64..0.6, -0.6f64..0.6, 0.05f64..2.0),
        ) {
            let cam = camera();
            let p = |(x, y, z): (f64, f64, f64)| [(x * z) as f32, (y * z) as f32, z as f32];
            let mesh = TriangleMesh {
                vertices: vec![p(a), p(b), p(c)],
                triangles: vec![[0, 1, 2]],
                ..Default::default()
            };
            let v = |i: usize| Vector3::new(mesh.vertices[i][0] as f64, mesh.vertices[i][1] as f64, mesh.vertices[i][2] as f64);
            let normal = (v(1) - v(0)).cross(&(v(2) - v(0)));
            proptest::prop_assume!(normal.norm() > 1e-4);
            let opts = RasterOptions { cull: CullMode::None, ..Default::default() };
            let mut out = RasterOutput::new(1, 1);
            Rasterizer::new().render_mesh(&mesh, &cam, &Pose::identity(), &opts, &mut out).expect("renders");
            for y in 0..cam.height {
                for x in 0..cam.width {
                    let z = out.depth_m.get(x, y) as f64;
                    if z.is_nan() {
                        proptest::prop_assert_eq!(out.triangle_id.get(x, y), NO_TRIANGLE);
                        continue;
                    }
                    let ray = Vector3::new((x as f64 - cam.cx) / cam.fx, (y as f64 - cam.cy) / cam.fy, 1.0);
                    let expect = normal.dot(&v(0)) / normal.dot(&ray);
                    // Relative 1e-5: f32 storage, plus grazing planes amplifying rounding.
                    proptest::prop_assert!((z - expect).abs() <= 1e-5 * expect, "({x}, {y}): {z} vs {expect}");
                    let q = out.interpolate(&mesh.triangles, &mesh.vertices, x, y).expect("covered");
                    let seen = ray * z;
                    for k in 0..3 {
                        proptest::prop_assert!((q[k] as f64 - seen[k]).abs() <= 1e-4 * z.max(1.0));
                    }
                }
            }
        }
    }
}
