//! The two scenes' surfaces (as meshes in a scene frame) and their camera paths.
//!
//! **Tube.** A centreline is integrated as a curve with a Bishop (rotation-minimising) frame
//! `(T, N1, N2)`, `dT/ds = k1 N1 + k2 N2`, `dN_i/ds = -k_i T` (Bishop, *There is more than one
//! way to frame a curve*, 1975), with curvatures `k1, k2` sums of slow sinusoids. The wall is
//! `c(s) + r(s, theta) (cos theta N1 + sin theta N2)` with
//! `r = R (1 + a sin(2 pi s / 90 mm + phi)) - A(theta) exp(-d^2 / (2 w^2))`, where `d` is the
//! axial distance to the nearest haustral fold centre `s_k = k lambda + delta(theta)`; the
//! fold height `A(theta)` and the fold position `delta(theta)` vary with the angle in three
//! lobes (the colon's three taeniae). Texture coordinates are `(s, R theta)` metres.
//!
//! **Surface.** A height field `z = (x^2 + y^2) / (2 Rc) + sum_k a_k exp(-|p - p_k|^2 / (2
//! s_k^2))` (a slightly concave wall with smooth bumps), seen from `+z`. Texture coordinates
//! are `(x, y)` shifted to the patch corner.
//!
//! Both meshes wind their triangles so that normals point to where the camera is.
//!
//! **Camera paths** are sums of slow sinusoids with seed-random phases, plus hand tremor
//! (5-10 Hz) on rotation and translation. A path gives `scene_from_camera(t)`.

use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;
use std::f64::consts::TAU;

use super::config::{SurfaceParams, SynthConfig, TubeParams};
use super::rng::SplitMix64;
use crate::geometry::Pose;
use crate::geometry::lie::so3_exp;

/// A scene surface in the scene frame, before the move to the world frame.
#[derive(Debug, Clone, Default)]
pub(crate) struct SceneSurface {
    pub vertices: Vec<Vector3<f64>>,
    pub texcoords: Vec<[f32; 2]>,
    pub triangles: Vec<[u32; 3]>,
    /// Pairs of vertices at the same position (a texture seam) whose normals are averaged.
    pub seams: Vec<(u32, u32)>,
    /// Texture period along `(s, t)`, metres.
    pub texture_size_m: (f64, f64),
}

/// `a sin(2 pi t / period + phase)`.
#[derive(Debug, Clone, Copy, Serialize)]
pub(crate) struct Wave {
    pub amplitude: f64,
    pub period: f64,
    pub phase: f64,
}

impl Wave {
    fn random(rng: &mut SplitMix64, amplitude: f64, period_lo: f64, period_hi: f64) -> Self {
        Self {
            amplitude,
            period: rng.uniform(period_lo, period_hi),
            phase: rng.phase(),
        }
    }

    #[inline]
    fn at(&self, t: f64) -> f64 {
        self.amplitude * (TAU * t / self.period + self.phase).sin()
    }
}

/// Hand tremor: three rotation and three translation sinusoids at 5-10 Hz.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Tremor {
    pub rotation: [Wave; 3],
    pub translation: [Wave; 3],
}

impl Tremor {
    fn random(rng: &mut SplitMix64, rotation_rad: f64, translation_m: f64) -> Self {
        // 1 / f in seconds: 0.1 to 0.2 s.
        let mut w = |a: f64| Wave::random(rng, a, 0.1, 0.2);
        Self {
            rotation: [w(rotation_rad), w(rotation_rad), w(rotation_rad)],
            translation: [w(translation_m), w(translation_m), w(translation_m)],
        }
    }

    /// Applies the tremor to a pose in the camera's own frame (right multiplication).
    fn apply(&self, pose: &Pose, t: f64) -> Pose {
        let omega = Vector3::new(
            self.rotation[0].at(t),
            self.rotation[1].at(t),
            self.rotation[2].at(t),
        );
        let dt = Vector3::new(
            self.translation[0].at(t),
            self.translation[1].at(t),
            self.translation[2].at(t),
        );
        let shake = Pose::from_parts(
            Translation3::from(dt),
            UnitQuaternion::from_rotation_matrix(&so3_exp(&omega)),
        );
        pose * shake
    }
}

