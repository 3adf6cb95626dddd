//! `defnet`: the command line. Thin: it parses flags, calls the library crates
//! (`defnet-bag`, `defnet-synth`, `defnet-flow`, `defnet-model`, `defnet-node`) and prints
//! what they return.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use defnet_bag::BagInfo;
use defnet_node::pipeline::params::{shipped, NodeParams};
use defnet_synth::SynthParams;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    name = "defnet",
    version,
    about = "Depth forecasting ROS 2 node (DeFNet) and its tools"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Show the libtorch runtime: CUDA availability, threads.
    Info,
    /// Inspect rosbag2 MCAP bags.
    Bag {
        #[command(subcommand)]
        command: BagCommand,
    },
    /// Generate synthetic drives with exact depth, flow and poses as rosbag2 bags.
    Synth(SynthArgs),
    /// Train the Oracle and DeFNet (self-supervised, odometry poses from /tf).
    Train(Box<TrainArgs>),
    /// Evaluate forecasts on the test split: the paper's metrics against the baselines.
    Eval(EvalArgs),
    /// Inspect a weight set, and set the sky thresholds chosen with `eval --sky-threshold`.
    Weights {
        #[command(subcommand)]
        command: WeightsCommand,
    },
    /// Plot a training log (NAME.log.jsonl) as a loss-curve PNG.
    PlotLoss {
        log: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run the ROS 2 node: image, flow and camera_info in over DDS; forecasts out over DDS
    /// and iceoryx2.
    Node(NodeArgs),
    /// Print forecasts as a planner uses them: nearest obstacle in a corridor, time to
    /// collision.
    Probe(ProbeArgs),
    /// Replay a bag through the node's pipeline (no DDS) into an output bag; optionally
    /// compare its forecasts with a golden bag and exit non-zero on regression.
    Replay(ReplayArgs),
    /// Publish a bag's topics over DDS at their recorded rate, like `ros2 bag play`.
    Play(PlayArgs),
    /// Compute optical flow from a bag's images (OpenCV DIS): writes a copy of BAG whose flow
    /// topic holds it, every other topic as it was.
    Flow(FlowArgs),
    /// DDS Security (SROS2) keystores.
    Security {
        #[command(subcommand)]
        command: SecurityCommand,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
}

#[derive(Subcommand)]
enum SecurityCommand {
    /// Make an SROS2 keystore (CA, governance, and per enclave an identity and permissions),
    /// in the layout of `ros2 security create_keystore` + `create_enclave`.
    CreateKeystore {
        /// The keystore folder (must not exist).
        dir: PathBuf,
        /// Enclave paths, e.g. /defnet (repeatable).
        #[arg(long = "enclave", required = true)]
        enclaves: Vec<String>,
        /// Days the certificates and permissions are valid.
        #[arg(long, default_value_t = 3650)]
        days: u32,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The running node over DDS at fixed input rates: output rate, missed forecasts,
    /// latency, jitter and CPU, DDS and iceoryx2 outputs side by side.
    Node {
        #[arg(long, default_value = "bags/sample")]
        bag: PathBuf,
        #[arg(long, default_value = "launch-configs/ci.yaml")]
        params: PathBuf,
        /// Input rates, Hz (0: flat out).
        #[arg(long, value_delimiter = ',', default_value = "5,10,20,0")]
        rates: Vec<f64>,
        /// Frames per rate.
        #[arg(long, default_value_t = 100)]
        frames: usize,
        /// Horizon to time.
        #[arg(long, default_value_t = 5)]
        k: usize,
        /// First search the peak input rate (at most 5 % of forecasts missed) between these
        /// bounds, Hz, by bisection (`--peak` alone: 5,100, as ros2_benchmark).
        #[arg(long, value_delimiter = ',', num_args = 0..=2, default_missing_value = "5,100")]
        peak: Option<Vec<f64>>,
        /// Runs per fixed rate; from 3 on the summary drops the best and the worst.
        #[arg(long, default_value_t = 1)]
        iterations: usize,
        /// Also write the results as JSON (with the configuration and the bag's CRC-32).
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Built-in optical flow (DIS) against the renderer's exact flow on held-out drives:
    /// end-point error and time per frame, per preset and working width, next to zero flow.
    Flow {
        /// Image sizes, WxH.
        #[arg(long, value_delimiter = ',', default_value = "128x64,256x128,512x256")]
        sizes: Vec<String>,
        #[arg(
            long,
            value_enum,
            value_delimiter = ',',
            default_value = "ultrafast,fast,medium"
        )]
        presets: Vec<defnet_flow::Preset>,
        /// Working widths to try (0: the image's own width).
        #[arg(long, value_delimiter = ',', default_value = "0,128")]
        working_widths: Vec<u32>,
        /// Scenes of the dataset seed's `--split`, and frame pairs per scene.
        #[arg(long, default_value_t = 6)]
        scenes: usize,
        /// `val` to choose settings, `test` to report them.
        #[arg(long, default_value = "test")]
        split: String,
        #[arg(long, default_value_t = 4)]
        pairs: usize,
        #[arg(long, default_value_t = 2000)]
        seed: u64,
        /// Also write the image pairs here (pairs_WxH.bin) for tests/interop/cv2_dis.py.
        #[arg(long)]
        dump: Option<PathBuf>,
        /// Also write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Forward time per new frame: streaming cache vs full-window recompute.
    Model {
        /// Presets to measure (each at every size).
        #[arg(long, value_enum, value_delimiter = ',', default_value = "tiny")]
        presets: Vec<defnet_model::config::Preset>,
        /// Input sizes, HxW.
        #[arg(long, value_delimiter = ',', default_value = "64x128,128x256,256x512")]
        sizes: Vec<String>,
        #[arg(long, value_delimiter = ',', default_value = "5,10")]
        horizons: Vec<usize>,
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// CPU threads for libtorch (default: its own choice).
        #[arg(long)]
        threads: Option<i32>,
        #[arg(long, value_enum, default_value = "f32")]
        precision: defnet_model::forecaster::Precision,
        /// Weight sets to measure instead of random weights of the presets, each at its own
        /// input size: folders, or `builtin` for the compiled-in default.
        #[arg(long, value_delimiter = ',')]
        weights: Vec<String>,
        /// With --weights: each set also with test-time mirror averaging (the node's
        /// `mirror_tta`).
        #[arg(long, requires = "weights")]
        mirror_tta: bool,
    },
}

/// `WxH` or `HxW` pairs (`order` names which) as (first, second).
fn parse_sizes(sizes: &[String], order: &str) -> Result<Vec<(i64, i64)>> {
    sizes
        .iter()
        .map(|s| {
            let (a, b) = s
                .split_once('x')
                .with_context(|| format!("sizes are {order}, got {s}"))?;
            Ok((a.parse()?, b.parse()?))
        })
        .collect()
}

/// The params file at `path`, or the shipped one compiled in.
fn load_params(path: Option<&Path>, shipped: &str) -> Result<NodeParams> {
    match path {
        Some(p) => NodeParams::from_file(p),
        None => NodeParams::from_yaml(shipped).context("the built-in params"),
    }
}

#[derive(Args)]
struct NodeArgs {
    /// ROS 2 params file (default: the shipped launch-configs/live.yaml, built in).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Record every input and output to this bag (finalised on SIGINT/SIGTERM).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
    /// Print every parameter with its value (defaults filled in) as a params file, and exit.
    #[arg(long)]
    print_params: bool,
}

fn node(args: NodeArgs) -> Result<()> {
    let params = load_params(args.params.as_deref(), shipped::LIVE)?;
    if args.print_params {
        print!("{}", params.to_params_yaml()?);
        return Ok(());
    }
    defnet_node::ros::node::run(
        params,
        defnet_node::ros::node::RunOptions {
            record: args.record,
            duration: args.duration.map(std::time::Duration::from_secs_f64),
        },
    )
}

#[derive(Args)]
struct ProbeArgs {
    /// Transport to listen on.
    #[arg(long, value_enum, default_value = "ipc")]
    source: defnet_node::probe::Source,
    /// Horizon, frames.
    #[arg(long, default_value_t = 5)]
    k: usize,
    /// The node's params file (topic names, QoS, discovery, iceoryx2 settings; default: the
    /// shipped live.yaml).
    #[arg(long)]
    params: Option<PathBuf>,
    #[command(flatten)]
    corridor: CorridorArgs,
    /// Camera height above the ground, metres.
    #[arg(long, default_value_t = defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M)]
    camera_height: f64,
    /// Stop after this many forecasts.
    #[arg(long)]
    count: Option<usize>,
    /// Stop after this many seconds.
    #[arg(long)]
    timeout: Option<f64>,
    /// Print JSON lines instead of text.
    #[arg(long)]
    json: bool,
}

/// The planner's corridor (`planning::Corridor`), as `probe` and `eval` take it.
#[derive(Args)]
struct CorridorArgs {
    /// Corridor width, metres.
    #[arg(long, default_value_t = 2.0)]
    corridor_width: f64,
    /// Points lower than this above the road are road, not obstacles, metres.
    #[arg(long, default_value_t = defnet_msgs::planning::DEFAULT_MIN_OBSTACLE_HEIGHT_M)]
    min_obstacle_height: f64,
    /// Fewest pixels that make an obstacle.
    #[arg(long, default_value_t = defnet_msgs::planning::DEFAULT_MIN_OBSTACLE_PIXELS)]
    min_obstacle_pixels: usize,
}

impl CorridorArgs {
    /// The corridor for a camera `camera_height_m` above the road.
    fn corridor(&self, camera_height_m: f64) -> defnet_msgs::planning::Corridor {
        defnet_msgs::planning::Corridor {
            width_m: self.corridor_width,
            camera_height_m,
            min_height_m: self.min_obstacle_height,
            min_pixels: self.min_obstacle_pixels,
            ..Default::default()
        }
    }
}

fn probe(args: ProbeArgs) -> Result<()> {
    let params = load_params(args.params.as_deref(), shipped::LIVE)?;
    let corridor = args.corridor.corridor(args.camera_height);
    let json = args.json;
    let n = defnet_node::probe::probe(
        args.source,
        args.k,
        &params,
        &corridor,
        args.count,
        args.timeout.map(std::time::Duration::from_secs_f64),
        &mut |line| {
            if json {
                println!("{}", serde_json::to_string(line).unwrap_or_default());
            } else {
                println!("{line}");
            }
        },
    )?;
    tracing::info!(forecasts = n, "probe done");
    Ok(())
}

#[derive(Args)]
struct FlowArgs {
    /// Input bag (folder with metadata.yaml, or an .mcap file).
    bag: PathBuf,
    /// Output bag (`.mcap` file or a folder).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = defnet_msgs::topics::IMAGE)]
    image_topic: String,
    /// Written with the flow; the input's own topic of this name is replaced.
    #[arg(long, default_value = defnet_msgs::topics::FLOW)]
    flow_topic: String,
    /// DIS preset (default: the node's `flow.preset`).
    #[arg(long, value_enum)]
    preset: Option<defnet_flow::Preset>,
    /// Shrink wider images to this before DIS, pixels; 0: the image's size (default: the
    /// node's `flow.working_width`).
    #[arg(long)]
    working_width: Option<u32>,
    /// A longer time between consecutive images gives the later one no flow, seconds.
    #[arg(long, default_value_t = 1.0)]
    max_gap_s: f64,
}

fn flow(a: FlowArgs) -> Result<()> {
    let d = defnet_flow::DisOptions::NODE;
    let o = defnet_flow::bag::RewriteOptions {
        image_topic: a.image_topic,
        flow_topic: a.flow_topic,
        dis: defnet_flow::DisOptions {
            preset: a.preset.unwrap_or(d.preset),
            working_width: a.working_width.unwrap_or(d.working_width),
        },
        max_gap_ns: (a.max_gap_s * 1e9) as i64,
    };
    let s = defnet_flow::bag::rewrite_with_flow(&a.bag, &a.out, &o)?;
    println!(
        "{} images: {} flow fields written to {} ({} without a predecessor, {} unreadable); {} messages copied, {} flow messages replaced",
        s.images, s.flows, a.out.display(), s.restarts, s.unreadable, s.copied, s.replaced
    );
    Ok(())
}

#[derive(Args)]
struct PlayArgs {
    /// Bag (folder or .mcap).
    bag: PathBuf,
    /// ROS 2 params file: discovery range, domain and the input QoS the node subscribes with
    /// (default: the shipped live.yaml).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Multiple of the recorded rate.
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Also publish /clock (rosgraph_msgs/Clock) with the bag's time, at this many Hz
    /// (`--clock` alone: 40, as rosbag2).
    #[arg(long, num_args = 0..=1, default_missing_value = "40")]
    clock: Option<f64>,
    /// Start again from the beginning when the bag ends.
    #[arg(long = "loop")]
    repeat: bool,
    /// Seconds to wait for a subscriber on every topic before the first message.
    #[arg(long, default_value_t = 10.0)]
    wait: f64,
    /// Only these topics (repeatable; default: every topic of a supported type).
    #[arg(long = "topic")]
    topics: Vec<String>,
}

fn play(args: PlayArgs) -> Result<()> {
    let params = load_params(args.params.as_deref(), shipped::LIVE)?;
    anyhow::ensure!(
        args.wait.is_finite() && args.wait >= 0.0,
        "--wait must be >= 0 seconds"
    );
    let summary = defnet_node::ros::play::play(
        &params,
        &defnet_node::ros::play::PlayOptions {
            bag: args.bag,
            rate: args.rate,
            clock_hz: args.clock,
            repeat: args.repeat,
            wait: std::time::Duration::from_secs_f64(args.wait),
            topics: args.topics,
        },
    )?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

#[derive(Args)]
struct ReplayArgs {
    /// Input bag (folder or .mcap) with image, flow and camera_info topics.
    bag: PathBuf,
    /// ROS 2 params file of the node (default: the shipped replay.yaml).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Output bag: the input topics plus forecasts and diagnostics.
    #[arg(long)]
    out: PathBuf,
    /// Feed at this multiple of the recorded rate (default: as fast as possible).
    #[arg(long)]
    rate: Option<f64>,
    /// Write only the node's outputs, not a copy of the input topics.
    #[arg(long)]
    outputs_only: bool,
    /// Golden output bag to compare the forecasts with.
    #[arg(long)]
    compare: Option<PathBuf>,
    /// Absolute tolerance of --compare, metres.
    #[arg(long, default_value_t = defnet_node::replay::compare::Tolerance::default().abs)]
    tolerance: f64,
    /// Relative tolerance of --compare.
    #[arg(long, default_value_t = defnet_node::replay::compare::Tolerance::default().rel)]
    rel_tolerance: f64,
    /// Write the summary (and comparison) as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn replay(args: ReplayArgs) -> Result<bool> {
    use defnet_node::replay::{compare::Tolerance, compare_outputs, replay, CheckedReplay};
    let params = load_params(args.params.as_deref(), shipped::REPLAY)?;
    if let Some(r) = args.rate {
        anyhow::ensure!(r > 0.0, "--rate must be > 0");
    }
    let tol = Tolerance {
        abs: args.tolerance,
        rel: args.rel_tolerance,
    };
    let summary = replay(
        &args.bag,
        &params,
        &defnet_node::replay::ReplayOptions {
            out: args.out.clone(),
            rate: args.rate,
            outputs_only: args.outputs_only,
        },
    )?;
    print!("{}", summary.text());
    let mut comparison = None;
    if let Some(expected) = &args.compare {
        let c = compare_outputs(&params, &args.out, expected, tol)?;
        print!("{}", c.text());
        comparison = Some(c);
    }
    let checked = CheckedReplay {
        summary,
        comparison,
    };
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&checked)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(checked.ok())
}

#[derive(Args)]
struct EvalArgs {
    /// Dataset folder (with manifest.json: its test split), a folder of bags, or one bag.
    #[arg(long)]
    data: PathBuf,
    /// Folder with oracle.safetensors and defnet_k*.safetensors (default: the built-in
    /// weights, the shipped models/).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Also write the table as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write PNG strips (frame t | ground truth t+k | forecast | Copy-Last | error) here.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Camera height, metres: the metric scale of learned-pose models.
    #[arg(long, default_value_t = defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M)]
    camera_height: f64,
    /// Which split of a dataset with a manifest: choose settings on `val`, read `test` once.
    #[arg(long, default_value = "test")]
    split: String,
    /// Flow input: `exact` (the bags' flow topic) or `builtin` (DIS on their images, the
    /// node's `flow.*` defaults).
    #[arg(long, value_enum, default_value = "topic")]
    flow: defnet_flow::FlowSource,
    /// Evaluate with this sky threshold instead of the one in the network's file: the sky
    /// logit above which the published depth is +inf. `NAME=LOGIT` for one network
    /// (`oracle`, `defnet_k5`...), `LOGIT` for every network with a sky head; repeatable, a
    /// later one wins. Choose on `--split val`, then write it with `defnet weights
    /// set-sky-threshold`.
    #[arg(long, value_name = "[NAME=]LOGIT")]
    sky_threshold: Vec<defnet_model::weights::SkyThreshold>,
    /// The planner's view's corridor (its camera height is `--camera-height`).
    #[command(flatten)]
    corridor: CorridorArgs,
    /// Test-time mirror averaging: every network also runs on the mirrored drive and its
    /// logits are averaged with the flipped-back result (twice the compute; the node's
    /// `mirror_tta` parameter does the same).
    #[arg(long)]
    mirror_tta: bool,
}

fn eval(args: EvalArgs) -> Result<()> {
    use defnet_model::weights::WeightSet;
    let weights = args.weights.map_or(WeightSet::Builtin, WeightSet::Folder);
    let ev = defnet_model::eval::evaluate(
        &args.data,
        &weights.oracle(),
        &weights.forecasters()?,
        &defnet_model::eval::EvalOptions {
            split: &args.split,
            flow: args.flow,
            camera_height: args.camera_height,
            sky_thresholds: &args.sky_threshold,
            viz: args.viz.as_deref(),
            corridor: args.corridor.corridor(args.camera_height),
            mirror_tta: args.mirror_tta,
        },
    )?;
    println!(
        "{} {} forecasts from {}",
        ev.images,
        args.split,
        args.data.display()
    );
    if !ev.sky_thresholds.is_empty() {
        let t: Vec<String> = ev
            .sky_thresholds
            .iter()
            .map(|(n, t)| format!("{n} {t}"))
            .collect();
        println!("sky thresholds (logit): {}", t.join(", "));
    }
    print!("{}", ev.markdown());
    if let Some(p) = defnet_model::eval::pose_check(&args.data, &args.split, &weights.oracle())? {
        println!(
            "\nLearned pose net against /tf on {} {} frame pairs: translation direction cos {:.3}, \
             scale |t| / |t_tf| {:.3} (median; spread {:.2})",
            p.pairs, args.split, p.direction_cos, p.scale, p.scale_spread
        );
    }
    if let Some(path) = args.json {
        std::fs::write(&path, serde_json::to_string_pretty(&ev.to_json())?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

#[derive(Args)]
struct TrainArgs {
    /// Dataset folder (with manifest.json: its train split), a folder of bags, or one bag.
    #[arg(long)]
    data: PathBuf,
    /// Where weights, configs and logs go.
    #[arg(long, default_value = "models")]
    out: PathBuf,
    #[arg(long, value_enum, default_value = "tiny")]
    preset: defnet_model::config::Preset,
    /// Forecast horizons in frames.
    #[arg(long, value_delimiter = ',', default_value = "5,10")]
    horizons: Vec<usize>,
    #[arg(long, value_enum, default_value = "all")]
    stage: defnet_model::train::Stages,
    /// Oracle weights for the forecast stage (default: OUT/oracle.safetensors).
    #[arg(long)]
    oracle: Option<PathBuf>,
    /// Optimiser steps per job.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Forecast-stage steps (default: --steps).
    #[arg(long)]
    forecast_steps: Option<usize>,
    /// Wall-clock budget per job, minutes.
    #[arg(long)]
    minutes: Option<f64>,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Adam's peak learning rate, cosine-decayed to a tenth (default: 5e-4 for the Oracle,
    /// 1e-4 for the forecasters).
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Ablation: no flow branch.
    #[arg(long)]
    no_flow: bool,
    /// Ablation: no automask.
    #[arg(long)]
    no_automask: bool,
    /// The paper's loss weights instead of monodepth2's.
    #[arg(long)]
    paper_weights: bool,
    /// Flow input noise, pixels.
    #[arg(long, default_value_t = 0.5)]
    flow_noise: f64,
    /// Forecast stage: weight of the distillation term, L1 between the forecast's disparity
    /// logit and the frozen Oracle's on the real frame t+k (0 turns it off).
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_DISTILL)]
    distill: f64,
    /// Oracle stage: ego-motion from the bags' /tf (metric depth) or the learned pose net
    /// (default: odometry when every training bag has /tf poses, learned otherwise).
    #[arg(long, value_enum)]
    pose_source: Option<defnet_model::train::PoseSource>,
    /// Oracle stage with learned poses: leave out the PCAB (the paper's ablation).
    #[arg(long)]
    no_pcab: bool,
    /// Start from these weights instead of random ones (every variable whose name and shape
    /// match). Oracle stage: a file, e.g. the shipped `models/oracle.safetensors`, to
    /// fine-tune on drives of your own. Forecast stage: a folder holding a forecaster per
    /// horizon (e.g. `models`), loaded over the warm start from the Oracle.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Oracle stage with learned poses: the pose net on the image pair only, as in the paper
    /// (by default it also sees the optical flow between the two images).
    #[arg(long)]
    no_pose_flow: bool,
    /// Oracle stage with learned poses: the factor on the pose net's translation output
    /// (monodepth2: 0.01).
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_POSE_TRANSLATION_SCALE)]
    pose_translation_scale: f64,
    /// Weight of the flow-consistency term (the static-scene flow of the predicted depth and
    /// ego-motion against the input flow; 0 turns it off).
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_FLOW_CONSISTENCY)]
    flow_consistency: f64,
    /// The flow-consistency term on every pixel, not only where the photometric automask
    /// keeps it.
    #[arg(long)]
    no_flow_automask: bool,
    /// With the automask, also keep pixels whose input flow shows more parallax than this
    /// (pixels from the flow of infinity under the ego-motion); 0 turns it off.
    #[arg(long, default_value_t = 0.0)]
    flow_parallax_px: f64,
    /// Scale of the flow-consistency term's robust penalty `s ln(1 + e / s)`, pixels: L1 for
    /// errors well under it, logarithmic above.
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_FLOW_ROBUST_PX)]
    flow_robust_px: f64,
    /// Weight of the prior that pulls the mean disparity logit towards that of 10 m (keeps
    /// the sigmoid out of saturation early on; 0 turns it off).
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_PRIOR_WEIGHT)]
    prior_weight: f64,
    /// That prior's mean over the pixels the photometric automask keeps (the masked sky
    /// then stays out of it), not over the whole image.
    #[arg(long)]
    prior_automask: bool,
    /// Oracle stage: the depth decoder's last, full-resolution stage also sees the image
    /// (the encoder's finest level is at half resolution); the forecasters inherit it.
    #[arg(long)]
    decoder_image_skip: bool,
    /// Oracle stage: the depth decoder also reads what the previous frame's flow and the
    /// odometry triangulate (an inverse depth and how far to trust it), at every stage.
    /// Forecasters on such an Oracle are not supported yet.
    #[arg(long)]
    motion_hint: bool,
    /// Forecast stage: weight of Eq. 2 as a dense loss (forecast features against the frozen
    /// Oracle encoder's features of frame t+k, per level; 0 turns it off).
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_FEATURE_LOSS)]
    feature_loss: f64,
    /// Forecast stage: distil from the Oracle averaged over the mirror (frame t+k and its
    /// mirror image), as `eval --mirror-tta` scores it.
    #[arg(long)]
    distill_mirror: bool,
    /// Oracle stage: weight of self-distillation, L1 between the Oracle's disparity logit
    /// and that of its `--init` (frozen) averaged over the mirror, as `eval --mirror-tta`
    /// scores it (0 turns it off; needs `--init`).
    #[arg(long, default_value_t = 0.0)]
    self_distill: f64,
    /// Forecast stage: the forecasters also read the ego-motion over their window (the
    /// odometry's relative poses, as the node gets them from /tf); needs odometry poses.
    #[arg(long)]
    ego_motion: bool,
    /// Forecast stage: the RGB forecasting block also reads each window frame's flow
    /// features (a zero-initialised input of its ConvGRU), not only the fusion.
    #[arg(long)]
    flow_to_rgb: bool,
    /// CPU threads per job (default: 2 for the Oracle, 1 for each forecast job).
    #[arg(long)]
    threads: Option<i32>,
    /// Flow input (and flow-consistency target): `exact` (the bags' flow topic) or `builtin`
    /// (DIS on their images with the node's `flow.*` defaults), as the node will see it.
    #[arg(long, value_enum, default_value = "topic")]
    flow: defnet_flow::FlowSource,
    /// Add a photometric term with sources this many frames from the target (more parallax
    /// for far things and the focus of expansion; learned poses chain the pose net's between
    /// neighbouring frames); 0 turns it off.
    #[arg(long, default_value_t = 0)]
    wide_baseline: usize,
    /// Leave photometric samples that fall outside their source image out of the loss
    /// (instead of scoring them against the border-padded edge).
    #[arg(long)]
    mask_out_of_view: bool,
    /// Also train on every drive's mirror image (left and right swapped, poses and
    /// intrinsics reflected to match): flip augmentation.
    #[arg(long)]
    mirror: bool,
    /// Residual blocks after each depth-decoder stage, each starting as the identity (so
    /// `--init` from a network without them starts as that network). Forecast stage: blocks
    /// beyond the Oracle's grow the forecaster's decoder alone; a forecaster keeps those of
    /// its `--init`.
    #[arg(long, default_value_t = 0)]
    decoder_blocks: usize,
    /// Forecast stage: refinement blocks per level in the RGB forecasting block (3x3
    /// residual blocks over the recurrent state and the warped feature), each starting as
    /// the identity; a forecaster keeps those of its `--init`.
    #[arg(long, default_value_t = 0)]
    refine_blocks: usize,
    /// Odometry poses: weight of the prior that pushes beyond `far_depth` the pixels above
    /// the horizon that no baseline shows parallax for (the sky); 0 turns it off.
    #[arg(long, default_value_t = 0.0)]
    sky_prior: f64,
    /// Weight of the road-plane bound (below the horizon nothing lies beyond the flat road
    /// the camera height below a level camera: what drives ahead stands on it; with learned
    /// poses the plane is scaled to the road in each image's bottom rows); 0 turns it off.
    #[arg(long, default_value_t = 0.0)]
    road_bound: f64,
    /// Camera height above the road, metres (the road-plane bound's).
    #[arg(long, default_value_t = defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M)]
    camera_height: f64,
    /// Parallax under which the sky prior takes a pixel for sky (pixels between neighbouring
    /// frames, from the input flow): above the flow's error.
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_SKY_MAX_PARALLAX_PX)]
    sky_parallax_px: f64,
    /// Weight of the sky head's loss (a per-pixel "no surface within range" output beside the
    /// depth, published as +inf; labels from the view synthesis, see the README; with learned
    /// poses the camera height gives their travel in metres). Oracle stage: adds the head;
    /// forecast stage: needs an Oracle that has one. 0 turns it off.
    #[arg(long, default_value_t = 0.0)]
    sky_head: f64,
    /// Only the sky head trains; the rest keeps its initial weights (`--init`).
    #[arg(long)]
    sky_head_only: bool,
    /// Parallax above which the sky head's labels take a pixel for a surface (pixels between
    /// neighbouring frames, from the input flow); between it and `--sky-parallax-px` a pixel
    /// is unlabelled.
    #[arg(long, default_value_t = defnet_model::train::DEFAULT_SKY_SURFACE_PARALLAX_PX)]
    sky_surface_parallax_px: f64,
    /// With `--sky-head` and `--wide-baseline`: the sky head's labels also take for a surface
    /// a pixel that the depth explains better than points at infinity do, by more than this
    /// photometric error, against either wide source. 0 turns it off.
    #[arg(long, default_value_t = 0.0)]
    sky_wide_evidence: f64,
    /// Forecast stage, with `--sky-head`: each forecaster's sky head predicts a correction to
    /// the Oracle's sky of frame t (starting as Copy-Last's sky) instead of its own.
    #[arg(long)]
    sky_residual: bool,
    /// Continue from existing checkpoints.
    #[arg(long)]
    resume: bool,
    /// Name suffix for ablation runs (e.g. `_noflow`).
    #[arg(long, default_value = "")]
    suffix: String,
}

