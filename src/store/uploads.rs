//! Resumable uploads (tus 1.0.0) in the store: one row per upload with the length of its
//! durable prefix, and the partial body as the file `blobs/uploads/<id>`, outside the
//! per-process temp folders, so that both survive a restart of the service.
//!
//! The row is the truth: a PATCH syncs its bytes to the file before it raises `received`, and
//! the next PATCH cuts the file back to `received` first, so bytes of a PATCH that died before
//! its update are never counted. The last byte moves the row to `ingesting` in the same
//! update, so exactly one request (or, after a crash, the restarted service) ingests it.

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::blobs::io_err;
use super::db::{utc_timestamp, Db, StoreError};

/// An upload's id: 32 lower-case hex digits, so that it is safe as a file name.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct UploadId(String);

impl UploadId {
    pub fn new() -> Self {
        Self(uuid::Uuid::new_v4().simple().to_string())
    }

    /// The id of a URL path segment, or `None` when it cannot be one of ours.
    pub fn parse(text: &str) -> Option<Self> {
        (text.len() == 32 && text.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')))
            .then(|| Self(text.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl Default for UploadId {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Display for UploadId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Where an upload is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UploadStatus {
    Receiving,
    /// The last byte arrived; the body is being ingested.
    Ingesting,
    Stored,
    Rejected,
}

impl UploadStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Receiving => "receiving",
            Self::Ingesting => "ingesting",
            Self::Stored => "stored",
            Self::Rejected => "rejected",
        }
    }

    fn parse(text: &str) -> Result<Self, StoreError> {
        Ok(match text {
            "receiving" => Self::Receiving,
            "ingesting" => Self::Ingesting,
            "stored" => Self::Stored,
            "rejected" => Self::Rejected,
            other => {
                return Err(StoreError::Corrupt(format!(
                    "uploads holds an unknown status {other:?}"
                )))
            }
        })
    }
}

/// What an upload's creation states: its length and how `POST /v1/recordings` would have
/// been called.
#[derive(Debug, Clone, PartialEq)]
pub struct NewUpload {
    pub length: u64,
    pub content_type: String,
    pub query: String,
    pub file_name: Option<String>,
}

/// A stored upload.
#[derive(Debug, Clone, PartialEq)]
pub struct Upload {
    pub id: UploadId,
    pub request: NewUpload,
    pub received: u64,
    pub status: UploadStatus,
    /// The recording's 200/201 body once stored, the problem document once rejected.
    pub outcome_json: Option<String>,
}

impl Upload {
    pub fn is_complete(&self) -> bool {
        self.received == self.request.length
    }
}

#[derive(sqlx::FromRow)]
struct UploadRow {
    id: String,
    length: i64,
    received: i64,
    content_type: String,
    query: String,
    file_name: Option<String>,
    status: String,
    outcome_json: Option<String>,
}

impl TryFrom<UploadRow> for Upload {
    type Error = StoreError;

    fn try_from(row: UploadRow) -> Result<Self, StoreError> {
        let id = UploadId::parse(&row.id)
            .ok_or_else(|| StoreError::Corrupt(format!("uploads holds a bad id {:?}", row.id)))?;
        let bytes = |v: i64, column: &str| {
            u64::try_from(v)
                .map_err(|_| StoreError::Corrupt(format!("uploads.{column} is negative: {v}")))
        };
        Ok(Self {
            id,
            request: NewUpload {
                length: bytes(row.length, "length")?,
                content_type: row.content_type,
                query: row.query,
                file_name: row.file_name,
            },
            received: bytes(row.received, "received")?,
            status: UploadStatus::parse(&row.status)?,
            outcome_json: row.outcome_json,
        })
    }
}

/// The columns of [`UploadRow`], as a literal: sqlx takes only audited (static) SQL.
macro_rules! select_uploads {
    ($rest:literal) => {
        concat!(
            "SELECT id, length, received, content_type, query, file_name, status, outcome_json \
             FROM uploads ",
            $rest
        )
    };
}

/// SQLite's integers are signed; lengths come from a header already bounded by the upload
/// limit, so this only fails for absurd values.
fn to_i64(v: u64) -> Result<i64, StoreError> {
    i64::try_from(v).map_err(|_| StoreError::Corrupt(format!("{v} bytes does not fit SQLite")))
}

/// The partial bodies: `blobs/uploads/<id>`.
#[derive(Debug, Clone)]
pub struct UploadFiles {
    dir: PathBuf,
}

impl UploadFiles {
    /// The folder under the blob store's root (same file system as the blobs, so the complete
    /// body is renamed, not copied, into the ingest), created if missing.
    pub fn open(blobs_root: &Path) -> Result<Self, StoreError> {
        let dir = blobs_root.join("uploads");
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        Ok(Self { dir })
    }

    pub fn path_of(&self, id: &UploadId) -> PathBuf {
        self.dir.join(id.as_str())
    }

    /// Removes an upload's body; a missing one is not an error.
    pub fn remove(&self, id: &UploadId) -> Result<(), StoreError> {
        let path = self.path_of(id);
        match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_err(&path)(e)),
            _ => Ok(()),
        }
    }

    /// The ids of the bodies on disk.
    fn ids(&self) -> Result<Vec<UploadId>, StoreError> {
        let entries = std::fs::read_dir(&self.dir).map_err(io_err(&self.dir))?;
        Ok(entries
            .flatten()
            .filter_map(|e| UploadId::parse(&e.file_name().to_string_lossy()))
            .collect())
    }
}

/// Inserts the row and creates its empty body file.
pub async fn create(db: &Db, files: &UploadFiles, new: NewUpload) -> Result<Upload, StoreError> {
    let id = UploadId::new();
    let path = files.path_of(&id);
    std::fs::File::create_new(&path).map_err(io_err(&path))?;
    let inserted = sqlx::query(
        "INSERT INTO uploads (id, length, content_type, query, file_name) VALUES ($1, $2, $3, $4, $5)",
    )
    .bind(id.as_str())
    .bind(to_i64(new.length)?)
    .bind(&new.content_type)
    .bind(&new.query)
    .bind(&new.file_name)
    .execute(&db.writer)
    .await;
    if let Err(e) = inserted {
        let _ = files.remove(&id);
        return Err(e.into());
    }
    Ok(Upload {
        id,
        request: new,
        received: 0,
        status: UploadStatus::Receiving,
        outcome_json: None,
    })
}

pub async fn get(db: &Db, id: &UploadId) -> Result<Option<Upload>, StoreError> {
    let row: Option<UploadRow> = sqlx::query_as(select_uploads!("WHERE id = $1"))
        .bind(id.as_str())
        .fetch_optional(&db.reader)
        .await?;
    row.map(Upload::try_from).transpose()
}

/// Raises `received` from `from` to `to` (the bytes in between are synced to the body file);
/// reaching the length moves the upload to `ingesting` in the same update. False when the
/// row is no longer at `from` or not receiving (another request got there first).
pub async fn advance(db: &Db, id: &UploadId, from: u64, to: u64) -> Result<bool, StoreError> {
    let updated = sqlx::query(
        "UPDATE uploads SET received = $1, \
         status = CASE WHEN $1 = length THEN 'ingesting' ELSE status END, \
         touched_at = $4 \
         WHERE id = $2 AND received = $3 AND status = 'receiving'",
    )
    .bind(to_i64(to)?)
    .bind(id.as_str())
    .bind(to_i64(from)?)
    .bind(utc_timestamp(time::Duration::ZERO))
    .execute(&db.writer)
    .await?;
    Ok(updated.rows_affected() == 1)
}

/// Records the outcome of an ingest (`Stored` or `Rejected`) and removes the body.
pub async fn finish(
    db: &Db,
    files: &UploadFiles,
    id: &UploadId,
    status: UploadStatus,
    outcome_json: &str,
) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE uploads SET status = $1, outcome_json = $2, \
         touched_at = $4 WHERE id = $3 AND status = 'ingesting'",
    )
    .bind(status.as_str())
    .bind(outcome_json)
    .bind(id.as_str())
    .bind(utc_timestamp(time::Duration::ZERO))
    .execute(&db.writer)
    .await?;
    files.remove(id)
}

