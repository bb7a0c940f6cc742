//! Preprocessing throughput on a simulated bundle folder: BEV warping alone in frames/s
//! (frames decoded beforehand), then the whole stage (audio, STFT, geometry, warping, path
//! labels, patches, writing the artifacts) in seconds, against the recording's duration.
//!
//! `cargo bench --bench preprocess -- <bundle dir>`; see docs/benchmarks.md.

use std::path::Path;
use std::time::Instant;

use terrasense::preprocess::{preprocess, FrameFile, PreprocessParams, RecordingInput, Silent};
use terrasense::recording::Manifest;
use terrasense::vision::BevWarp;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with("--"))
        .ok_or("usage: preprocess <bundle dir>")?;
    let dir = Path::new(&dir);
    let manifest = Manifest::parse(&std::fs::read(dir.join("recording.json"))?)?;
    let mut reader = csv::Reader::from_path(dir.join(&manifest.frames.index))?;
    let mut frames = Vec::new();
    for (index, row) in reader.records().enumerate() {
        let row = row?;
        frames.push(FrameFile {
            index,
            timestamp: row[0].parse()?,
            path: dir.join(&row[1]),
        });
    }
    let bev = manifest.bev.ok_or("bundle without a bev block")?;
    let camera = manifest.camera_model();

    let sample: Vec<_> = frames
        .iter()
        .take(100)
        .map(|f| image::open(&f.path).map(|i| i.into_rgb8()))
        .collect::<Result<_, _>>()?;
    let warp = BevWarp::new(&bev, &camera);
    let start = Instant::now();
    for image in &sample {
        std::hint::black_box(warp.warp(image)?);
    }
    let warp_fps = sample.len() as f64 / start.elapsed().as_secs_f64();

    let duration_s = frames
        .last()
        .map(|f| f.timestamp - frames[0].timestamp)
        .unwrap_or(0.0);
    let input = RecordingInput {
        bev,
        audio_path: dir.join(&manifest.audio.file),
        poses_path: dir.join(&manifest.poses.file),
        manifest,
        frames,
    };
    let out = tempfile::tempdir()?;
    let start = Instant::now();
    let summary = preprocess(&input, &PreprocessParams::default(), out.path(), &Silent)?;
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "{{\"bev_warp_frames_per_s\": {warp_fps:.1}, \"preprocess_s\": {seconds:.2}, \"recording_s\": {duration_s:.1}, \"threads\": {}, \"clips\": {}, \"frames\": {}, \"clips_without_patch\": {}}}",
        rayon::current_num_threads(),
        summary.clips_kept,
        summary.frames_kept,
        summary.clips_without_patch
    );
    Ok(())
}
