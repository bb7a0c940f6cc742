//! terrasense: self-supervised visual terrain classification from unsupervised acoustic
//! feature learning (Zürn, Burgard and Valada, IEEE T-RO 2020), as a library and a service.
//!
//! The method's stages are library modules with no HTTP or SQL in them; the service
//! (`api`, `store`, `jobs`) is a thin layer over them. Data flows one way: recording →
//! preprocessing artifacts → embeddings → clusters → labels → models → maps → routes.

pub mod api;
pub mod audio;
pub mod cache;
pub mod clustering;
pub mod device;
pub mod embedding;
pub mod evaluate;
pub mod experiment;
pub mod geometry;
pub mod jobs;
pub mod mapping;
pub mod palette;
pub mod planning;
pub mod preprocess;
pub mod recording;
pub mod segmentation;
pub mod service;
pub mod simulate;
pub mod store;
pub mod training;
pub mod vision;
