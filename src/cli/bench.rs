//! `edam bench ...`: timing commands whose figures the docs and issues quote. Medians over
//! repeated runs, warm-up excluded; run them on a quiet machine and compare against a baseline
//! measured in the same command.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Subcommand;
use edam::depth::DepthEstimator;
use edam::depth::onnx::{OnnxConfig, OnnxDepthEstimator};
use edam::depth::post::depth_from_disparity;
use edam::image::{BlackBorderParams, Image, Rgb8Image, black_border_mask};

/// What to benchmark.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Depth network: pre-processing, inference and post-processing, per model and thread count.
    Depth(BenchDepthArgs),
    /// The three nodes over DDS fed by the headless publisher: rates, latencies, memory,
    /// accuracy (in a loopback-only network namespace).
    Pipeline(Box<super::pipeline::PipelineArgs>),
    /// Camera input per frame: the raw `sensor_msgs/Image` conversion against decoding the
    /// same frame as a `CompressedImage` (JPEG, PNG), as the depth and tracker nodes do.
    Decode(BenchDecodeArgs),
    /// Makes every CPU this process may use slower (a machine of the same kind with a slower
    /// CPU): real-time busy loops take (1 - speed) of each CPU in every short period, all
    /// CPUs in step, so every task keeps `speed` of a core, niceness deciding per core. Run
    /// it beside any command, under `chrt -f 1` (root): `chrt -f 1 edam bench slow-cpu
    /// --speed 0.4 --duration-s 120 & edam track ...`.
    SlowCpu(super::slow_cpu::SlowCpuArgs),
}

/// Arguments of `edam bench decode`.
#[derive(Debug, clap::Args)]
pub struct BenchDecodeArgs {
    /// A colour frame (e.g. a Hamlyn image01 frame; default: a 640x480 synthetic texture).
    #[arg(long)]
    pub frame: Option<PathBuf>,
    /// JPEG quality of the encoded frame.
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// Timed runs per case.
    #[arg(long, default_value_t = 200)]
    pub iterations: usize,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `edam bench depth`.
#[derive(Debug, clap::Args)]
pub struct BenchDepthArgs {
    /// ONNX models to time (repeat the flag); default: the shipped model.
    #[arg(long = "model")]
    pub models: Vec<PathBuf>,
    /// Intra-op thread counts to try, comma separated.
    #[arg(long, default_value = "1,2", value_delimiter = ',')]
    pub threads: Vec<usize>,
    /// Timed runs per configuration.
    #[arg(long, default_value_t = 20)]
    pub iterations: usize,
    /// A colour frame to use (default: a 640x480 synthetic texture).
    #[arg(long)]
    pub frame: Option<PathBuf>,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs a benchmark.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Depth(args) => depth(args),
        BenchCommand::Pipeline(args) => super::pipeline::run(*args),
        BenchCommand::Decode(args) => decode(args),
        BenchCommand::SlowCpu(args) => super::slow_cpu::run(args),
    }
}

fn median_ms(samples: &mut [f64]) -> f64 {
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

fn test_frame() -> Rgb8Image {
    let (w, h) = (640u32, 480u32);
    let data = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let v = ((x * 0.05).sin() * (y * 0.07).cos() * 60.0 + 120.0) as u8;
            [v.saturating_add(40), v, v / 2]
        })
        .collect();
    let mut img = Image::from_vec(w, h, data).unwrap_or_else(|_| Image::new(w, h, [0, 0, 0]));
    for y in 0..h {
        for x in 0..35 {
            img.set(x, y, [0, 0, 0]);
        }
    }
    img
}

/// One model at one thread count, with its timings so far.
struct DepthConfig {
    name: String,
    threads: usize,
    net: OnnxDepthEstimator,
    depth: Image<f32>,
    pre: Vec<f64>,
    infer: Vec<f64>,
    post: Vec<f64>,
    total: Vec<f64>,
}

/// Timed runs per configuration in one round of the interleaved schedule.
const RUNS_PER_ROUND: usize = 5;

