//! Persistence for the service: SQLite (one writer connection, a pool of readers, WAL) for
//! metadata and the job queue, and a content-addressed blob store on disk for files.

pub mod blobs;
pub mod db;

pub use blobs::BlobStore;
pub use db::{Db, StoreError};
