//! Command-line definitions; each subcommand's module parses its options and calls into the
//! library or the service.

pub mod bench_ingest;
pub mod serve;
pub mod token;
pub mod worker;

use clap::{Parser, Subcommand};
use terrasense::store::DatabaseUrl;

mod backup;
mod bench;
mod evaluate;
mod experiment;
mod experiment_clustering;
mod experiment_costs_from_sound;
mod experiment_ladder;
mod experiment_seed_spread;
mod experiment_segmentation;
mod import_bag;
mod simulate;
mod upload;

#[derive(Debug, Parser)]
#[command(
    name = "terrasense",
    version,
    about = "Self-supervised terrain classification from wheel sounds"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Prints which torch device `--device auto` picks on this machine.
    Device(DeviceArgs),
    /// Scores the service's outputs against a simulator ground-truth folder.
    Evaluate(Box<evaluate::EvaluateArgs>),
    /// Reproduces the paper's experiments on simulated drives (writes docs/results/).
    Experiment(experiment::ExperimentArgs),
    /// Writes a simulated drive: a recording bundle and its ground truth.
    Simulate(simulate::SimulateArgs),
    /// Converts a ROS 2 bag (MCAP) into a recording bundle tar, as an upload of the bag would.
    ImportBag(import_bag::ImportBagArgs),
    /// Timing entry points for the benchmark scripts.
    #[command(hide = true)]
    Bench(bench::BenchArgs),
    /// Uploads a bundle or bag resumably (tus), resuming by itself; prints the recording id.
    Upload(upload::UploadArgs),
    /// Runs the HTTP service (with in-process job workers).
    Serve(serve::ServeArgs),
    /// Manages API bearer tokens.
    Token(token::TokenArgs),
    /// Benchmarks recording ingestion (throughput, peak RSS) against a child server.
    #[command(hide = true)]
    BenchIngest(bench_ingest::BenchIngestArgs),
    /// Runs job workers in a separate process on the same data directory.
    Worker(worker::WorkerArgs),
    /// Writes a consistent backup of a data directory, also while the service runs.
    Backup(backup::BackupArgs),
    /// Restores a backup into a new data directory.
    Restore(backup::RestoreArgs),
    /// Removes blobs and folders that no row references (also done at `serve` start).
    Gc(backup::GcArgs),
}

#[derive(Debug, clap::Args)]
pub struct DatabaseArg {
    /// The metadata database: `postgres://USER:PASSWORD@HOST/DB` (several hosts share it) or
    /// a SQLite file [default: `terrasense.db` in the data directory].
    #[arg(long, env = "TERRASENSE_DATABASE", value_parser = DatabaseUrl::parse)]
    pub database: Option<DatabaseUrl>,
}

#[derive(Debug, clap::Args)]
pub struct DeviceArgs {
    /// `auto` (CUDA when available), `cpu` or `cuda`.
    #[arg(long, default_value = "auto", env = "TERRASENSE_DEVICE")]
    pub device: terrasense::device::DeviceChoice,
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Device(args) => {
            let device = args.device.resolve()?;
            println!(
                "{device:?} (cuda available: {}; inference in {})",
                tch::Cuda::is_available(),
                terrasense::device::Precision::for_inference(device).name()
            );
            Ok(())
        }
        Command::Evaluate(args) => evaluate::run(*args),
        Command::Simulate(args) => simulate::run(args),
        Command::ImportBag(args) => import_bag::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Upload(args) => upload::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Token(args) => token::run(args),
        Command::BenchIngest(args) => bench_ingest::run(args),
        Command::Worker(args) => worker::run(args),
        Command::Backup(args) => backup::run_backup(args),
        Command::Restore(args) => backup::run_restore(args),
        Command::Gc(args) => backup::run_gc(args),
        Command::Experiment(args) => experiment::run(args),
    }
}
