//! Consistent backups of a data directory while the service runs, and restoring them.
//!
//! A backup is a data directory of its own: `VACUUM INTO` writes a transactionally consistent
//! snapshot of the database, and then every file the snapshot references is brought along:
//! the blobs of the recordings' files and the folders of model versions, clusterings, maps
//! and stage artifacts. Those are written once (into a temp folder, renamed into place) and
//! never changed, so files taken after the snapshot are the snapshot's files. One that is
//! deleted meanwhile (a recording removed during the backup) fails the backup, naming it;
//! running it again gives a snapshot without it. Files are hard-linked where the backup is on
//! the same file system (for a file never written again a link is a copy) and copied
//! elsewhere. `backup.json` says what was taken.
//!
//! Restoring copies a backup into an empty data directory, opens its database (applying any
//! newer migrations), checks it (`PRAGMA integrity_check`) and checks that every referenced
//! file arrived.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sqlx::any::AnyPoolOptions;
use sqlx::AnyPool;

use super::blobs::io_err as io;
use super::db::{utc_timestamp, Backend, Db, StoreError};
use super::DataDir;

/// The file a backup describes itself in.
pub const MANIFEST: &str = "backup.json";
pub const FORMAT: &str = "terrasense-backup/1";

/// What a backup holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackupManifest {
    pub format: String,
    pub created_at: String,
    /// Blobs (recording files) taken.
    pub blobs: usize,
    /// Version, map and artifact folders taken.
    pub folders: usize,
    /// Files in all (database included) and their bytes.
    pub files: usize,
    pub bytes: u64,
}

/// Refuses a destination that holds anything (a backup never overwrites).
fn require_empty(dir: &Path) -> Result<(), StoreError> {
    match std::fs::read_dir(dir) {
        Ok(mut entries) => match entries.next() {
            None => Ok(()),
            Some(_) => Err(StoreError::Corrupt(format!(
                "{} is not empty: a backup or restore goes into a new or empty folder",
                dir.display()
            ))),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io(dir)(e)),
    }
}

/// A read-only pool on a database file (the snapshot or the restored copy).
async fn open_read_only(path: &Path) -> Result<AnyPool, StoreError> {
    sqlx::any::install_default_drivers();
    Ok(AnyPoolOptions::new()
        .max_connections(1)
        .connect(&format!("sqlite://{}?mode=ro", path.display()))
        .await?)
}

/// Every path, relative to the data directory, that a database's rows reference: the blobs
/// (recordings' archives and files) and the folders (versions, maps, stage artifacts).
pub(super) async fn referenced_paths(
    pool: &AnyPool,
) -> Result<(Vec<PathBuf>, Vec<PathBuf>), StoreError> {
    let hashes: Vec<(String,)> = sqlx::query_as(
        "SELECT blob_sha256 FROM recording_files UNION SELECT archive_sha256 FROM recordings \
         ORDER BY 1",
    )
    .fetch_all(pool)
    .await?;
    let mut blobs = Vec::with_capacity(hashes.len());
    for (hash,) in hashes {
        if hash.len() < 3 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(StoreError::Corrupt(format!(
                "recording_files holds a blob hash that is not hex: {hash:?}"
            )));
        }
        blobs.push(Path::new("blobs").join(&hash[..2]).join(&hash[2..]));
    }
    let folders: Vec<(String,)> = sqlx::query_as(
        "SELECT path FROM models UNION SELECT path FROM clusterings \
         UNION SELECT path FROM maps UNION SELECT path FROM artifacts ORDER BY 1",
    )
    .fetch_all(pool)
    .await?;
    let mut out = Vec::with_capacity(folders.len());
    for (path,) in folders {
        let path = PathBuf::from(path);
        let inside = path
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_)));
        if !inside {
            return Err(StoreError::Corrupt(format!(
                "a stored folder path leaves the data directory: {}",
                path.display()
            )));
        }
        out.push(path);
    }
    Ok((blobs, out))
}

/// Files and bytes brought over.
#[derive(Debug, Default, Clone, Copy)]
struct Tally {
    files: usize,
    bytes: u64,
}

