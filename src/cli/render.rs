//! `edam render`: draw a mesh and a camera path into a PNG, headless.

use std::path::PathBuf;

use anyhow::Context;
use edam::io::ply::read_ply;
use edam::io::png::write_rgb_png;
use edam::io::trajectory::read_tum;
use edam::render::{ViewOptions, render_overview};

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
}

/// Runs the subcommand.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    let mesh = read_ply(&args.mesh)?;
    let path: Vec<_> = match &args.trajectory {
        Some(p) => read_tum(p)?
            .into_iter()
            .map(|t| t.world_from_camera)
            .collect(),
        None => Vec::new(),
    };
    let options = ViewOptions {
        width: args.width,
        height: args.height,
        frustum_every: args.frustum_every,
        ..ViewOptions::default()
    };
    let image = render_overview(&mesh, &path, &options)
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
