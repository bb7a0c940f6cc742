//! STFT throughput on 10 minutes of 44.1 kHz audio, the peer of `scripts/bench_stft.py`
//! (scipy.signal.stft). Reads the same raw little-endian f32 samples the script writes, times
//! only the transform (one thread), and prints one JSON line.
//!
//! Run through `scripts/bench_stft.sh`, which alternates the two programs.

use std::time::Instant;

use terrasense::audio::{Stft, StftParams};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args().nth(1).ok_or("usage: stft <samples.f32>")?;
    let bytes = std::fs::read(&path)?;
    let samples: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let stft = Stft::new(&StftParams::default(), 44_100)?;
    let start = Instant::now();
    let spectrogram = stft.power(&samples);
    let seconds = start.elapsed().as_secs_f64();
    let checksum: f64 = spectrogram
        .data
        .iter()
        .step_by(997)
        .map(|&v| v as f64)
        .sum();
    println!(
        "{{\"impl\": \"terrasense\", \"seconds\": {seconds:.4}, \"frames\": {}, \"bins\": {}, \"checksum\": {checksum:.6e}}}",
        spectrogram.frames, spectrogram.bands
    );
    Ok(())
}
