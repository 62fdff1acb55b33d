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
    /// First frame index to fuse (inclusive).
    #[arg(long, default_value_t = 0)]
    pub first: usize,
    /// Last frame index to fuse (inclusive; default: the last frame).
    #[arg(long)]
    pub last: Option<usize>,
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
    /// Fuse this folder's depth instead of the dataset's: `edam depth` output (uint16 mm
    /// PNGs or float metre `.npy`, named after the colour frames).
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Refine each frame's depth against the map before fusing it: fit a robust scale (and
    /// shift) to the map's depth ray-cast from the frame's pose (`edam::depth::refine`).
    #[arg(long, value_enum, default_value_t = RefineArg::Off)]
    pub refine: RefineArg,
    /// Frame offsets of the views for `--refine multiview` (their poses from the trajectory;
    /// the live fusion node has only past keyframes: use negative offsets to mimic it).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        default_value = "-10,-5,5,10"
    )]
    pub refine_views: Vec<i64>,
    /// Write the depth that was fused (after refinement) here, float metre `.npy` named after
    /// the colour frames, for `edam eval depth` / `edam eval depth-stability`.
    #[arg(long)]
    pub integrated_depth_out: Option<PathBuf>,
    /// Print the statistics as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `--refine` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RefineArg {
    /// Fuse the depth as given.
    Off,
    /// A scale per frame.
    Scale,
    /// A scale and a shift per frame.
    ScaleShift,
    /// Multi-view photometric refinement with the frames at `--refine-views` offsets.
    Multiview,
    /// Multi-view refinement, then a scale against the map.
    MultiviewScale,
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
    /// Frames whose depth was corrected against the map (`--refine`).
    frames_refined: usize,
    /// Median over refined frames of `|scale - 1|`, percent.
    median_scale_change_pct: f64,
    /// Median over refined frames of `|shift|`, mm.
    median_shift_mm: f64,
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
    let last = args
        .last
        .unwrap_or(usize::MAX)
        .min(seq.len().saturating_sub(1));
    let mut picked: Vec<usize> = (args.first..=last)
        .step_by(args.every)
        .filter(|&i| i < seq.len())
        .collect();
    if let Some(max) = args.max_frames {
        picked.truncate(max);
    }
    anyhow::ensure!(
        !picked.is_empty(),
        "{}: no frames to fuse",
        seq.root.display()
    );

    // One pose per picked frame: from the trajectory by time stamp, or the dataset's GT.
    // The trajectory is read once; `--refine multiview` also needs the other frames' poses.
    let trajectory = match &args.trajectory {
        Some(path) => Some((path, read_tum(path)?)),
        None => None,
    };
    let frame_times: Vec<f64> = picked.iter().map(|&i| seq.frames[i].timestamp_s).collect();
    let poses: Vec<Option<edam::geometry::Pose>> = match &trajectory {
        Some((path, trajectory)) => {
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

    let refine = edam::depth::refine::RefineSettings {
        mode: match args.refine {
            RefineArg::Off => edam::depth::refine::RefineMode::Off,
            RefineArg::Scale => edam::depth::refine::RefineMode::Scale,
            RefineArg::ScaleShift => edam::depth::refine::RefineMode::ScaleShift,
            RefineArg::Multiview => edam::depth::refine::RefineMode::Off,
            RefineArg::MultiviewScale => edam::depth::refine::RefineMode::Scale,
        },
        ..Default::default()
    };
    let raycast = edam::fusion::raycast::RaycastOptions {
        max_depth_m: args.max_depth_m,
        ..Default::default()
    };
    if let Some(dir) = &args.integrated_depth_out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut corrections: Vec<edam::depth::refine::DepthCorrection> = Vec::new();
    let multiview = matches!(
        args.refine,
        RefineArg::Multiview | RefineArg::MultiviewScale
    );
    let mv_settings = edam::depth::multiview::MultiViewSettings::default();
    let mut mv_stats: Vec<edam::depth::multiview::MultiViewStats> = Vec::new();
    // Poses of every frame (not only the fused ones), for the multi-view neighbours.
    let all_poses: Vec<Option<edam::geometry::Pose>> = match (&trajectory, multiview) {
        (Some((_, trajectory)), true) => {
            let times: Vec<f64> = trajectory.iter().map(|p| p.timestamp_s).collect();
            let frame_times: Vec<f64> = seq.frames.iter().map(|f| f.timestamp_s).collect();
            edam::fusion::match_poses_to_frames(&frame_times, &times, ASSOCIATION_TOLERANCE_S)
                .into_iter()
                .map(|m| m.map(|k| trajectory[k].world_from_camera))
                .collect()
        }
        (None, true) => seq.frames.iter().map(|f| f.world_from_camera_gt).collect(),
        _ => Vec::new(),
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
        let stem = seq.frames[i]
            .color_path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut depth = match &args.depth {
            Some(dir) => super::eval_depth::read_pred(dir, &stem)
                .with_context(|| format!("depth of frame {i}"))?,
            None => frame.depth_m.clone().with_context(|| {
                format!("frame {i} of {} has no depth image", seq.root.display())
            })?,
        };
        let start = Instant::now();
        if multiview {
            let (refined, st) = refine_multiview_frame(
                &seq,
                i,
                &frame,
                pose,
                &depth,
                &all_poses,
                &args.refine_views,
                &mv_settings,
            )?;
            depth = refined;
            mv_stats.push(st);
        }
        if refine.mode != edam::depth::refine::RefineMode::Off {
            let map_depth =
                edam::fusion::raycast::render_depth(&volume, &seq.camera, pose, &raycast);
            if let Ok(c) = edam::depth::refine::fit_to_reference(&depth, &map_depth, &refine) {
                edam::depth::refine::apply(&mut depth, &c);
                corrections.push(c);
            }
        }
        volume
            .integrate(&seq.camera, pose, &depth, Some(&frame.color))
            .with_context(|| format!("integrating frame {i}"))?;
        integration_s += start.elapsed().as_secs_f64();
        if let Some(dir) = &args.integrated_depth_out {
            edam::io::npy::write_npy_f32(&dir.join(format!("{stem}.npy")), &depth)?;
        }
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
    let median = |mut v: Vec<f64>| -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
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
        frames_refined: corrections.len(),
        median_scale_change_pct: median(
            corrections
                .iter()
                .map(|c| (c.scale - 1.0).abs() * 100.0)
                .collect(),
        ),
        median_shift_mm: median(corrections.iter().map(|c| c.shift_m.abs() * 1e3).collect()),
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
        if multiview {
            let measured: usize = mv_stats.iter().map(|s| s.measured).sum();
            let cells: usize = mv_stats.iter().map(|s| s.cells).sum();
            let mut change: Vec<f64> = mv_stats.iter().map(|s| s.median_change_rel).collect();
            change.sort_by(f64::total_cmp);
            println!(
                "multi-view refinement of {} frames: {:.1} % of grid cells measured, median change {:.2} %",
                mv_stats.len(),
                100.0 * measured as f64 / cells.max(1) as f64,
                100.0 * change.get(change.len() / 2).copied().unwrap_or(0.0)
            );
        }
        if refine.mode != edam::depth::refine::RefineMode::Off {
            println!(
                "refined {} of {} frames against the map: median |scale - 1| {:.2} %, median |shift| {:.3} mm",
                stats.frames_refined,
                stats.frames_fused,
                stats.median_scale_change_pct,
                stats.median_shift_mm
            );
        }
    }
    Ok(())
}

/// Multi-view refinement of frame `i`'s depth with the frames at `offsets` that have poses.
#[allow(clippy::too_many_arguments)]
fn refine_multiview_frame(
    seq: &edam::io::dataset::Sequence,
    i: usize,
    frame: &edam::io::dataset::Frame,
    world_from_keyframe: &edam::geometry::Pose,
    depth: &edam::image::DepthImage,
    poses: &[Option<edam::geometry::Pose>],
    offsets: &[i64],
    settings: &edam::depth::multiview::MultiViewSettings,
) -> anyhow::Result<(
    edam::image::DepthImage,
    edam::depth::multiview::MultiViewStats,
)> {
    use edam::image::{GreyImage, Mask};
    let grey_of = |rgb: &edam::image::Rgb8Image| -> anyhow::Result<GreyImage> {
        let mut g = GreyImage::new(rgb.width(), rgb.height(), 0.0);
        edam::image::grey_from_rgb(rgb, &mut g)?;
        Ok(g)
    };
    let grey = grey_of(&frame.color)?;
    let mut ignore = Mask::new(1, 1, false);
    edam::image::black_border_mask(&frame.color, &Default::default(), &mut ignore);
    edam::image::add_specular_mask(&frame.color, 250, 3, &mut ignore);
    let mut images = Vec::new();
    for &o in offsets {
        let j = i as i64 + o;
        if j < 0 || j as usize >= seq.len() || o == 0 {
            continue;
        }
        let j = j as usize;
        let Some(Some(world_from_view)) = poses.get(j) else {
            continue;
        };
        let other = seq
            .load(j)
            .with_context(|| format!("frame {j} of {}", seq.root.display()))?;
        images.push((
            grey_of(&other.color)?,
            world_from_view.inverse() * world_from_keyframe,
        ));
    }
    let views: Vec<edam::depth::multiview::View<'_>> = images
        .iter()
        .map(|(g, p)| edam::depth::multiview::View {
            grey: g,
            view_from_keyframe: *p,
        })
        .collect();
    Ok(edam::depth::multiview::refine_multiview(
        &seq.camera,
        &grey,
        Some(&ignore),
        depth,
        &views,
        settings,
    ))
}
