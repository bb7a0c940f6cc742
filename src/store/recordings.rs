//! Recordings in the store: one row per ingested bundle, and each bundle file as its own blob
//! (`recording_files`), so later stages read the audio, frames and poses directly.
//!
//! Storing is all or nothing: blobs are placed first, then the rows are written in one
//! `BEGIN IMMEDIATE` transaction; if anything fails, the blobs this ingest created are removed
//! again. Blobs that existed before (shared with another recording) are never removed. Both
//! storing and deleting run under the blob lock, so a blob cannot be removed while another
//! ingest is about to reference it.

use std::io::Read;
use std::path::Path;

use sha2::{Digest, Sha256};
use tokio::sync::Mutex;

use super::blobs::{io_err, BlobHash, BlobStore};
use super::db::{Db, StoreError};
use super::{page_fetch_limit, SeqPage, Sequenced};
use crate::recording::archive::ExtractedFile;

/// A stored recording's metadata.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct RecordingRow {
    pub seq: i64,
    pub id: String,
    pub archive_sha256: String,
    pub archive_size: i64,
    pub archive_format: String,
    pub robot_id: String,
    pub name: Option<String>,
    pub manifest_json: String,
    pub bev_json: String,
    pub bev_source: String,
    pub clips: i64,
    pub frames: i64,
    pub skipped_clips: i64,
    pub skipped_frames: i64,
    pub summary_json: String,
    pub created_at: String,
}

impl Sequenced for RecordingRow {
    fn seq(&self) -> i64 {
        self.seq
    }
}

/// One file of a stored recording.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct RecordingFile {
    pub path: String,
    pub blob_sha256: String,
    pub size: i64,
}

/// The metadata of a recording about to be stored (everything but the id and the time).
#[derive(Debug, Clone)]
pub struct NewRecording {
    pub archive_sha256: String,
    pub archive_size: u64,
    pub archive_format: String,
    pub robot_id: String,
    pub name: Option<String>,
    pub manifest_json: String,
    pub bev_json: String,
    pub bev_source: String,
    pub clips: usize,
    pub frames: usize,
    pub skipped_clips: usize,
    pub skipped_frames: usize,
    pub summary_json: String,
}

/// The result of storing: a new recording, or the one stored earlier from the same archive.
#[derive(Debug, Clone)]
pub enum StoreOutcome {
    Created(RecordingRow),
    Existing(RecordingRow),
}

/// `SELECT <every column> FROM recordings <rest>`, as one literal (sqlx wants static SQL).
macro_rules! select_recording {
    ($rest:literal) => {
        concat!(
            "SELECT seq, id, archive_sha256, archive_size, archive_format, robot_id, name, \
             manifest_json, bev_json, bev_source, clips, frames, skipped_clips, skipped_frames, \
             summary_json, created_at FROM recordings ",
            $rest
        )
    };
}

pub async fn get(db: &Db, id: &str) -> Result<Option<RecordingRow>, StoreError> {
    Ok(
        sqlx::query_as::<_, RecordingRow>(select_recording!("WHERE id = $1"))
            .bind(id)
            .fetch_optional(&db.reader)
            .await?,
    )
}

pub async fn find_by_archive(db: &Db, sha256: &str) -> Result<Option<RecordingRow>, StoreError> {
    Ok(
        sqlx::query_as::<_, RecordingRow>(select_recording!("WHERE archive_sha256 = $1"))
            .bind(sha256)
            .fetch_optional(&db.reader)
            .await?,
    )
}

/// A page of recordings in ingest order after `after_seq`.
pub async fn list(
    db: &Db,
    after_seq: i64,
    limit: u32,
) -> Result<SeqPage<RecordingRow>, StoreError> {
    let rows = sqlx::query_as::<_, RecordingRow>(select_recording!(
        "WHERE seq > $1 ORDER BY seq LIMIT $2"
    ))
    .bind(after_seq)
    .bind(page_fetch_limit(limit))
    .fetch_all(&db.reader)
    .await?;
    Ok(SeqPage::from_overfetch(rows, limit))
}

/// The files of a recording, by path.
pub async fn files(db: &Db, id: &str) -> Result<Vec<RecordingFile>, StoreError> {
    Ok(sqlx::query_as::<_, RecordingFile>(
        "SELECT path, blob_sha256, size FROM recording_files WHERE recording_id = $1 ORDER BY path",
    )
    .bind(id)
    .fetch_all(&db.reader)
    .await?)
}

/// A file's SHA-256, read in 256 KiB pieces.
pub fn sha256_of_file(path: &Path) -> Result<BlobHash, StoreError> {
    let mut file = std::fs::File::open(path).map_err(io_err(path))?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 256 * 1024];
    loop {
        let n = file.read(&mut buffer).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
    }
    Ok(hex::encode(hasher.finalize()))
}

/// Hashes an unpacked file and makes its content durable, before it is placed.
fn hash_and_sync(path: &Path) -> Result<BlobHash, StoreError> {
    let hash = sha256_of_file(path)?;
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io_err(path))?;
    Ok(hash)
}

