//! `edam track-live`: the tracker node's logic ([`TrackerCore`]) over a dataset with the live
//! pipeline's timing simulated, deterministically and without DDS: images at the camera's
//! rate, only some of them tracked (a tracker that cannot keep up sheds the rest), depth for
//! the image after each request arriving some frames later (the depth network's latency),
//! graph corrections adopted some frames after their keyframe (the worker's latency).
//!
//! It answers "is tracking lost because of load?" on any machine and in seconds: an overload
//! that `edam bench pipeline` shows only on a slow or busy CPU, and never twice the same way,
//! is a pair of numbers here (`--track-every`, `--depth-latency-frames`).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use edam::image::DepthImage;
use edam::io::dataset::{DatasetOptions, open_dataset};
use edam::io::trajectory::{TimedPose, write_tum};
use edam::ros::tracker_node::{
    CarriedKeyframe, Outcome, TrackerCore, TrackerNodeConfig, WorkerResult,
};
use edam::tracking::{GraphOptimiser, TrackingStatus};

/// Arguments of `edam track-live`.
#[derive(Debug, clap::Args)]
pub struct TrackLiveArgs {
    /// Dataset folder (TUM RGB-D, Hamlyn rectified or EDaM test layout).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Depth the depth node would send: `gt` (the dataset's own) or a folder of 16-bit PNGs
    /// named like the colour frames (`edam depth` output), in the dataset's depth units.
    #[arg(long, default_value = "gt")]
    pub depth: String,
    /// Depth PNG units per metre (default: the layout's).
    #[arg(long)]
    pub depth_scale: Option<f64>,
    /// Tracker node parameters (a params file's `tracker:` section, as `edam node tracker`
    /// reads it); default: the node's defaults.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Turn the keyframe graph on or off (overrides the parameters).
    #[arg(long)]
    pub graph: Option<bool>,
    /// Move late depth into the newest tracked frame and make that the keyframe (overrides
    /// the parameters' `transfer_late_depth`).
    #[arg(long)]
    pub transfer_late_depth: Option<bool>,
    /// The smallest age of late depth that is transferred, seconds (overrides the
    /// parameters' `transfer_late_depth_min_age_s`).
    #[arg(long)]
    pub transfer_min_age_s: Option<f64>,
    /// Make a keyframe of the newest frame tracked `Ok`, with the keyframe's depth carried
    /// into it, when no depth came for a while (overrides the parameters'
    /// `carry_keyframe_depth`).
    #[arg(long)]
    pub carry_keyframe_depth: Option<bool>,
    /// ... after this many seconds without depth (overrides the parameters'
    /// `carry_keyframe_depth_after_s`).
    #[arg(long)]
    pub carry_after_s: Option<f64>,
    /// ... and after a carry, the next no sooner than this many seconds later (overrides
    /// the parameters' `carry_keyframe_depth_repeat_s`).
    #[arg(long)]
    pub carry_repeat_s: Option<f64>,
    /// Carried keyframes go to the keyframe graph (overrides the parameters'
    /// `carried_keyframes_in_graph`).
    #[arg(long)]
    pub carried_in_graph: Option<bool>,
    /// Frames between a carry's start (after its frame's pose) and its keyframe's install
    /// (before the image this many frames later is tracked, after the depth and corrections
    /// that came meanwhile): the node's carry worker builds it while the next images are
    /// tracked. 0: at once, as on the tracking thread (`carry_on_worker: false`).
    #[arg(long, default_value_t = 0)]
    pub carry_latency_frames: usize,
    /// Track one image in this many (the others are skipped, as an overloaded tracker node
    /// sheds them).
    #[arg(long, default_value_t = 1)]
    pub track_every: usize,
    /// Frames between a depth request and the depth's arrival (the network's latency in
    /// camera frames; the depth is for the first image after the request, as the on-demand
    /// depth node computes it). One request is in flight at a time.
    #[arg(long, default_value_t = 3)]
    pub depth_latency_frames: usize,
    /// Frames between a keyframe's graph job and the adoption of its correction.
    #[arg(long, default_value_t = 3)]
    pub graph_latency_frames: usize,
    /// One graph job in this many runs with all its alignments, the others reduced (the
    /// previous keyframe only, and the place candidate with `graph.reduced_keeps_place`):
    /// a graph worker starved of CPU, as beside a stalled viewer (70 % of the jobs reduced
    /// in a 10-minute soak, about 3). 1: every job in full, as a worker that keeps up.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub graph_full_every: u64,
    /// Camera rate, frames per second (the stamps are frame / fps, as replay makes them).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// First frame index.
    #[arg(long, default_value_t = 0)]
    pub first: usize,
    /// Last frame index, inclusive (default: the last frame).
    #[arg(long)]
    pub last: Option<usize>,
    /// Output trajectory (TUM, the poses the node would publish, as published, stamped with
    /// the dataset's frame times).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Per tracked image, one CSV line: frame, keyframe frame, status, inlier ratio, RMS
    /// residual, overlap, mean flow (px), valid points, iterations, log gain, condition.
    #[arg(long)]
    pub frames_csv: Option<PathBuf>,
}

