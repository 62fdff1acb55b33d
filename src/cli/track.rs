//! `edam track`: the photometric keyframe tracker over a dataset, writing a TUM trajectory
//! (`world_from_camera`) and per-frame statistics.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use edam::eval::perturb::{DepthCorruption, corrupt_depth};
use edam::eval::trajectory::depth_warp_error;
use edam::image::DepthImage;
use edam::io::dataset::{DatasetOptions, open_dataset};
use edam::io::png::read_depth_png;
use edam::io::trajectory::{TimedPose, write_tum};
use edam::tracking::{
    FrameInput, GraphEffort, GraphOptimiser, KeyframePolicy, RobustLoss, TrackResult, Tracker,
    TrackerConfig, TrackingStatus,
};

/// Arguments of `edam track`.
#[derive(Debug, clap::Args)]
pub struct TrackArgs {
    /// Dataset folder (TUM RGB-D, Hamlyn rectified or EDaM test layout).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Depth source: `gt` (the dataset's own depth), `none`, or a folder of 16-bit PNGs named
    /// like the colour frames (`<stem>.png`, in the dataset's depth units).
    #[arg(long, default_value = "gt")]
    pub depth: String,
    /// Depth PNG units per metre (default: the layout's).
    #[arg(long)]
    pub depth_scale: Option<f64>,
    /// Base configuration.
    #[arg(long, value_enum, default_value_t = ConfigChoice::Default)]
    pub config: ConfigChoice,
    /// A JSON file with a full `TrackerConfig` (overrides `--config`).
    #[arg(long)]
    pub config_json: Option<PathBuf>,
    /// Fixed keyframe interval in frames (the paper's ratio 0.1 / 0.2 / 0.5 = 10 / 5 / 2).
    #[arg(long)]
    pub keyframe_every: Option<u32>,
    /// Robust loss of the photometric residual, with its threshold in grey levels.
    #[arg(long, value_enum)]
    pub robust: Option<RobustChoice>,
    /// Threshold of `--robust` (grey levels; default 10 for Huber, 30 for Tukey, 120 clamp).
    #[arg(long)]
    pub robust_threshold: Option<f64>,
    /// Turn affine brightness compensation on or off.
    #[arg(long)]
    pub affine: Option<bool>,
    /// Turn the depth residual on or off (needs depth in every frame).
    #[arg(long)]
    pub depth_residual: Option<bool>,
    /// Turn the constant-velocity initialisation on or off.
    #[arg(long)]
    pub constant_velocity: Option<bool>,
    /// Pyramid levels.
    #[arg(long)]
    pub levels: Option<u32>,
    /// Turn the keyframe pose graph (drift correction with window and loop edges) on or off.
    #[arg(long)]
    pub graph: Option<bool>,
    /// Corrupt the depth: per-frame scale error up to this fraction (e.g. 0.05).
    #[arg(long)]
    pub corrupt_depth_scale: Option<f64>,
    /// Smooth relative noise amplitude of the corruption (with `--corrupt-depth-scale`).
    #[arg(long, default_value_t = 0.02)]
    pub corrupt_depth_noise: f64,
    /// Seed of the corruption.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// First frame index to track (it becomes the first keyframe, at the identity).
    #[arg(long, default_value_t = 0)]
    pub first: usize,
    /// Last frame index to track, inclusive (default: the last frame).
    #[arg(long)]
    pub last: Option<usize>,
    /// Track at most this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Output trajectory (TUM format, `world_from_camera`).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the poses as the tracker returned them frame by frame, before the keyframe
    /// graph's later corrections (what a live map fused without re-integration has; `--out`
    /// has the final, corrected poses, which re-integration converges to).
    #[arg(long)]
    pub live_out: Option<PathBuf>,
    /// Per-frame statistics and a summary as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Run single-threaded inside the tracker (deterministic).
    #[arg(long)]
    pub sequential: bool,
}

/// The base configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ConfigChoice {
    /// The improved tracker.
    Default,
    /// The improved tracker as it was before real-video tuning: photometric only (no depth
    /// term even with depth in every frame), no specular mask, no keyframe graph.
    Photometric,
    /// The original EDaM Python tracker.
    Original,
}

