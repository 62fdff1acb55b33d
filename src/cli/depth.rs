//! `edam depth`: batch depth inference over a dataset with the ONNX backend, or, with
//! `--stereo`, semi-global matching of the dataset's rectified left/right pairs.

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
    /// Every this many frames from `--first` (1 = all).
    #[arg(long, default_value_t = 1)]
    pub step: usize,
    /// Stereo matching of the rectified left/right pairs instead of the network (needs the
    /// dataset's right views: Hamlyn `image02/`, `right.txt` of `edam synth --stereo-baseline-mm`).
    #[arg(long)]
    pub stereo: bool,
    /// Stereo baseline, millimetres (default: `config.stereo_baseline_m` of the dataset's
    /// `scene.json`, as `edam synth` writes it). Hamlyn rectified01: 5.382236.
    #[arg(long)]
    pub baseline_mm: Option<f64>,
    /// JSON file with a full or partial stereo matcher config (`edam::depth::stereo::StereoConfig`).
    #[arg(long)]
    pub stereo_config: Option<PathBuf>,
}

fn output_stem(seq: &edam::io::dataset::Sequence, i: usize) -> String {
    seq.frames[i]
        .color_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| format!("{i:06}"))
}

fn write_depth(
    format: DepthFormat,
    out: &Path,
    stem: &str,
    depth: &edam::image::DepthImage,
) -> anyhow::Result<()> {
    match format {
        DepthFormat::PngMm => {
            edam::io::png::write_depth_png(&out.join(format!("{stem}.png")), depth, 1000.0)?
        }
        DepthFormat::Npy => edam::io::npy::write_npy_f32(&out.join(format!("{stem}.npy")), depth)?,
    }
    Ok(())
}

/// `edam depth --stereo`.
fn run_stereo(
    args: &DepthArgs,
    seq: &edam::io::dataset::Sequence,
    last: usize,
) -> anyhow::Result<()> {
    use edam::depth::stereo::{StereoConfig, StereoMatcher, StereoOutput};
    let baseline_m = match args.baseline_mm {
        Some(mm) => mm * 1e-3,
        None => edam::io::dataset::stereo_baseline_m(&args.dataset)?.with_context(|| {
            format!(
                "{}: no --baseline-mm given and the dataset records no stereo baseline (scene.json config.stereo_baseline_m, or \"Stereo baseline: B mm\" in its README.md)",
                args.dataset.display()
            )
        })?,
    };
    let mut config = match &args.stereo_config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            serde_json::from_str::<StereoConfig>(&text)
                .with_context(|| format!("{}: invalid stereo config", p.display()))?
        }
        None => StereoConfig::default(),
    };
    if args.no_border_mask {
        config.mask_border = false;
    }
    let mut matcher = StereoMatcher::new(config)?;
    let fx = seq.camera.fx;
    tracing::info!("stereo: fx {fx:.3} px, baseline {:.4} mm", baseline_m * 1e3);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let frames: Vec<usize> = (args.first..=last).step_by(args.step).collect();
    let bar = super::progress_bar(frames.len() as u64, "stereo");
    let mut out = StereoOutput::default();
    let (mut total_s, mut valid, mut pixels) = (0.0f64, 0usize, 0usize);
    for &i in &frames {
        let frame = seq.load(i)?;
        let right = frame.right.as_ref().with_context(|| {
            format!("frame {i}: the dataset has no right view (Hamlyn image02/, TUM right.txt)")
        })?;
        // Matching time only (decoding and writing excluded), for the peers table.
        let t0 = std::time::Instant::now();
        let stats = matcher
            .compute(&frame.color, right, fx, baseline_m, &mut out)
            .with_context(|| format!("frame {i}"))?;
        total_s += t0.elapsed().as_secs_f64();
        valid += stats.valid;
        pixels += out.depth.len();
        tracing::debug!("frame {i}: {stats:?}");
        write_depth(args.format, &args.out, &output_stem(seq, i), &out.depth)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    println!(
        "wrote {} stereo depth maps to {} ({:.1} ms per frame matching, {:.1} % of pixels with depth)",
        frames.len(),
        args.out.display(),
        total_s * 1e3 / frames.len().max(1) as f64,
        100.0 * valid as f64 / pixels.max(1) as f64
    );
    Ok(())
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
    let seq = open_dataset(&args.dataset, &DatasetOptions::default())?;
    let last = args.last.unwrap_or(seq.len() - 1);
    if args.first > last || last >= seq.len() {
        bail!(
            "frame range {}..={last} is outside the sequence's {} frames",
            args.first,
            seq.len()
        );
    }
    if args.step == 0 {
        bail!("--step must be at least 1");
    }
    if args.stereo {
        return run_stereo(&args, &seq, last);
    }
    let model = resolve_model(args.model)?;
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
    let frames: Vec<usize> = (args.first..=last).step_by(args.step).collect();
    let bar = super::progress_bar(frames.len() as u64, "depth");
    let mut mask = Image::new(1, 1, false);
    let mut depth = Image::new(seq.camera.width, seq.camera.height, 0.0f32);
    for &i in &frames {
        let frame = seq.load(i)?;
        let invalid = if args.no_border_mask {
            None
        } else {
            black_border_mask(&frame.color, &BlackBorderParams::default(), &mut mask);
            Some(&mask)
        };
        net.estimate(&frame.color, invalid, &mut depth)
            .with_context(|| format!("frame {i}"))?;
        write_depth(args.format, &args.out, &output_stem(&seq, i), &depth)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    println!(
        "wrote {} depth maps to {}",
        frames.len(),
        args.out.display()
    );
    Ok(())
}
