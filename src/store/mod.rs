//! Persistence for the service: SQLite (one writer connection, a pool of readers, WAL) for
//! metadata and the job queue, and a content-addressed blob store on disk for files.

pub mod artifacts;
pub mod blobs;
pub mod datasets;
pub mod db;
pub mod jobs;
pub mod maps;
pub mod models;
pub mod recordings;
pub mod tokens;

use std::path::{Path, PathBuf};

pub use blobs::BlobStore;
pub use db::{Db, StoreError};

/// The data directory's layout, in one place: `DIR/terrasense.db` and `DIR/blobs/`.
#[derive(Debug, Clone)]
pub struct DataDir {
    root: PathBuf,
}

impl DataDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn db_path(&self) -> PathBuf {
        self.root.join("terrasense.db")
    }

    pub fn blobs_dir(&self) -> PathBuf {
        self.root.join("blobs")
    }

    /// Stage outputs: `artifacts/<stage>/<recording>/<params key>/`, and `artifacts/tmp/` for
    /// folders being written (renamed into place when complete).
    pub fn artifacts_dir(&self) -> PathBuf {
        self.root.join("artifacts")
    }

    /// Model versions and clusterings: `models/<id>/`, `clusterings/<id>/`.
    pub fn models_dir(&self) -> PathBuf {
        self.root.join("models")
    }

    pub fn clusterings_dir(&self) -> PathBuf {
        self.root.join("clusterings")
    }

    /// Creates the directory if needed, opens the database (applying migrations) and the
    /// blob store.
    pub async fn open(&self) -> Result<(Db, BlobStore), StoreError> {
        std::fs::create_dir_all(&self.root).map_err(|source| StoreError::Io {
            path: self.root.display().to_string(),
            source,
        })?;
        let db = Db::open(&self.db_path()).await?;
        let blobs = BlobStore::open(&self.blobs_dir())?;
        Ok((db, blobs))
    }
}
