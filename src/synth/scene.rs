//! [`SynthScene`]: the scene mesh, texture and trajectory built once from a [`SynthConfig`],
//! and the per-frame renderer (rasterise, shade, add noise).
//!
//! # Shading
//!
//! With the co-located light (the endoscope's light guide next to the lens), a surface point
//! `p` (camera frame) with unit normal `n` and albedo `rho` has radiance
//!
//! ```text
//! L = V(u, v) * g / |p - l|^2 * (rho * max(0, n . w) + k_s * max(0, n . h)^alpha) + rho * e0
//! ```
//!
//! with `l` the light position, `w = (l - p) / |l - p|`, `h` the half vector of `w` and the view
//! direction (Blinn-Phong; with the light at the eye `h = w`), `g` the exposure times a
//! reference distance squared, `V = 1 - vignetting * r^2` (r the distance to the principal
//! point over the half diagonal) and `e0` a faint ambient floor. The ambient mode is
//! `L = 0.9 * exposure * rho`. The grey level is `255 * min(L, 1)^(1 / gamma)` plus Gaussian
//! noise, rounded and clipped to 8 bits.
//!
//! Under `deform` the vertices move along their rest normals by
//! `A * w(p) * sin(2 pi t / T)` (breathing, `w` a smooth spatial weight in `[0.5, 1]`) and are
//! shaded with the rest normals; the ground-truth mesh is the rest state (frame 0).

use nalgebra::{Matrix3, Translation3, Vector3};
use rayon::prelude::*;
use std::f64::consts::TAU;

use super::SynthError;
use super::config::{LightMode, SceneKind, SynthConfig};
use super::geometry::{SurfaceScene, TubeScene, transform, vertex_normals};
use super::rng::{NormalTable, SplitMix64, hash};
use super::texture::AlbedoTexture;
use crate::geometry::{PinholeCamera, Pose, TriangleMesh};
use crate::image::{DepthImage, Image, Rgb8Image};
use crate::render::{
    CullMode, NO_TRIANGLE, RasterOptions, RasterOutput, Rasterizer, TriangleClusters,
};

/// Entries of the tone-mapping table over linear radiance `[0, 1]`.
const TONE_LUT: usize = 4096;

/// One rendered frame with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthFrame {
    /// Frame index.
    pub index: usize,
    /// Timestamp, seconds (`index / fps`).
    pub timestamp_s: f64,
    /// Ground-truth pose of the (left) camera; frame 0 is the identity.
    pub world_from_camera: Pose,
    /// The (left) colour image.
    pub color: Rgb8Image,
    /// Exact z-depth of the (left) view, metres; NaN where nothing is seen or in the border.
    pub depth_m: DepthImage,
    /// The right view of a stereo pair, when a baseline is configured.
    pub right_color: Option<Rgb8Image>,
    /// The right view's z-depth, metres, when a baseline is configured.
    pub right_depth_m: Option<DepthImage>,
    /// Ids of the mesh triangles visible in the left view (outside the border), without
    /// duplicates, in the scan order of the first pixel that shows each.
    pub visible_triangles: Vec<u32>,
}

/// Per-caller scratch memory of [`SynthScene::render`]; reused across frames so rendering
/// allocates nothing once grown.
#[derive(Debug)]
pub struct SynthBuffers {
    /// Run the rasteriser and the shader on rayon (true, the default) or on the calling
    /// thread. The images are identical either way.
    pub parallel: bool,
    raster: Rasterizer,
    left: RasterOutput,
    right: RasterOutput,
    deformed: Vec<[f32; 3]>,
    seen_stamp: Vec<u32>,
    stamp: u32,
    frame: SynthFrame,
}

impl Default for SynthBuffers {
    fn default() -> Self {
        Self {
            parallel: true,
            raster: Rasterizer::new(),
            left: RasterOutput::new(1, 1),
            right: RasterOutput::new(1, 1),
            deformed: Vec::new(),
            seen_stamp: Vec::new(),
            stamp: 0,
            frame: SynthFrame {
                index: 0,
                timestamp_s: 0.0,
                world_from_camera: Pose::identity(),
                color: Image::new(1, 1, [0; 3]),
                depth_m: Image::new(1, 1, f32::NAN),
                right_color: None,
                right_depth_m: None,
                visible_triangles: Vec::new(),
            },
        }
    }
}

