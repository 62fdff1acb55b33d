//! The overview picture `edam render` draws: a mesh, shaded, with the camera path on it.
//!
//! A virtual camera is placed automatically so that the bounding sphere of the mesh and the
//! path fills the view. With a path, it looks along the cameras' mean viewing direction
//! tilted towards their "up" side (so a surface seen by the endoscope is seen from the same
//! side, obliquely): by 35 degrees when the cameras moved sideways, up to 75 degrees (a side
//! view) when they moved forward along their view direction, as in a tube. Without a path it
//! takes a 3/4 view. The mesh is rasterised at `supersample` times the size (anti-aliasing),
//! shaded with a headlight and a key light from the upper left over the vertex colours (or a
//! neutral tissue tone), given dark silhouette lines and a slight depth fog, and box-filtered
//! down. With a path, faces are culled by orientation so that the side the cameras saw is
//! drawn and the other is cut away (a tube shows its inside); the orientation is detected
//! from the cameras' positions, so meshes wound either way work.
//!
//! The camera path is drawn on top as an anti-aliased polyline whose colour runs from blue
//! (first frame) through green to yellow (last frame), dimmed where the surface hides it,
//! with small frustums every few poses and markers at the start and end.

use nalgebra::{Point3, Rotation3, UnitQuaternion, Vector3};

use super::raster::{CullMode, NO_TRIANGLE, RasterOptions, RasterOutput, Rasterizer, RenderError};
use crate::geometry::{PinholeCamera, Pose, TriangleMesh};
use crate::image::{Image, Rgb8Image};

/// Options of [`render_overview`].
#[derive(Debug, Clone, PartialEq)]
pub struct ViewOptions {
    /// Output width, pixels. Default 1280.
    pub width: u32,
    /// Output height, pixels. Default 960.
    pub height: u32,
    /// Draw a frustum every this many poses; 0 chooses about 12 along the path. Default 0.
    pub frustum_every: usize,
    /// Supersampling factor per axis (1 to 4). Default 2.
    pub supersample: u32,
    /// Run the rasteriser on rayon. Default true.
    pub parallel: bool,
}

impl Default for ViewOptions {
    fn default() -> Self {
        Self {
            width: 1280,
            height: 960,
            frustum_every: 0,
            supersample: 2,
            parallel: true,
        }
    }
}

/// The virtual camera of an overview: intrinsics and pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewCamera {
    /// Intrinsics at the output size.
    pub camera: PinholeCamera,
    /// Pose of the virtual camera.
    pub world_from_camera: Pose,
    /// Orientation culling chosen for the mesh.
    pub cull: CullMode,
    /// Radius of the bounding sphere of the mesh and the path, metres.
    pub radius_m: f64,
}

/// Horizontal field of view of the virtual camera, radians (50 degrees).
const FOV_X: f64 = 0.8727;

fn look_at(forward: &Vector3<f64>, down_hint: &Vector3<f64>) -> UnitQuaternion<f64> {
    let z = forward.normalize();
    let mut x = down_hint.cross(&z);
    if x.norm() < 1e-6 {
        x = Vector3::x().cross(&z);
        if x.norm() < 1e-6 {
            x = Vector3::y().cross(&z);
        }
    }
    let x = x.normalize();
    let y = z.cross(&x);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        nalgebra::Matrix3::from_columns(&[x, y, z]),
    ))
}

