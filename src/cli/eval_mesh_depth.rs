//! `edam eval mesh-depth`: a ground-truth-free check of a fused mesh on real data. The mesh is
//! rendered into frames that were *not* fused, at their tracked poses, and the rendered depth
//! is compared with those frames' own (stereo) depth.

use std::path::PathBuf;

use anyhow::{Context, bail};
use edam::fusion::poses::match_poses_to_frames;
use edam::io::dataset::{DatasetOptions, open_dataset};
use edam::render::{CullMode, RasterOptions, RasterOutput, Rasterizer};

/// Arguments of `edam eval mesh-depth`.
#[derive(Debug, clap::Args)]
pub struct EvalMeshDepthArgs {
    /// The fused mesh (PLY), in the trajectory's world frame.
    #[arg(long)]
    pub mesh: PathBuf,
    /// The dataset whose depth is the reference.
    #[arg(long)]
    pub dataset: PathBuf,
    /// The trajectory the mesh was fused with (TUM, world_from_camera).
    #[arg(long)]
    pub trajectory: PathBuf,
    /// Evaluate frames whose index modulo `every` is `offset`, e.g. `--every 2 --offset 1` for
    /// the frames that `edam fuse --every 2` skipped.
    #[arg(long, default_value_t = 2)]
    pub every: usize,
    /// See `--every`.
    #[arg(long, default_value_t = 1)]
    pub offset: usize,
    /// Reference depth beyond this is ignored, metres (EDaM's saturation).
    #[arg(long, default_value_t = 0.3)]
    pub max_depth_m: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `edam eval mesh-depth`.
pub fn run(args: EvalMeshDepthArgs) -> anyhow::Result<()> {
    if args.every == 0 || args.offset >= args.every {
        bail!("--offset must be below --every (> 0)");
    }
    let mesh = edam::io::ply::read_ply(&args.mesh)?;
    if mesh.triangles.is_empty() {
        bail!("{}: the mesh has no triangles", args.mesh.display());
    }
    let seq = open_dataset(&args.dataset, &DatasetOptions::default())?;
    let poses = edam::io::trajectory::read_tum(&args.trajectory)?;
    let frame_times: Vec<f64> = seq.frames.iter().map(|f| f.timestamp_s).collect();
    let pose_times: Vec<f64> = poses.iter().map(|p| p.timestamp_s).collect();
    let matched = match_poses_to_frames(&frame_times, &pose_times, 1e-3);
    let cam = seq.camera;
    let mut raster = Rasterizer::new();
    let mut out = RasterOutput::new(cam.width, cam.height);
    let options = RasterOptions {
        cull: CullMode::None,
        far_m: 10.0,
        ..Default::default()
    };
    let mut errors_mm: Vec<f32> = Vec::new();
    let (mut reference_px, mut covered_px, mut frames) = (0usize, 0usize, 0usize);
    let bar = super::progress_bar(seq.len() as u64, "mesh-depth");
    for (i, m) in matched.iter().enumerate() {
        bar.inc(1);
        if i % args.every != args.offset {
            continue;
        }
        let Some(pose_index) = m else { continue };
        let frame = seq.load(i)?;
        let Some(depth) = frame.depth_m else { continue };
        raster
            .render(
                &mesh.vertices,
                &mesh.triangles,
                None,
                &cam,
                &poses[*pose_index].world_from_camera,
                &options,
                &mut out,
            )
            .with_context(|| format!("rendering the mesh into frame {i}"))?;
        frames += 1;
        for (r, d) in out.depth_m.data().iter().zip(depth.data()) {
            if !(d.is_finite() && (*d as f64) < args.max_depth_m) {
                continue;
            }
            reference_px += 1;
            if r.is_finite() {
                covered_px += 1;
                errors_mm.push((r - d).abs() * 1e3);
            }
        }
    }
    bar.finish_and_clear();
    if errors_mm.is_empty() {
        bail!("the mesh covers no reference depth pixel in the evaluated frames");
    }
    errors_mm.sort_by(f32::total_cmp);
    let q = |p: f64| errors_mm[((errors_mm.len() - 1) as f64 * p) as usize];
    let mean = errors_mm.iter().map(|&e| e as f64).sum::<f64>() / errors_mm.len() as f64;
    let coverage = covered_px as f64 / reference_px.max(1) as f64;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "frames": frames, "median_mm": q(0.5), "mean_mm": mean, "p90_mm": q(0.9),
                "coverage": coverage, "pixels": errors_mm.len(),
            }))?
        );
    } else {
        println!(
            "{frames} held-out frames: |rendered mesh depth - reference depth| median {:.3} mm, mean {mean:.3} mm, p90 {:.3} mm; the mesh covers {:.1} % of the reference pixels",
            q(0.5),
            q(0.9),
            coverage * 100.0
        );
    }
    Ok(())
}
