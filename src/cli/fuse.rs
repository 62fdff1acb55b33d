//! `edam fuse`: integrate the registered RGB-D frames of a dataset into a TSDF and write the
//! mesh as binary PLY with colours.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use edam::fusion::{SdfMode, TsdfConfig, TsdfVolume, require_pose_for_every_frame};
use edam::io::dataset::{ASSOCIATION_TOLERANCE_S, DatasetOptions, open_dataset};
use edam::io::ply::write_ply;
use edam::io::trajectory::read_tum;

/// Arguments of `edam fuse`.
#[derive(Debug, clap::Args)]
pub struct FuseArgs {
    /// Dataset folder with depth (TUM RGB-D, Hamlyn rectified or EDaM test layout).
    #[arg(long)]
    pub dataset: PathBuf,
    /// TUM trajectory (`t tx ty tz qx qy qz qw`, world_from_camera); poses are matched to
    /// frames by time stamp. Without it, the dataset's ground-truth poses are used.
    #[arg(long)]
    pub trajectory: Option<PathBuf>,
    /// Output mesh (binary PLY with normals and colours).
    #[arg(long)]
    pub out: PathBuf,
    /// Voxel edge, metres.
    #[arg(long, default_value_t = 0.001)]
    pub voxel_size_m: f64,
    /// Truncation distance, metres.
    #[arg(long, default_value_t = 0.005)]
    pub truncation_m: f64,
    /// Fuse every N-th frame.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Depth at or beyond this is ignored, metres (EDaM saturates at 0.3).
    #[arg(long, default_value_t = 0.3)]
    pub max_depth_m: f64,
    /// Weight cap per voxel, in observations.
    #[arg(long, default_value_t = 64.0)]
    pub max_weight: f32,
    /// Exact depth (synthetic or ground truth): point-to-plane distances, a two-voxel
    /// behind-surface band and no depth error; overrides the three options below.
    #[arg(long)]
    pub exact_depth: bool,
    /// Signed distance: along-z (KinectFusion, Open3D), along-ray (voxblox) or
    /// point-to-plane (the pixel's tangent plane; for exact depth).
    #[arg(long, value_enum, default_value_t = SdfModeArg::AlongZ)]
    pub sdf_mode: SdfModeArg,
    /// Voxels more than this many voxel edges (or three depth errors, if wider) behind the
    /// observed depth are not updated; truncation / voxel size: the classic symmetric band.
    #[arg(long, default_value_t = TsdfConfig::default().behind_band_voxels)]
    pub behind_band_voxels: f64,
    /// Relative standard deviation of the depth (0 for exact depth).
    #[arg(long, default_value_t = TsdfConfig::default().depth_noise_rel)]
    pub depth_noise_rel: f64,
    /// Allocate blocks from every N-th pixel's ray (both directions); 1 = every pixel.
    #[arg(long, default_value_t = 2)]
    pub allocation_stride_px: u32,
    /// Depth PNG units per metre (default: the layout's).
    #[arg(long)]
    pub depth_scale: Option<f64>,
    /// Fuse at most this many frames (after --every).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Skip frames without a pose instead of failing (a tracker that lost track).
    #[arg(long)]
    pub allow_missing_poses: bool,
    /// Threads for integration and meshing (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Also save the whole TSDF map here (reload it with --load-map).
    #[arg(long)]
    pub save_map: Option<PathBuf>,
    /// Start from a saved map instead of an empty one (its voxel size and truncation win).
    #[arg(long)]
    pub load_map: Option<PathBuf>,
    /// Print the statistics as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `--sdf-mode` values.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SdfModeArg {
    /// Distance to the pixel's tangent plane.
    PointToPlane,
    /// Difference of z-depths.
    AlongZ,
    /// Distance along the viewing ray.
    AlongRay,
}

/// What a run measured, for people (text) and machines (`--json`).
#[derive(Debug, serde::Serialize)]
struct FuseStats {
    frames_fused: usize,
    frames_skipped_without_pose: usize,
    integration_ms_per_frame: f64,
    integration_total_s: f64,
    mesh_extraction_s: f64,
    blocks: usize,
    memory_bytes: usize,
    vertices: usize,
    triangles: usize,
    surface_area_cm2: f64,
    bytes_per_cm2: f64,
    threads: usize,
}

/// Runs `edam fuse`.
pub fn run(args: FuseArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.every >= 1, "--every must be at least 1, got 0");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build()
        .context("cannot start the thread pool")?;
    pool.install(|| fuse(&args))
}