fn depth(args: BenchDepthArgs) -> anyhow::Result<()> {
    let models = if args.models.is_empty() {
        vec![super::depth::resolve_model(None)?]
    } else {
        args.models
    };
    let frame = match &args.frame {
        Some(p) => edam::io::png::read_rgb(p)?,
        None => test_frame(),
    };
    let iterations = args.iterations.max(3);
    let mut configs = Vec::new();
    for model in &models {
        for &threads in &args.threads {
            let config = OnnxConfig {
                intra_threads: threads,
                ..Default::default()
            };
            let net = OnnxDepthEstimator::open(model, &config)
                .with_context(|| format!("loading {}", model.display()))?;
            configs.push(DepthConfig {
                name: model
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                threads,
                net,
                depth: Image::new(frame.width(), frame.height(), 0.0f32),
                pre: vec![],
                infer: vec![],
                post: vec![],
                total: vec![],
            });
        }
    }
    // Interleaved rounds: the shared machine's load changes over seconds, so every
    // configuration gets a few runs in turn instead of all its runs in one block; the
    // medians and the ratios to the first configuration then see the same conditions.
    let mut mask = Image::new(1, 1, false);
    let mut done = 0;
    while done < iterations {
        let runs = RUNS_PER_ROUND.min(iterations - done);
        for c in &mut configs {
            // One untimed run per round: the previous configuration's ONNX Runtime
            // threads may still be spinning, and the first run after a switch pays for it.
            c.net.estimate(&frame, None, &mut c.depth)?;
            for _ in 0..runs {
                let t0 = Instant::now();
                black_border_mask(&frame, &BlackBorderParams::default(), &mut mask);
                c.net.prepare(&frame)?;
                let t1 = Instant::now();
                let (disp, dw, dh) = c.net.run_network()?;
                let t2 = Instant::now();
                depth_from_disparity(
                    &disp,
                    dw,
                    dh,
                    c.net.post_params(),
                    Some(&mask),
                    &mut c.depth,
                )?;
                let t3 = Instant::now();
                c.pre.push((t1 - t0).as_secs_f64() * 1e3);
                c.infer.push((t2 - t1).as_secs_f64() * 1e3);
                c.post.push((t3 - t2).as_secs_f64() * 1e3);
                c.total.push((t3 - t0).as_secs_f64() * 1e3);
            }
        }
        done += runs;
    }
    if !args.json {
        println!(
            "frame {}x{}, {iterations} timed runs each in interleaved rounds of {RUNS_PER_ROUND}, medians in ms; \
             ratio = network time / the first row's",
            frame.width(),
            frame.height()
        );
        println!("| model | input | threads | network | ratio | pre | post | pre+post | total |");
        println!("|---|---|---|---|---|---|---|---|---|");
    }
    let mut first_ms = None;
    for c in &mut configs {
        let (w, h) = c.net.input_size();
        let (pre_ms, net_ms, post_ms, total_ms) = (
            median_ms(&mut c.pre),
            median_ms(&mut c.infer),
            median_ms(&mut c.post),
            median_ms(&mut c.total),
        );
        let ratio = net_ms / *first_ms.get_or_insert(net_ms);
        let (name, threads) = (&c.name, c.threads);
        if args.json {
            println!(
                "{}",
                serde_json::json!({"model": name, "width": w, "height": h, "threads": threads,
                    "network_ms": net_ms, "ratio_to_first": ratio, "pre_ms": pre_ms,
                    "post_ms": post_ms, "total_ms": total_ms})
            );
        } else {
            println!(
                "| {name} | {w}x{h} | {threads} | {net_ms:.1} | {ratio:.2} | {pre_ms:.2} | {post_ms:.2} | {:.2} | {total_ms:.1} |",
                pre_ms + post_ms
            );
        }
    }
    Ok(())
}

/// `edam bench decode`: what the camera input costs per frame on each transport, through the
/// nodes' own code (`ros::image_input::CameraImage::decode`), in interleaved rounds.
fn decode(args: BenchDecodeArgs) -> anyhow::Result<()> {
    use edam::msgs::compressed::{Codec, compressed_from_rgb};
    use edam::ros::image_input::CameraImage;
    let frame = match &args.frame {
        Some(p) => edam::io::png::read_rgb(p)?,
        None => test_frame(),
    };
    let header = edam::msgs::Header::default();
    let raw = edam::msgs::convert::image_from_rgb(&frame, &header);
    let jpeg = compressed_from_rgb(&frame, &header, Codec::Jpeg, args.jpeg_quality)?;
    let png = compressed_from_rgb(&frame, &header, Codec::Png, 0)?;
    let cases = [
        ("raw rgb8", raw.data.len(), CameraImage::Raw(raw)),
        (
            "jpeg",
            jpeg.data.len(),
            CameraImage::Compressed(jpeg.clone()),
        ),
        ("png", png.data.len(), CameraImage::Compressed(png)),
    ];
    // The decoded JPEG against the frame: what the lossy transport changes.
    let back = CameraImage::Compressed(jpeg).decode()?;
    let mean_abs = frame
        .data()
        .iter()
        .zip(back.data())
        .flat_map(|(a, b)| (0..3).map(move |k| (a[k] as f64 - b[k] as f64).abs()))
        .sum::<f64>()
        / (frame.data().len() * 3) as f64;
    let iterations = args.iterations.max(3);
    let mut samples: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    let mut done = 0;
    while done < iterations {
        let runs = RUNS_PER_ROUND.min(iterations - done);
        for (case, times) in cases.iter().zip(samples.iter_mut()) {
            for _ in 0..runs {
                let t0 = Instant::now();
                let img = case.2.decode()?;
                times.push(t0.elapsed().as_secs_f64() * 1e3);
                std::hint::black_box(img);
            }
        }
        done += runs;
    }
    if !args.json {
        println!(
            "frame {}x{}, {iterations} timed runs each in interleaved rounds of {RUNS_PER_ROUND}, \
             medians in ms; ratio = time / the raw conversion's; JPEG quality {}, mean abs \
             error after JPEG {mean_abs:.2} of 255",
            frame.width(),
            frame.height(),
            args.jpeg_quality
        );
        println!("| input | bytes | decode ms | ratio to raw |");
        println!("|---|---|---|---|");
    }
    let mut raw_ms = None;
    for ((name, bytes, _), times) in cases.iter().zip(samples.iter_mut()) {
        let ms = median_ms(times);
        let ratio = ms / *raw_ms.get_or_insert(ms);
        if args.json {
            println!(
                "{}",
                serde_json::json!({"input": name, "bytes": bytes, "decode_ms": ms,
                    "ratio_to_raw": ratio, "jpeg_quality": args.jpeg_quality,
                    "jpeg_mean_abs_error": mean_abs})
            );
        } else {
            println!("| {name} | {bytes} | {ms:.3} | {ratio:.1} |");
        }
    }
    Ok(())
}