/// Robust loss choices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RobustChoice {
    /// The original's clamp, Jacobian kept.
    Clamp,
    /// Least squares.
    L2,
    /// Huber IRLS.
    Huber,
    /// Tukey IRLS.
    Tukey,
}

#[derive(serde::Serialize)]
struct FrameStats {
    #[serde(flatten)]
    result: TrackResult,
    /// Wall time of `Tracker::track`.
    ms: f64,
    /// CPU time during `Tracker::track` (of the tracking thread with `--sequential`, else of
    /// the whole process), when the OS reports it: immune to other processes competing for
    /// the cores.
    cpu_ms: Option<f64>,
    depth_warp_median_mm: Option<f64>,
}

#[derive(serde::Serialize)]
struct Summary {
    frames: usize,
    ok: usize,
    degraded: usize,
    lost: usize,
    keyframes: usize,
    reanchors: usize,
    first_lost_frame: Option<usize>,
    mean_ms: f64,
    median_ms: f64,
    median_cpu_ms: Option<f64>,
    mean_iterations: f64,
    /// Median over tracked non-keyframe frames of the per-frame median depth-warp error.
    depth_warp_median_mm: Option<f64>,
}

fn build_config(args: &TrackArgs) -> anyhow::Result<TrackerConfig> {
    let mut config = match &args.config_json {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not a valid tracker config", path.display()))?
        }
        None => match args.config {
            ConfigChoice::Default => TrackerConfig::default(),
            ConfigChoice::Photometric => TrackerConfig::photometric(),
            ConfigChoice::Original => TrackerConfig::original(),
        },
    };
    if let Some(every) = args.keyframe_every {
        config.keyframe = KeyframePolicy::FixedInterval { every };
    }
    if let Some(choice) = args.robust {
        let t = args.robust_threshold;
        config.robust = match choice {
            RobustChoice::Clamp => RobustLoss::OriginalClamp {
                gamma: t.unwrap_or(120.0),
            },
            RobustChoice::L2 => RobustLoss::L2,
            RobustChoice::Huber => RobustLoss::Huber {
                k: t.unwrap_or(10.0),
            },
            RobustChoice::Tukey => RobustLoss::Tukey {
                c: t.unwrap_or(30.0),
            },
        };
    }
    if let Some(v) = args.affine {
        config.affine_brightness = v;
    }
    if let Some(v) = args.depth_residual {
        config.depth_residual = v;
    }
    if let Some(v) = args.constant_velocity {
        config.constant_velocity = v;
    }
    if let Some(v) = args.levels {
        config.levels = v;
    }
    if let Some(v) = args.graph {
        config.graph.enabled = v;
    }
    if args.sequential {
        config.parallel = false;
    }
    config.validate()?;
    Ok(config)
}