/// What deleting an upload found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeleteOutcome {
    Deleted,
    NotFound,
    /// The body is being ingested; it cannot be taken back now.
    Ingesting,
}

/// Deletes the row and the body (tus termination); an ingest under way is not stopped.
pub async fn delete(
    db: &Db,
    files: &UploadFiles,
    id: &UploadId,
) -> Result<DeleteOutcome, StoreError> {
    let deleted = sqlx::query("DELETE FROM uploads WHERE id = $1 AND status != 'ingesting'")
        .bind(id.as_str())
        .execute(&db.writer)
        .await?;
    if deleted.rows_affected() == 1 {
        files.remove(id)?;
        return Ok(DeleteOutcome::Deleted);
    }
    Ok(match get(db, id).await? {
        Some(_) => DeleteOutcome::Ingesting,
        None => DeleteOutcome::NotFound,
    })
}

/// The uploads whose last byte arrived but whose ingest never finished (the process died).
pub async fn interrupted_ingests(db: &Db) -> Result<Vec<Upload>, StoreError> {
    let rows: Vec<UploadRow> = sqlx::query_as(select_uploads!(
        "WHERE status = 'ingesting' ORDER BY created_at"
    ))
    .fetch_all(&db.reader)
    .await?;
    rows.into_iter().map(Upload::try_from).collect()
}

