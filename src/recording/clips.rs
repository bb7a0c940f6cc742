//! The contract's clip rule: clip k covers [start + k·L, start + (k + 1)·L); a last,
//! incomplete clip is dropped.

/// The time span of one audio clip, in seconds on the recording's clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClipSpan {
    pub index: usize,
    pub t_start: f64,
    pub t_end: f64,
    /// First sample of the clip in the WAV, and the number of samples.
    pub first_sample: usize,
    pub num_samples: usize,
}

impl ClipSpan {
    pub fn t_mid(&self) -> f64 {
        0.5 * (self.t_start + self.t_end)
    }

    /// The contract skips clips "outside the trajectory's time span"; a clip is kept when its
    /// whole span lies inside [t_first_pose, t_last_pose], so that every instant of it has a pose.
    pub fn within(&self, t_first: f64, t_last: f64) -> bool {
        self.t_start >= t_first && self.t_end <= t_last
    }
}

/// Every complete clip of an audio stream of `total_samples` at `sample_rate` Hz starting at
/// `start_time`, for clips of `clip_seconds`. Sample k of clip c is WAV sample
/// `first_sample + k`, where `first_sample = round(c · L · rate)`; a clip is complete when all
/// its samples exist.
pub fn clip_spans(
    start_time: f64,
    sample_rate: u32,
    total_samples: usize,
    clip_seconds: f64,
) -> Vec<ClipSpan> {
    assert!(
        clip_seconds > 0.0 && sample_rate > 0,
        "validated by the caller"
    );
    let rate = sample_rate as f64;
    let num_samples = (clip_seconds * rate).round() as usize;
    let mut spans = Vec::new();
    for index in 0.. {
        let first_sample = (index as f64 * clip_seconds * rate).round() as usize;
        // Clip k ends at start + (k + 1)·L; it is complete when that instant is within the audio.
        let end_sample = ((index + 1) as f64 * clip_seconds * rate).round() as usize;
        if end_sample > total_samples || num_samples == 0 {
            break;
        }
        spans.push(ClipSpan {
            index,
            t_start: start_time + index as f64 * clip_seconds,
            t_end: start_time + (index + 1) as f64 * clip_seconds,
            first_sample,
            num_samples: end_sample - first_sample,
        });
    }
    spans
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clips_follow_the_contract_rule() {
        // 1.2 s at 44.1 kHz: two complete 0.5 s clips, the last 0.2 s dropped.
        let spans = clip_spans(100.0, 44_100, 52_920, 0.5);
        assert_eq!(spans.len(), 2);
        assert_eq!((spans[0].t_start, spans[0].t_end), (100.0, 100.5));
        assert_eq!((spans[1].t_start, spans[1].t_end), (100.5, 101.0));
        assert_eq!(
            (spans[1].first_sample, spans[1].num_samples),
            (22_050, 22_050)
        );
        assert_eq!(spans[1].t_mid(), 100.75);
    }

    #[test]
    fn an_exact_multiple_keeps_the_last_clip() {
        assert_eq!(clip_spans(0.0, 8_000, 8_000, 0.5).len(), 2);
        assert_eq!(clip_spans(0.0, 8_000, 7_999, 0.5).len(), 1);
        assert!(clip_spans(0.0, 8_000, 100, 0.5).is_empty());
    }
}
