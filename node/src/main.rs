//! `defnet`: the command line. Thin: every subcommand calls into the library.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use defnet::bag::BagInfo;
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
    /// Inspect and make rosbag2 MCAP bags.
    Bag {
        #[command(subcommand)]
        command: BagCommand,
    },
}

#[derive(Subcommand)]
enum BagCommand {
    /// Print a bag's summary, like `ros2 bag info`.
    Info {
        /// A `.mcap` file or a rosbag2 bag folder.
        bag: PathBuf,
    },
    /// Write the small analytic sample drive (the bundled `bags/sample`).
    Sample {
        /// Output bag folder (or `.mcap` file).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 30)]
        frames: u32,
        #[arg(long, default_value_t = 256)]
        width: u32,
        #[arg(long, default_value_t = 128)]
        height: u32,
    },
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
            command:
                BagCommand::Sample {
                    out,
                    frames,
                    width,
                    height,
                },
        } => {
            let drive = defnet::sample::SampleDrive {
                frames,
                width,
                height,
                ..Default::default()
            };
            let summary = drive.write(&out)?;
            tracing::info!(messages = summary.message_count, file = %summary.file.display(), "sample bag written");
        }
    }
    Ok(())
}
