//! The `edam` command line: one binary for the offline tools, the ROS 2 nodes and the demo.

mod cli;

use clap::{Parser, Subcommand};

/// mimalloc instead of glibc's malloc: the fusion node frees and allocates thousands of 5.6 kB
/// voxel blocks a second (evictions, copy-on-write for snapshots) from rayon's threads, and
/// glibc's per-thread arenas kept growing with it (see ARCHITECTURE, "A bounded map").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// edam: monocular endoscope video to camera trajectory and dense 3D map.
#[derive(Debug, Parser)]
#[command(name = "edam", version, about, long_about = None)]
struct Cli {
    /// Log filter (tracing `EnvFilter` syntax); `RUST_LOG` overrides it.
    #[arg(long, global = true, default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a synthetic endoscopy sequence with exact ground truth (TUM RGB-D layout).
    Synth(cli::synth::SynthArgs),
    /// Print what a dataset folder holds (layout, frames, camera, depth, ground truth).
    Info(cli::info::InfoArgs),
    /// Track the camera through a dataset with the photometric keyframe tracker.
    Track(cli::track::TrackArgs),
    /// Run the tracker node's logic over a dataset with the live timing simulated (skipped
    /// images, late depth, late corrections): overload reproduced without DDS.
    TrackLive(cli::track_live::TrackLiveArgs),
    /// Estimate depth for every frame of a dataset with the ONNX depth network.
    Depth(cli::depth::DepthArgs),
    /// Fuse registered RGB-D frames into a TSDF and extract a mesh.
    Fuse(cli::fuse::FuseArgs),
    /// Draw a mesh and a camera path into a PNG, headless.
    Render(cli::render::RenderArgs),
    /// Evaluate trajectories, meshes or depth maps against ground truth.
    #[command(subcommand)]
    Eval(cli::eval::EvalCommand),
    /// Benchmarks (medians over repeated runs).
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
    /// Run one ROS 2 node (depth, tracker or fusion).
    Node(cli::ros::NodeArgs),
    /// Start the three nodes as processes with one params file; restart any that dies.
    Launch(cli::ros::LaunchArgs),
    /// Play a dataset folder (as a camera) or a rosbag2 recording over DDS, with /clock.
    Replay(cli::ros::ReplayArgs),
    /// Record topics into a rosbag2 MCAP bag (ROS 2 tools and rosbags read it).
    Record(cli::ros::RecordArgs),
    /// List, get or set a running node's parameters over DDS (as `ros2 param`).
    #[command(subcommand)]
    Param(cli::ros::ParamCommand),
    /// DDS Security: keystores and enclaves as `ros2 security` makes them (README "Security").
    #[command(subcommand)]
    Security(cli::security::SecurityCommand),
    /// Run the demo: synthesise a sequence and run every stage that exists on it.
    Demo(cli::demo::DemoArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cli::init_logging(&cli.log);
    let result = match cli.command {
        Command::Synth(args) => cli::synth::run(args),
        Command::Info(args) => cli::info::run(args),
        Command::Track(args) => cli::track::run(args),
        Command::TrackLive(args) => cli::track_live::run(args),
        Command::Depth(args) => cli::depth::run(args),
        Command::Fuse(args) => cli::fuse::run(args),
        Command::Render(args) => cli::render::run(args),
        Command::Eval(cmd) => cli::eval::run(cmd),
        Command::Bench(cmd) => cli::bench::run(cmd),
        Command::Demo(args) => cli::demo::run(args),
        Command::Node(args) => cli::ros::run_node(args),
        Command::Launch(args) => cli::ros::run_launch(args),
        Command::Replay(args) => cli::ros::run_replay(args),
        Command::Record(args) => cli::ros::run_record(args),
        Command::Param(cmd) => cli::ros::run_param(cmd),
        Command::Security(cmd) => cli::security::run(cmd),
    };
    // The one place where an error becomes an exit code.
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