/// Removes uploads idle for longer than `max_idle` (an ingest under way is never idle) and
/// bodies without a row; returns how many uploads were removed.
pub async fn sweep_expired(
    db: &Db,
    files: &UploadFiles,
    max_idle: Duration,
) -> Result<usize, StoreError> {
    let idle = time::Duration::try_from(max_idle).unwrap_or(time::Duration::MAX);
    let expired: Vec<(String,)> = sqlx::query_as(
        "DELETE FROM uploads WHERE status != 'ingesting' AND touched_at < $1 RETURNING id",
    )
    .bind(utc_timestamp(-idle))
    .fetch_all(&db.writer)
    .await?;
    for (id,) in &expired {
        if let Some(id) = UploadId::parse(id) {
            files.remove(&id)?;
        }
    }
    // A body whose creation failed before its row was written, or whose row was swept by
    // another process between our listing and its removal, has no row.
    let known: std::collections::HashSet<String> =
        sqlx::query_as::<_, (String,)>("SELECT id FROM uploads")
            .fetch_all(&db.reader)
            .await?
            .into_iter()
            .map(|(id,)| id)
            .collect();
    for id in files.ids()? {
        if !known.contains(id.as_str()) && is_older_than(&files.path_of(&id), ORPHAN_MIN_AGE) {
            files.remove(&id)?;
        }
    }
    Ok(expired.len())
}

/// A body file is created just before its row; one younger than this may be about to get it.
const ORPHAN_MIN_AGE: Duration = Duration::from_secs(60);

fn is_older_than(path: &Path, age: Duration) -> bool {
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_some_and(|elapsed| elapsed > age)
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn open() -> (tempfile::TempDir, Db, UploadFiles) {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open(&dir.path().join("t.db")).await.unwrap();
        let files = UploadFiles::open(&dir.path().join("blobs")).unwrap();
        (dir, db, files)
    }

    fn new_upload(length: u64) -> NewUpload {
        NewUpload {
            length,
            content_type: "application/x-tar".into(),
            query: String::new(),
            file_name: None,
        }
    }

    #[test]
    fn only_our_ids_parse() {
        let id = UploadId::new();
        assert_eq!(UploadId::parse(id.as_str()), Some(id));
        assert_eq!(UploadId::parse("../../etc/passwd"), None);
        assert_eq!(UploadId::parse(&"A".repeat(32)), None);
        assert_eq!(UploadId::parse("abc"), None);
    }

    #[tokio::test]
    async fn advancing_is_compare_and_set_and_the_last_byte_starts_the_ingest() {
        let (_dir, db, files) = open().await;
        let up = create(&db, &files, new_upload(10)).await.unwrap();
        assert!(files.path_of(&up.id).is_file());
        assert!(advance(&db, &up.id, 0, 4).await.unwrap());
        // A stale offset does not move it.
        assert!(!advance(&db, &up.id, 0, 6).await.unwrap());
        let got = get(&db, &up.id).await.unwrap().unwrap();
        assert_eq!((got.received, got.status), (4, UploadStatus::Receiving));
        assert!(advance(&db, &up.id, 4, 10).await.unwrap());
        let got = get(&db, &up.id).await.unwrap().unwrap();
        assert_eq!((got.received, got.status), (10, UploadStatus::Ingesting));
        assert_eq!(interrupted_ingests(&db).await.unwrap(), vec![got]);
        // Nor can an ingesting upload be deleted or advanced.
        assert_eq!(
            delete(&db, &files, &up.id).await.unwrap(),
            DeleteOutcome::Ingesting
        );
        finish(&db, &files, &up.id, UploadStatus::Stored, "{}")
            .await
            .unwrap();
        assert!(!files.path_of(&up.id).exists());
        assert_eq!(
            delete(&db, &files, &up.id).await.unwrap(),
            DeleteOutcome::Deleted
        );
        assert_eq!(
            delete(&db, &files, &up.id).await.unwrap(),
            DeleteOutcome::NotFound
        );
    }

    #[tokio::test]
    async fn idle_uploads_are_swept_with_their_bodies() {
        let (_dir, db, files) = open().await;
        let old = create(&db, &files, new_upload(10)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(1100)).await;
        let fresh = create(&db, &files, new_upload(10)).await.unwrap();
        assert_eq!(
            sweep_expired(&db, &files, Duration::from_secs(1))
                .await
                .unwrap(),
            1
        );
        assert!(get(&db, &old.id).await.unwrap().is_none());
        assert!(!files.path_of(&old.id).exists());
        assert!(get(&db, &fresh.id).await.unwrap().is_some());
        assert!(files.path_of(&fresh.id).is_file());
    }
}
