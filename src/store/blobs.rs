//! Files on disk, content-addressed by SHA-256: `blobs/ab/cdef…`. A blob is written to a
//! temp file in the same directory tree and renamed into place, so a reader never sees a
//! partial blob and a crash leaves at most a temp file (swept at start).

use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::db::StoreError;

#[derive(Debug, Clone)]
pub struct BlobStore {
    root: PathBuf,
}

/// A SHA-256 digest as 64 lower-case hex characters.
pub type BlobHash = String;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.display().to_string(),
        source,
    }
}

impl BlobStore {
    /// Opens the store under `root`, creating it, and removes temp files left by a crash.
    pub fn open(root: &Path) -> Result<Self, StoreError> {
        let tmp = root.join("tmp");
        std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
        for entry in std::fs::read_dir(&tmp).map_err(io_err(&tmp))?.flatten() {
            let _ = std::fs::remove_file(entry.path());
        }
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    /// Directory for temp files; on the same file system as the blobs, so renames are atomic.
    pub fn tmp_dir(&self) -> PathBuf {
        self.root.join("tmp")
    }

    pub fn path_of(&self, hash: &str) -> PathBuf {
        self.root.join(&hash[..2]).join(&hash[2..])
    }

    pub fn contains(&self, hash: &str) -> bool {
        self.path_of(hash).is_file()
    }

    /// Stores bytes; returns their hash. Storing the same content twice is a no-op.
    pub fn put_bytes(&self, bytes: &[u8]) -> Result<BlobHash, StoreError> {
        let hash = hex::encode(Sha256::digest(bytes));
        if self.contains(&hash) {
            return Ok(hash);
        }
        let tmp_dir = self.tmp_dir();
        let mut tmp = tempfile::NamedTempFile::new_in(&tmp_dir).map_err(io_err(&tmp_dir))?;
        tmp.write_all(bytes).map_err(io_err(tmp.path()))?;
        tmp.as_file().sync_all().map_err(io_err(tmp.path()))?;
        self.persist(tmp, &hash)?;
        Ok(hash)
    }

    /// Moves an already hashed temp file (created in [`BlobStore::tmp_dir`]) into place.
    pub fn persist(&self, tmp: tempfile::NamedTempFile, hash: &str) -> Result<(), StoreError> {
        let dest = self.path_of(hash);
        let dir = dest.parent().unwrap_or(&self.root).to_path_buf();
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        tmp.persist(&dest).map_err(|e| StoreError::Io {
            path: dest.display().to_string(),
            source: e.error,
        })?;
        Ok(())
    }

    pub fn read(&self, hash: &str) -> Result<Vec<u8>, StoreError> {
        let path = self.path_of(hash);
        std::fs::read(&path).map_err(io_err(&path))
    }

    /// Deletes a blob; a missing blob is not an error.
    pub fn remove(&self, hash: &str) -> Result<(), StoreError> {
        let path = self.path_of(hash);
        match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_err(&path)(e)),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn put_read_remove() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::open(dir.path()).unwrap();
        let h = store.put_bytes(b"abc").unwrap();
        assert_eq!(
            h,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_eq!(store.put_bytes(b"abc").unwrap(), h);
        assert_eq!(store.read(&h).unwrap(), b"abc");
        store.remove(&h).unwrap();
        assert!(!store.contains(&h));
        assert_eq!(std::fs::read_dir(store.tmp_dir()).unwrap().count(), 0);
    }
}