/// Runs `edam track`.
pub fn run(args: TrackArgs) -> anyhow::Result<()> {
    let config = build_config(&args)?;
    let seq = open_dataset(
        &args.dataset,
        &DatasetOptions {
            depth_units_per_m: args.depth_scale,
        },
    )?;
    let depth_dir = match args.depth.as_str() {
        "gt" | "none" => None,
        dir => {
            let p = PathBuf::from(dir);
            if !p.is_dir() {
                bail!("--depth {dir}: expected gt, none or a folder of depth PNGs");
            }
            Some(p)
        }
    };
    let use_depth = args.depth != "none";
    let corruption = args.corrupt_depth_scale.map(|scale_error| DepthCorruption {
        scale_error,
        smooth_noise: args.corrupt_depth_noise,
        seed: args.seed,
    });
    let end = args.last.map_or(seq.len(), |l| (l + 1).min(seq.len())).min(
        args.max_frames
            .map_or(usize::MAX, |m| args.first.saturating_add(m)),
    );
    if args.first >= end {
        bail!(
            "{}: no frames to track in --first {} .. --last {:?} ({} frames)",
            args.dataset.display(),
            args.first,
            args.last,
            seq.len()
        );
    }
    let n = end - args.first;
    let mut tracker = Tracker::new(seq.camera, config.clone())?;
    // A config made for the node (`graph.on_worker`) hands each keyframe's graph job out
    // instead of running it: offline there is no worker, so the jobs run here, after their
    // frame, in full (else such a config would track with no graph at all).
    let mut graph_worker = (config.graph.enabled && config.graph.on_worker)
        .then(|| GraphOptimiser::new(seq.camera, config.clone()));
    // Sequential runs happen on the single worker of a one-thread pool, so the image kernels'
    // rayon calls run inline on the same thread and its CPU time is the tracker's.
    let mut track_all = || -> anyhow::Result<(Vec<TimedPose>, Vec<FrameStats>)> {
        let bar = super::progress_bar(n as u64, "tracking");
        let mut poses = Vec::with_capacity(n);
        let mut stats: Vec<FrameStats> = Vec::with_capacity(n);
        let mut keyframe_depth: Option<DepthImage> = None;
        for i in args.first..end {
            let frame = seq
                .load(i)
                .with_context(|| format!("frame {i} of {}", seq.root.display()))?;
            let mut depth = if !use_depth {
                None
            } else if let Some(dir) = &depth_dir {
                Some(load_depth_for(
                    dir,
                    &seq.frames[i].color_path,
                    seq.depth_units_per_m,
                )?)
            } else {
                frame.depth_m.clone()
            };
            if let (Some(c), Some(d)) = (&corruption, depth.as_mut()) {
                corrupt_depth(d, i, c);
            }
            let cpu_start = cpu_ns(args.sequential);
            let start = Instant::now();
            let result = tracker.track(&FrameInput {
                frame_index: i,
                timestamp_s: frame.timestamp_s,
                color: &frame.color,
                depth_m: depth.as_ref(),
            })?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            let cpu_ms = match (cpu_start, cpu_ns(args.sequential)) {
                (Some(a), Some(b)) => Some(b.saturating_sub(a) as f64 * 1e-6),
                _ => None,
            };
            // (Not in the frame's time: the node runs it on its worker thread.)
            if let Some(optimiser) = graph_worker.as_mut()
                && let Some(job) = tracker.take_graph_job()
            {
                let (correction, pyramid) = optimiser.run(job, GraphEffort::Full);
                tracker.recycle_pyramid(pyramid);
                tracker.adopt_graph_correction(&correction);
            }
            // The GT-free figure: the keyframe's depth warped into this frame vs its own depth.
            let mut warp_mm = None;
            if !result.is_keyframe
                && result.status != TrackingStatus::Lost
                && let (Some(kd), Some(d), Some(kf)) = (&keyframe_depth, &depth, tracker.keyframe())
            {
                let current_from_keyframe =
                    result.world_from_camera.inverse() * kf.world_from_keyframe;
                if let Some(e) = depth_warp_error(&seq.camera, kd, d, &current_from_keyframe, 4)? {
                    warp_mm = Some(e.median_abs_error_m * 1e3);
                }
            }
            if result.is_keyframe {
                keyframe_depth = depth.clone();
            }
            if result.reanchored {
                tracing::warn!(frame = i, "tracking lost: re-anchored on this frame");
            } else if result.status == TrackingStatus::Lost {
                tracing::warn!(
                    frame = i,
                    "tracking lost: no depth to re-anchor, keeping the prediction"
                );
            }
            poses.push(TimedPose {
                timestamp_s: frame.timestamp_s,
                world_from_camera: result.world_from_camera,
            });
            stats.push(FrameStats {
                result,
                ms,
                cpu_ms,
                depth_warp_median_mm: warp_mm,
            });
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok((poses, stats))
    };
    let (poses, stats) = if args.sequential {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()?
            .install(track_all)?
    } else {
        track_all()?
    };
    // With the keyframe graph the keyframes moved after their frames were tracked: each
    // frame's final pose is its keyframe's final pose times its pose relative to it. (The
    // live node publishes the pose it had at the time; this is the offline best estimate.)
    if let Some(path) = &args.live_out {
        write_tum(path, &poses)?;
    }
    let poses = if config.graph.enabled {
        tracker.flush_graph();
        let kf = tracker.keyframe_poses();
        poses
            .iter()
            .zip(&stats)
            .map(|(p, f)| {
                let r = &f.result;
                let anchor = if r.is_keyframe {
                    kf.get(&r.frame_index).copied()
                } else if r.status == TrackingStatus::Lost {
                    None
                } else {
                    r.keyframe_index
                        .and_then(|k| kf.get(&k))
                        .map(|w| w * r.keyframe_from_camera)
                };
                TimedPose {
                    timestamp_s: p.timestamp_s,
                    world_from_camera: anchor.unwrap_or(p.world_from_camera),
                }
            })
            .collect()
    } else {
        poses
    };
    write_tum(&args.out, &poses)?;
    let summary = summarise(&stats);
    println!(
        "{} frames: {} ok, {} degraded, {} lost ({} re-anchors), {} keyframes; {:.2} ms/frame median ({:.2} mean, {} CPU), {:.1} iterations/frame{}",
        summary.frames,
        summary.ok,
        summary.degraded,
        summary.lost,
        summary.reanchors,
        summary.keyframes,
        summary.median_ms,
        summary.mean_ms,
        summary
            .median_cpu_ms
            .map_or("n/a".to_string(), |c| format!("{c:.2}")),
        summary.mean_iterations,
        summary
            .depth_warp_median_mm
            .map_or(String::new(), |e| format!(
                "; depth-warp median error {e:.2} mm"
            )),
    );
    println!("trajectory: {}", args.out.display());
    if let Some(path) = &args.json {
        let doc = serde_json::json!({
            "dataset": seq.root,
            "config": config,
            "summary": summary,
            "graph": tracker.graph_totals(),
            "frames": stats,
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// CPU time, nanoseconds, from Linux `schedstat` (`None` elsewhere): of the calling thread when
/// `this_thread`, else of all threads of the process.
fn cpu_ns(this_thread: bool) -> Option<u64> {
    if this_thread {
        let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
        return text.split_whitespace().next()?.parse::<u64>().ok();
    }
    let mut total = 0u64;
    for entry in std::fs::read_dir("/proc/self/task").ok()? {
        let path = entry.ok()?.path().join("schedstat");
        let text = std::fs::read_to_string(path).ok()?;
        total += text.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
}

/// The depth PNG of `dir` named like the colour frame `color_path` (`<stem>.png`).
pub(crate) fn load_depth_for(
    dir: &Path,
    color_path: &Path,
    units_per_m: f64,
) -> anyhow::Result<DepthImage> {
    let stem = color_path
        .file_stem()
        .with_context(|| format!("{}: no file name", color_path.display()))?;
    let path = dir.join(stem).with_extension("png");
    Ok(read_depth_png(&path, units_per_m)?)
}

fn summarise(stats: &[FrameStats]) -> Summary {
    let count = |s: TrackingStatus| stats.iter().filter(|f| f.result.status == s).count();
    let mut ms: Vec<f64> = stats.iter().map(|f| f.ms).collect();
    ms.sort_by(f64::total_cmp);
    let mut warp: Vec<f64> = stats
        .iter()
        .filter_map(|f| f.depth_warp_median_mm)
        .collect();
    warp.sort_by(f64::total_cmp);
    let n = stats.len().max(1) as f64;
    Summary {
        frames: stats.len(),
        ok: count(TrackingStatus::Ok),
        degraded: count(TrackingStatus::Degraded),
        lost: count(TrackingStatus::Lost),
        keyframes: stats.iter().filter(|f| f.result.is_keyframe).count(),
        reanchors: stats.iter().filter(|f| f.result.reanchored).count(),
        first_lost_frame: stats
            .iter()
            .find(|f| f.result.status == TrackingStatus::Lost)
            .map(|f| f.result.frame_index),
        mean_ms: ms.iter().sum::<f64>() / n,
        median_ms: ms.get(ms.len() / 2).copied().unwrap_or(0.0),
        median_cpu_ms: {
            let mut cpu: Vec<f64> = stats.iter().filter_map(|f| f.cpu_ms).collect();
            cpu.sort_by(f64::total_cmp);
            cpu.get(cpu.len() / 2).copied()
        },
        mean_iterations: stats
            .iter()
            .map(|f| f.result.iterations as f64)
            .sum::<f64>()
            / n,
        depth_warp_median_mm: warp.get(warp.len() / 2).copied(),
    }
}
