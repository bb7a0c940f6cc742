//! Collecting what no row references: blobs of no recording file, version, map and artifact
//! folders of no row, and the temp folders of writes that never finished (a process killed
//! mid-upload or mid-job leaves them).
//!
//! Everything is written before its row is inserted (a blob before its recording, a folder
//! renamed into place before its version), so a file without a row may be one whose row is
//! about to come. Only what is older than a grace period is collected; another process on
//! the same data directory finishes its writes well within it.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use serde::Serialize;

use super::backup::referenced_paths;
use super::blobs::io_err as io;
use super::db::{Db, StoreError};
use super::DataDir;

/// The default grace period: what is younger is kept.
pub const DEFAULT_MIN_AGE: Duration = Duration::from_secs(3600);

/// What a collection removed (or, in a dry run, would remove).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct GcReport {
    pub blobs: usize,
    pub folders: usize,
    pub temp: usize,
    pub bytes: u64,
    /// Unreferenced entries kept because they are younger than the grace period.
    pub young: usize,
    /// Paths (relative to the data directory) removed, sorted.
    pub removed: Vec<PathBuf>,
}

/// Version roots whose direct subfolders are versions, and the artifacts root whose folders
/// sit three levels down (`<stage>/<recording>/<params key>`).
const VERSION_ROOTS: [&str; 3] = ["models", "clusterings", "maps"];
const ARTIFACTS: &str = "artifacts";
const ARTIFACT_DEPTH: usize = 3;

/// The entries of a folder (none if it does not exist).
fn entries(dir: &Path) -> Result<Vec<std::fs::DirEntry>, StoreError> {
    match std::fs::read_dir(dir) {
        Ok(read) => read.collect::<Result<_, _>>().map_err(io(dir)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(io(dir)(e)),
    }
}

/// Bytes under a path (a file or a folder).
fn size_of(path: &Path) -> u64 {
    if path.is_dir() {
        entries(path)
            .unwrap_or_default()
            .iter()
            .map(|e| size_of(&e.path()))
            .sum()
    } else {
        std::fs::metadata(path).map_or(0, |m| m.len())
    }
}

/// One collection pass over a data directory.
struct Collector<'a> {
    root: &'a Path,
    cutoff: SystemTime,
    dry_run: bool,
    report: GcReport,
}

enum Kind {
    Blob,
    Folder,
    Temp,
}

impl Collector<'_> {
    /// Removes `path` if it is older than the grace period; counts it either way.
    fn collect(&mut self, path: &Path, kind: Kind) -> Result<(), StoreError> {
        let modified = std::fs::metadata(path)
            .and_then(|m| m.modified())
            .map_err(io(path))?;
        if modified > self.cutoff {
            self.report.young += 1;
            return Ok(());
        }
        self.report.bytes += size_of(path);
        if !self.dry_run {
            let removed = if path.is_dir() {
                std::fs::remove_dir_all(path)
            } else {
                std::fs::remove_file(path)
            };
            match removed {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(path)(e)),
                _ => {}
            }
        }
        match kind {
            Kind::Blob => self.report.blobs += 1,
            Kind::Folder => self.report.folders += 1,
            Kind::Temp => self.report.temp += 1,
        }
        let relative = path.strip_prefix(self.root).unwrap_or(path);
        self.report.removed.push(relative.to_path_buf());
        Ok(())
    }

    /// Blobs live at `blobs/<2 hex>/<62 hex>`; `blobs/tmp` belongs to the blob store, which
    /// sweeps it itself.
    fn blobs(&mut self, referenced: &[PathBuf]) -> Result<(), StoreError> {
        let dir = self.root.join("blobs");
        for shard in entries(&dir)? {
            let name = shard.file_name();
            let is_shard = name.len() == 2
                && name
                    .to_string_lossy()
                    .bytes()
                    .all(|b| b.is_ascii_hexdigit());
            if !is_shard || !shard.path().is_dir() {
                continue;
            }
            for blob in entries(&shard.path())? {
                let relative = Path::new("blobs").join(&name).join(blob.file_name());
                if referenced.binary_search(&relative).is_err() {
                    self.collect(&blob.path(), Kind::Blob)?;
                }
            }
        }
        Ok(())
    }

    /// Folders `depth` levels under `top` that no row names; `tmp` and `.tmp-*` entries of
    /// `top` are unfinished writes.
    fn folders(
        &mut self,
        top: &str,
        depth: usize,
        referenced: &[PathBuf],
    ) -> Result<(), StoreError> {
        let dir = self.root.join(top);
        for entry in entries(&dir)? {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name == "tmp" {
                for unfinished in entries(&entry.path())? {
                    self.collect(&unfinished.path(), Kind::Temp)?;
                }
            } else if name.starts_with(".tmp-") {
                self.collect(&entry.path(), Kind::Temp)?;
            } else if entry.path().is_dir() {
                self.level(&Path::new(top).join(&name), depth - 1, referenced)?;
            }
        }
        Ok(())
    }

    fn level(
        &mut self,
        relative: &Path,
        depth: usize,
        referenced: &[PathBuf],
    ) -> Result<(), StoreError> {
        if depth == 0 {
            if referenced.binary_search(&relative.to_path_buf()).is_err() {
                self.collect(&self.root.join(relative), Kind::Folder)?;
            }
            return Ok(());
        }
        // A folder above the versions: its unreferenced children go, not the folder.
        for entry in entries(&self.root.join(relative))? {
            if entry.path().is_dir() {
                self.level(&relative.join(entry.file_name()), depth - 1, referenced)?;
            }
        }
        Ok(())
    }
}

/// Removes (with `dry_run`, only lists) what no row of `db` references and is older than
/// `min_age`, under `data`.
pub async fn collect_garbage(
    data: &DataDir,
    db: &Db,
    min_age: Duration,
    dry_run: bool,
) -> Result<GcReport, StoreError> {
    // Taken before the listing: anything written after it is young by definition.
    let cutoff = SystemTime::now()
        .checked_sub(min_age)
        .unwrap_or(SystemTime::UNIX_EPOCH);
    let (mut blobs, mut folders) = referenced_paths(&db.reader).await?;
    blobs.sort();
    folders.sort();
    let root = data.root().to_path_buf();
    tokio::task::spawn_blocking(move || {
        let mut collector = Collector {
            root: &root,
            cutoff,
            dry_run,
            report: GcReport::default(),
        };
        collector.blobs(&blobs)?;
        for top in VERSION_ROOTS {
            collector.folders(top, 1, &folders)?;
        }
        collector.folders(ARTIFACTS, ARTIFACT_DEPTH, &folders)?;
        collector.report.removed.sort();
        Ok(collector.report)
    })
    .await
    .map_err(|e| StoreError::Corrupt(format!("garbage collection panicked: {e}")))?
}
