//! Decoding every WAV form the contract allows: RIFF PCM 16-, 24- or 32-bit integer, or
//! 32-bit float, any rate from 8 kHz, any channel count. Channels are mixed to mono by their
//! mean: one microphone per wheel is the usual set-up, and for a stereo pair the mean keeps
//! the common terrain sound while halving uncorrelated noise.

use std::io::Read;

use hound::{SampleFormat, WavReader};

use crate::recording::manifest::MIN_SAMPLE_RATE_HZ;

/// Decoded audio, mixed to mono, samples in [-1, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct WavAudio {
    pub sample_rate: u32,
    /// Channels in the file (the samples are their mono mix).
    pub channels: u16,
    pub samples: Vec<f32>,
}

impl WavAudio {
    pub fn duration_s(&self) -> f64 {
        self.samples.len() as f64 / self.sample_rate as f64
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WavError {
    #[error("not a RIFF/WAVE file or a malformed header: {0}")]
    Header(String),
    #[error("unsupported sample format: {bits}-bit {kind}; the contract allows PCM 16-, 24- or 32-bit integer, or 32-bit float")]
    UnsupportedFormat { bits: u16, kind: &'static str },
    #[error("sample rate {0} Hz is below the contract's minimum of 8000 Hz")]
    SampleRateTooLow(u32),
    #[error("no channels")]
    NoChannels,
    #[error("the data chunk is truncated or corrupt after {samples_read} samples: {message}")]
    Data {
        samples_read: usize,
        message: String,
    },
}

/// Checks the header of a WAV and returns its spec, without reading the samples.
pub fn check_spec(spec: hound::WavSpec) -> Result<hound::WavSpec, WavError> {
    let kind = match spec.sample_format {
        SampleFormat::Int => "integer",
        SampleFormat::Float => "float",
    };
    let allowed = matches!(
        (spec.sample_format, spec.bits_per_sample),
        (SampleFormat::Int, 16 | 24 | 32) | (SampleFormat::Float, 32)
    );
    if !allowed {
        return Err(WavError::UnsupportedFormat {
            bits: spec.bits_per_sample,
            kind,
        });
    }
    if spec.sample_rate < MIN_SAMPLE_RATE_HZ {
        return Err(WavError::SampleRateTooLow(spec.sample_rate));
    }
    if spec.channels == 0 {
        return Err(WavError::NoChannels);
    }
    Ok(spec)
}

/// Decodes a whole WAV stream to a mono mix.
pub fn decode_wav<R: Read>(reader: R) -> Result<WavAudio, WavError> {
    let mut wav = WavReader::new(reader).map_err(|e| WavError::Header(e.to_string()))?;
    let spec = check_spec(wav.spec())?;
    let samples = read_mono(&mut wav, None)?;
    Ok(WavAudio {
        sample_rate: spec.sample_rate,
        channels: spec.channels,
        samples,
    })
}

/// Reads up to `max_frames` sample frames (all when `None`) from the reader's position as a
/// mono mix in [-1, 1]. The spec must have passed [`check_spec`].
pub fn read_mono<R: Read>(
    wav: &mut WavReader<R>,
    max_frames: Option<usize>,
) -> Result<Vec<f32>, WavError> {
    let spec = wav.spec();
    let channels = spec.channels as usize;
    let limit = max_frames.map_or(usize::MAX, |n| n.saturating_mul(channels));
    let interleaved: Vec<f32> = match spec.sample_format {
        SampleFormat::Float => collect(wav.samples::<f32>().take(limit))?,
        SampleFormat::Int => {
            let scale = 1.0 / (1u64 << (spec.bits_per_sample - 1)) as f32;
            collect(
                wav.samples::<i32>()
                    .take(limit)
                    .map(|s| s.map(|v| v as f32 * scale)),
            )?
        }
    };
    if channels == 1 {
        return Ok(interleaved);
    }
    let inv = 1.0 / channels as f32;
    Ok(interleaved
        .chunks_exact(channels)
        .map(|frame| frame.iter().sum::<f32>() * inv)
        .collect())
}

fn collect(samples: impl Iterator<Item = hound::Result<f32>>) -> Result<Vec<f32>, WavError> {
    let mut out = Vec::with_capacity(samples.size_hint().0);
    for s in samples {
        out.push(s.map_err(|e| WavError::Data {
            samples_read: out.len(),
            message: e.to_string(),
        })?);
    }
    Ok(out)
}

/// Mono samples in [-1, 1] as a 16-bit PCM WAV file, the form every browser and player reads.
pub fn encode_mono_pcm16(sample_rate: u32, samples: &[f32]) -> Result<Vec<u8>, hound::Error> {
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate,
        bits_per_sample: 16,
        sample_format: SampleFormat::Int,
    };
    let mut bytes = std::io::Cursor::new(Vec::with_capacity(44 + 2 * samples.len()));
    let mut writer = hound::WavWriter::new(&mut bytes, spec)?;
    for &s in samples {
        writer.write_sample((s.clamp(-1.0, 1.0) * f32::from(i16::MAX)).round() as i16)?;
    }
    writer.finalize()?;
    Ok(bytes.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn write_wav(spec: hound::WavSpec, frames: &[[f64; 2]]) -> Vec<u8> {
        let mut buf = Cursor::new(Vec::new());
        let mut w = hound::WavWriter::new(&mut buf, spec).unwrap();
        for frame in frames {
            for &x in &frame[..spec.channels as usize] {
                match (spec.sample_format, spec.bits_per_sample) {
                    (SampleFormat::Float, _) => w.write_sample(x as f32).unwrap(),
                    (SampleFormat::Int, 8) => w.write_sample((x * 127.0) as i8).unwrap(),
                    (SampleFormat::Int, 16) => w.write_sample((x * 32767.0) as i16).unwrap(),
                    (SampleFormat::Int, bits) => w
                        .write_sample((x * ((1i64 << (bits - 1)) - 1) as f64) as i32)
                        .unwrap(),
                }
            }
        }
        w.finalize().unwrap();
        buf.into_inner()
    }

    fn spec(channels: u16, bits: u16, sample_format: SampleFormat) -> hound::WavSpec {
        hound::WavSpec {
            channels,
            sample_rate: 8_000,
            bits_per_sample: bits,
            sample_format,
        }
    }

    #[test]
    fn a_clip_encoded_as_pcm16_decodes_to_its_samples() {
        let samples = [0.0, 0.5, -0.5, 1.0, -1.0, 2.0];
        let bytes = encode_mono_pcm16(8_000, &samples).unwrap();
        let decoded = decode_wav(Cursor::new(bytes)).unwrap();
        assert_eq!((decoded.sample_rate, decoded.channels), (8_000, 1));
        // Out-of-range samples are clipped; the rest keep 16 bits.
        let expected = [0.0, 0.5, -0.5, 1.0, -1.0, 1.0];
        for (got, want) in decoded.samples.iter().zip(expected) {
            assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        }
    }

    #[test]
    fn every_allowed_form_decodes_to_the_same_signal() {
        let frames = [[0.5, -0.25], [-0.5, 0.25], [0.0, 1.0]];
        for (bits, format) in [
            (16, SampleFormat::Int),
            (24, SampleFormat::Int),
            (32, SampleFormat::Int),
            (32, SampleFormat::Float),
        ] {
            let audio = decode_wav(Cursor::new(write_wav(spec(2, bits, format), &frames))).unwrap();
            assert_eq!(
                (audio.channels, audio.sample_rate, audio.samples.len()),
                (2, 8_000, 3)
            );
            for (got, want) in audio.samples.iter().zip([0.125, -0.125, 0.5]) {
                assert!(
                    (got - want).abs() < 1e-4,
                    "{bits}-bit {format:?}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn eight_bit_and_low_rates_are_rejected() {
        let err = decode_wav(Cursor::new(write_wav(
            spec(1, 8, SampleFormat::Int),
            &[[0.0, 0.0]],
        )))
        .unwrap_err();
        assert!(
            matches!(err, WavError::UnsupportedFormat { bits: 8, .. }),
            "{err}"
        );
        let mut low = spec(1, 16, SampleFormat::Int);
        low.sample_rate = 4_000;
        assert!(matches!(
            decode_wav(Cursor::new(write_wav(low, &[[0.0, 0.0]]))),
            Err(WavError::SampleRateTooLow(4_000))
        ));
        assert!(matches!(
            decode_wav(Cursor::new(b"not a wav at all".to_vec())),
            Err(WavError::Header(_))
        ));
    }
}