impl SynthBuffers {
    /// Buffers that run in parallel (`true`) or on the calling thread.
    pub fn new(parallel: bool) -> Self {
        Self {
            parallel,
            ..Self::default()
        }
    }

    /// The frame rendered last.
    pub fn frame(&self) -> &SynthFrame {
        &self.frame
    }
}

/// The scene-specific part: geometry parameters and camera path.
#[derive(Debug, Clone)]
enum Path {
    Tube(Box<TubeScene>),
    Surface(Box<SurfaceScene>),
}

impl Path {
    fn scene_from_camera(&self, t: f64) -> Pose {
        match self {
            Path::Tube(s) => s.scene_from_camera(t),
            Path::Surface(s) => s.scene_from_camera(t),
        }
    }
}

/// A synthetic endoscopy scene with exact ground truth, built once from a config.
#[derive(Debug, Clone)]
pub struct SynthScene {
    config: SynthConfig,
    camera: PinholeCamera,
    path: Path,
    world_from_scene: Pose,
    mesh: TriangleMesh,
    clusters: TriangleClusters,
    texcoords: Vec<[f32; 2]>,
    breathing_weight: Vec<f32>,
    texture: AlbedoTexture,
    poses: Vec<Pose>,
    border: Vec<bool>,
    vignette: Vec<f32>,
    tone: Vec<f32>,
    normal_table: NormalTable,
    light_gain: f64,
}

impl SynthScene {
    /// Validates the config and builds the mesh, the texture and the trajectory.
    pub fn new(config: &SynthConfig) -> Result<Self, SynthError> {
        config.validate()?;
        let (w, h) = (config.width, config.height);
        let f = config.focal_scale * w as f64;
        let camera = PinholeCamera::new(f, f, 0.5 * (w as f64 - 1.0), 0.5 * (h as f64 - 1.0), w, h)
            .map_err(|e| SynthError::Camera {
                reason: e.to_string(),
            })?;
        let mut rng = SplitMix64::new(hash(config.seed, &[0x5ce4e]));
        let (path, surface, reference_distance_m) = match config.scene {
            SceneKind::Tube => {
                let t = TubeScene::new(config, &mut rng);
                let s = t.surface(config.edge_length_m);
                (Path::Tube(Box::new(t)), s, 1.25 * config.tube.radius_m)
            }
            SceneKind::Surface => {
                let t = SurfaceScene::new(config, &mut rng);
                let s = t.surface(config.edge_length_m);
                (Path::Surface(Box::new(t)), s, config.surface.distance_m)
            }
        };
        let world_from_scene = path.scene_from_camera(0.0).inverse();
        let mut normals = vertex_normals(&surface.vertices, &surface.triangles);
        for &(a, b) in &surface.seams {
            let n = (normals[a as usize] + normals[b as usize]).normalize();
            normals[a as usize] = n;
            normals[b as usize] = n;
        }
        let texture = AlbedoTexture::generate(
            hash(config.seed, &[0x7e47]),
            surface.texture_size_m.0,
            surface.texture_size_m.1,
            config.texel_size_m,
        );
        let rot = world_from_scene.rotation;
        let vertices: Vec<[f32; 3]> = surface
            .vertices
            .iter()
            .map(|p| transform(&world_from_scene, p).map(|v| v as f32).into())
            .collect();
        let normals: Vec<[f32; 3]> = normals
            .iter()
            .map(|n| (rot * n).map(|v| v as f32).into())
            .collect();
        let mut tone = vec![0.0f32; TONE_LUT + 1];
        for (i, t) in tone.iter_mut().enumerate() {
            *t = (255.0 * (i as f64 / TONE_LUT as f64).powf(1.0 / config.gamma)) as f32;
        }
        let colors = surface
            .texcoords
            .iter()
            .map(|t| {
                let a = texture.sample(t[0], t[1]);
                a.map(|c| tone_map(&tone, c * 0.9) as u8)
            })
            .collect();
        let breathing_weight = if config.deform {
            let mut r = SplitMix64::new(hash(config.seed, &[0xb4ea7]));
            let k = [r.normal(), r.normal(), r.normal()];
            let kn = (k[0] * k[0] + k[1] * k[1] + k[2] * k[2]).sqrt().max(1e-9);
            let k = k.map(|c| c / kn * TAU / 0.06);
            let phase = r.phase();
            surface
                .vertices
                .iter()
                .map(|p| {
                    let a = k[0] * p.x + k[1] * p.y + k[2] * p.z + phase;
                    (config.breathing_amplitude_m * (0.75 + 0.25 * a.sin())) as f32
                })
                .collect()
        } else {
            Vec::new()
        };
        // Frame 0 is the world frame exactly, not up to the rounding of T^-1 * T.
        let poses = (0..config.frames)
            .map(|i| match i {
                0 => Pose::identity(),
                _ => world_from_scene * path.scene_from_camera(config.path_time_s(i)),
            })
            .collect();
        let (wu, hu) = (w as usize, h as usize);
        let mut border = Vec::new();
        if config.black_border {
            border = vec![false; wu * hu];
            let left = (0.1 * w as f64).round() as usize;
            for y in 0..hu {
                for x in 0..wu {
                    // A curved bottom edge: 3 % of the height in the middle, 12 % at the sides.
                    let xn = (x as f64 - camera.cx) / (0.5 * w as f64);
                    let bottom = h as f64 * (1.0 - 0.03 - 0.09 * xn * xn);
                    border[y * wu + x] = x < left || y as f64 > bottom;
                }
            }
        }
        let half_diag2 = camera.cx * camera.cx + camera.cy * camera.cy;
        let vignette = (0..wu * hu)
            .map(|i| {
                let (x, y) = ((i % wu) as f64 - camera.cx, (i / wu) as f64 - camera.cy);
                (1.0 - config.vignetting * (x * x + y * y) / half_diag2.max(1.0)) as f32
            })
            .collect();
        let mesh = TriangleMesh {
            vertices,
            normals,
            colors,
            triangles: surface.triangles,
        };
        // Consecutive triangles are neighbours (rings of the tube, tiles of the surface), so
        // runs of 512 make compact clusters; breathing moves vertices by at most its amplitude.
        let margin = if config.deform {
            config.breathing_amplitude_m
        } else {
            0.0
        };
        let clusters = TriangleClusters::build(&mesh.vertices, &mesh.triangles, 512, margin)?;
        Ok(Self {
            config: config.clone(),
            camera,
            path,
            world_from_scene,
            mesh,
            clusters,
            texcoords: surface.texcoords,
            breathing_weight,
            texture,
            poses,
            border,
            vignette,
            tone,
            normal_table: NormalTable::default(),
            light_gain: config.exposure * reference_distance_m * reference_distance_m,
        })
    }