/// The rotation `scene_from_camera` of an optical camera (x right, y down, z forward) looking
/// along `forward` with its image "down" as close to `down_hint` as possible.
fn look_rotation(forward: &Vector3<f64>, down_hint: &Vector3<f64>) -> UnitQuaternion<f64> {
    let z = forward.normalize();
    let mut x = down_hint.cross(&z);
    if x.norm() < 1e-9 {
        x = Vector3::new(0.0, 0.0, 1.0).cross(&z);
        if x.norm() < 1e-9 {
            x = Vector3::x();
        }
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let m = Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// A sample of the tube's centreline with its Bishop frame.
#[derive(Debug, Clone, Copy)]
struct CentreSample {
    position: Vector3<f64>,
    tangent: Vector3<f64>,
    n1: Vector3<f64>,
    n2: Vector3<f64>,
}

/// The tube's centreline sampled every `ds` from `s0`.
#[derive(Debug, Clone)]
struct Centreline {
    s0: f64,
    ds: f64,
    samples: Vec<CentreSample>,
}

impl Centreline {
    fn build(s0: f64, s1: f64, ds: f64, k1: &[Wave; 2], k2: &[Wave; 2]) -> Self {
        let n = ((s1 - s0) / ds).ceil() as usize + 2;
        let mut samples = Vec::with_capacity(n);
        let mut c = CentreSample {
            position: Vector3::new(0.0, 0.0, s0),
            tangent: Vector3::z(),
            n1: Vector3::x(),
            n2: Vector3::y(),
        };
        // Integrates from s = 0 both ways so that the frame at s = 0 is the canonical one.
        let curvature = |s: f64| (k1[0].at(s) + k1[1].at(s), k2[0].at(s) + k2[1].at(s));
        let step = |c: &CentreSample, s: f64, h: f64| {
            let (a, b) = curvature(s + 0.5 * h);
            let omega = c.tangent.cross(&(c.n1 * a + c.n2 * b)) * h;
            let r = so3_exp(&omega);
            let tangent = (r * c.tangent).normalize();
            let n1 = (r * c.n1 - tangent * tangent.dot(&(r * c.n1))).normalize();
            let n2 = tangent.cross(&n1);
            CentreSample {
                position: c.position + (c.tangent + tangent) * (0.5 * h),
                tangent,
                n1,
                n2,
            }
        };
        let i0 = (-s0 / ds).round() as usize;
        let mut backward = Vec::with_capacity(i0);
        c.position = Vector3::zeros();
        let origin = c;
        for k in 0..i0 {
            c = step(&c, -(k as f64) * ds, -ds);
            backward.push(c);
        }
        samples.extend(backward.into_iter().rev());
        samples.push(origin);
        c = origin;
        for k in 0..(n - i0) {
            c = step(&c, k as f64 * ds, ds);
            samples.push(c);
        }
        Self {
            s0: -(i0 as f64) * ds,
            ds,
            samples,
        }
    }

    /// The centreline frame at arc length `s` (linear interpolation, re-orthonormalised).
    fn at(&self, s: f64) -> CentreSample {
        let f = ((s - self.s0) / self.ds).clamp(0.0, (self.samples.len() - 2) as f64);
        let i = f.floor() as usize;
        let a = f - i as f64;
        let (p, q) = (&self.samples[i], &self.samples[i + 1]);
        let tangent = (p.tangent * (1.0 - a) + q.tangent * a).normalize();
        let n1 = p.n1 * (1.0 - a) + q.n1 * a;
        let n1 = (n1 - tangent * tangent.dot(&n1)).normalize();
        CentreSample {
            position: p.position * (1.0 - a) + q.position * a,
            tangent,
            n1,
            n2: tangent.cross(&n1),
        }
    }
}

/// The random parameters of the tube: curvature, radius, folds and camera motion.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct TubeScene {
    pub params: TubeParams,
    pub curvature1: [Wave; 2],
    pub curvature2: [Wave; 2],
    pub radius_wave: Wave,
    pub fold_phase: f64,
    pub fold_angle_phase: f64,
    pub speed_wave: Wave,
    pub offset: [Wave; 2],
    pub yaw: Wave,
    pub pitch: Wave,
    pub roll: Wave,
    pub tremor: Tremor,
    pub s_min: f64,
    pub s_max: f64,
    #[serde(skip)]
    centreline: Centreline,
}

impl TubeScene {
    pub fn new(config: &SynthConfig, rng: &mut SplitMix64) -> Self {
        let p = config.tube.clone();
        let k = 0.5 * p.max_curvature_per_m;
        let curvature1 = [
            Wave::random(rng, k, 0.15, 0.3),
            Wave::random(rng, k, 0.08, 0.15),
        ];
        let curvature2 = [
            Wave::random(rng, k, 0.15, 0.3),
            Wave::random(rng, k, 0.08, 0.15),
        ];
        let radius_wave = Wave {
            amplitude: p.radius_variation,
            period: 0.09,
            phase: rng.phase(),
        };
        let fold_phase = rng.uniform(0.0, p.fold_wavelength_m);
        let fold_angle_phase = rng.phase();
        // Speed between 0.5 and 1.5 times the mean: the axial position never goes backwards.
        let speed_period = rng.uniform(4.0, 7.0);
        let speed_wave = Wave {
            amplitude: 0.5 * p.speed_m_per_s * speed_period / TAU,
            period: speed_period,
            phase: rng.phase(),
        };
        let offset = [
            Wave::random(rng, 0.7 * p.camera_offset_m, 5.0, 9.0),
            Wave::random(rng, 0.7 * p.camera_offset_m, 5.0, 9.0),
        ];
        let yaw = Wave::random(rng, p.wobble_rad, 3.0, 7.0);
        let pitch = Wave::random(rng, 0.8 * p.wobble_rad, 3.0, 7.0);
        let roll = Wave::random(rng, 0.25, 8.0, 14.0);
        let tremor = Tremor::random(rng, config.tremor_rad, config.tremor_m);
        let duration = config.frames.saturating_sub(1) as f64 / config.fps;
        let s_min = -0.03 - speed_wave.amplitude;
        let s_max = p.speed_m_per_s * duration + speed_wave.amplitude * 2.0 + p.lookahead_m;
        let centreline =
            Centreline::build(s_min - 0.01, s_max + 0.01, 0.5e-3, &curvature1, &curvature2);
        Self {
            params: p,
            curvature1,
            curvature2,
            radius_wave,
            fold_phase,
            fold_angle_phase,
            speed_wave,
            offset,
            yaw,
            pitch,
            roll,
            tremor,
            s_min,
            s_max,
            centreline,
        }
    }

    fn radius(&self, s: f64, theta: f64) -> f64 {
        let p = &self.params;
        let base = p.radius_m * (1.0 + self.radius_wave.at(s));
        let lobes = (3.0 * theta + self.fold_angle_phase).sin();
        let centre_shift = 0.12 * p.fold_wavelength_m * lobes;
        let height =
            p.fold_amplitude_m * (0.75 + 0.25 * (3.0 * theta + self.fold_angle_phase + 1.3).cos());
        let u = (s - self.fold_phase - centre_shift) / p.fold_wavelength_m;
        let d = (u - u.round()) * p.fold_wavelength_m;
        base - height * (-0.5 * d * d / (p.fold_width_m * p.fold_width_m)).exp()
    }

    pub fn surface(&self, edge_m: f64) -> SceneSurface {
        let r0 = self.params.radius_m;
        let around = ((TAU * r0 / edge_m).ceil() as usize).max(12);
        // Folds are narrow (a 2 mm Gaussian): sample the axis more densely than the
        // circumference, about 7 samples across a fold's +-2 sigma at the default edge length.
        let ds = 0.75 * edge_m;
        let rings = ((self.s_max - self.s_min) / ds).ceil() as usize + 1;
        let per_ring = around + 1; // the seam vertex is duplicated for the texture coordinate
        let mut out = SceneSurface {
            texture_size_m: (self.s_max - self.s_min + 0.02, TAU * r0),
            ..Default::default()
        };
        out.vertices.reserve(rings * per_ring + 1);
        for k in 0..rings {
            let s = self.s_min + k as f64 * ds;
            let c = self.centreline.at(s);
            for j in 0..per_ring {
                let theta = j as f64 / around as f64 * TAU;
                let r = self.radius(s, theta);
                let dir = c.n1 * theta.cos() + c.n2 * theta.sin();
                out.vertices.push(c.position + dir * r);
                out.texcoords
                    .push([(s - self.s_min) as f32, (theta * r0) as f32]);
            }
            out.seams
                .push(((k * per_ring) as u32, (k * per_ring + around) as u32));
        }
        for k in 0..rings - 1 {
            for j in 0..around {
                let a = (k * per_ring + j) as u32;
                let b = a + per_ring as u32;
                // (a, b, a + 1) has normal T x e_theta = -e_r: towards the axis.
                out.triangles.push([a, b, a + 1]);
                out.triangles.push([b, b + 1, a + 1]);
            }
        }
        // Cap the far end so that the view down the lumen ends on tissue, facing back.
        let s_end = self.s_min + (rings - 1) as f64 * ds;
        let centre = out.vertices.len() as u32;
        out.vertices.push(self.centreline.at(s_end).position);
        out.texcoords
            .push([(s_end - self.s_min) as f32 + 0.01, 0.0]);
        let last = ((rings - 1) * per_ring) as u32;
        for j in 0..around as u32 {
            out.triangles.push([centre, last + j + 1, last + j]);
        }
        out
    }

    pub fn scene_from_camera(&self, t: f64) -> Pose {
        let p = &self.params;
        let s = p.speed_m_per_s * t + self.speed_wave.at(t) - self.speed_wave.at(0.0);
        let c = self.centreline.at(s);
        let position = c.position + c.n1 * self.offset[0].at(t) + c.n2 * self.offset[1].at(t);
        let ahead = self.centreline.at(s + 0.015).position;
        let base = look_rotation(&(ahead - position), &c.n1);
        let wobble =
            UnitQuaternion::from_euler_angles(self.pitch.at(t), self.yaw.at(t), self.roll.at(t));
        let pose = Pose::from_parts(Translation3::from(position), base * wobble);
        self.tremor.apply(&pose, t)
    }
}

/// A smooth bump of the surface height field.
#[derive(Debug, Clone, Copy, Serialize)]
pub(crate) struct Bump {
    pub x_m: f64,
    pub y_m: f64,
    pub sigma_m: f64,
    pub height_m: f64,
}

/// The random parameters of the surface scene and its camera motion.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct SurfaceScene {
    pub params: SurfaceParams,
    pub bumps: Vec<Bump>,
    pub target: [Wave; 3],
    pub distance: Wave,
    pub tilt: Wave,
    pub azimuth0: f64,
    pub azimuth: Wave,
    pub roll: Wave,
    pub tremor: Tremor,
    /// The patch `[x0, x1] x [y0, y1]`, metres, covering every frame's view.
    pub extent_m: [f64; 4],
}