/// Places the virtual camera for a mesh and an optional camera path (see the module docs).
pub fn view_camera(
    mesh: &TriangleMesh,
    path: &[Pose],
    width: u32,
    height: u32,
) -> Result<ViewCamera, RenderError> {
    if width == 0 || height == 0 || width > 16384 || height > 16384 {
        return Err(RenderError::InvalidSize { width, height });
    }
    let finite = |p: &Vector3<f64>| p.iter().all(|v| v.is_finite());
    let mut points: Vec<Vector3<f64>> = mesh
        .vertices
        .iter()
        .map(|v| Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64))
        .filter(finite)
        .collect();
    let path: Vec<&Pose> = path
        .iter()
        .filter(|p| {
            finite(&p.translation.vector) && p.rotation.coords.iter().all(|v| v.is_finite())
        })
        .collect();
    points.extend(path.iter().map(|p| p.translation.vector));
    if points.is_empty() {
        return Err(RenderError::InvalidMesh {
            reason: "nothing to draw: no finite vertex and no camera pose".into(),
        });
    }
    // Subsample large meshes for the framing; every path point counts.
    let step = (points.len() / 50_000).max(1);
    let sample: Vec<Vector3<f64>> = points.iter().step_by(step).copied().collect();
    let mean = sample.iter().sum::<Vector3<f64>>() / sample.len() as f64;
    // The long axis (principal component) of what is drawn is laid horizontally.
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in &sample {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let eigen = cov.symmetric_eigen();
    let imax = eigen.eigenvalues.imax();
    let long_axis: Vector3<f64> = eigen.eigenvectors.column(imax).into_owned();
    let (preferred, down, tilt, yaw) = if path.is_empty() {
        // 3/4 view in an optical world frame (y down): from the upper left, in front.
        (
            Vector3::new(0.45, 0.55, 1.0).normalize(),
            Vector3::y(),
            0.0,
            0.0,
        )
    } else {
        let mut f = Vector3::zeros();
        let mut d = Vector3::zeros();
        for p in &path {
            f += p.rotation * Vector3::z();
            d += p.rotation * Vector3::y();
        }
        let f = if f.norm() > 1e-9 {
            f.normalize()
        } else {
            Vector3::z()
        };
        let d = d - f * f.dot(&d);
        let d = if d.norm() > 1e-9 {
            d.normalize()
        } else {
            look_at(&f, &Vector3::y()) * Vector3::y()
        };
        // How much of the motion is along the view direction: forward motion (a tube) asks
        // for a view from the cameras' up side, sideways motion (a surface) for a view from
        // behind the cameras; both tilted so that depth reads.
        let first = path[0].translation.vector;
        let last = path[path.len() - 1].translation.vector;
        let extent = path
            .iter()
            .map(|p| (p.translation.vector - first).norm())
            .fold(0.0f64, f64::max);
        let along = if extent > 1e-9 {
            ((last - first).dot(&f).abs() / extent).min(1.0)
        } else {
            0.0
        };
        let preferred = (f * (1.0 - along) + d * along).normalize();
        (
            preferred,
            d,
            (35.0 * (1.0 - along)).to_radians(),
            (22.0 * along).to_radians(),
        )
    };
    // Look across the long axis, then tilt about it towards the cameras' down direction.
    let mut view = preferred - long_axis * long_axis.dot(&preferred);
    if view.norm() < 1e-6 {
        view = preferred;
    }
    let view = view.normalize();
    let axis = nalgebra::Unit::new_normalize(if long_axis.cross(&view).norm() > 1e-9 {
        long_axis
    } else {
        Vector3::x()
    });
    let a = Rotation3::from_axis_angle(&axis, tilt) * view;
    let b = Rotation3::from_axis_angle(&axis, -tilt) * view;
    let forward = if a.dot(&down) >= b.dot(&down) { a } else { b };
    // A tube seen from the side reads better a little from its end: turn about the down axis.
    let forward = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(down), yaw) * forward;
    // Image x along the long axis, image y as close to the cameras' down as possible.
    let mut x = long_axis - forward * forward.dot(&long_axis);
    if x.norm() < 1e-6 {
        x = down.cross(&forward);
    }
    let mut x = x.normalize();
    if forward.cross(&x).dot(&down) < 0.0 {
        x = -x;
    }
    let y = forward.cross(&x);
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        nalgebra::Matrix3::from_columns(&[x, y, forward]),
    ));
    let fx = 0.5 * width as f64 / (0.5 * FOV_X).tan();
    // Frame tightly: centre the extent across the view, then back off until every point is
    // inside the image with a margin.
    let in_view: Vec<Vector3<f64>> = sample
        .iter()
        .chain(path.iter().map(|p| &p.translation.vector))
        .map(|p| rotation.inverse() * (p - mean))
        .collect();
    let (mut lo, mut hi) = (in_view[0], in_view[0]);
    for q in &in_view {
        lo = lo.inf(q);
        hi = hi.sup(q);
    }
    let shift = Vector3::new(0.5 * (lo.x + hi.x), 0.5 * (lo.y + hi.y), 0.0);
    let (tx, ty) = (
        0.5 * width as f64 / fx / 1.08,
        0.5 * height as f64 / fx / 1.08,
    );
    let mut distance = 0.0f64;
    for q in &in_view {
        let r = q - shift;
        distance = distance.max(r.x.abs() / tx - r.z).max(r.y.abs() / ty - r.z);
    }
    let radius = in_view
        .iter()
        .map(|q| (q - shift).norm())
        .fold(1e-3, f64::max);
    let distance = distance.max(0.1 * radius);
    let centre = mean + rotation * shift;
    let position = centre - forward * distance;
    let camera = PinholeCamera::new(
        fx,
        fx,
        0.5 * (width as f64 - 1.0),
        0.5 * (height as f64 - 1.0),
        width,
        height,
    )
    .map_err(|e| RenderError::InvalidMesh {
        reason: e.to_string(),
    })?;
    let cull = if path.is_empty() {
        CullMode::None
    } else {
        orientation(mesh, &path)
    };
    Ok(ViewCamera {
        camera,
        world_from_camera: Pose::from_parts(position.into(), rotation),
        cull,
        radius_m: radius,
    })
}