    /// The configuration the scene was built from.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The (left) camera; the right camera of a stereo pair has the same intrinsics.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether the sequence has no frames (never, for a validated config).
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Timestamp of frame `index`, seconds.
    pub fn timestamp_s(&self, index: usize) -> f64 {
        index as f64 / self.config.fps
    }

    /// Ground-truth pose of frame `index`'s (left) camera, `None` past the end.
    pub fn world_from_camera(&self, index: usize) -> Option<Pose> {
        self.poses.get(index).copied()
    }

    /// The pose of the right camera given the left one: `+baseline` along the left x axis.
    pub fn right_from_left_world_pose(&self, world_from_left: &Pose) -> Pose {
        world_from_left * Translation3::new(self.config.stereo_baseline_m, 0.0, 0.0)
    }

    /// The whole scene mesh (rest state), world frame, with normals and display colours.
    pub fn mesh(&self) -> &TriangleMesh {
        &self.mesh
    }

    /// The rasteriser options the scene renders with.
    pub fn raster_options(&self, parallel: bool) -> RasterOptions {
        RasterOptions {
            near_m: self.config.near_m,
            far_m: self.config.far_m,
            cull: CullMode::Back,
            parallel,
        }
    }

    /// Renders frame `index` (left view, and right view when stereo) into `buffers`.
    pub fn render<'b>(
        &self,
        index: usize,
        buffers: &'b mut SynthBuffers,
    ) -> Result<&'b SynthFrame, SynthError> {
        let pose = self
            .world_from_camera(index)
            .ok_or(SynthError::FrameOutOfRange {
                index,
                frames: self.len(),
            })?;
        self.render_at(index, self.timestamp_s(index), &pose, buffers)
    }

    /// Renders the scene at time `timestamp_s` from an arbitrary pose (the deformation and the
    /// noise follow the time); `index` only labels the frame.
    pub fn render_at<'b>(
        &self,
        index: usize,
        timestamp_s: f64,
        world_from_camera: &Pose,
        buffers: &'b mut SynthBuffers,
    ) -> Result<&'b SynthFrame, SynthError> {
        let parallel = buffers.parallel;
        let opts = self.raster_options(parallel);
        let vertices: &[[f32; 3]] = if self.config.deform {
            self.deform_into(timestamp_s, &mut buffers.deformed, parallel);
            &buffers.deformed
        } else {
            &self.mesh.vertices
        };
        let noise_key = timestamp_s.to_bits();
        buffers.raster.render(
            vertices,
            &self.mesh.triangles,
            Some(&self.clusters),
            &self.camera,
            world_from_camera,
            &opts,
            &mut buffers.left,
        )?;
        let frame = &mut buffers.frame;
        frame.index = index;
        frame.timestamp_s = timestamp_s;
        frame.world_from_camera = *world_from_camera;
        let rot = world_from_camera.rotation.inverse().to_rotation_matrix();
        self.shade(
            &buffers.left,
            &rot,
            [0.0; 3],
            [noise_key, 0],
            &mut frame.color,
            &mut frame.depth_m,
            parallel,
        );
        if self.config.stereo_baseline_m > 0.0 {
            let right_pose = self.right_from_left_world_pose(world_from_camera);
            buffers.raster.render(
                vertices,
                &self.mesh.triangles,
                Some(&self.clusters),
                &self.camera,
                &right_pose,
                &opts,
                &mut buffers.right,
            )?;
            let color = frame
                .right_color
                .get_or_insert_with(|| Image::new(1, 1, [0; 3]));
            let depth = frame
                .right_depth_m
                .get_or_insert_with(|| Image::new(1, 1, f32::NAN));
            // The light stays on the endoscope tip at the left camera: (-B, 0, 0) in the right frame.
            let light = [-self.config.stereo_baseline_m as f32, 0.0, 0.0];
            self.shade(
                &buffers.right,
                &rot,
                light,
                [noise_key, 1],
                color,
                depth,
                parallel,
            );
        } else {
            frame.right_color = None;
            frame.right_depth_m = None;
        }
        // Visible triangles: a per-triangle stamp avoids sorting the id image.
        buffers.stamp = buffers.stamp.wrapping_add(1);
        if buffers.stamp == 0 || buffers.seen_stamp.len() != self.mesh.triangles.len() {
            buffers.seen_stamp.clear();
            buffers.seen_stamp.resize(self.mesh.triangles.len(), 0);
            buffers.stamp = 1;
        }
        frame.visible_triangles.clear();
        for (i, &id) in buffers.left.triangle_id.data().iter().enumerate() {
            if id != NO_TRIANGLE && !self.border.get(i).copied().unwrap_or(false) {
                let s = &mut buffers.seen_stamp[id as usize];
                if *s != buffers.stamp {
                    *s = buffers.stamp;
                    frame.visible_triangles.push(id);
                }
            }
        }
        Ok(&buffers.frame)
    }

    fn deform_into(&self, t: f64, out: &mut Vec<[f32; 3]>, parallel: bool) {
        let phase = (TAU * t / self.config.breathing_period_s).sin() as f32;
        out.resize(self.mesh.vertices.len(), [0.0; 3]);
        type Item<'a> = ((&'a mut [f32; 3], &'a [f32; 3]), (&'a [f32; 3], &'a f32));
        let f = |((o, v), (n, w)): Item<'_>| {
            let d = w * phase;
            *o = [v[0] + n[0] * d, v[1] + n[1] * d, v[2] + n[2] * d];
        };
        let verts = &self.mesh.vertices;
        let normals = &self.mesh.normals;
        let weights = &self.breathing_weight;
        if parallel {
            out.par_iter_mut()
                .zip(verts.par_iter())
                .zip(normals.par_iter().zip(weights.par_iter()))
                .with_min_len(4096)
                .for_each(f);
        } else {
            out.iter_mut()
                .zip(verts.iter())
                .zip(normals.iter().zip(weights.iter()))
                .for_each(f);
        }
    }

    /// Shades one view from its raster output: colour with noise and depth (NaN in the border).
    fn shade(
        &self,
        raster: &RasterOutput,
        camera_from_world: &nalgebra::Rotation3<f64>,
        light_in_camera: [f32; 3],
        noise_key: [u64; 2],
        color: &mut Rgb8Image,
        depth: &mut DepthImage,
        parallel: bool,
    ) {
        let cam = &self.camera;
        let (w, h) = (cam.width, cam.height);
        color.reset(w, h, [0; 3]);
        depth.reset(w, h, f32::NAN);
        let r: Matrix3<f32> = camera_from_world.matrix().map(|v| v as f32);
        let ctx = ShadeContext {
            scene: self,
            raster,
            r,
            light: Vector3::from(light_in_camera),
            noise_key,
            width: w as usize,
        };
        let wu = w as usize;
        if parallel {
            color
                .data_mut()
                .par_chunks_mut(wu)
                .zip(depth.data_mut().par_chunks_mut(wu))
                .enumerate()
                .for_each(|(y, (c, d))| ctx.row(y, c, d));
        } else {
            color
                .data_mut()
                .chunks_mut(wu)
                .zip(depth.data_mut().chunks_mut(wu))
                .enumerate()
                .for_each(|(y, (c, d))| ctx.row(y, c, d));
        }
    }

    /// The ground-truth mesh of the triangles flagged in `seen` (one flag per triangle of
    /// [`SynthScene::mesh`]), with unused vertices removed.
    pub fn mesh_subset(&self, seen: &[bool]) -> Result<TriangleMesh, SynthError> {
        let n = self.mesh.triangles.len();
        if seen.len() != n {
            return Err(SynthError::SeenLength {
                expected: n,
                got: seen.len(),
            });
        }
        let mut remap = vec![u32::MAX; self.mesh.vertices.len()];
        let mut out = TriangleMesh::default();
        for (t, _) in self.mesh.triangles.iter().zip(seen).filter(|(_, s)| **s) {
            let tri = t.map(|v| {
                let r = &mut remap[v as usize];
                if *r == u32::MAX {
                    *r = out.vertices.len() as u32;
                    out.vertices.push(self.mesh.vertices[v as usize]);
                    out.normals.push(self.mesh.normals[v as usize]);
                    out.colors.push(self.mesh.colors[v as usize]);
                }
                *r
            });
            out.triangles.push(tri);
        }
        Ok(out)
    }

    /// Every parameter of the scene as JSON (for `scene.json`): the config, the camera, the
    /// random parameters derived from the seed, mesh and texture sizes and the conventions.
    pub fn parameters_json(&self) -> serde_json::Value {
        let derived = match &self.path {
            Path::Tube(t) => serde_json::to_value(t.as_ref()),
            Path::Surface(s) => serde_json::to_value(s.as_ref()),
        }
        .unwrap_or(serde_json::Value::Null);
        let q = self.world_from_scene.rotation;
        let t = self.world_from_scene.translation.vector;
        serde_json::json!({
            "generator": "edam synth",
            "version": env!("CARGO_PKG_VERSION"),
            "config": self.config,
            "camera": self.camera,
            "derived": derived,
            "world_from_scene": {
                "translation_m": [t.x, t.y, t.z],
                "quaternion_xyzw": [q.i, q.j, q.k, q.w],
            },
            "mesh": {
                "vertices": self.mesh.vertices.len(),
                "triangles": self.mesh.triangles.len(),
                "edge_length_m": self.config.edge_length_m,
            },
            "texture_texels": self.texture.size(),
            "conventions": {
                "world_frame": "the first camera's optical frame (world_from_camera of frame 0 is the identity)",
                "camera_frame": "optical: x right, y down, z forward; pixel centres at integer coordinates",
                "depth": "z-depth along the optical axis in metres, invalid (0 in PNG) where nothing is seen or in the black border",
                "right_camera": "displaced by +stereo_baseline_m along the left camera's x axis, same intrinsics (rectified)",
                "light": "co-located: point light at the left camera centre with inverse-square falloff",
                "mesh_gt": "the rest-state mesh (no breathing) of the triangles seen in some left frame outside the border",
            },
        })
    }
}