/// Threads for hashing and syncing bundle files: fsync waits on the disk, not the CPU, so
/// more threads than cores overlap the waits (measured: about 3 ms per fsync here).
fn blob_io_pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(8)
            .thread_name(|i| format!("blob-io-{i}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// A bundle file as stored: path in the bundle, blob, size in bytes.
type StoredFile = (String, BlobHash, u64);

fn place_blobs(
    blobs: &BlobStore,
    archive: tempfile::NamedTempFile,
    archive_sha256: &str,
    root: &Path,
    files: &[ExtractedFile],
) -> (Result<Vec<StoredFile>, StoreError>, Vec<BlobHash>) {
    use rayon::prelude::*;
    let mut created = Vec::new();
    let result = (|| {
        if !blobs.claim(archive_sha256) {
            archive
                .as_file()
                .sync_all()
                .map_err(io_err(archive.path()))?;
            blobs.persist(archive, archive_sha256)?;
            created.push(archive_sha256.to_string());
        }
        let hash_all = || {
            files
                .par_iter()
                .map(|f| hash_and_sync(&root.join(&f.path)))
                .collect::<Result<Vec<_>, _>>()
        };
        let hashes = match blob_io_pool() {
            Some(pool) => pool.install(hash_all),
            None => hash_all(),
        }?;
        // Placing is sequential, so that a content twice in one bundle is created once.
        let mut stored = Vec::with_capacity(files.len());
        for (file, hash) in files.iter().zip(hashes) {
            if !blobs.claim(&hash) {
                let dest = blobs.path_of(&hash);
                if let Some(dir) = dest.parent() {
                    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
                }
                let source = root.join(&file.path);
                std::fs::rename(&source, &dest).map_err(io_err(&dest))?;
                created.push(hash.clone());
            }
            stored.push((file.path.clone(), hash, file.size));
        }
        Ok(stored)
    })();
    (result, created)
}

fn remove_blobs(blobs: &BlobStore, hashes: &[BlobHash]) {
    for hash in hashes {
        if let Err(e) = blobs.remove(hash) {
            tracing::error!(%hash, error = %e, "cannot remove a blob of a failed ingest");
        }
    }
}

fn is_unique_violation(e: &StoreError) -> bool {
    matches!(e, StoreError::Sqlx(sqlx::Error::Database(db)) if db.is_unique_violation())
}

async fn insert_rows(
    db: &Db,
    id: &str,
    new: &NewRecording,
    files: &[StoredFile],
) -> Result<(), StoreError> {
    let mut tx = db.begin_write().await?;
    sqlx::query(
        "INSERT INTO recordings (id, archive_sha256, archive_size, archive_format, robot_id, \
         name, manifest_json, bev_json, bev_source, clips, frames, skipped_clips, \
         skipped_frames, summary_json) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14)",
    )
    .bind(id)
    .bind(&new.archive_sha256)
    .bind(new.archive_size as i64)
    .bind(&new.archive_format)
    .bind(&new.robot_id)
    .bind(&new.name)
    .bind(&new.manifest_json)
    .bind(&new.bev_json)
    .bind(&new.bev_source)
    .bind(new.clips as i64)
    .bind(new.frames as i64)
    .bind(new.skipped_clips as i64)
    .bind(new.skipped_frames as i64)
    .bind(&new.summary_json)
    .execute(&mut *tx)
    .await?;
    for (path, hash, size) in files {
        sqlx::query(
            "INSERT INTO recording_files (recording_id, path, blob_sha256, size) VALUES ($1, $2, $3, $4)",
        )
        .bind(id)
        .bind(path)
        .bind(hash)
        .bind(*size as i64)
        .execute(&mut *tx)
        .await?;
    }
    Ok(tx.commit().await?)
}

/// Stores a validated bundle: the archive (the upload's temp file) and every file under
/// `root` as blobs, then the rows. On failure nothing of it remains.
pub async fn store(
    db: &Db,
    blobs: &BlobStore,
    blob_lock: &Mutex<()>,
    archive: tempfile::NamedTempFile,
    root: &Path,
    files: Vec<ExtractedFile>,
    new: NewRecording,
) -> Result<StoreOutcome, StoreError> {
    let _guard = blob_lock.lock().await;
    let (placed, created) = {
        let blobs = blobs.clone();
        let root = root.to_path_buf();
        let sha = new.archive_sha256.clone();
        tokio::task::spawn_blocking(move || place_blobs(&blobs, archive, &sha, &root, &files))
            .await
            .map_err(|e| StoreError::Corrupt(format!("blob placement task failed: {e}")))?
    };
    let files = match placed {
        Ok(files) => files,
        Err(e) => {
            remove_blobs(blobs, &created);
            return Err(e);
        }
    };
    let id = uuid::Uuid::new_v4().to_string();
    match insert_rows(db, &id, &new, &files).await {
        Ok(()) => {}
        Err(e) => {
            // Blobs this ingest created existed nowhere before, so no row references them.
            remove_blobs(blobs, &created);
            if is_unique_violation(&e) {
                // The same archive was stored meanwhile by a concurrent upload.
                if let Some(existing) = find_by_archive(db, &new.archive_sha256).await? {
                    return Ok(StoreOutcome::Existing(existing));
                }
            }
            return Err(e);
        }
    }
    let row = get(db, &id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("recording {id} vanished after insert")))?;
    Ok(StoreOutcome::Created(row))
}

/// The result of a delete.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeleteOutcome {
    Deleted,
    NotFound,
    /// Datasets that use the recording; it is kept.
    InUse(Vec<String>),
}

