//! `defnet`: the command line. Thin: every subcommand calls into the library.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use defnet::bag::BagInfo;
use defnet::synth::{self, SynthParams};
use std::path::PathBuf;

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
    #[arg(long, default_value_t = 1.65)]
    camera_height: f64,
    /// Drive without stops.
    #[arg(long)]
    no_stops: bool,
}

fn synth(args: SynthArgs) -> Result<()> {
    let params = SynthParams {
        width: args.width,
        height: args.height,
        fps: args.fps,
        frames: args.frames,
        camera_height: args.camera_height,
        stops: !args.no_stops,
    };
    anyhow::ensure!(
        params.width >= 16 && params.height >= 16,
        "image must be at least 16x16"
    );
    anyhow::ensure!(
        params.fps > 0.0 && params.frames > 0,
        "--fps and --frames must be positive"
    );
    let bar = indicatif::ProgressBar::new(params.frames as u64 * args.sequences as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    if args.sequences <= 1 {
        let w = synth::write_sequence(
            &params,
            synth::dataset::sequence_seed(args.seed, 0),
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
        let m = synth::write_dataset(&params, args.seed, args.sequences, &args.out, || bar.inc(1))?;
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
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Info => println!("{}", defnet::torch_info::TorchInfo::probe()),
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
            defnet::viz::contact_sheet(&bag, &out, frames)?;
            tracing::info!(png = %out.display(), "contact sheet written");
        }
        Command::Synth(args) => synth(args)?,
    }
    Ok(())
}