/// What a simulated run did.
#[derive(Debug, Default, serde::Serialize)]
pub struct LiveSummary {
    /// Images played.
    pub images: usize,
    /// Images given to the tracker.
    pub tracked: usize,
    /// Images skipped (`--track-every`).
    pub skipped: usize,
    /// Tracked images by status once the map was anchored.
    pub ok: usize,
    /// See `ok`.
    pub degraded: usize,
    /// See `ok`.
    pub lost: usize,
    /// Depth frames delivered.
    pub depth_frames: usize,
    /// Depth frames that became keyframes.
    pub keyframes: usize,
    /// Of those, re-anchors (the frame had been lost).
    pub reanchors: usize,
    /// Tracker keyframes with the previous keyframe's depth carried into them (no depth
    /// came for `carry_keyframe_depth_after_s`).
    pub carried: usize,
    /// Late keyframes re-aligned with their depth (`refine_late_keyframes`), and those whose
    /// re-alignment was not `Ok` (kept at the tracked pose).
    pub keyframes_refined: u64,
    /// See `keyframes_refined`.
    pub keyframes_refine_refused: u64,
    /// Frames lost (or degraded) from the prediction that came out better when aligned again
    /// from the last pose (`retry_from_last_pose`, `retry_degraded`).
    pub retries_held: u64,
    /// How far the re-alignments (accepted or not) moved the tracked poses: median and 90th
    /// percentile, mm and degrees.
    pub refine_moved_mm_p50: f64,
    /// See `refine_moved_mm_p50`.
    pub refine_moved_mm_p90: f64,
    /// See `refine_moved_mm_p50`.
    pub refine_moved_deg_p50: f64,
    /// See `refine_moved_mm_p50`.
    pub refine_moved_deg_p90: f64,
    /// Graph corrections adopted.
    pub corrections: usize,
    /// Poses published.
    pub poses: usize,
    /// Wall time of tracking per tracked image (`TrackerCore::image`, what a pose waits
    /// for), ms: median and 99th percentile. Wall time on a shared machine: compare runs made
    /// in the same batch.
    pub track_ms_p50: f64,
    /// See `track_ms_p50`.
    pub track_ms_p99: f64,
    /// Wall time of each carried keyframe (`TrackerCore::carry_keyframe_depth`: the depth
    /// transfer and the keyframe build, after the pose), ms: median and 99th percentile
    /// (null when none carried).
    pub carry_ms_p50: f64,
    /// See `carry_ms_p50`.
    pub carry_ms_p99: f64,
    /// Wall time of the depth frames' keyframe promotion (`TrackerCore::rgbd`), ms, total.
    pub promote_ms_total: f64,
    /// Graph jobs run (the worker's, inline here) and their total wall time, ms.
    pub graph_jobs: usize,
    /// See `graph_jobs`.
    pub graph_job_ms_total: f64,
    /// The keyframe graph's totals at the last correction (edges by kind, refusals).
    pub graph: edam::tracking::GraphTotals,
}

