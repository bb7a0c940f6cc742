//! Files on disk, content-addressed by SHA-256: `blobs/ab/cdef…`. A blob is written to a
//! temp file in the same directory tree and renamed into place, so a reader never sees a
//! partial blob and a crash leaves at most a temp file.
//!
//! Several processes share one data directory (`serve` and `terrasense worker`), so temp
//! files are per process: each open store owns `blobs/tmp/<name>/`, announced by
//! `blobs/tmp/<name>.lock`, which it holds locked (an OS file lock, released when the process
//! dies, however it dies). Opening a store sweeps only what no live process holds: folders
//! whose lock can be taken, and loose files and folders of earlier versions.

use std::fs::{File, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use sha2::{Digest, Sha256};

use super::db::StoreError;

#[derive(Debug, Clone)]
pub struct BlobStore {
    root: PathBuf,
    tmp: Arc<OwnedTmp>,
}

/// This process's temp folder and the locked file that says it is alive; both removed when
/// the last handle of the store goes.
#[derive(Debug)]
struct OwnedTmp {
    dir: PathBuf,
    lock_path: PathBuf,
    _lock: File,
}

impl Drop for OwnedTmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
        let _ = std::fs::remove_file(&self.lock_path);
    }
}

const LOCK_SUFFIX: &str = ".lock";

/// Whether the owner of `lock_path` is gone: its lock can be taken (and is let go at once).
fn owner_gone(lock_path: &Path) -> bool {
    match File::options().read(true).write(true).open(lock_path) {
        Ok(file) => !matches!(file.try_lock(), Err(TryLockError::WouldBlock)),
        Err(e) => e.kind() == std::io::ErrorKind::NotFound,
    }
}

/// Removes what no live process holds under `tmp`: folders whose lock file is free or
/// missing (missing: an earlier version's unpack folder), lock files of the dead, loose files.
fn sweep_tmp(tmp: &Path) {
    let Ok(entries) = std::fs::read_dir(tmp) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(owner) = name.strip_suffix(LOCK_SUFFIX) {
            // A live owner creates its lock before its folder, so a free lock means dead.
            if owner_gone(&path) {
                let _ = std::fs::remove_dir_all(tmp.join(owner));
                let _ = std::fs::remove_file(&path);
            }
        } else if path.is_dir() {
            if owner_gone(&tmp.join(format!("{name}{LOCK_SUFFIX}"))) {
                let _ = std::fs::remove_dir_all(&path);
            }
        } else {
            let _ = std::fs::remove_file(&path);
        }
    }
}

/// Creates and locks this process's temp folder under `tmp`.
fn own_tmp(tmp: &Path) -> Result<OwnedTmp, StoreError> {
    let name = format!(
        "p{}-{}",
        std::process::id(),
        &uuid::Uuid::new_v4().simple().to_string()[..12]
    );
    let lock_path = tmp.join(format!("{name}{LOCK_SUFFIX}"));
    let lock = File::create_new(&lock_path).map_err(io_err(&lock_path))?;
    lock.lock().map_err(io_err(&lock_path))?;
    let dir = tmp.join(&name);
    std::fs::create_dir(&dir).map_err(io_err(&dir))?;
    Ok(OwnedTmp {
        dir,
        lock_path,
        _lock: lock,
    })
}

/// A SHA-256 digest as 64 lower-case hex characters.
pub type BlobHash = String;

/// The store's I/O error for `path`, as a `map_err` argument.
pub(super) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.display().to_string(),
        source,
    }
}

impl BlobStore {
    /// Opens the store under `root`, creating it; removes the temp files of processes that
    /// are gone (a crash) and takes a temp folder of its own.
    pub fn open(root: &Path) -> Result<Self, StoreError> {
        let tmp = root.join("tmp");
        std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
        sweep_tmp(&tmp);
        Ok(Self {
            root: root.to_path_buf(),
            tmp: Arc::new(own_tmp(&tmp)?),
        })
    }

    /// This process's directory for temp files (uploads, unpacked bundles); on the same file
    /// system as the blobs, so renames are atomic.
    pub fn tmp_dir(&self) -> PathBuf {
        self.tmp.dir.clone()
    }

    pub fn path_of(&self, hash: &str) -> PathBuf {
        self.root.join(&hash[..2]).join(&hash[2..])
    }

    pub fn contains(&self, hash: &str) -> bool {
        self.path_of(hash).is_file()
    }

    /// Whether the blob is stored, for a writer about to reference it instead of storing it
    /// again: its modification time is set to now, so a garbage collection that listed the
    /// rows before this reference exists sees it as young and keeps it (`store::gc`).
    pub fn claim(&self, hash: &str) -> bool {
        let path = self.path_of(hash);
        match std::fs::File::open(&path) {
            Ok(file) => {
                if let Err(e) = file.set_modified(std::time::SystemTime::now()) {
                    tracing::warn!(path = %path.display(), error = %e, "cannot refresh a blob's time");
                }
                true
            }
            Err(_) => false,
        }
    }

    /// Stores bytes; returns their hash. Storing the same content twice is a no-op.
    pub fn put_bytes(&self, bytes: &[u8]) -> Result<BlobHash, StoreError> {
        let hash = hex::encode(Sha256::digest(bytes));
        if self.claim(&hash) {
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

    #[test]
    fn opening_sweeps_only_what_no_live_process_holds() {
        let dir = tempfile::tempdir().unwrap();
        let tmp = dir.path().join("tmp");
        let live = BlobStore::open(dir.path()).unwrap();
        let in_flight = live.tmp_dir().join("upload-in-flight");
        std::fs::write(&in_flight, b"half an upload").unwrap();
        // What a process killed mid-upload leaves: its folder and an unlocked lock file.
        std::fs::create_dir(tmp.join("pdead")).unwrap();
        std::fs::write(tmp.join("pdead/unpacked"), b"x").unwrap();
        std::fs::write(tmp.join("pdead.lock"), b"").unwrap();
        // An earlier version's leftovers: a loose temp file and an unpack folder.
        std::fs::write(tmp.join(".tmpAbc"), b"x").unwrap();
        std::fs::create_dir(tmp.join("unpack-old")).unwrap();

        let other = BlobStore::open(dir.path()).unwrap();
        assert!(in_flight.is_file(), "a live process's temp file was swept");
        for gone in ["pdead", "pdead.lock", ".tmpAbc", "unpack-old"] {
            assert!(!tmp.join(gone).exists(), "{gone} survived the sweep");
        }
        assert_ne!(other.tmp_dir(), live.tmp_dir());
        // A store's folder and lock go with its last handle.
        let (live_dir, clone) = (live.tmp_dir(), live.clone());
        drop(live);
        assert!(live_dir.is_dir());
        drop(clone);
        assert!(!live_dir.exists());
        let names: Vec<String> = std::fs::read_dir(&tmp)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}"); // `other`'s folder and lock
    }
}
