//! `terrasense backup --to DIR`: a consistent snapshot of a data directory, taken while the
//! service runs; `terrasense restore --from DIR`: the snapshot into a new data directory
//! (`terrasense::store::backup`).

use std::path::PathBuf;

use anyhow::Context;
use terrasense::store::backup::{backup, restore, BackupManifest};
use terrasense::store::DataDir;

#[derive(Debug, clap::Args)]
pub struct BackupArgs {
    /// Data directory to back up (the service may be running on it).
    #[arg(long, default_value = "./data", env = "TERRASENSE_DATA_DIR")]
    pub data_dir: PathBuf,
    /// A new or empty folder for the backup.
    #[arg(long)]
    pub to: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct RestoreArgs {
    /// A folder written by `terrasense backup`.
    #[arg(long)]
    pub from: PathBuf,
    /// A new or empty data directory to restore into.
    #[arg(long, default_value = "./data", env = "TERRASENSE_DATA_DIR")]
    pub data_dir: PathBuf,
}

fn report(verb: &str, dir: &std::path::Path, m: &BackupManifest) {
    println!(
        "{verb} {}: snapshot of {}, {} blobs, {} folders, {} files, {:.1} MB",
        dir.display(),
        m.created_at,
        m.blobs,
        m.folders,
        m.files,
        m.bytes as f64 / 1e6
    );
}

pub fn run_backup(args: BackupArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let data = DataDir::new(&args.data_dir);
        anyhow::ensure!(
            data.db_path().is_file(),
            "{} holds no terrasense.db: not a data directory",
            args.data_dir.display()
        );
        let (db, _blobs) = data.open().await?;
        let manifest = backup(&data, &db, &args.to).await.with_context(|| {
            format!(
                "backing up {} to {}",
                args.data_dir.display(),
                args.to.display()
            )
        })?;
        report("backed up to", &args.to, &manifest);
        Ok(())
    })
}

pub fn run_restore(args: RestoreArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let data = DataDir::new(&args.data_dir);
        let manifest = restore(&args.from, &data).await.with_context(|| {
            format!(
                "restoring {} into {}",
                args.from.display(),
                args.data_dir.display()
            )
        })?;
        report("restored into", &args.data_dir, &manifest);
        Ok(())
    })
}
