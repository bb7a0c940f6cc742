//! Persistence for the service: SQLite (one writer connection, a pool of readers, WAL) for
//! metadata and the job queue, and a content-addressed blob store on disk for files.

pub mod artifacts;
pub mod backup;
pub mod blobs;
pub mod datasets;
pub mod db;
pub mod gc;
pub mod jobs;
pub mod maps;
pub mod models;
pub mod recordings;
pub mod tokens;
pub mod uploads;

use std::path::{Path, PathBuf};

pub use blobs::BlobStore;
pub use db::{Backend, DatabaseUrl, Db, StoreError};

/// A row with a creation sequence number: the key every listing pages on.
pub trait Sequenced {
    fn seq(&self) -> i64;
}

/// One page of a listing in `seq` order after a cursor (keyset pagination: a page is
/// fetched with one row more than asked, [`page_fetch_limit`], to learn whether more follow).
#[derive(Debug, Clone, PartialEq)]
pub struct SeqPage<T> {
    pub rows: Vec<T>,
    /// The cursor of the next page (the last row's `seq`) when more rows follow.
    pub next_seq: Option<i64>,
}

/// The `LIMIT` that fetches a page of `limit` rows and tells whether more follow.
pub fn page_fetch_limit(limit: u32) -> i64 {
    i64::from(limit) + 1
}

impl<T: Sequenced> SeqPage<T> {
    /// The page of `limit` rows out of rows fetched with [`page_fetch_limit`].
    pub fn from_overfetch(mut rows: Vec<T>, limit: u32) -> Self {
        let more = rows.len() > limit as usize;
        rows.truncate(limit as usize);
        let next_seq = if more { rows.last().map(T::seq) } else { None };
        Self { rows, next_seq }
    }
}

impl<T> SeqPage<T> {
    /// The same page with each row replaced by `f`'s (the cursor is unchanged).
    pub fn map<U>(self, f: impl FnMut(T) -> U) -> SeqPage<U> {
        SeqPage {
            rows: self.rows.into_iter().map(f).collect(),
            next_seq: self.next_seq,
        }
    }
}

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

    /// `DIR/backend`: which metadata backend the directory's files belong to.
    fn backend_marker(&self) -> PathBuf {
        self.root.join("backend")
    }

    /// Refuses to open the directory with another backend than the one its files belong to:
    /// a `serve` that forgot `--database` would otherwise start a new empty SQLite database
    /// here, and its garbage collection would remove every file the real database references.
    /// The first open writes the marker (an existing `terrasense.db` means SQLite).
    fn claim_for(&self, backend: Backend) -> Result<(), StoreError> {
        let marker = self.backend_marker();
        let io = |source| StoreError::Io {
            path: marker.display().to_string(),
            source,
        };
        let recorded = match std::fs::read_to_string(&marker) {
            Ok(text) => Some(text.trim().to_string()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io(e)),
        };
        let name = backend.key();
        match recorded {
            Some(recorded) if recorded == name => Ok(()),
            Some(recorded) => Err(StoreError::WrongBackend {
                dir: self.root.display().to_string(),
                recorded,
                asked: name,
            }),
            None => {
                let existing = if self.db_path().exists() {
                    Backend::Sqlite
                } else {
                    backend
                };
                std::fs::write(&marker, format!("{}\n", existing.key())).map_err(io)?;
                self.claim_for(backend)
            }
        }
    }

    /// Creates the directory if needed, opens the database (applying migrations) and the
    /// blob store.
    pub async fn open(&self) -> Result<(Db, BlobStore), StoreError> {
        self.open_with(None).await
    }

    /// [`DataDir::open`] with the metadata in `database` instead of the directory's own
    /// SQLite file when one is given.
    pub async fn open_with(
        &self,
        database: Option<&DatabaseUrl>,
    ) -> Result<(Db, BlobStore), StoreError> {
        std::fs::create_dir_all(&self.root).map_err(|source| StoreError::Io {
            path: self.root.display().to_string(),
            source,
        })?;
        let backend = database.map_or(Backend::Sqlite, DatabaseUrl::backend);
        self.claim_for(backend)?;
        let db = match database {
            Some(url) => Db::connect(url).await?,
            None => Db::open(&self.db_path()).await?,
        };
        let blobs = BlobStore::open(&self.blobs_dir())?;
        Ok((db, blobs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_data_directory_opens_only_with_the_backend_its_files_belong_to() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = DataDir::new(tmp.path());
        dir.claim_for(Backend::Postgres).unwrap();
        dir.claim_for(Backend::Postgres).unwrap();
        let refused = dir.claim_for(Backend::Sqlite).unwrap_err().to_string();
        assert!(
            refused.contains("postgres") && refused.contains("--database"),
            "{refused}"
        );
        // A directory from before the marker, with its SQLite file, is SQLite's.
        let old = tempfile::tempdir().unwrap();
        std::fs::write(old.path().join("terrasense.db"), b"").unwrap();
        let old = DataDir::new(old.path());
        assert!(old.claim_for(Backend::Postgres).is_err());
        old.claim_for(Backend::Sqlite).unwrap();
    }

    struct Row(i64);

    impl Sequenced for Row {
        fn seq(&self) -> i64 {
            self.0
        }
    }

    #[test]
    fn an_overfetched_page_is_cut_to_its_limit_with_the_next_cursor() {
        let rows = |n: i64| (1..=n).map(Row).collect::<Vec<_>>();
        let page = SeqPage::from_overfetch(rows(4), 3);
        assert_eq!(page.rows.iter().map(|r| r.0).collect::<Vec<_>>(), [1, 2, 3]);
        assert_eq!(page.next_seq, Some(3));
        let last = SeqPage::from_overfetch(rows(3), 3);
        assert_eq!((last.rows.len(), last.next_seq), (3, None));
        assert_eq!(page_fetch_limit(3), 4);
        assert_eq!(page.map(|r| r.0 * 10).rows, [10, 20, 30]);
    }
}
