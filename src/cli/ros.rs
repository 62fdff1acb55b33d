//! `edam node`, `edam launch`, `edam replay`: the ROS 2 side of the binary.

use std::path::PathBuf;

use anyhow::Context;
use edam::ros::context::NetworkSettings;
use edam::ros::nodes;
use edam::ros::params::ParamsFile;

/// The default params file, relative to the working directory.
pub const DEFAULT_PARAMS: &str = "config/edam.yaml";

/// Networking flags shared by every DDS command.
#[derive(Debug, Clone, clap::Args)]
pub struct NetArgs {
    /// Keep DDS on 127.0.0.1 whatever the environment says.
    #[arg(long)]
    pub localhost: bool,
    /// DDS domain (overrides `ROS_DOMAIN_ID`).
    #[arg(long)]
    pub domain_id: Option<u16>,
}

impl NetArgs {
    /// The settings: the ROS 2 environment, then these flags.
    pub fn settings(&self) -> anyhow::Result<NetworkSettings> {
        let mut s = NetworkSettings::from_env()?;
        if self.localhost {
            s.localhost_only = true;
        }
        if let Some(d) = self.domain_id {
            anyhow::ensure!(d <= 232, "--domain-id {d}: expected 0 to 232");
            s.domain_id = d;
        }
        Ok(s)
    }
}

/// `edam node`.
#[derive(Debug, clap::Args)]
pub struct NodeArgs {
    /// The node to run (`edam::ros::nodes::NODES`).
    #[arg(value_parser = clap::builder::PossibleValuesParser::new(nodes::names()))]
    pub node: String,
    /// ROS 2 params file (`depth:` / `tracker:` / `fusion:` -> `ros__parameters:`).
    #[arg(long, default_value = DEFAULT_PARAMS)]
    pub params: PathBuf,
    /// Take time from `/clock` (replays).
    #[arg(long)]
    pub use_sim_time: bool,
    /// Print the node's effective parameters as JSON and exit.
    #[arg(long)]
    pub print_params: bool,
    /// Scheduling niceness (0-19) set before any thread starts: `edam launch` runs depth and
    /// fusion niced so that the tracker, the latency-critical stage, wins the CPU. A process
    /// already nicer than this keeps its niceness.
    #[arg(long, default_value_t = 0)]
    pub nice: i32,
    #[command(flatten)]
    pub net: NetArgs,
}

/// Runs one node.
pub fn run_node(args: NodeArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        (0..=19).contains(&args.nice),
        "--nice {}: expected 0 to 19",
        args.nice
    );
    // A process that already runs at least this nice (started under `nice -n 15`, say) keeps
    // its niceness: lowering it needs privileges an unprivileged user (or a user namespace)
    // lacks, and `--nice` asks for "at least this nice", not for more priority.
    let current = rustix::process::getpriority_process(None).unwrap_or(0);
    if args.nice > current {
        // Before any thread exists, so that every thread of the node inherits it.
        rustix::process::setpriority_process(None, args.nice)
            .with_context(|| format!("cannot set niceness {}", args.nice))?;
    }
    let file =
        if args.params.exists() || args.params.as_path() != std::path::Path::new(DEFAULT_PARAMS) {
            ParamsFile::read(&args.params)?
        } else {
            tracing::warn!(
                "{} not found: using the built-in defaults",
                args.params.display()
            );
            ParamsFile::default()
        };
    let node = nodes::node(&args.node)?;
    if args.print_params {
        println!("{}", serde_json::to_string_pretty(&(node.check)(&file)?)?);
        return Ok(());
    }
    let net = args.net.settings()?;
    let sim = args.use_sim_time || file.use_sim_time(node.name);
    (node.run)(&file, net, sim).with_context(|| format!("{} node", node.name))?;
    Ok(())
}