/// Back-face culling if the triangles' normals point to the nearest camera on the whole (the
/// side the cameras saw), front-face culling if they point away.
fn orientation(mesh: &TriangleMesh, path: &[&Pose]) -> CullMode {
    let step = (mesh.triangles.len() / 2000).max(1);
    let mut vote = 0.0f64;
    for tri in mesh.triangles.iter().step_by(step) {
        let Some([a, b, c]) = tri
            .iter()
            .map(|&i| {
                mesh.vertices
                    .get(i as usize)
                    .map(|v| Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            })
            .collect::<Option<Vec<_>>>()
            .map(|v| [v[0], v[1], v[2]])
        else {
            continue;
        };
        let n = (b - a).cross(&(c - a));
        let centroid = (a + b + c) / 3.0;
        let nearest = path.iter().map(|p| p.translation.vector).min_by(|p, q| {
            (p - centroid)
                .norm_squared()
                .total_cmp(&(q - centroid).norm_squared())
        });
        if let Some(cam) = nearest {
            let to_cam = cam - centroid;
            if n.norm() > 0.0 && to_cam.norm() > 0.0 {
                vote += n.dot(&to_cam).signum();
            }
        }
    }
    if vote >= 0.0 {
        CullMode::Back
    } else {
        CullMode::Front
    }
}

/// Colour along the path, `s` in `[0, 1]`: blue, teal, green, yellow (a viridis-like ramp).
fn path_colour(s: f64) -> [f32; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [0.23, 0.32, 0.95],
        [0.10, 0.62, 0.90],
        [0.15, 0.80, 0.55],
        [0.60, 0.90, 0.20],
        [1.00, 0.85, 0.10],
    ];
    let x = s.clamp(0.0, 1.0) as f32 * (STOPS.len() - 1) as f32;
    let i = (x as usize).min(STOPS.len() - 2);
    let a = x - i as f32;
    std::array::from_fn(|k| STOPS[i][k] + a * (STOPS[i + 1][k] - STOPS[i][k]))
}

/// A linear RGB canvas with the depth of the mesh (virtual camera z, metres, NaN = none).
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<[f32; 3]>,
    depth: Vec<f32>,
}

