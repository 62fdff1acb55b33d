//! The configuration of a synthetic sequence: every parameter, with documented defaults.

use serde::{Deserialize, Serialize};

use super::SynthError;

/// Which scene to render.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SceneKind {
    /// A colon-like tube with haustral folds; the camera moves inside along its axis.
    Tube,
    /// A tissue height field (abdominal wall) seen from 5-15 cm, slow camera motion.
    Surface,
}

/// How the scene is lit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LightMode {
    /// A point light at the (left) camera centre: inverse-square falloff, cosine term,
    /// vignetting and specular highlights, so brightness changes as the camera moves.
    CoLocated,
    /// Constant illumination (albedo only): the brightness constancy assumption holds.
    Ambient,
}

/// Geometry and camera motion of the tube scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TubeParams {
    /// Mean tube radius, metres. Default 20 mm (the human colon is 15-30 mm).
    pub radius_m: f64,
    /// Relative slow variation of the radius along the axis. Default 0.1.
    pub radius_variation: f64,
    /// Height of the haustral folds (inward), metres. Default 3.5 mm.
    pub fold_amplitude_m: f64,
    /// Distance between folds along the axis, metres. Default 20 mm.
    pub fold_wavelength_m: f64,
    /// Gaussian half-width of a fold's profile along the axis, metres. Default 2 mm.
    pub fold_width_m: f64,
    /// Largest curvature of the centreline, 1/m. Default 5 (a 20 cm radius of curvature).
    pub max_curvature_per_m: f64,
    /// Mean forward speed of the camera, m/s. Default 12 mm/s.
    pub speed_m_per_s: f64,
    /// Largest distance of the camera from the centreline, metres. Default 4 mm.
    pub camera_offset_m: f64,
    /// Amplitude of the slow yaw / pitch wobble of the view direction, radians. Default 0.12.
    pub wobble_rad: f64,
    /// Length of tube modelled ahead of the last camera position, metres. Default 150 mm
    /// (there the co-located light has fallen off to a fortieth; the end is capped).
    pub lookahead_m: f64,
}

impl Default for TubeParams {
    fn default() -> Self {
        Self {
            radius_m: 0.020,
            radius_variation: 0.1,
            fold_amplitude_m: 0.0035,
            fold_wavelength_m: 0.020,
            fold_width_m: 0.002,
            max_curvature_per_m: 5.0,
            speed_m_per_s: 0.012,
            camera_offset_m: 0.004,
            wobble_rad: 0.12,
            lookahead_m: 0.15,
        }
    }
}

/// Geometry and camera motion of the surface scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfaceParams {
    /// Mean distance of the camera from the surface along its view ray, metres. Default 80 mm.
    pub distance_m: f64,
    /// Relative amplitude of the slow distance change. Default 0.25 (60-100 mm).
    pub distance_variation: f64,
    /// Largest height of the smooth bumps, metres. Default 4 mm.
    pub bump_amplitude_m: f64,
    /// Number of Gaussian bumps on the surface. Default 60.
    pub bump_count: usize,
    /// Radius of the slight concave curvature of the wall, metres. Default 0.3 m.
    pub curvature_radius_m: f64,
    /// Amplitude of the slow lateral motion of the viewed point, metres. Default 12 mm.
    pub lateral_motion_m: f64,
    /// Mean tilt of the view direction from the surface normal, radians. Default 0.35.
    pub tilt_rad: f64,
}

impl Default for SurfaceParams {
    fn default() -> Self {
        Self {
            distance_m: 0.08,
            distance_variation: 0.25,
            bump_amplitude_m: 0.004,
            bump_count: 60,
            curvature_radius_m: 0.3,
            lateral_motion_m: 0.012,
            tilt_rad: 0.35,
        }
    }
}