/// Hard-links `from` to `to`, or copies it where linking fails (another file system).
fn link_or_copy(from: &Path, to: &Path, tally: &mut Tally) -> Result<(), StoreError> {
    if let Some(parent) = to.parent() {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    let bytes = match std::fs::hard_link(from, to) {
        Ok(()) => std::fs::metadata(to).map_err(io(to))?.len(),
        Err(_) => std::fs::copy(from, to).map_err(io(from))?,
    };
    tally.files += 1;
    tally.bytes += bytes;
    Ok(())
}

/// Brings the folder `from` (recursively) over to `to`.
fn link_or_copy_tree(from: &Path, to: &Path, tally: &mut Tally) -> Result<(), StoreError> {
    std::fs::create_dir_all(to).map_err(io(to))?;
    for entry in std::fs::read_dir(from).map_err(io(from))? {
        let entry = entry.map_err(io(from))?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if entry.file_type().map_err(io(&src))?.is_dir() {
            link_or_copy_tree(&src, &dst, tally)?;
        } else {
            link_or_copy(&src, &dst, tally)?;
        }
    }
    Ok(())
}

/// Brings every referenced blob and folder of `from` over to `to`.
fn take_referenced(
    from: &Path,
    to: &Path,
    blobs: &[PathBuf],
    folders: &[PathBuf],
    tally: &mut Tally,
) -> Result<(), StoreError> {
    for blob in blobs {
        link_or_copy(&from.join(blob), &to.join(blob), tally)?;
    }
    for folder in folders {
        let src = from.join(folder);
        if !src.is_dir() {
            return Err(StoreError::Corrupt(format!(
                "{} is referenced by the database but missing",
                src.display()
            )));
        }
        link_or_copy_tree(&src, &to.join(folder), tally)?;
    }
    Ok(())
}

/// Writes a consistent backup of the live `data` directory (whose open database is `db`)
/// into `dest`, which must be new or empty.
pub async fn backup(data: &DataDir, db: &Db, dest: &Path) -> Result<BackupManifest, StoreError> {
    if db.backend() != Backend::Sqlite {
        return Err(StoreError::Unsupported("backup", db.backend()));
    }
    require_empty(dest)?;
    std::fs::create_dir_all(dest).map_err(io(dest))?;
    let snapshot = DataDir::new(dest).db_path();
    let target = snapshot
        .to_str()
        .ok_or_else(|| StoreError::Corrupt(format!("{} is not UTF-8", snapshot.display())))?;
    let created_at = utc_timestamp(time::Duration::ZERO);
    sqlx::query("VACUUM INTO $1")
        .bind(target)
        .execute(&db.reader)
        .await?;
    let pool = open_read_only(&snapshot).await?;
    let (blobs, folders) = referenced_paths(&pool).await?;
    pool.close().await;
    let mut tally = Tally {
        files: 1,
        bytes: std::fs::metadata(&snapshot).map_err(io(&snapshot))?.len(),
    };
    take_referenced(data.root(), dest, &blobs, &folders, &mut tally)?;
    let manifest = BackupManifest {
        format: FORMAT.to_string(),
        created_at,
        blobs: blobs.len(),
        folders: folders.len(),
        files: tally.files,
        bytes: tally.bytes,
    };
    let path = dest.join(MANIFEST);
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| StoreError::Corrupt(format!("backup manifest: {e}")))?;
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(manifest)
}

/// Restores the backup in `from` into `data`, which must be new or empty; the restored
/// database is migrated and checked, and so is every file it references.
pub async fn restore(from: &Path, data: &DataDir) -> Result<BackupManifest, StoreError> {
    let manifest_path = from.join(MANIFEST);
    let text = std::fs::read_to_string(&manifest_path).map_err(io(&manifest_path))?;
    let manifest: BackupManifest = serde_json::from_str(&text)
        .map_err(|e| StoreError::Corrupt(format!("{}: {e}", manifest_path.display())))?;
    if manifest.format != FORMAT {
        return Err(StoreError::Corrupt(format!(
            "{}: format {:?}, this build reads {FORMAT:?}",
            manifest_path.display(),
            manifest.format
        )));
    }
    require_empty(data.root())?;
    std::fs::create_dir_all(data.root()).map_err(io(data.root()))?;
    let snapshot = DataDir::new(from).db_path();
    let mut tally = Tally::default();
    let pool = open_read_only(&snapshot).await?;
    let (blobs, folders) = referenced_paths(&pool).await?;
    pool.close().await;
    // Files first, the database last: a restore cut short leaves no database that points at
    // files that are not there.
    take_referenced(from, data.root(), &blobs, &folders, &mut tally)?;
    std::fs::copy(&snapshot, data.db_path()).map_err(io(&snapshot))?;
    let db = Db::open(&data.db_path()).await?;
    let (check,): (String,) = sqlx::query_as("PRAGMA integrity_check")
        .fetch_one(&db.reader)
        .await?;
    if check != "ok" {
        return Err(StoreError::Corrupt(format!(
            "{}: integrity check: {check}",
            data.db_path().display()
        )));
    }
    db.writer.close().await;
    db.reader.close().await;
    let pool = open_read_only(&data.db_path()).await?;
    let (blobs, folders) = referenced_paths(&pool).await?;
    pool.close().await;
    if let Some(missing) = blobs
        .iter()
        .chain(&folders)
        .find(|p| !data.root().join(p).exists())
    {
        return Err(StoreError::Corrupt(format!(
            "{} is referenced by the restored database but missing",
            data.root().join(missing).display()
        )));
    }
    Ok(manifest)
}
