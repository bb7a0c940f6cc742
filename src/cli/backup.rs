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

/// Opens a data directory that must already hold a database.
async fn open_existing(dir: &std::path::Path) -> anyhow::Result<(DataDir, terrasense::store::Db)> {
    let data = DataDir::new(dir);
    anyhow::ensure!(
        data.db_path().is_file(),
        "{} holds no terrasense.db: not a data directory",
        dir.display()
    );
    let (db, _blobs) = data.open().await?;
    Ok((data, db))
}

pub fn run_backup(args: BackupArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let (data, db) = open_existing(&args.data_dir).await?;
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

#[derive(Debug, clap::Args)]
pub struct GcArgs {
    #[arg(long, default_value = "./data", env = "TERRASENSE_DATA_DIR")]
    pub data_dir: PathBuf,
    /// Keep what is younger than this many seconds (writes of other processes in flight).
    #[arg(long, default_value_t = terrasense::store::gc::DEFAULT_MIN_AGE.as_secs())]
    pub min_age_s: u64,
    /// List what would go, remove nothing.
    #[arg(long)]
    pub dry_run: bool,
}

pub fn run_gc(args: GcArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let (data, db) = open_existing(&args.data_dir).await?;
        let min_age = std::time::Duration::from_secs(args.min_age_s);
        let report = terrasense::store::gc::collect_garbage(&data, &db, min_age, args.dry_run)
            .await
            .with_context(|| format!("collecting garbage in {}", args.data_dir.display()))?;
        for path in &report.removed {
            println!(
                "{}{}",
                if args.dry_run {
                    "would remove "
                } else {
                    "removed "
                },
                path.display()
            );
        }
        println!(
            "{} {} blobs, {} folders, {} unfinished writes ({:.1} MB); kept {} younger than {} s",
            if args.dry_run {
                "would remove"
            } else {
                "removed"
            },
            report.blobs,
            report.folders,
            report.temp,
            report.bytes as f64 / 1e6,
            report.young,
            args.min_age_s
        );
        Ok(())
    })
}