/// Linear radiance to grey level through the tone table (linear interpolation).
#[inline]
fn tone_map(table: &[f32], radiance: f32) -> f32 {
    let x = radiance.clamp(0.0, 1.0) * TONE_LUT as f32;
    let i = (x as usize).min(TONE_LUT - 1);
    let a = x - i as f32;
    table[i] + a * (table[i + 1] - table[i])
}

/// Gaussian noise source for one row: three samples per 64 random bits.
struct RowNoise<'a> {
    rng: SplitMix64,
    table: &'a NormalTable,
    cache: [f32; 3],
    next: usize,
    sigma: f32,
}

impl RowNoise<'_> {
    #[inline]
    fn next(&mut self) -> f32 {
        if self.sigma == 0.0 {
            return 0.0;
        }
        if self.next == 3 {
            self.cache = self.table.three(self.rng.next_u64());
            self.next = 0;
        }
        self.next += 1;
        self.cache[self.next - 1] * self.sigma
    }
}

struct ShadeContext<'a> {
    scene: &'a SynthScene,
    raster: &'a RasterOutput,
    r: Matrix3<f32>,
    light: Vector3<f32>,
    noise_key: [u64; 2],
    width: usize,
}

impl ShadeContext<'_> {
    fn row(&self, y: usize, color: &mut [[u8; 3]], depth: &mut [f32]) {
        let s = self.scene;
        let cfg = &s.config;
        let cam = &s.camera;
        let mut noise = RowNoise {
            rng: SplitMix64::new(hash(
                cfg.seed,
                &[self.noise_key[0], self.noise_key[1], y as u64],
            )),
            table: &s.normal_table,
            cache: [0.0; 3],
            next: 3,
            sigma: cfg.noise_sigma as f32,
        };
        let base = y * self.width;
        let ids = &self.raster.triangle_id.data()[base..base + self.width];
        let bary = &self.raster.barycentric.data()[base..base + self.width];
        let zs = &self.raster.depth_m.data()[base..base + self.width];
        let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
        let gain = s.light_gain as f32;
        let spec = cfg.specular as f32;
        let shininess = cfg.shininess as f32;
        let ambient_gain = (0.9 * cfg.exposure) as f32;
        for x in 0..self.width {
            let quantise = |v: f32| (v.clamp(0.0, 255.0) + 0.5) as u8;
            let in_border = s.border.get(base + x).copied().unwrap_or(false);
            let id = ids[x];
            if in_border || id == NO_TRIANGLE {
                color[x] = [
                    quantise(noise.next()),
                    quantise(noise.next()),
                    quantise(noise.next()),
                ];
                continue;
            }
            let z = zs[x];
            depth[x] = z;
            let tri = s.mesh.triangles[id as usize];
            let [b1, b2] = bary[x];
            let b0 = 1.0 - b1 - b2;
            let [t0, t1, t2] = tri.map(|i| s.texcoords[i as usize]);
            let st = [
                b0 * t0[0] + b1 * t1[0] + b2 * t2[0],
                b0 * t0[1] + b1 * t1[1] + b2 * t2[1],
            ];
            let albedo = s.texture.sample(st[0], st[1]);
            let radiance = match cfg.light {
                LightMode::Ambient => albedo.map(|a| a * ambient_gain),
                LightMode::CoLocated => {
                    let [n0, n1, n2] = tri.map(|i| Vector3::from(s.mesh.normals[i as usize]));
                    let n = self.r * (n0 * b0 + n1 * b1 + n2 * b2);
                    let n = n / n.norm().max(1e-12);
                    let p = Vector3::new((x as f32 - cx) / fx * z, (y as f32 - cy) / fy * z, z);
                    let to_light = self.light - p;
                    let r2 = to_light.norm_squared().max(1e-12);
                    let wl = to_light / r2.sqrt();
                    let cos = n.dot(&wl).max(0.0);
                    let view = -p / p.norm().max(1e-12);
                    let half = wl + view;
                    let half = half / half.norm().max(1e-12);
                    let nh = n.dot(&half).max(0.0);
                    let light = gain / r2 * s.vignette[base + x];
                    // Below n.h = 0.8 the lobe is negligible for shiny tissue (0.8^40 = 1e-4); skip powf.
                    let highlight = if spec > 0.0 && nh > 0.8 {
                        spec * nh.powf(shininess)
                    } else {
                        0.0
                    };
                    albedo.map(|a| light * (a * cos + highlight) + a * 0.01)
                }
            };
            color[x] = radiance.map(|l| quantise(tone_map(&s.tone, l) + noise.next()));
        }
    }
}