/// `edam launch`.
#[derive(Debug, clap::Args)]
pub struct LaunchArgs {
    /// ROS 2 params file for all nodes.
    #[arg(long, default_value = DEFAULT_PARAMS)]
    pub params: PathBuf,
    /// Nodes to start (default: all of `edam::ros::nodes::NODES`).
    #[arg(long, value_delimiter = ',', value_parser = clap::builder::PossibleValuesParser::new(nodes::names()))]
    pub nodes: Vec<String>,
    /// Restarts allowed per node (a node that ran for a minute earns them back).
    #[arg(long, default_value_t = 5)]
    pub max_restarts: u32,
    /// Take time from `/clock`.
    #[arg(long)]
    pub use_sim_time: bool,
    /// Niceness per node, `node=N`, over each node's default (depth 10, its work niced by
    /// `worker_nice` too, so `depth=0` raises its loop alone; tracker 0; fusion 10: the
    /// tracker is the latency-critical stage, depth and fusion are throughput stages that
    /// may wait).
    #[arg(long, value_delimiter = ',')]
    pub nice: Vec<String>,
    #[command(flatten)]
    pub net: NetArgs,
}

/// Launches the nodes.
pub fn run_launch(args: LaunchArgs) -> anyhow::Result<()> {
    // Parse once here so that a bad file fails before any process starts.
    let file = ParamsFile::read(&args.params)?;
    let names = if args.nodes.is_empty() {
        nodes::names().iter().map(|n| n.to_string()).collect()
    } else {
        args.nodes
    };
    for name in &names {
        (nodes::node(name)?.check)(&file)?;
    }
    let mut nice: std::collections::BTreeMap<String, i32> = nodes::NODES
        .iter()
        .map(|n| (n.name.to_string(), n.launch_nice))
        .collect();
    for kv in &args.nice {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--nice {kv}: expected node=N"))?;
        nodes::node(k).with_context(|| format!("--nice {kv}"))?;
        let n: i32 = v
            .parse()
            .ok()
            .filter(|n| (0..=19).contains(n))
            .ok_or_else(|| anyhow::anyhow!("--nice {kv}: N must be 0 to 19"))?;
        nice.insert(k.to_string(), n);
    }
    let opts = edam::ros::launch::LaunchOptions {
        exe: std::env::current_exe().context("cannot find the edam executable")?,
        params: args.params,
        nodes: names,
        max_restarts: args.max_restarts,
        grace_s: 10.0,
        net: args.net.settings()?,
        use_sim_time: args.use_sim_time,
        nice,
    };
    edam::ros::launch::launch(&opts)?;
    Ok(())
}

/// `edam replay`.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// A dataset folder (any layout `edam info` reads) or a rosbag2 recording.
    pub source: PathBuf,
    /// Speed factor.
    #[arg(long, default_value_t = 1.0, conflicts_with = "fast")]
    pub rate: f64,
    /// As fast as possible.
    #[arg(long)]
    pub fast: bool,
    /// Start again at the end.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Forwards, then backwards, and so on.
    #[arg(long, conflicts_with = "looping")]
    pub bounce: bool,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Also publish the dataset's depth on /endoscope/depth.
    #[arg(long)]
    pub with_depth: bool,
    /// Frame rate for the stamps (0: the dataset's time stamps).
    #[arg(long, default_value_t = 0.0)]
    pub fps: f64,
    /// Share of image messages not sent (0..1).
    #[arg(long, default_value_t = 0.0)]
    pub drop_fraction: f64,
    /// Seed of the drop pattern.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Every N frames, also publish malformed messages on every input topic.
    #[arg(long, default_value_t = 0)]
    pub inject_faults_every: usize,
    /// Bursts `FACTOR,ON_S,EVERY_S`: for ON_S seconds out of every EVERY_S, images come
    /// FACTOR times as often (e.g. `3,2,6`; needs --fps or --bounce).
    #[arg(long, value_parser = parse_burst)]
    pub burst: Option<edam::ros::replay::Burst>,
    /// At most this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Wait for this many subscribers on the image topic before playing.
    #[arg(long, default_value_t = 0)]
    pub wait_for_subscribers: usize,
    /// Publish a dataset's images compressed (jpeg or png) on /endoscope/image_raw/compressed,
    /// as image_transport's `compressed` transport, instead of raw on /endoscope/image_raw.
    #[arg(long, value_name = "CODEC")]
    pub compressed: Option<edam::msgs::compressed::Codec>,
    /// JPEG quality 1-100 with --compressed jpeg (image_transport's default).
    #[arg(long, default_value_t = edam::msgs::compressed::DEFAULT_JPEG_QUALITY,
          value_parser = clap::value_parser!(u8).range(1..=100))]
    pub jpeg_quality: u8,
    /// Publish the camera streams (images, right views, depth) reliable instead of best
    /// effort: nodes with `image_reliability: reliable` then get lost fragments repaired
    /// (a lossy link between hosts); best-effort readers are served as before.
    #[arg(long)]
    pub reliable_images: bool,
    /// Play a stereo scope: also the right views on /endoscope/right/image_raw and the right
    /// camera (baseline in P[3]) on /endoscope/right/camera_info, for the depth node's
    /// `source: stereo`. The baseline is --baseline-mm or what the dataset records
    /// (scene.json of `edam synth --stereo-baseline-mm`, Hamlyn's README.md).
    #[arg(long)]
    pub stereo: bool,
    /// Stereo baseline, millimetres (with --stereo).
    #[arg(long, requires = "stereo")]
    pub baseline_mm: Option<f64>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub net: NetArgs,
}

