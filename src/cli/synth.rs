//! `edam synth`: render a synthetic endoscopy sequence with exact ground truth into the TUM
//! RGB-D layout, plus `mesh_gt.ply` (the part of the scene the camera saw) and `scene.json`.

use std::path::PathBuf;

use anyhow::Context;
use edam::io::dataset::TumWriter;
use edam::io::ply::write_ply;
use edam::synth::{LightMode, SceneKind, SynthBuffers, SynthConfig, SynthScene};

/// Depth PNG units per metre for synthetic sequences: 0.02 mm steps, far below the 0.05 mm
/// consistency tolerance, and up to 1.31 m in a uint16.
pub const SYNTH_DEPTH_UNITS_PER_M: f64 = 50_000.0;

/// Scene choice on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SceneArg {
    /// A colon-like tube with haustral folds, the camera inside.
    Tube,
    /// A tissue surface (abdominal wall) seen from 6-10 cm.
    Surface,
}

/// Lighting choice on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum LightArg {
    /// A point light at the camera: falloff, cosine, vignetting, highlights.
    CoLocated,
    /// Constant illumination.
    Ambient,
}

/// Arguments of `edam synth`.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Output folder (created; existing files with the same names are overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of frames.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Image width, pixels.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = 256)]
    pub height: u32,
    /// Seed of everything random; the same seed gives the same bytes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Scene.
    #[arg(long, value_enum, default_value_t = SceneArg::Tube)]
    pub scene: SceneArg,
    /// Lighting.
    #[arg(long, value_enum, default_value_t = LightArg::CoLocated)]
    pub light: LightArg,
    /// Also render the right view of a rectified stereo pair with this baseline, millimetres.
    #[arg(long, default_value_t = 0.0)]
    pub stereo_baseline_mm: f64,
    /// Slow breathing deformation (the ground-truth mesh is the rest state).
    #[arg(long)]
    pub deform: bool,
    /// A rectification-like black border with invalid depth.
    #[arg(long)]
    pub black_border: bool,
    /// Go out and come back over the same tissue (the last frame at the first frame's pose).
    #[arg(long)]
    pub revisit: bool,
    /// Sensor noise, standard deviation in grey levels.
    #[arg(long, default_value_t = 2.0)]
    pub noise: f64,
    /// Frame rate, frames per second.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// A JSON file with a full or partial generator config, or a `scene.json` written
    /// earlier (its "config" is used). When given it replaces the flags above, so a
    /// `scene.json` reproduces its sequence exactly.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

impl SynthArgs {
    /// The generator configuration these arguments describe.
    pub fn to_config(&self) -> anyhow::Result<SynthConfig> {
        if let Some(path) = &self.config {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read synth config {}", path.display()))?;
            let mut value: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{}: not JSON", path.display()))?;
            if let Some(inner) = value.get_mut("config").filter(|c| c.is_object()) {
                value = inner.take();
            }
            let config: SynthConfig = serde_json::from_value(value)
                .with_context(|| format!("{}: not a valid synth config", path.display()))?;
            return Ok(config);
        }
        Ok(SynthConfig {
            scene: match self.scene {
                SceneArg::Tube => SceneKind::Tube,
                SceneArg::Surface => SceneKind::Surface,
            },
            frames: self.frames,
            width: self.width,
            height: self.height,
            seed: self.seed,
            fps: self.fps,
            light: match self.light {
                LightArg::CoLocated => LightMode::CoLocated,
                LightArg::Ambient => LightMode::Ambient,
            },
            stereo_baseline_m: self.stereo_baseline_mm * 1e-3,
            deform: self.deform,
            revisit: self.revisit,
            black_border: self.black_border,
            noise_sigma: self.noise,
            ..SynthConfig::default()
        })
    }
}

