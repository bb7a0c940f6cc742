//! Checking a bundle's WAV against the contract: RIFF PCM 16/24/32-bit integer or 32-bit float,
//! at least 8 kHz, any channel count, and a data chunk that the file really holds.

use std::io::{Seek, SeekFrom};
use std::path::Path;

use hound::{SampleFormat, WavReader};

use super::manifest::MIN_SAMPLE_RATE_HZ;

/// The audio's format and length, as the header declares and the file confirms.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AudioInfo {
    pub sample_rate_hz: u32,
    pub channels: u16,
    pub bits_per_sample: u16,
    /// `true` for IEEE float samples, `false` for integer PCM.
    pub float: bool,
    /// Samples per channel.
    pub num_frames: u64,
    pub duration_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum WavError {
    #[error("not a RIFF WAV file: {0}")]
    NotWav(String),
    #[error(
        "{bits}-bit integer PCM is not supported; use 16-, 24- or 32-bit integer or 32-bit float"
    )]
    UnsupportedIntBits { bits: u16 },
    #[error("{bits}-bit float samples are not supported; use 32-bit float")]
    UnsupportedFloatBits { bits: u16 },
    #[error("sample rate {rate} Hz is below the minimum of {min} Hz")]
    SampleRateTooLow { rate: u32, min: u32 },
    #[error("the data chunk declares {declared} bytes but the file holds only {available}")]
    Truncated { declared: u64, available: u64 },
    #[error("the audio holds no samples")]
    Empty,
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
}

/// Reads the header and checks the sample format, rate and data length; no samples are decoded.
pub fn check_wav(path: &Path) -> Result<AudioInfo, WavError> {
    let reader = WavReader::open(path).map_err(|e| match e {
        hound::Error::IoError(e) => WavError::Io(e),
        other => WavError::NotWav(other.to_string()),
    })?;
    let spec = reader.spec();
    match (spec.sample_format, spec.bits_per_sample) {
        (SampleFormat::Int, 16 | 24 | 32) | (SampleFormat::Float, 32) => {}
        (SampleFormat::Int, bits) => return Err(WavError::UnsupportedIntBits { bits }),
        (SampleFormat::Float, bits) => return Err(WavError::UnsupportedFloatBits { bits }),
    }
    if spec.sample_rate < MIN_SAMPLE_RATE_HZ {
        return Err(WavError::SampleRateTooLow {
            rate: spec.sample_rate,
            min: MIN_SAMPLE_RATE_HZ,
        });
    }
    let num_frames = u64::from(reader.duration());
    let total_samples = u64::from(reader.len());
    if num_frames == 0 || spec.channels == 0 {
        return Err(WavError::Empty);
    }
    // hound stops its header parse at the start of the data chunk; the rest of the file must
    // hold every declared sample.
    let mut inner = reader.into_inner();
    let data_start = inner.stream_position()?;
    let file_len = inner.seek(SeekFrom::End(0))?;
    let declared = total_samples * u64::from(spec.bits_per_sample.div_ceil(8));
    let available = file_len.saturating_sub(data_start);
    if available < declared {
        return Err(WavError::Truncated {
            declared,
            available,
        });
    }
    Ok(AudioInfo {
        sample_rate_hz: spec.sample_rate,
        channels: spec.channels,
        bits_per_sample: spec.bits_per_sample,
        float: spec.sample_format == SampleFormat::Float,
        num_frames,
        duration_s: num_frames as f64 / f64::from(spec.sample_rate),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_wav(path: &Path, bits: u16, format: SampleFormat, frames: usize) {
        let spec = hound::WavSpec {
            channels: 2,
            sample_rate: 16_000,
            bits_per_sample: bits,
            sample_format: format,
        };
        let mut w = hound::WavWriter::create(path, spec).unwrap();
        for i in 0..frames * 2 {
            match format {
                SampleFormat::Float => w.write_sample(i as f32 * 1e-4).unwrap(),
                SampleFormat::Int if bits == 8 => w.write_sample((i % 100) as i8).unwrap(),
                SampleFormat::Int => w.write_sample((i % 1000) as i32).unwrap(),
            }
        }
        w.finalize().unwrap();
    }

    #[test]
    fn accepts_contract_formats_and_rejects_8_bit_and_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.wav");
        for (bits, format) in [
            (16, SampleFormat::Int),
            (24, SampleFormat::Int),
            (32, SampleFormat::Int),
            (32, SampleFormat::Float),
        ] {
            write_wav(&p, bits, format, 8000);
            let info = check_wav(&p).unwrap();
            assert_eq!((info.channels, info.num_frames), (2, 8000));
            assert_eq!(info.duration_s, 0.5);
        }
        write_wav(&p, 8, SampleFormat::Int, 100);
        assert!(matches!(
            check_wav(&p),
            Err(WavError::UnsupportedIntBits { bits: 8 })
        ));
        write_wav(&p, 16, SampleFormat::Int, 8000);
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
        assert!(matches!(check_wav(&p), Err(WavError::Truncated { .. })));
        std::fs::write(&p, b"ID3 not a wav").unwrap();
        assert!(matches!(check_wav(&p), Err(WavError::NotWav(_))));
    }
}