/// `FACTOR,ON_S,EVERY_S` as a [`edam::ros::replay::Burst`] (for `--burst`).
pub fn parse_burst(s: &str) -> Result<edam::ros::replay::Burst, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{s:?}: expected FACTOR,ON_S,EVERY_S (three numbers): {e}"))?;
    let [factor, on_s, every_s] = v[..] else {
        return Err(format!(
            "{s:?}: expected FACTOR,ON_S,EVERY_S (three numbers)"
        ));
    };
    let b = edam::ros::replay::Burst {
        factor,
        on_s,
        every_s,
    };
    b.validate().map_err(|e| e.to_string())?;
    Ok(b)
}

/// Plays a dataset or a bag.
pub fn run_replay(args: ReplayArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        (0.0..1.0).contains(&args.drop_fraction),
        "--drop-fraction {}: expected a share from 0 to below 1",
        args.drop_fraction
    );
    anyhow::ensure!(
        args.rate > 0.0 && args.rate.is_finite(),
        "--rate {}: expected a positive factor",
        args.rate
    );
    let net = args.net.settings()?;
    if edam::ros::replay::is_bag(&args.source) {
        anyhow::ensure!(
            !args.stereo,
            "--stereo: a bag is played as recorded (record /endoscope/right/image_raw and /endoscope/right/camera_info)"
        );
        anyhow::ensure!(
            args.compressed.is_none(),
            "--compressed: a bag is played as recorded (record the /compressed topic, or play a dataset folder with --compressed)"
        );
        anyhow::ensure!(
            !args.reliable_images,
            "--reliable-images: a bag is played with the graph's QoS (best-effort camera streams); play a dataset folder for reliable ones"
        );
        anyhow::ensure!(
            args.burst.is_none(),
            "--burst: a bag is played at its recorded rate (--rate); bursts need a dataset folder"
        );
        let counts = edam::ros::bag::replay_bag(
            &args.source,
            args.rate,
            args.fast,
            args.looping,
            args.wait_for_subscribers,
            &net,
        )?;
        if args.json {
            println!("{}", serde_json::to_string(&counts)?);
        } else {
            for (topic, n) in &counts {
                println!("{topic}: {n} messages");
            }
        }
        return Ok(());
    }
    let stereo_baseline_m = if args.stereo {
        Some(match args.baseline_mm {
            Some(mm) => mm * 1e-3,
            None => edam::io::dataset::stereo_baseline_m(&args.source)?.with_context(|| {
                format!(
                    "{}: --stereo without --baseline-mm, and the dataset records no baseline (scene.json config.stereo_baseline_m, or \"Stereo baseline: B mm\" in README.md)",
                    args.source.display()
                )
            })?,
        })
    } else {
        None
    };
    let options = edam::ros::replay::ReplayOptions {
        stereo_baseline_m,
        rate: args.rate,
        fast: args.fast,
        looping: args.looping,
        bounce: args.bounce,
        duration_s: args.duration_s,
        with_depth: args.with_depth,
        fps: args.fps,
        drop_fraction: args.drop_fraction,
        seed: args.seed,
        inject_faults_every: args.inject_faults_every,
        burst: args.burst,
        max_frames: args.max_frames,
        wait_for_subscribers: args.wait_for_subscribers,
        compressed: args.compressed,
        jpeg_quality: args.jpeg_quality,
        image_reliability: if args.reliable_images {
            edam::ros::image_input::ImageReliability::Reliable
        } else {
            edam::ros::image_input::ImageReliability::BestEffort
        },
        ..Default::default()
    };
    let report = edam::ros::replay::replay_dataset(&args.source, &options, &net)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} frames in {:.1} s: {} images, {} dropped on purpose, {} depth, {} malformed, {} late",
            report.frames,
            report.elapsed_s,
            report.images,
            report.dropped,
            report.depths,
            report.faults,
            report.late_frames
        );
    }
    Ok(())
}