impl SurfaceScene {
    pub fn new(config: &SynthConfig, rng: &mut SplitMix64) -> Self {
        let p = config.surface.clone();
        let region = 2.5 * p.distance_m * (1.0 + p.distance_variation) + 2.0 * p.lateral_motion_m;
        let bumps = (0..p.bump_count)
            .map(|_| Bump {
                x_m: rng.uniform(-region, region),
                y_m: rng.uniform(-region, region),
                sigma_m: rng.uniform(0.005, 0.015),
                height_m: p.bump_amplitude_m * rng.uniform(-0.6, 1.0),
            })
            .collect();
        let l = p.lateral_motion_m;
        let target = [
            Wave::random(rng, l, 8.0, 14.0),
            Wave::random(rng, 0.7 * l, 10.0, 18.0),
            Wave::random(rng, 0.0, 1.0, 2.0),
        ];
        let distance = Wave::random(rng, p.distance_variation * p.distance_m, 9.0, 15.0);
        let tilt = Wave::random(rng, 0.3 * p.tilt_rad, 7.0, 12.0);
        let azimuth0 = rng.phase();
        let azimuth = Wave::random(rng, 0.3, 10.0, 20.0);
        let roll = Wave::random(rng, 0.15, 9.0, 16.0);
        let tremor = Tremor::random(rng, config.tremor_rad, config.tremor_m);
        let mut scene = Self {
            params: p,
            bumps,
            target,
            distance,
            tilt,
            azimuth0,
            azimuth,
            roll,
            tremor,
            extent_m: [0.0; 4],
        };
        scene.extent_m = scene.footprint(config);
        scene
    }