impl Canvas {
    /// Blends an anti-aliased segment from `a` to `b` (pixel coordinates with their camera
    /// depth) of half-width `r` pixels; where the mesh is in front, the alpha is multiplied
    /// by `hidden_alpha`.
    fn segment(
        &mut self,
        a: (f64, f64, f64),
        b: (f64, f64, f64),
        r: f64,
        colour: [f32; 3],
        alpha: f32,
        hidden_alpha: f32,
    ) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len2 = dx * dx + dy * dy;
        let reach = r + 1.0;
        let x0 = (a.0.min(b.0) - reach).floor().max(0.0) as usize;
        let x1 = (a.0.max(b.0) + reach).ceil().min(self.w as f64 - 1.0);
        let y0 = (a.1.min(b.1) - reach).floor().max(0.0) as usize;
        let y1 = (a.1.max(b.1) + reach).ceil().min(self.h as f64 - 1.0);
        if x1 < 0.0 || y1 < 0.0 {
            return;
        }
        for y in y0..=y1 as usize {
            for x in x0..=x1 as usize {
                let (px, py) = (x as f64, y as f64);
                let u = if len2 > 0.0 {
                    (((px - a.0) * dx + (py - a.1) * dy) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (qx, qy) = (a.0 + u * dx - px, a.1 + u * dy - py);
                let d = (qx * qx + qy * qy).sqrt();
                let coverage = (r + 0.5 - d).clamp(0.0, 1.0) as f32;
                if coverage <= 0.0 {
                    continue;
                }
                // 1/z is affine along the projected segment.
                let z = 1.0 / ((1.0 - u) / a.2 + u / b.2);
                let i = y * self.w + x;
                let surface = self.depth[i];
                let visible = !(surface.is_finite() && (surface as f64) < z * 0.995);
                let k = coverage * alpha * if visible { 1.0 } else { hidden_alpha };
                let p = &mut self.rgb[i];
                for c in 0..3 {
                    p[c] += k * (colour[c] - p[c]);
                }
            }
        }
    }

    fn disc(&mut self, c: (f64, f64), r: f64, colour: [f32; 3]) {
        self.segment((c.0, c.1, 1e-9), (c.0, c.1, 1e-9), r, colour, 1.0, 1.0);
    }
}

/// Renders the overview picture of `mesh` (world frame) with the camera `path`
/// (`world_from_camera` per pose, may be empty).
pub fn render_overview(
    mesh: &TriangleMesh,
    path: &[Pose],
    options: &ViewOptions,
) -> Result<Rgb8Image, RenderError> {
    let view = view_camera(mesh, path, options.width, options.height)?;
    render_view(mesh, path, &view, options)
}

/// Renders `mesh` with the camera `path` as [`render_overview`] does, but seen by `view`
/// (at `view.camera`'s size; `options.width` and `height` are not used): e.g. from one of the
/// endoscope's own poses, with its intrinsics.
pub fn render_view(
    mesh: &TriangleMesh,
    path: &[Pose],
    view: &ViewCamera,
    options: &ViewOptions,
) -> Result<Rgb8Image, RenderError> {
    mesh.validate()
        .map_err(|reason| RenderError::InvalidMesh { reason })?;
    let ss = options.supersample.clamp(1, 4);
    let (width, height) = (view.camera.width, view.camera.height);
    if width == 0 || height == 0 || width > 16384 || height > 16384 {
        return Err(RenderError::InvalidSize { width, height });
    }
    let (w, h) = (width as usize, height as usize);
    let big = view.camera.resized(width * ss, height * ss);
    let radius = {
        let c = view.world_from_camera.translation.vector;
        mesh.vertices
            .iter()
            .map(|v| (Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64) - c).norm())
            .chain(path.iter().map(|p| (p.translation.vector - c).norm()))
            .filter(|d| d.is_finite())
            .fold(0.0f64, f64::max)
    };
    let far_m = (2.0 * radius).max(1e-2);
    let options_raster = RasterOptions {
        near_m: far_m * 1e-4,
        far_m,
        cull: view.cull,
        parallel: options.parallel,
    };
    let mut raster = RasterOutput::new(1, 1);
    Rasterizer::new().render_mesh(
        mesh,
        &big,
        &view.world_from_camera,
        &options_raster,
        &mut raster,
    )?;