/// `edam record`.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// Output bag folder (rosbag2 layout: metadata.yaml + MCAP); must not exist or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// Topics: a graph topic (`/edam/pose`) or `TOPIC:pkg/msg/Type`.
    #[arg(required = true)]
    pub topics: Vec<String>,
    /// Stop after this many seconds (else at SIGINT/SIGTERM).
    #[arg(long)]
    pub duration_s: Option<f64>,
    #[command(flatten)]
    pub net: NetArgs,
}

/// Records topics into a bag.
pub fn run_record(args: RecordArgs) -> anyhow::Result<()> {
    let mut topics = Vec::new();
    for t in &args.topics {
        let (name, ty) = match t.split_once(':') {
            Some((n, ty)) => (n.to_string(), ty.to_string()),
            None => {
                let ty = edam::ros::bag::graph_type(t).ok_or_else(|| {
                    anyhow::anyhow!(
                        "{t}: not a topic of the edam graph; give its type as {t}:pkg/msg/Type"
                    )
                })?;
                (t.clone(), ty)
            }
        };
        topics.push((name, ty));
    }
    let report =
        edam::ros::bag::record(&args.out, &topics, args.duration_s, &args.net.settings()?)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// `edam param`: the parameter services of a running node, as `ros2 param` calls them.
#[derive(Debug, clap::Subcommand)]
pub enum ParamCommand {
    /// Every parameter name of NODE.
    List {
        /// `tracker` or `/edam/tracker`.
        node: String,
        #[command(flatten)]
        opts: ParamOpts,
    },
    /// The values of parameters of NODE.
    Get {
        /// `tracker` or `/edam/tracker`.
        node: String,
        /// Parameter names (dotted: `tracker.levels`).
        #[arg(required = true)]
        names: Vec<String>,
        #[command(flatten)]
        opts: ParamOpts,
    },
    /// Set a parameter (edam's nodes refuse: they read parameters at start; exit 1).
    Set {
        /// `tracker` or `/edam/tracker`.
        node: String,
        /// Parameter name.
        name: String,
        /// Value, parsed as YAML (`true`, `3`, `0.5`, else a string).
        value: String,
        #[command(flatten)]
        opts: ParamOpts,
    },
}

/// Flags of `edam param`.
#[derive(Debug, clap::Args)]
pub struct ParamOpts {
    /// Seconds to wait for the node's services.
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
    #[command(flatten)]
    pub net: NetArgs,
}

fn qualified(node: &str) -> String {
    if node.starts_with('/') {
        node.to_string()
    } else {
        format!("/edam/{node}")
    }
}

/// Runs `edam param`.
pub fn run_param(cmd: ParamCommand) -> anyhow::Result<()> {
    use edam::ros::param_client::{self, ParamReply, ParamRequest};
    let (node, request, opts) = match cmd {
        ParamCommand::List { node, opts } => (node, ParamRequest::List, opts),
        ParamCommand::Get { node, names, opts } => (node, ParamRequest::Get(names), opts),
        ParamCommand::Set {
            node,
            name,
            value,
            opts,
        } => (
            node,
            ParamRequest::Set(name, param_client::parse_value(&value)),
            opts,
        ),
    };
    let node = qualified(&node);
    match param_client::call(&node, &request, &opts.net.settings()?, opts.timeout_s)? {
        ParamReply::Names(names) => {
            for n in names {
                println!("  {n}");
            }
        }
        ParamReply::Values(values) => {
            for (name, v) in values {
                if values_len_one(&request) {
                    println!("{}", param_client::format_value(&v));
                } else {
                    println!("{name}: {}", param_client::format_value(&v));
                }
            }
        }
        ParamReply::Set { successful, reason } => {
            if successful {
                println!("Set parameter successful");
            } else {
                anyhow::bail!("setting the parameter failed: {reason}");
            }
        }
    }
    Ok(())
}

fn values_len_one(r: &edam::ros::param_client::ParamRequest) -> bool {
    matches!(r, edam::ros::param_client::ParamRequest::Get(n) if n.len() == 1)
}