/// The configuration of a synthetic sequence. Every field has a default (see [`Default`]);
/// `validate` checks ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Scene. Default tube.
    pub scene: SceneKind,
    /// Number of frames. Default 300.
    pub frames: usize,
    /// Image width, pixels. Default 320.
    pub width: u32,
    /// Image height, pixels. Default 256.
    pub height: u32,
    /// Seed of everything random (scene, trajectory phases, texture, noise). Default 1.
    pub seed: u64,
    /// Frame rate, frames per second. Default 30.
    pub fps: f64,
    /// Lighting. Default co-located.
    pub light: LightMode,
    /// Stereo baseline, metres; 0 renders the left view only. Default 0. The right camera is
    /// displaced by `+baseline` along the left camera's x axis (rectified pair).
    pub stereo_baseline_m: f64,
    /// Slow breathing deformation (vertices move along their normals). Default false.
    pub deform: bool,
    /// The camera goes out and comes back over the same tissue: frame `i` past the middle
    /// takes the path's pose of frame `frames - 1 - i`, so the last frame is at the first
    /// frame's pose (a revisit for loop closure; breathing and noise still follow real time).
    /// Default false.
    pub revisit: bool,
    /// Breathing amplitude, metres. Default 1 mm.
    pub breathing_amplitude_m: f64,
    /// Breathing period, seconds. Default 4 s.
    pub breathing_period_s: f64,
    /// A rectification-like black border (10 % on the left, a curved bottom edge) with invalid
    /// depth. Default false.
    pub black_border: bool,
    /// Sensor noise, standard deviation in grey levels (0-255). Default 2.
    pub noise_sigma: f64,
    /// Focal length as a fraction of the width: `fx = fy = focal_scale * width`. Default 0.6
    /// (a wide endoscope field of view, 80 degrees horizontally).
    pub focal_scale: f64,
    /// Target edge length of the scene mesh, metres. Default 0.8 mm.
    pub edge_length_m: f64,
    /// Texel size of the albedo texture, metres. Default 0.2 mm.
    pub texel_size_m: f64,
    /// Strength of the Blinn-Phong specular highlights (co-located light), 0 = none. Default 0.3.
    pub specular: f64,
    /// Blinn-Phong exponent. Default 40.
    pub shininess: f64,
    /// Brightness scale before tone mapping. Default 1.
    pub exposure: f64,
    /// Brightness lost at the image corners by vignetting (co-located light), 0-1. Default 0.35.
    pub vignetting: f64,
    /// Display gamma of the tone mapping. Default 2.2.
    pub gamma: f64,
    /// Hand tremor amplitude of the rotation, radians. Default 0.0015.
    pub tremor_rad: f64,
    /// Hand tremor amplitude of the translation, metres. Default 0.1 mm.
    pub tremor_m: f64,
    /// Near clipping plane, metres. Default 2 mm.
    pub near_m: f64,
    /// Far clipping plane, metres. Default 0.5 m.
    pub far_m: f64,
    /// Tube scene parameters.
    pub tube: TubeParams,
    /// Surface scene parameters.
    pub surface: SurfaceParams,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            scene: SceneKind::Tube,
            frames: 300,
            width: 320,
            height: 256,
            seed: 1,
            fps: 30.0,
            light: LightMode::CoLocated,
            stereo_baseline_m: 0.0,
            deform: false,
            breathing_amplitude_m: 0.001,
            breathing_period_s: 4.0,
            black_border: false,
            noise_sigma: 2.0,
            revisit: false,
            focal_scale: 0.6,
            edge_length_m: 0.0008,
            texel_size_m: 0.0002,
            specular: 0.3,
            shininess: 40.0,
            exposure: 1.0,
            vignetting: 0.35,
            gamma: 2.2,
            tremor_rad: 0.0015,
            tremor_m: 0.0001,
            near_m: 0.002,
            far_m: 0.5,
            tube: TubeParams::default(),
            surface: SurfaceParams::default(),
        }
    }
}

fn check(
    ok: bool,
    field: &'static str,
    value: f64,
    expected: &'static str,
) -> Result<(), SynthError> {
    if ok {
        Ok(())
    } else {
        Err(SynthError::InvalidConfig {
            field,
            value,
            expected,
        })
    }
}

