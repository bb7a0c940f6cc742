//! Unsupervised acoustic feature learning: the visual triplets that supervise the audio embedding.

pub mod triplets;