    pub fn height(&self, x: f64, y: f64) -> f64 {
        let mut z = (x * x + y * y) / (2.0 * self.params.curvature_radius_m);
        for b in &self.bumps {
            let (dx, dy) = (x - b.x_m, y - b.y_m);
            let r2 = dx * dx + dy * dy;
            if r2 < 16.0 * b.sigma_m * b.sigma_m {
                z += b.height_m * (-0.5 * r2 / (b.sigma_m * b.sigma_m)).exp();
            }
        }
        z
    }

    /// The bounding box of where the image corners' rays meet the plane `z = 0` over all
    /// frames, plus a margin: the curved wall lies in front of that plane, so its visible part
    /// is inside.
    fn footprint(&self, config: &SynthConfig) -> [f64; 4] {
        let f = config.focal_scale * config.width as f64;
        let (hw, hh) = (
            0.5 * config.width as f64 / f,
            0.5 * config.height as f64 / f,
        );
        let mut b = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let reach = 4.0 * self.params.distance_m;
        let bl = config.stereo_baseline_m;
        for i in 0..config.frames {
            let pose = self.scene_from_camera(i as f64 / config.fps);
            for (cx, cy) in [(-hw, -hh), (hw, -hh), (-hw, hh), (hw, hh), (0.0, 0.0)] {
                let o = pose.translation.vector;
                let d = pose.rotation * Vector3::new(cx, cy, 1.0);
                let t = if d.z < -1e-6 {
                    (-o.z / d.z).min(reach)
                } else {
                    reach
                };
                for dx in [0.0, bl] {
                    let q = o + pose.rotation * Vector3::new(dx, 0.0, 0.0) + d * t;
                    b = [b[0].min(q.x), b[1].max(q.x), b[2].min(q.y), b[3].max(q.y)];
                }
            }
        }
        let m = 0.01;
        [b[0] - m, b[1] + m, b[2] - m, b[3] + m]
    }