fn train(args: TrainArgs) -> Result<()> {
    use defnet_model::losses::LossWeights;
    use defnet_model::train::{self as tr, Stage, TrainOptions};
    let options = |stage: Stage| {
        let mut o = TrainOptions::new(stage);
        o.steps = args.steps;
        o.minutes = args.minutes;
        o.batch = args.batch;
        if let Some(lr) = args.lr {
            o.lr = lr;
        }
        o.seed = args.seed;
        o.use_flow = !args.no_flow;
        o.automask = !args.no_automask;
        o.flow_noise = args.flow_noise;
        o.flow_source = args.flow;
        o.flow_consistency = args.flow_consistency;
        o.flow_automask = !args.no_flow_automask;
        o.flow_parallax_px = args.flow_parallax_px;
        o.flow_robust_px = args.flow_robust_px;
        o.prior_weight = args.prior_weight;
        o.prior_automask = args.prior_automask;
        o.decoder_image_skip = args.decoder_image_skip;
        o.motion_hint = args.motion_hint;
        o.wide_baseline = args.wide_baseline;
        o.mask_out_of_view = args.mask_out_of_view;
        o.mirror = args.mirror;
        o.decoder_blocks = args.decoder_blocks;
        o.refine_blocks = args.refine_blocks;
        o.self_distill = args.self_distill;
        o.sky_prior = args.sky_prior;
        o.road_bound = args.road_bound;
        o.camera_height_m = args.camera_height;
        o.sky_max_parallax_px = args.sky_parallax_px;
        o.sky_head = args.sky_head;
        o.sky_head_only = args.sky_head_only;
        o.sky_surface_parallax_px = args.sky_surface_parallax_px;
        o.sky_wide_evidence = args.sky_wide_evidence;
        o.sky_residual = args.sky_residual;
        if let Stage::Forecast { k, .. } = &o.stage {
            o.steps = args.forecast_steps.unwrap_or(args.steps);
            o.distill = args.distill;
            o.feature_loss = args.feature_loss;
            o.distill_mirror = args.distill_mirror;
            o.ego_motion = args.ego_motion;
            o.flow_to_rgb = args.flow_to_rgb;
            o.init = args.init.as_ref().map(|dir| {
                dir.join(format!(
                    "{}{}.{}",
                    defnet_model::weights::forecaster_name(*k),
                    args.suffix,
                    defnet_model::weights::WEIGHTS_EXT
                ))
            });
        } else {
            o.init = args.init.clone();
            o.pose_flow = !args.no_pose_flow;
            o.pose_translation_scale = args.pose_translation_scale;
        }
        o.preset = args.preset;
        o.pcab = !args.no_pcab;
        o.resume = args.resume;
        if args.paper_weights {
            o.weights = LossWeights::paper();
        }
        o
    };
    let multi = indicatif::MultiProgress::new();
    let bar = |name: &str| {
        let b = indicatif::ProgressBar::new(0);
        b.set_style(
            indicatif::ProgressStyle::with_template(&format!(
                "{name:>12} {{bar:30}} {{pos}}/{{len}} {{msg}} eta {{eta}}"
            ))
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        multi.add(b)
    };
    let plan = tr::TrainPlan {
        data: args.data.clone(),
        out: args.out.clone(),
        stages: args.stage,
        horizons: args.horizons.clone(),
        oracle: args.oracle.clone(),
        pose_source: args.pose_source,
        threads: args.threads,
        suffix: args.suffix.clone(),
    };
    tr::train_plan(&plan, &options, &bar)?;
    Ok(())
}

#[derive(Subcommand)]
enum BagCommand {
    /// Print a bag's summary, like `ros2 bag info`.
    Info {
        /// A `.mcap` file or a rosbag2 bag folder.
        bag: PathBuf,
    },
    /// Write a PNG contact sheet (image | depth | flow) of a few frames of a bag.
    ContactSheet {
        bag: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Number of frames (rows), evenly spaced over the bag.
        #[arg(long, default_value_t = 4)]
        frames: usize,
    },
}

#[derive(Subcommand)]
enum WeightsCommand {
    /// List the networks of a set: horizon, size, sky head and threshold, training steps.
    Show {
        /// A folder of NAME.safetensors + NAME.json (default: the built-in weights).
        dir: Option<PathBuf>,
    },
    /// Write sky thresholds into a folder's NAME.json files (the weights stay as they are).
    SetSkyThreshold {
        /// A folder of NAME.safetensors + NAME.json (the built-in set is compiled in: copy
        /// `models/` first).
        dir: PathBuf,
        /// `NAME=LOGIT` for one network, `LOGIT` for every network with a sky head.
        #[arg(required = true, value_name = "[NAME=]LOGIT")]
        thresholds: Vec<defnet_model::weights::SkyThreshold>,
    },
}

fn weights(command: WeightsCommand) -> Result<()> {
    use defnet_model::weights::{resolve_sky_thresholds, write_sky_threshold, WeightSet};
    let networks = |set: &WeightSet| -> Result<Vec<_>> {
        let mut files = vec![set.oracle()];
        files.extend(set.forecasters()?);
        files
            .into_iter()
            .map(|f| Ok((f.checkpoint()?, f.name)))
            .collect()
    };
    match command {
        WeightsCommand::Show { dir } => {
            let set = dir.map_or(WeightSet::Builtin, WeightSet::Folder);
            println!("{set}:");
            println!("| network | horizon | size | sky head | sky threshold | steps | minutes |");
            println!("|---|---|---|---|---|---|---|");
            for (c, name) in networks(&set)? {
                let sky = match (c.config.sky_head, c.config.sky_residual) {
                    (false, _) => "no",
                    (true, false) => "yes",
                    (true, true) => "residual",
                };
                let threshold = if c.config.sky_head {
                    c.config.sky_threshold.to_string()
                } else {
                    "-".to_string()
                };
                // The Oracle's config has horizon 0 (the current frame).
                println!(
                    "| {name} | {} | {}x{} | {sky} | {threshold} | {} | {:.1} |",
                    c.config.horizon,
                    c.config.width,
                    c.config.height,
                    c.step,
                    c.seconds / 60.0
                );
            }
        }
        WeightsCommand::SetSkyThreshold { dir, thresholds } => {
            let set = WeightSet::Folder(dir.clone());
            let nets = networks(&set)?;
            let with: Vec<(&str, bool)> = nets
                .iter()
                .map(|(c, n)| (n.as_str(), c.config.sky_head))
                .collect();
            // Every threshold is checked before any file is written.
            for (name, logit) in resolve_sky_thresholds(&with, &thresholds)? {
                write_sky_threshold(&dir, &name, logit)?;
                println!("{name}: sky threshold {logit}");
            }
        }
    }
    Ok(())
}

#[derive(Args)]
struct SynthArgs {
    /// Output: the bag folder (one sequence) or the dataset folder (several).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 256)]
    width: u32,
    #[arg(long, default_value_t = 128)]
    height: u32,
    /// Frames per second.
    #[arg(long, default_value_t = 10.0)]
    fps: f64,
    /// Frames per sequence.
    #[arg(long, default_value_t = 100)]
    frames: u32,
    /// Number of sequences; more than one writes a dataset with `manifest.json`.
    #[arg(long, default_value_t = 1)]
    sequences: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera height above the road, metres.
    #[arg(long, default_value_t = defnet_msgs::planning::DEFAULT_CAMERA_HEIGHT_M)]
    camera_height: f64,
    /// Drive without stops.
    #[arg(long)]
    no_stops: bool,
    /// A static world: the traffic stays where it starts (and no vehicle leads the ego in
    /// its lane), so only the ego moves.
    #[arg(long)]
    static_world: bool,
    /// Datasets: render only the scenes of this split (train, val or test), with the names
    /// and splits they have in the full dataset (e.g. its test scenes at another size).
    #[arg(long)]
    split: Option<String>,
}

fn synth(args: SynthArgs) -> Result<()> {
    let params = SynthParams {
        width: args.width,
        height: args.height,
        fps: args.fps,
        frames: args.frames,
        camera_height: args.camera_height,
        stops: !args.no_stops,
        traffic: !args.static_world,
    };
    params.validate()?;
    let bar = indicatif::ProgressBar::new(params.frames as u64 * args.sequences as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    if args.sequences <= 1 {
        let w = defnet_synth::write_sequence(
            &params,
            defnet_synth::dataset::sequence_seed(args.seed, 0),
            &args.out,
            || bar.inc(1),
        )?;
        bar.finish_and_clear();
        let total = started.elapsed().as_secs_f64();
        tracing::info!(
            bag = %args.out.display(),
            frames = w.info.frames,
            distance_m = format!("{:.1}", w.info.distance),
            render_fps = format!("{:.1}", w.info.frames as f64 / w.render_seconds),
            total_fps = format!("{:.1}", w.info.frames as f64 / total),
            threads = rayon::current_num_threads(),
            "sequence written"
        );
    } else {
        let m = defnet_synth::dataset::write_dataset_split(
            &params,
            args.seed,
            args.sequences,
            &args.out,
            args.split.as_deref(),
            || bar.inc(1),
        )?;
        bar.finish_and_clear();
        let count = |s: &str| m.sequences.iter().filter(|q| q.split == s).count();
        tracing::info!(
            dataset = %args.out.display(),
            train = count("train"),
            val = count("val"),
            test = count("test"),
            seconds = format!("{:.1}", started.elapsed().as_secs_f64()),
            "dataset written"
        );
    }
    Ok(())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                // RustDDS warns per large datagram and near saturation: noise in the node's log.
                "info,rustdds::network::udp_sender=error,rustdds::structure::sequence_number=error,ros2_client=warn"
                    .into()
            }),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Info => println!("{}", defnet_model::torch_info::TorchInfo::probe()),
        Command::Security {
            command:
                SecurityCommand::CreateKeystore {
                    dir,
                    enclaves,
                    days,
                },
        } => {
            let opts = defnet_node::ros::keystore::KeystoreOptions {
                enclaves,
                days,
                ..Default::default()
            };
            defnet_node::ros::keystore::create_keystore(&dir, &opts)
                .with_context(|| format!("creating the keystore {}", dir.display()))?;
            println!(
                "keystore {} with enclaves {:?}",
                dir.display(),
                opts.enclaves
            );
        }
        Command::Bag {
            command: BagCommand::Info { bag },
        } => {
            let info = BagInfo::read(&bag)
                .with_context(|| format!("cannot read bag {}", bag.display()))?;
            print!("{info}");
        }
        Command::Bag {
            command: BagCommand::ContactSheet { bag, out, frames },
        } => {
            defnet_model::viz::contact_sheet(&bag, &out, frames)?;
            tracing::info!(png = %out.display(), "contact sheet written");
        }
        Command::Synth(args) => synth(args)?,
        Command::Train(args) => train(*args)?,
        Command::Eval(args) => eval(args)?,
        Command::Weights { command } => weights(command)?,
        Command::Node(args) => node(args)?,
        Command::Probe(args) => probe(args)?,
        Command::Flow(args) => flow(args)?,
        Command::Play(args) => play(args)?,
        Command::Replay(args) => {
            if !replay(args)? {
                std::process::exit(1);
            }
        }
        Command::PlotLoss { log, out } => defnet_model::viz::plot_loss_log(&log, &out)?,
        Command::Bench {
            command:
                BenchCommand::Node {
                    bag,
                    params,
                    rates,
                    frames,
                    k,
                    peak,
                    iterations,
                    json,
                },
        } => {
            let peak = match peak.as_deref() {
                None => None,
                Some([lo, hi]) if *lo > 0.0 && hi >= lo => Some((*lo, *hi)),
                Some(other) => anyhow::bail!("--peak LO,HI needs 0 < LO <= HI, got {other:?}"),
            };
            let report = defnet_node::bench::node::bench_node(
                &defnet_node::bench::node::NodeBenchOptions {
                    bag,
                    params,
                    rates,
                    frames,
                    k,
                    peak,
                    iterations,
                },
            )?;
            println!("{}", defnet_node::bench::node::markdown(&report));
            if let Some(j) = json {
                std::fs::write(&j, serde_json::to_string_pretty(&report)?)?;
            }
        }
        Command::Bench {
            command:
                BenchCommand::Flow {
                    sizes,
                    presets,
                    working_widths,
                    scenes,
                    split,
                    pairs,
                    seed,
                    dump,
                    json,
                },
        } => {
            let sizes = parse_sizes(&sizes, "WxH")?
                .into_iter()
                .map(|(w, h)| Ok((u32::try_from(w)?, u32::try_from(h)?)))
                .collect::<Result<Vec<(u32, u32)>>>()?;
            let configs = presets
                .iter()
                .flat_map(|&preset| {
                    working_widths
                        .iter()
                        .map(move |&working_width| defnet_flow::DisOptions {
                            preset,
                            working_width,
                        })
                })
                .collect();
            let rows = defnet_node::bench::flow::bench_flow(
                &defnet_node::bench::flow::FlowBenchOptions {
                    sizes,
                    configs,
                    scenes,
                    pairs,
                    seed,
                    split,
                    dump,
                },
            )?;
            println!("{}", defnet_node::bench::flow::markdown(&rows));
            if let Some(j) = json {
                std::fs::write(&j, serde_json::to_string_pretty(&rows)?)?;
            }
        }
        Command::Bench {
            command:
                BenchCommand::Model {
                    presets,
                    sizes,
                    horizons,
                    iters,
                    threads,
                    precision,
                    weights,
                    mirror_tta,
                },
        } => {
            let rows = if weights.is_empty() {
                defnet_node::bench::model::bench_models(
                    &presets,
                    &parse_sizes(&sizes, "HxW")?,
                    &horizons,
                    iters,
                    threads,
                    precision,
                )?
            } else {
                let sets: Vec<(String, defnet_model::weights::WeightSet)> = weights
                    .iter()
                    .map(|w| {
                        let set = defnet_node::pipeline::params::weight_set_named(w.as_ref());
                        (w.clone(), set)
                    })
                    .collect();
                defnet_node::bench::model::bench_weight_sets(
                    &sets, &horizons, iters, threads, precision, mirror_tta,
                )?
            };
            print!("{}", defnet_node::bench::model::markdown(&rows));
        }
    }
    Ok(())
}