/// Deletes a recording's rows and then those of its blobs that no other recording references.
pub async fn delete(
    db: &Db,
    blobs: &BlobStore,
    blob_lock: &Mutex<()>,
    id: &str,
) -> Result<DeleteOutcome, StoreError> {
    let _guard = blob_lock.lock().await;
    let mut tx = db.begin_write().await?;
    let archive: Option<(String,)> =
        sqlx::query_as("SELECT archive_sha256 FROM recordings WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
    let Some((archive,)) = archive else {
        return Ok(DeleteOutcome::NotFound);
    };
    let datasets: Vec<(String,)> = sqlx::query_as(
        "SELECT dataset_id FROM dataset_recordings WHERE recording_id = $1 ORDER BY dataset_id",
    )
    .bind(id)
    .fetch_all(&mut *tx)
    .await?;
    if !datasets.is_empty() {
        return Ok(DeleteOutcome::InUse(
            datasets.into_iter().map(|(d,)| d).collect(),
        ));
    }
    let mut hashes: Vec<String> = sqlx::query_as::<_, (String,)>(
        "SELECT blob_sha256 FROM recording_files WHERE recording_id = $1",
    )
    .bind(id)
    .fetch_all(&mut *tx)
    .await?
    .into_iter()
    .map(|(h,)| h)
    .collect();
    hashes.push(archive);
    hashes.sort();
    hashes.dedup();
    sqlx::query("DELETE FROM recordings WHERE id = $1")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    let mut unreferenced = Vec::new();
    for hash in &hashes {
        let (uses,): (i64,) = sqlx::query_as(
            "SELECT (SELECT COUNT(*) FROM recording_files WHERE blob_sha256 = $1) \
             + (SELECT COUNT(*) FROM recordings WHERE archive_sha256 = $1)",
        )
        .bind(hash)
        .fetch_one(&mut *tx)
        .await?;
        if uses == 0 {
            unreferenced.push(hash.clone());
        }
    }
    tx.commit().await?;
    // After the commit: a crash here leaves unreferenced blobs (harmless), never dangling rows.
    for hash in &unreferenced {
        blobs.remove(hash)?;
    }
    Ok(DeleteOutcome::Deleted)
}

/// A stored recording's files as the method's stages read them: the parsed manifest, the
/// grid in force, and the blob paths of the audio, the poses and every frame (in row order).
/// `None` when there is no such recording.
pub async fn recording_input(
    db: &Db,
    blobs: &BlobStore,
    id: &str,
) -> Result<Option<crate::preprocess::RecordingInput>, StoreError> {
    use crate::preprocess::{FrameFile, RecordingInput};
    let Some(row) = get(db, id).await? else {
        return Ok(None);
    };
    let corrupt = |what: &str, e: &dyn std::fmt::Display| {
        StoreError::Corrupt(format!("recording {id}: {what}: {e}"))
    };
    let manifest: crate::recording::Manifest =
        serde_json::from_str(&row.manifest_json).map_err(|e| corrupt("manifest", &e))?;
    let bev: crate::geometry::BevGrid =
        serde_json::from_str(&row.bev_json).map_err(|e| corrupt("bev", &e))?;
    let files: std::collections::HashMap<String, String> = files(db, id)
        .await?
        .into_iter()
        .map(|f| (f.path, f.blob_sha256))
        .collect();
    let blob_of = |path: &str| {
        files
            .get(path)
            .map(|hash| blobs.path_of(hash))
            .ok_or_else(|| StoreError::Corrupt(format!("recording {id}: no stored file {path}")))
    };
    let frames_csv = std::fs::read(blob_of(&manifest.frames.index)?)
        .map_err(io_err(Path::new(&manifest.frames.index)))?;
    let rows = crate::recording::frames_index::parse_frames_csv(&frames_csv)
        .map_err(|e| corrupt("frames.csv", &e))?;
    let frames = rows
        .iter()
        .map(|r| {
            Ok(FrameFile {
                index: r.index,
                timestamp: r.timestamp,
                path: blob_of(&r.file)?,
            })
        })
        .collect::<Result<Vec<_>, StoreError>>()?;
    Ok(Some(RecordingInput {
        audio_path: blob_of(&manifest.audio.file)?,
        poses_path: blob_of(&manifest.poses.file)?,
        bev,
        manifest,
        frames,
    }))
}