impl SynthConfig {
    /// The path time of frame `index`, seconds: `index / fps`, mirrored past the middle of
    /// the sequence when `revisit` is set.
    pub fn path_time_s(&self, index: usize) -> f64 {
        let i = if self.revisit && self.frames > 1 && index >= self.frames / 2 {
            (self.frames - 1).saturating_sub(index)
        } else {
            index
        };
        i as f64 / self.fps
    }

    /// Checks every field's range; the error names the field, its value and what was expected.
    pub fn validate(&self) -> Result<(), SynthError> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let non_neg = |v: f64| v.is_finite() && v >= 0.0;
        check(
            self.frames > 0,
            "frames",
            self.frames as f64,
            "at least 1 frame",
        )?;
        check(
            (8..=8192).contains(&self.width),
            "width",
            self.width as f64,
            "a width of 8 to 8192 pixels",
        )?;
        check(
            (8..=8192).contains(&self.height),
            "height",
            self.height as f64,
            "a height of 8 to 8192 pixels",
        )?;
        check(pos(self.fps), "fps", self.fps, "a finite frame rate > 0")?;
        check(
            non_neg(self.stereo_baseline_m) && self.stereo_baseline_m < 0.1,
            "stereo_baseline_m",
            self.stereo_baseline_m,
            "a baseline of 0 (mono) to 0.1 m",
        )?;
        check(
            non_neg(self.breathing_amplitude_m) && self.breathing_amplitude_m < 0.005,
            "breathing_amplitude_m",
            self.breathing_amplitude_m,
            "0 to 5 mm",
        )?;
        check(
            pos(self.breathing_period_s),
            "breathing_period_s",
            self.breathing_period_s,
            "a period > 0 s",
        )?;
        check(
            non_neg(self.noise_sigma) && self.noise_sigma <= 64.0,
            "noise_sigma",
            self.noise_sigma,
            "0 to 64 grey levels",
        )?;
        check(
            self.focal_scale.is_finite() && (0.1..=10.0).contains(&self.focal_scale),
            "focal_scale",
            self.focal_scale,
            "0.1 to 10 (fx / width)",
        )?;
        check(
            self.edge_length_m.is_finite() && (1e-4..=0.01).contains(&self.edge_length_m),
            "edge_length_m",
            self.edge_length_m,
            "0.1 to 10 mm",
        )?;
        check(
            self.texel_size_m.is_finite() && (2e-5..=0.005).contains(&self.texel_size_m),
            "texel_size_m",
            self.texel_size_m,
            "0.02 to 5 mm",
        )?;
        check(
            non_neg(self.specular),
            "specular",
            self.specular,
            "a strength >= 0",
        )?;
        check(
            pos(self.shininess),
            "shininess",
            self.shininess,
            "an exponent > 0",
        )?;
        check(pos(self.exposure), "exposure", self.exposure, "a scale > 0")?;
        check(
            self.vignetting.is_finite() && (0.0..=1.0).contains(&self.vignetting),
            "vignetting",
            self.vignetting,
            "0 to 1",
        )?;
        check(pos(self.gamma), "gamma", self.gamma, "a gamma > 0")?;
        check(
            non_neg(self.tremor_rad) && self.tremor_rad < 0.1,
            "tremor_rad",
            self.tremor_rad,
            "0 to 0.1 rad",
        )?;
        check(
            non_neg(self.tremor_m) && self.tremor_m < 0.005,
            "tremor_m",
            self.tremor_m,
            "0 to 5 mm",
        )?;
        check(
            pos(self.near_m),
            "near_m",
            self.near_m,
            "a near plane > 0 m",
        )?;
        check(
            self.far_m.is_finite() && self.far_m > self.near_m,
            "far_m",
            self.far_m,
            "a far plane beyond near_m",
        )?;
        let t = &self.tube;
        check(
            t.radius_m.is_finite() && (0.003..=0.2).contains(&t.radius_m),
            "tube.radius_m",
            t.radius_m,
            "3 mm to 0.2 m",
        )?;
        check(
            t.radius_variation.is_finite() && (0.0..0.5).contains(&t.radius_variation),
            "tube.radius_variation",
            t.radius_variation,
            "0 to 0.5",
        )?;
        check(
            non_neg(t.fold_amplitude_m) && t.fold_amplitude_m < 0.4 * t.radius_m,
            "tube.fold_amplitude_m",
            t.fold_amplitude_m,
            "0 to 0.4 radius",
        )?;
        check(
            pos(t.fold_wavelength_m),
            "tube.fold_wavelength_m",
            t.fold_wavelength_m,
            "> 0 m",
        )?;
        check(
            pos(t.fold_width_m),
            "tube.fold_width_m",
            t.fold_width_m,
            "> 0 m",
        )?;
        check(
            non_neg(t.max_curvature_per_m) && t.max_curvature_per_m < 0.5 / t.radius_m,
            "tube.max_curvature_per_m",
            t.max_curvature_per_m,
            "0 to 0.5 / radius (the tube must not fold over itself)",
        )?;
        check(
            non_neg(t.speed_m_per_s) && t.speed_m_per_s < 1.0,
            "tube.speed_m_per_s",
            t.speed_m_per_s,
            "0 to 1 m/s",
        )?;
        check(
            non_neg(t.camera_offset_m) && t.camera_offset_m < 0.4 * t.radius_m,
            "tube.camera_offset_m",
            t.camera_offset_m,
            "0 to 0.4 radius",
        )?;
        check(
            non_neg(t.wobble_rad) && t.wobble_rad < 0.6,
            "tube.wobble_rad",
            t.wobble_rad,
            "0 to 0.6 rad",
        )?;
        check(
            t.lookahead_m.is_finite() && (0.01..=2.0).contains(&t.lookahead_m),
            "tube.lookahead_m",
            t.lookahead_m,
            "0.01 to 2 m",
        )?;
        if self.scene == SceneKind::Tube {
            // The tube mesh and texture grow with the path: 3 m is 1.2 M vertices.
            let length_m =
                t.speed_m_per_s * self.frames.saturating_sub(1) as f64 / self.fps + t.lookahead_m;
            check(
                length_m <= 3.0,
                "frames",
                self.frames as f64,
                "a tube path (speed x duration + lookahead) of at most 3 m",
            )?;
        }
        let s = &self.surface;
        check(
            s.distance_m.is_finite() && (0.005..=1.0).contains(&s.distance_m),
            "surface.distance_m",
            s.distance_m,
            "5 mm to 1 m",
        )?;
        check(
            s.distance_variation.is_finite() && (0.0..0.8).contains(&s.distance_variation),
            "surface.distance_variation",
            s.distance_variation,
            "0 to 0.8",
        )?;
        check(
            non_neg(s.bump_amplitude_m) && s.bump_amplitude_m < 0.5 * s.distance_m,
            "surface.bump_amplitude_m",
            s.bump_amplitude_m,
            "0 to half the distance",
        )?;
        check(
            s.bump_count <= 10_000,
            "surface.bump_count",
            s.bump_count as f64,
            "at most 10000 bumps",
        )?;
        check(
            s.curvature_radius_m.is_finite() && s.curvature_radius_m > 2.0 * s.distance_m,
            "surface.curvature_radius_m",
            s.curvature_radius_m,
            "a radius above twice the distance",
        )?;
        check(
            non_neg(s.lateral_motion_m) && s.lateral_motion_m < 1.0,
            "surface.lateral_motion_m",
            s.lateral_motion_m,
            "0 to 1 m",
        )?;
        check(
            s.tilt_rad.is_finite() && (0.0..1.0).contains(&s.tilt_rad),
            "surface.tilt_rad",
            s.tilt_rad,
            "0 to 1 rad",
        )?;
        Ok(())
    }
}
