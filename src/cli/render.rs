//! `edam render`: draw a mesh and a camera path into a PNG, headless; with `--dataset` and
//! `--frame`, the four panels of [`edam::render::composite`] (the frame, its depth, the map
//! from its pose, the overview).

use std::path::PathBuf;

use anyhow::Context;
use edam::fusion::poses::match_poses_to_frames;
use edam::io::dataset::{ASSOCIATION_TOLERANCE_S, DatasetOptions, open_dataset};
use edam::io::ply::read_ply;
use edam::io::png::write_rgb_png;
use edam::io::trajectory::read_tum;
use edam::render::{CompositeInputs, ViewOptions, render_composite, render_overview};

/// Arguments of `edam render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// The mesh (PLY, binary or ASCII), world frame.
    pub mesh: PathBuf,
    /// A TUM trajectory (`t tx ty tz qx qy qz qw`, world_from_camera) to draw on the mesh.
    #[arg(long)]
    pub trajectory: Option<PathBuf>,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Image width, pixels.
    #[arg(long, default_value_t = 1280)]
    pub width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = 960)]
    pub height: u32,
    /// Draw a camera frustum every N poses (0: about 12 along the path).
    #[arg(long, default_value_t = 0)]
    pub frustum_every: usize,
    /// The dataset the trajectory was estimated on: draw four panels, frame `--frame` of it,
    /// its depth, the map from its estimated pose and the overview (each panel
    /// `--width / 2` wide).
    #[arg(long, requires_all = ["frame", "trajectory"])]
    pub dataset: Option<PathBuf>,
    /// Frame index (with `--dataset`); its pose is the trajectory's at the frame's time.
    #[arg(long, requires = "dataset")]
    pub frame: Option<usize>,
    /// The frame's depth: `gt` (the dataset's own) or a folder of 16-bit PNGs named like the
    /// colour frames (`edam depth --format png-mm` output).
    #[arg(long, default_value = "gt")]
    pub depth: String,
    /// Depth PNG units per metre (default: the layout's).
    #[arg(long)]
    pub depth_scale: Option<f64>,
}

/// Frames tried around `--frame` for one with a pose and depth.
const MAX_FRAMES_TRIED: usize = 200;

/// The frame nearest `wanted` (itself first) that the trajectory has a pose for and that has
/// depth (`depth`: `gt` or a folder of PNGs), with that pose, its images and its depth.
fn posed_frame(
    seq: &edam::io::dataset::Sequence,
    timed: &[edam::io::trajectory::TimedPose],
    wanted: usize,
    depth: &str,
) -> anyhow::Result<(
    usize,
    edam::geometry::Pose,
    edam::io::dataset::Frame,
    edam::image::DepthImage,
)> {
    if depth != "gt" && !std::path::Path::new(depth).is_dir() {
        anyhow::bail!("--depth {depth}: expected gt or a folder of depth PNGs");
    }
    let frame_times: Vec<f64> = seq.frames.iter().map(|f| f.timestamp_s).collect();
    let pose_times: Vec<f64> = timed.iter().map(|p| p.timestamp_s).collect();
    let pose_of = match_poses_to_frames(&frame_times, &pose_times, ASSOCIATION_TOLERANCE_S);
    let mut order: Vec<usize> = (0..seq.len()).collect();
    order.sort_by_key(|&j| j.abs_diff(wanted));
    for &j in order.iter().take(MAX_FRAMES_TRIED) {
        let Some(pose) = pose_of[j].map(|k| timed[k].world_from_camera) else {
            continue;
        };
        let mut frame = seq
            .load(j)
            .with_context(|| format!("frame {j} of {}", seq.root.display()))?;
        let d = match depth {
            "gt" => frame.depth_m.take(),
            dir => super::track::load_depth_for(
                std::path::Path::new(dir),
                &seq.frames[j].color_path,
                seq.depth_units_per_m,
            )
            .ok(),
        };
        if let Some(d) = d {
            return Ok((j, pose, frame, d));
        }
    }
    anyhow::bail!(
        "{}: none of the {MAX_FRAMES_TRIED} frames nearest --frame {wanted} has both a trajectory pose (within {ASSOCIATION_TOLERANCE_S} s) and depth ({depth})",
        seq.root.display()
    )
}

/// Runs the subcommand.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    let mesh = read_ply(&args.mesh)?;
    let timed = match &args.trajectory {
        Some(p) => read_tum(p)?,
        None => Vec::new(),
    };
    let path: Vec<_> = timed.iter().map(|t| t.world_from_camera).collect();
    let options = ViewOptions {
        width: args.width,
        height: args.height,
        frustum_every: args.frustum_every,
        ..ViewOptions::default()
    };
    let image = match (&args.dataset, args.frame) {
        (Some(dir), Some(i)) => {
            let seq = open_dataset(
                dir,
                &DatasetOptions {
                    depth_units_per_m: args.depth_scale,
                },
            )?;
            if i >= seq.len() {
                anyhow::bail!("--frame {i}: {} has {} frames", dir.display(), seq.len());
            }
            let (i, pose, frame, depth) = posed_frame(&seq, &timed, i, &args.depth)?;
            if Some(i) != args.frame {
                tracing::info!("frame {i} drawn: the nearest to --frame with a pose and depth");
            }
            let inputs = CompositeInputs {
                color: &frame.color,
                depth_m: &depth,
                camera: &seq.camera,
                world_from_camera: &pose,
                mesh: &mesh,
                path: &path,
            };
            render_composite(&inputs, (args.width / 2).max(1), &options)
        }
        _ => render_overview(&mesh, &path, &options),
    }
    .with_context(|| format!("cannot render {}", args.mesh.display()))?;
    write_rgb_png(&args.out, &image)?;
    tracing::info!(
        vertices = mesh.vertices.len(),
        triangles = mesh.triangles.len(),
        poses = path.len(),
        "wrote {}",
        args.out.display()
    );
    Ok(())
}