/// Runs `edam track-live`.
pub fn run(args: TrackLiveArgs) -> anyhow::Result<()> {
    if args.track_every == 0 {
        bail!("--track-every 0: expected at least 1");
    }
    if !(args.fps.is_finite() && args.fps > 0.0) {
        bail!("--fps {}: expected a positive rate", args.fps);
    }
    let mut node = match &args.params {
        Some(p) => {
            edam::ros::params::ParamsFile::read(p)?.config_for::<TrackerNodeConfig>("tracker")?
        }
        None => TrackerNodeConfig::default(),
    };
    if let Some(g) = args.graph {
        node.tracker.graph.enabled = g;
    }
    if let Some(on) = args.transfer_late_depth {
        node.transfer_late_depth = on;
    }
    if let Some(s) = args.transfer_min_age_s {
        node.transfer_late_depth_min_age_s = s;
    }
    if let Some(on) = args.carry_keyframe_depth {
        node.carry_keyframe_depth = on;
    }
    if let Some(s) = args.carry_after_s {
        node.carry_keyframe_depth_after_s = s;
    }
    if let Some(s) = args.carry_repeat_s {
        node.carry_keyframe_depth_repeat_s = s;
    }
    if let Some(on) = args.carried_in_graph {
        node.carried_keyframes_in_graph = on;
    }
    node.validate()?;
    let config = node.tracker.clone();
    let seq = open_dataset(
        &args.dataset,
        &DatasetOptions {
            depth_units_per_m: args.depth_scale,
        },
    )?;
    let depth_dir = match args.depth.as_str() {
        "gt" => None,
        dir => {
            let p = PathBuf::from(dir);
            if !p.is_dir() {
                bail!("--depth {dir}: expected gt or a folder of depth PNGs");
            }
            Some(p)
        }
    };
    let end = args.last.map_or(seq.len(), |l| (l + 1).min(seq.len()));
    if args.first >= end {
        bail!(
            "{}: no frames in --first {} .. --last {:?} ({} frames)",
            args.dataset.display(),
            args.first,
            args.last,
            seq.len()
        );
    }
    let stamp_ns = |i: usize| ((i - args.first) as f64 / args.fps * 1e9).round() as i64;
    let mut core = TrackerCore::for_node(&node, 1);
    core.set_camera(seq.camera)?;
    let graph_on = config.graph.enabled && config.graph.on_worker;
    let mut optimiser = graph_on.then(|| GraphOptimiser::new(seq.camera, config.clone()));
    let mut corrections: VecDeque<(usize, WorkerResult)> = VecDeque::new();
    // (frame index the depth is for, frame index it arrives at)
    let mut in_flight: Option<(usize, usize)> = None;
    let mut summary = LiveSummary::default();
    let mut poses: Vec<TimedPose> = Vec::new();
    let mut csv = String::from(
        "frame,keyframe,status,inlier_ratio,rms_residual,overlap,mean_flow_px,valid,iterations,log_gain,condition\n",
    );
    let (mut track_ms, mut carry_ms) = (Vec::new(), Vec::new());
    let (mut moved_mm, mut moved_deg) = (Vec::new(), Vec::new());
    // A carry begun and built, to install at that frame index.
    let mut carry_pending: Option<(usize, CarriedKeyframe)> = None;
    let bar = super::progress_bar((end - args.first) as u64, "tracking");
    for i in args.first..end {
        bar.inc(1);
        summary.images += 1;
        // Depth arrives between images.
        if let Some((for_frame, due)) = in_flight
            && due <= i
        {
            in_flight = None;
            let frame = seq
                .load(for_frame)
                .with_context(|| format!("frame {for_frame} of {}", seq.root.display()))?;
            let depth = depth_for(&depth_dir, &seq, for_frame, frame.depth_m)?;
            summary.depth_frames += 1;
            let started = Instant::now();
            let outcome = core.rgbd(stamp_ns(for_frame), &frame.color, &depth)?;
            summary.promote_ms_total += started.elapsed().as_secs_f64() * 1e3;
            if let Outcome::Promoted { reanchored, .. } = outcome {
                summary.keyframes += 1;
                summary.reanchors += usize::from(reanchored);
            }
            if let Some(r) = core.take_late_refinement() {
                moved_mm.push(r.moved_m * 1e3);
                moved_deg.push(r.moved_rad.to_degrees());
            }
        }
        while corrections.front().is_some_and(|(due, _)| *due <= i) {
            if let Some((_, r)) = corrections.pop_front()
                && let totals = r.correction.totals
                && core.adopt(r).is_some()
            {
                summary.corrections += 1;
                summary.graph = totals;
            }
        }
        if let Some((due, _)) = &carry_pending
            && *due <= i
            && let Some((_, carried)) = carry_pending.take()
        {
            let started = Instant::now();
            let job_ms = carried.job_ms;
            if core.finish_carry(carried)? {
                carry_ms.push(job_ms + started.elapsed().as_secs_f64() * 1e3);
                summary.carried += 1;
            }
        }
        if (i - args.first).is_multiple_of(args.track_every) {
            let frame = seq
                .load(i)
                .with_context(|| format!("frame {i} of {}", seq.root.display()))?;
            summary.tracked += 1;
            let started = Instant::now();
            let outcome = core.image(stamp_ns(i), &frame.color)?;
            track_ms.push(started.elapsed().as_secs_f64() * 1e3);
            // After the pose, as the node does.
            let started = Instant::now();
            if args.carry_latency_frames == 0 {
                if core.carry_keyframe_depth()? {
                    carry_ms.push(started.elapsed().as_secs_f64() * 1e3);
                    summary.carried += 1;
                }
            } else if let Some(job) = core.begin_carry() {
                carry_pending = Some((i + args.carry_latency_frames, job.run(true)));
            }
            if let Outcome::Tracked(t) = outcome
                && t.anchored
            {
                let r = &t.result;
                csv.push_str(&format!(
                    "{i},{},{:?},{:.3},{:.2},{:.3},{:.1},{},{},{:.3},{:.3e}\n",
                    r.keyframe_index.map_or(-1, |k| k as i64),
                    r.status,
                    r.inlier_ratio,
                    r.rms_residual,
                    r.overlap,
                    r.mean_flow_px,
                    r.valid,
                    r.iterations,
                    r.affine.log_gain,
                    r.condition
                ));
                match t.result.status {
                    TrackingStatus::Ok => summary.ok += 1,
                    TrackingStatus::Degraded => summary.degraded += 1,
                    TrackingStatus::Lost => summary.lost += 1,
                }
                summary.poses += 1;
                poses.push(TimedPose {
                    // The dataset's own time, so that the file can be scored against it
                    // (the tracker runs on the simulated camera clock, `--fps`).
                    timestamp_s: seq.frames[i].timestamp_s,
                    world_from_camera: t.result.world_from_camera,
                });
            }
        } else {
            summary.skipped += 1;
        }
        // The node asks after each frame; the depth node takes the next image.
        if in_flight.is_none() && core.wants_depth() && i + 1 < end {
            in_flight = Some((i + 1, i + 1 + args.depth_latency_frames));
        }
        if let (Some(opt), Some(mut job)) = (optimiser.as_mut(), core.take_graph_job()) {
            job.reduced = !(summary.graph_jobs as u64).is_multiple_of(args.graph_full_every);
            let started = Instant::now();
            let result = job.run_inline(opt);
            summary.graph_jobs += 1;
            summary.graph_job_ms_total += started.elapsed().as_secs_f64() * 1e3;
            corrections.push_back((i + args.graph_latency_frames, result));
        }
    }
    (summary.keyframes_refined, summary.keyframes_refine_refused) = core.late_refinements();
    summary.retries_held = core.retries_held();
    summary.refine_moved_mm_p50 = super::pipeline::quantile(&mut moved_mm, 0.5);
    summary.refine_moved_mm_p90 = super::pipeline::quantile(&mut moved_mm, 0.9);
    summary.refine_moved_deg_p50 = super::pipeline::quantile(&mut moved_deg, 0.5);
    summary.refine_moved_deg_p90 = super::pipeline::quantile(&mut moved_deg, 0.9);
    summary.track_ms_p50 = super::pipeline::quantile(&mut track_ms, 0.5);
    summary.track_ms_p99 = super::pipeline::quantile(&mut track_ms, 0.99);
    summary.carry_ms_p50 = super::pipeline::quantile(&mut carry_ms, 0.5);
    summary.carry_ms_p99 = super::pipeline::quantile(&mut carry_ms, 0.99);
    bar.finish_and_clear();
    if let Some(out) = &args.out {
        write_tum(out, &poses)?;
    }
    if let Some(p) = &args.frames_csv {
        std::fs::write(p, csv).with_context(|| format!("cannot write {}", p.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} images, {} tracked ({} skipped), after anchoring {} ok / {} degraded / {} lost; {} depth frames, {} keyframes ({} re-anchors), {} carried keyframes, {} corrections; tracking {:.1} / {:.1} ms (p50 / p99), {} graph jobs ({:.0} ms)",
            summary.images,
            summary.tracked,
            summary.skipped,
            summary.ok,
            summary.degraded,
            summary.lost,
            summary.depth_frames,
            summary.keyframes,
            summary.reanchors,
            summary.carried,
            summary.corrections,
            summary.track_ms_p50,
            summary.track_ms_p99,
            summary.graph_jobs,
            summary.graph_job_ms_total
        );
    }
    Ok(())
}

fn depth_for(
    dir: &Option<PathBuf>,
    seq: &edam::io::dataset::Sequence,
    i: usize,
    own: Option<DepthImage>,
) -> anyhow::Result<DepthImage> {
    match dir {
        Some(d) => {
            super::track::load_depth_for(d, &seq.frames[i].color_path, seq.depth_units_per_m)
        }
        None => own.with_context(|| {
            format!(
                "frame {i} of {}: the dataset has no depth (pass --depth DIR)",
                seq.root.display()
            )
        }),
    }
}