    // Shade at the supersampled size.
    let (bw, bh) = (w * ss as usize, h * ss as usize);
    let camera_from_world = view.world_from_camera.inverse();
    let rot = camera_from_world.rotation.to_rotation_matrix();
    let key = Vector3::new(-0.45, -0.75, -0.5).normalize();
    let (z_near, z_far) = raster
        .depth_m
        .data()
        .iter()
        .filter(|d| d.is_finite())
        .fold((f32::INFINITY, 0.0f32), |(lo, hi), &d| {
            (lo.min(d), hi.max(d))
        });
    let background = |y: usize| {
        let t = y as f32 / bh.max(1) as f32;
        [0.020 + 0.02 * t, 0.025 + 0.025 * t, 0.045 + 0.03 * t]
    };
    let mut big_rgb = vec![[0.0f32; 3]; bw * bh];
    for y in 0..bh {
        for x in 0..bw {
            let i = y * bw + x;
            let id = raster.triangle_id.data()[i];
            if id == NO_TRIANGLE {
                big_rgb[i] = background(y);
                continue;
            }
            let tri = mesh.triangles[id as usize];
            let [b1, b2] = raster.barycentric.data()[i];
            let b0 = 1.0 - b1 - b2;
            let vert = |k: usize| {
                let v = mesh.vertices[tri[k] as usize];
                Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
            };
            let face = (vert(1) - vert(0)).cross(&(vert(2) - vert(0)));
            let n_world = if mesh.normals.len() == mesh.vertices.len() {
                let n = |k: usize| {
                    let v = mesh.normals[tri[k] as usize];
                    Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
                };
                let s = n(0) * b0 as f64 + n(1) * b1 as f64 + n(2) * b2 as f64;
                if s.norm() > 1e-12 { s } else { face }
            } else {
                face
            };
            let mut n = rot * n_world;
            let len = n.norm();
            if len > 0.0 {
                n /= len;
            }
            let z = raster.depth_m.data()[i] as f64;
            let p = Vector3::new(
                (x as f64 - big.cx) / big.fx * z,
                (y as f64 - big.cy) / big.fy * z,
                z,
            );
            let view_dir = -p.normalize();
            // Two-sided: light the side we look at.
            if n.dot(&view_dir) < 0.0 {
                n = -n;
            }
            let albedo: [f32; 3] = if mesh.colors.len() == mesh.vertices.len() {
                let c =
                    |k: usize| mesh.colors[tri[k] as usize].map(|v| (v as f32 / 255.0).powf(2.2));
                let (c0, c1, c2) = (c(0), c(1), c(2));
                std::array::from_fn(|k| b0 * c0[k] + b1 * c1[k] + b2 * c2[k])
            } else {
                [0.62, 0.45, 0.42]
            };
            let head = n.dot(&view_dir).max(0.0);
            let key_l = n.dot(&(-key)).max(0.0);
            let light = (0.18 + 0.62 * head + 0.35 * key_l) as f32;
            // A touch of fog with depth separates near from far.
            let fog = if z_far > z_near {
                0.35 * ((z as f32 - z_near) / (z_far - z_near)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let bg = background(y);
            big_rgb[i] = std::array::from_fn(|k| (albedo[k] * light) * (1.0 - fog) + bg[k] * fog);
        }
    }
    // Silhouette lines: darken where the depth jumps between neighbours.
    let depth = raster.depth_m.data();
    let mut shaded = big_rgb.clone();
    for y in 1..bh.saturating_sub(1) {
        for x in 1..bw.saturating_sub(1) {
            let i = y * bw + x;
            let d = depth[i];
            let mut edge = false;
            for j in [i - 1, i + 1, i - bw, i + bw] {
                let e = depth[j];
                edge |= d.is_finite() != e.is_finite()
                    || (d.is_finite() && (d - e).abs() > 0.02 * d.min(e));
            }
            if edge && d.is_finite() {
                shaded[i] = shaded[i].map(|c| c * 0.35);
            }
        }
    }
    // Box filter down to the output size; keep the nearest depth of each block.
    let mut canvas = Canvas {
        w,
        h,
        rgb: vec![[0.0; 3]; w * h],
        depth: vec![f32::NAN; w * h],
    };
    let s = ss as usize;
    let inv = 1.0 / (s * s) as f32;
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0.0f32; 3];
            let mut nearest = f32::INFINITY;
            for dy in 0..s {
                for dx in 0..s {
                    let i = (y * s + dy) * bw + x * s + dx;
                    for k in 0..3 {
                        acc[k] += shaded[i][k];
                    }
                    if depth[i].is_finite() {
                        nearest = nearest.min(depth[i]);
                    }
                }
            }
            canvas.rgb[y * w + x] = acc.map(|c| c * inv);
            canvas.depth[y * w + x] = if nearest.is_finite() {
                nearest
            } else {
                f32::NAN
            };
        }
    }
    // The camera path, its frustums and end markers.
    let cam = view.camera;
    let project = |p: &Vector3<f64>| {
        let q = camera_from_world * Point3::from(*p);
        (q.z > options_raster.near_m).then(|| {
            (
                cam.fx * q.x / q.z + cam.cx,
                cam.fy * q.y / q.z + cam.cy,
                q.z,
            )
        })
    };
    let n = path.len();
    if n > 0 {
        let every = if options.frustum_every > 0 {
            options.frustum_every
        } else {
            (n / 12).max(1)
        };
        let scale = w as f64 / 1280.0;
        let size = 0.06 * view.radius_m;
        for (k, pose) in path.iter().enumerate().step_by(every) {
            let colour = path_colour(k as f64 / (n.max(2) - 1) as f64);
            let apex = pose.translation.vector;
            let corner = |sx: f64, sy: f64| {
                pose.rotation * Vector3::new(0.55 * sx, 0.42 * sy, 1.0) * size + apex
            };
            let corners = [
                corner(-1.0, -1.0),
                corner(1.0, -1.0),
                corner(1.0, 1.0),
                corner(-1.0, 1.0),
            ];
            let mut lines: Vec<(Vector3<f64>, Vector3<f64>)> =
                corners.iter().map(|c| (apex, *c)).collect();
            for i in 0..4 {
                lines.push((corners[i], corners[(i + 1) % 4]));
            }
            for (a, b) in lines {
                if let (Some(pa), Some(pb)) = (project(&a), project(&b)) {
                    canvas.segment(pa, pb, 0.9 * scale, colour, 0.9, 0.35);
                }
            }
        }
        for pass in 0..2 {
            for k in 1..n {
                let (a, b) = (path[k - 1].translation.vector, path[k].translation.vector);
                let (Some(pa), Some(pb)) = (project(&a), project(&b)) else {
                    continue;
                };
                if pass == 0 {
                    // A dark halo under the line keeps it readable on bright tissue.
                    canvas.segment(pa, pb, 2.6 * scale, [0.0; 3], 0.45, 0.2);
                } else {
                    let colour = path_colour(k as f64 / (n.max(2) - 1) as f64);
                    canvas.segment(pa, pb, 1.4 * scale, colour, 1.0, 0.35);
                }
            }
        }
        for (k, fill) in [(0usize, path_colour(0.0)), (n - 1, path_colour(1.0))] {
            if let Some(p) = project(&path[k].translation.vector) {
                canvas.disc((p.0, p.1), 6.0 * scale, [1.0; 3]);
                canvas.disc((p.0, p.1), 4.2 * scale, fill);
            }
        }
    }
    let data = canvas
        .rgb
        .iter()
        .map(|c| c.map(|v| (255.0 * v.clamp(0.0, 1.0).powf(1.0 / 2.2) + 0.5) as u8))
        .collect();
    Image::from_vec(width, height, data).map_err(|e| RenderError::InvalidMesh {
        reason: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    fn quad() -> TriangleMesh {
        // A 10 cm square in the plane z = 0.1, facing the origin (normal -z).
        TriangleMesh {
            vertices: vec![
                [-0.05, -0.05, 0.1],
                [0.05, -0.05, 0.1],
                [0.05, 0.05, 0.1],
                [-0.05, 0.05, 0.1],
            ],
            triangles: vec![[0, 2, 1], [0, 3, 2]],
            colors: vec![[200, 80, 70]; 4],
            ..Default::default()
        }
    }

    #[test]
    fn overview_draws_mesh_and_path() {
        let mesh = quad();
        let path: Vec<Pose> = (0..20)
            .map(|i| {
                Pose::from_parts(
                    Translation3::new(-0.02 + 0.002 * i as f64, 0.0, 0.0),
                    UnitQuaternion::identity(),
                )
            })
            .collect();
        let options = ViewOptions {
            width: 160,
            height: 120,
            ..Default::default()
        };
        let view = view_camera(&mesh, &path, 160, 120).expect("camera");
        // The quad's normal points to the cameras: draw front faces, cut the back away.
        assert_eq!(view.cull, CullMode::Back);
        let img = render_overview(&mesh, &path, &options).expect("renders");
        assert_eq!(img.size(), (160, 120));
        // The reddish quad is in the picture, and so is the path's colour ramp.
        let reddish = img
            .data()
            .iter()
            .filter(|p| p[0] as i32 > p[1] as i32 + 40 && p[0] > 80)
            .count();
        assert!(reddish > 1000, "{reddish} reddish pixels");
        let bluish = img
            .data()
            .iter()
            .filter(|p| p[2] as i32 > p[0] as i32 + 60)
            .count();
        assert!(bluish > 10, "{bluish} path pixels");
        // Without a path: a 3/4 view, two-sided.
        let alone = view_camera(&mesh, &[], 160, 120).expect("camera");
        assert_eq!(alone.cull, CullMode::None);
        assert!(render_overview(&mesh, &[], &options).is_ok());
        assert!(matches!(
            render_overview(&TriangleMesh::default(), &[], &options),
            Err(RenderError::InvalidMesh { .. })
        ));
    }
}