/// Runs the subcommand.
pub fn run(args: SynthArgs) -> anyhow::Result<()> {
    let config = args.to_config()?;
    let scene = SynthScene::new(&config).context("cannot build the synthetic scene")?;
    let camera = *scene.camera();
    tracing::info!(
        scene = ?config.scene,
        frames = config.frames,
        width = config.width,
        height = config.height,
        vertices = scene.mesh().vertices.len(),
        triangles = scene.mesh().triangles.len(),
        "synthesising into {}",
        args.out.display()
    );
    let mut writer = TumWriter::create(&args.out, &camera, SYNTH_DEPTH_UNITS_PER_M)?;
    let mut buffers = SynthBuffers::default();
    let mut seen = vec![false; scene.mesh().triangles.len()];
    let bar = super::progress_bar(config.frames as u64, "synth");
    for i in 0..scene.len() {
        let frame = scene.render(i, &mut buffers)?;
        for &t in &frame.visible_triangles {
            seen[t as usize] = true;
        }
        writer.write_frame(
            frame.timestamp_s,
            &frame.color,
            Some(&frame.depth_m),
            frame.right_color.as_ref(),
            Some(&frame.world_from_camera),
        )?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    writer.finish()?;
    let gt = scene.mesh_subset(&seen)?;
    let mesh_path = args.out.join("mesh_gt.ply");
    write_ply(&mesh_path, &gt)?;
    let json_path = args.out.join("scene.json");
    let json = serde_json::to_string_pretty(&scene.parameters_json())?;
    std::fs::write(&json_path, json + "\n")
        .with_context(|| format!("cannot write {}", json_path.display()))?;
    tracing::info!(
        frames = scene.len(),
        gt_triangles = gt.triangles.len(),
        gt_area_cm2 = gt.area_m2() * 1e4,
        "wrote {} ({}, {})",
        args.out.display(),
        mesh_path.display(),
        json_path.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use edam::io::dataset::{DatasetOptions, open_dataset};
    use edam::synth::SynthFrame;
    use nalgebra::Point3;

    #[test]
    fn written_sequence_loads_and_is_consistent() {
        let dir = tempfile::tempdir().expect("temp dir");
        let out = dir.path().join("seq");
        let args = SynthArgs {
            out: out.clone(),
            frames: 4,
            width: 64,
            height: 48,
            seed: 5,
            scene: SceneArg::Surface,
            light: LightArg::CoLocated,
            stereo_baseline_mm: 4.0,
            deform: false,
            revisit: false,
            black_border: true,
            noise: 2.0,
            fps: 30.0,
            config: None,
        };
        let config = args.to_config().expect("config");
        run(args).expect("synth runs");
        let seq = open_dataset(&out, &DatasetOptions::default()).expect("loads as TUM");
        assert_eq!(seq.len(), 4);
        assert_eq!(seq.depth_units_per_m, SYNTH_DEPTH_UNITS_PER_M);
        let scene = SynthScene::new(&config).expect("valid");
        assert_eq!(&seq.camera, scene.camera());
        let f0 = seq.load(0).expect("frame 0");
        let f3 = seq.load(3).expect("frame 3");
        assert!(f0.right.is_some());
        // What was written is what the generator renders (depth quantised to 0.02 mm).
        let mut buffers = SynthBuffers::default();
        let rendered: SynthFrame = scene.render(3, &mut buffers).expect("renders").clone();
        assert_eq!(f3.color, rendered.color);
        let gt3 = f3.world_from_camera_gt.expect("gt pose");
        assert!(
            (gt3.translation.vector - rendered.world_from_camera.translation.vector).norm() < 1e-8
        );
        // Reprojection of frame 0's depth into frame 3 through the written GT poses.
        let (d0, d3) = (f0.depth_m.expect("depth"), f3.depth_m.expect("depth"));
        let gt0 = f0.world_from_camera_gt.expect("gt pose");
        let cam = seq.camera;
        let j_from_i = gt3.inverse() * gt0;
        let mut errors = Vec::new();
        for v in 0..cam.height {
            for u in 0..cam.width {
                let z = d0.get(u, v);
                if !z.is_finite() {
                    continue;
                }
                let p = j_from_i * Point3::from(cam.unproject(u as f64, v as f64, z as f64));
                if let Some(uv) = cam.project(&p.coords)
                    && let Some(zj) =
                        edam::image::sample_bilinear(&d3, uv.x, uv.y).filter(|d| d.is_finite())
                {
                    errors.push((zj as f64 - p.z).abs());
                }
            }
        }
        errors.sort_by(f64::total_cmp);
        assert!(errors.len() > 64 * 48 / 2);
        // Quantisation (0.02 mm) and pose text precision (1 nm) dominate; 0.05 mm is the spec.
        let median = errors[errors.len() / 2];
        assert!(median < 5e-5, "median reprojection error {median} m");
        let gt = edam::io::ply::read_ply(&out.join("mesh_gt.ply")).expect("mesh");
        assert!(!gt.triangles.is_empty() && gt.colors.len() == gt.vertices.len());
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("scene.json")).expect("json"))
                .expect("parses");
        assert_eq!(json["config"]["seed"], 5);
    }
}
