//! `edam depth`: batch depth inference over a dataset with the ONNX backend.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use edam::depth::DepthEstimator;
use edam::depth::onnx::{OnnxConfig, OnnxDepthEstimator, OptimizationLevel};
use edam::image::{BlackBorderParams, Image, black_border_mask};
use edam::io::dataset::{DatasetOptions, open_dataset};

/// Output format of `edam depth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DepthFormat {
    /// uint16 PNG in millimetres (0 = invalid), as the original Endo-Depth writes.
    PngMm,
    /// float32 `.npy` in metres, NaN invalid.
    Npy,
}

/// Arguments of `edam depth`.
#[derive(Debug, clap::Args)]
pub struct DepthArgs {
    /// ONNX model (default: the model edam ships, models/endo_depth.onnx).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Dataset folder.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Output format.
    #[arg(long, value_enum, default_value_t = DepthFormat::PngMm)]
    pub format: DepthFormat,
    /// First frame index (inclusive).
    #[arg(long, default_value_t = 0)]
    pub first: usize,
    /// Last frame index (inclusive; default: the last frame).
    #[arg(long)]
    pub last: Option<usize>,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Do not mask the black border of rectified frames.
    #[arg(long)]
    pub no_border_mask: bool,
    /// Override the model's metric scale (metres per network unit).
    #[arg(long)]
    pub metres_per_unit: Option<f64>,
}

/// The model edam ships, looked up beside the executable's repository and the current folder.
pub fn default_model() -> Option<PathBuf> {
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    if let Ok(dir) = std::env::current_dir() {
        roots.push(dir);
    }
    roots
        .into_iter()
        .map(|r| r.join("models").join("endo_depth.onnx"))
        .find(|p| p.is_file())
}

/// Resolves `--model`, falling back to the shipped model.
pub fn resolve_model(model: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    match model {
        Some(m) => Ok(m),
        None => default_model()
            .context("no --model given and the shipped model models/endo_depth.onnx was not found"),
    }
}

/// Runs `edam depth`.
pub fn run(args: DepthArgs) -> anyhow::Result<()> {
    let model = resolve_model(args.model)?;
    let seq = open_dataset(&args.dataset, &DatasetOptions::default())?;
    let last = args.last.unwrap_or(seq.len() - 1);
    if args.first > last || last >= seq.len() {
        bail!(
            "frame range {}..={last} is outside the sequence's {} frames",
            args.first,
            seq.len()
        );
    }
    let mut config = OnnxConfig {
        intra_threads: args.threads,
        optimization_level: OptimizationLevel::All,
        ..Default::default()
    };
    if let Some(m) = args.metres_per_unit {
        config.post.metres_per_unit = m;
        config.ignore_model_metadata = true;
    }
    let mut net = OnnxDepthEstimator::open(&model, &config)?;
    let (w, h) = net.input_size();
    tracing::info!(
        "model {} ({}x{}, loss {}, {:.3} mm per unit)",
        model.display(),
        w,
        h,
        net.loss().unwrap_or("unknown"),
        net.post_params().metres_per_unit * 1e3
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let bar = super::progress_bar((last - args.first + 1) as u64, "depth");
    let mut mask = Image::new(1, 1, false);
    let mut depth = Image::new(seq.camera.width, seq.camera.height, 0.0f32);
    for i in args.first..=last {
        let frame = seq.load(i)?;
        let invalid = if args.no_border_mask {
            None
        } else {
            black_border_mask(&frame.color, &BlackBorderParams::default(), &mut mask);
            Some(&mask)
        };
        net.estimate(&frame.color, invalid, &mut depth)
            .with_context(|| format!("frame {i}"))?;
        let stem = seq.frames[i]
            .color_path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| format!("{i:06}"));
        match args.format {
            DepthFormat::PngMm => edam::io::png::write_depth_png(
                &args.out.join(format!("{stem}.png")),
                &depth,
                1000.0,
            )?,
            DepthFormat::Npy => {
                edam::io::npy::write_npy_f32(&args.out.join(format!("{stem}.npy")), &depth)?
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    println!(
        "wrote {} depth maps to {}",
        last - args.first + 1,
        args.out.display()
    );
    Ok(())
}