    pub fn surface(&self, edge_m: f64) -> SceneSurface {
        let [x0, x1, y0, y1] = self.extent_m;
        let nx = ((x1 - x0) / edge_m).ceil() as usize + 1;
        let ny = ((y1 - y0) / edge_m).ceil() as usize + 1;
        let mut out = SceneSurface {
            texture_size_m: (x1 - x0 + edge_m, y1 - y0 + edge_m),
            ..Default::default()
        };
        out.vertices.reserve(nx * ny);
        for j in 0..ny {
            let y = y0 + j as f64 * edge_m;
            for i in 0..nx {
                let x = x0 + i as f64 * edge_m;
                out.vertices.push(Vector3::new(x, y, self.height(x, y)));
                out.texcoords.push([(x - x0) as f32, (y - y0) as f32]);
            }
        }
        // Tiles of 16 x 16 quads, so that runs of consecutive triangles are compact (the
        // rasteriser culls them by bounding sphere).
        const TILE: usize = 16;
        for tj in (0..ny - 1).step_by(TILE) {
            for ti in (0..nx - 1).step_by(TILE) {
                for j in tj..(tj + TILE).min(ny - 1) {
                    for i in ti..(ti + TILE).min(nx - 1) {
                        let a = (j * nx + i) as u32;
                        let b = a + 1;
                        let c = a + nx as u32;
                        // (b - a) x (c - a) = x x y = +z: towards the camera above the wall.
                        out.triangles.push([a, b, c]);
                        out.triangles.push([b, c + 1, c]);
                    }
                }
            }
        }
        out
    }

    pub fn scene_from_camera(&self, t: f64) -> Pose {
        let tx = self.target[0].at(t);
        let ty = self.target[1].at(t);
        let target = Vector3::new(tx, ty, self.height(tx, ty));
        let tilt = (self.params.tilt_rad + self.tilt.at(t)).max(0.0);
        let az = self.azimuth0 + self.azimuth.at(t);
        let up = Vector3::new(tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos());
        let distance = self.params.distance_m + self.distance.at(t);
        let position = target + up * distance;
        let roll = self.roll.at(t);
        let down_hint = Vector3::new(roll.sin(), roll.cos(), 0.0);
        let rotation = look_rotation(&(-up), &down_hint);
        let pose = Pose::from_parts(Translation3::from(position), rotation);
        self.tremor.apply(&pose, t)
    }
}

/// Area-weighted vertex normals, unit length (zero for unused vertices).
pub(crate) fn vertex_normals(
    vertices: &[Vector3<f64>],
    triangles: &[[u32; 3]],
) -> Vec<Vector3<f64>> {
    let mut n = vec![Vector3::zeros(); vertices.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| vertices[i as usize]);
        // The cross product's length is twice the area: area weighting for free.
        let face = (b - a).cross(&(c - a));
        for &i in t {
            n[i as usize] += face;
        }
    }
    for v in &mut n {
        let len = v.norm();
        if len > 0.0 {
            *v /= len;
        }
    }
    n
}

/// Moves a scene-frame point into another frame.
#[inline]
pub(crate) fn transform(pose: &Pose, p: &Vector3<f64>) -> Vector3<f64> {
    (pose * Point3::from(*p)).coords
}