fn fuse(args: &FuseArgs) -> anyhow::Result<()> {
    let seq = open_dataset(
        &args.dataset,
        &DatasetOptions {
            depth_units_per_m: args.depth_scale,
        },
    )?;
    let mut picked: Vec<usize> = (0..seq.len()).step_by(args.every).collect();
    if let Some(max) = args.max_frames {
        picked.truncate(max);
    }
    anyhow::ensure!(
        !picked.is_empty(),
        "{}: no frames to fuse",
        seq.root.display()
    );

    // One pose per picked frame: from the trajectory by time stamp, or the dataset's GT.
    let frame_times: Vec<f64> = picked.iter().map(|&i| seq.frames[i].timestamp_s).collect();
    let poses: Vec<Option<edam::geometry::Pose>> = match &args.trajectory {
        Some(path) => {
            let trajectory = read_tum(path)?;
            let times: Vec<f64> = trajectory.iter().map(|p| p.timestamp_s).collect();
            let matched = if args.allow_missing_poses {
                edam::fusion::match_poses_to_frames(&frame_times, &times, ASSOCIATION_TOLERANCE_S)
            } else {
                require_pose_for_every_frame(&frame_times, &times, ASSOCIATION_TOLERANCE_S)
                    .with_context(|| format!("matching {} to the frames", path.display()))?
                    .into_iter()
                    .map(Some)
                    .collect()
            };
            matched
                .into_iter()
                .map(|m| m.map(|i| trajectory[i].world_from_camera))
                .collect()
        }
        None => {
            let poses: Vec<_> = picked
                .iter()
                .map(|&i| seq.frames[i].world_from_camera_gt)
                .collect();
            if !args.allow_missing_poses
                && let Some(k) = poses.iter().position(Option::is_none)
            {
                anyhow::bail!(
                    "frame {} of {} has no ground-truth pose; pass --trajectory",
                    picked[k],
                    seq.root.display()
                );
            }
            poses
        }
    };

    let parallel = args.threads != 1;
    let mut volume = match &args.load_map {
        Some(path) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
            TsdfVolume::from_bytes(&bytes, parallel)
                .with_context(|| format!("{}: not loaded", path.display()))?
        }
        None => TsdfVolume::new({
            let config = TsdfConfig {
                voxel_size_m: args.voxel_size_m,
                truncation_m: args.truncation_m,
                max_depth_m: args.max_depth_m,
                max_weight: args.max_weight,
                allocation_stride_px: args.allocation_stride_px,
                sdf_mode: match args.sdf_mode {
                    SdfModeArg::PointToPlane => SdfMode::PointToPlane,
                    SdfModeArg::AlongZ => SdfMode::AlongZ,
                    SdfModeArg::AlongRay => SdfMode::AlongRay,
                },
                behind_band_voxels: args.behind_band_voxels,
                depth_noise_rel: args.depth_noise_rel,
                parallel,
                ..TsdfConfig::default()
            };
            if args.exact_depth {
                config.exact_depth()
            } else {
                config
            }
        })?,
    };

    let bar = super::progress_bar(picked.len() as u64, "fusing");
    let mut integration_s = 0.0;
    let mut fused = 0usize;
    let mut skipped = 0usize;
    for (&i, pose) in picked.iter().zip(&poses) {
        let Some(pose) = pose else {
            skipped += 1;
            bar.inc(1);
            continue;
        };
        let frame = seq
            .load(i)
            .with_context(|| format!("frame {i} of {}", seq.root.display()))?;
        let depth = frame
            .depth_m
            .as_ref()
            .with_context(|| format!("frame {i} of {} has no depth image", seq.root.display()))?;
        let start = Instant::now();
        volume
            .integrate(&seq.camera, pose, depth, Some(&frame.color))
            .with_context(|| format!("integrating frame {i}"))?;
        integration_s += start.elapsed().as_secs_f64();
        fused += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();

    let start = Instant::now();
    let mesh = volume.extract_mesh();
    let mesh_s = start.elapsed().as_secs_f64();
    write_ply(&args.out, &mesh)?;
    if let Some(path) = &args.save_map {
        std::fs::write(path, volume.to_bytes())
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let area_cm2 = mesh.area_m2() * 1e4;
    let stats = FuseStats {
        frames_fused: fused,
        frames_skipped_without_pose: skipped,
        integration_ms_per_frame: 1e3 * integration_s / fused.max(1) as f64,
        integration_total_s: integration_s,
        mesh_extraction_s: mesh_s,
        blocks: volume.block_count(),
        memory_bytes: volume.memory_bytes(),
        vertices: mesh.vertices.len(),
        triangles: mesh.triangles.len(),
        surface_area_cm2: area_cm2,
        bytes_per_cm2: volume.memory_bytes() as f64 / area_cm2.max(1e-12),
        threads: rayon::current_num_threads(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&stats)?);
    } else {
        println!(
            "fused {} frames ({} without pose skipped) on {} threads: integration {:.2} ms/frame \
             ({:.3} s), mesh {:.3} s",
            stats.frames_fused,
            stats.frames_skipped_without_pose,
            stats.threads,
            stats.integration_ms_per_frame,
            stats.integration_total_s,
            stats.mesh_extraction_s
        );
        println!(
            "map: {} blocks, {:.1} MiB, {:.0} bytes per cm^2 of surface; mesh: {} vertices, {} \
             triangles, {:.2} cm^2 -> {}",
            stats.blocks,
            stats.memory_bytes as f64 / (1024.0 * 1024.0),
            stats.bytes_per_cm2,
            stats.vertices,
            stats.triangles,
            stats.surface_area_cm2,
            args.out.display()
        );
    }
    Ok(())
}
