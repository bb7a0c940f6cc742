//! Color constancy per recording. A camera with fixed exposure and white balance sees the same
//! ground darker and warmer at dusk than by day: a global gain per channel, in linear light.
//! A model therefore scales each recording's frames by one gain per channel so that the mean
//! color of the ground the recording sees matches the mean of its training recordings (gray
//! world over a whole drive). Per drive and not per frame: a frame of asphalt alone must stay
//! darker than one of gravel alone, but every drive sees a mix of terrains, so the drive's
//! mean moves with the light and hardly with the terrain.

use image::RgbImage;
use serde::{Deserialize, Serialize};

/// Gains are kept within [1 / MAX_GAIN, MAX_GAIN]: 5 stops either way covers dusk; beyond
/// that the frame is nearly black or white and a gain only amplifies noise.
const MAX_GAIN: f32 = 32.0;

/// The sRGB transfer function's inverse (IEC 61966-2-1): sRGB [0, 1] → linear light.
pub fn srgb_to_linear(s: f32) -> f32 {
    if s <= 0.040_45 {
        s / 12.92
    } else {
        ((s + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear light → sRGB [0, 1] (clamped).
pub fn linear_to_srgb(l: f32) -> f32 {
    let l = l.clamp(0.0, 1.0);
    if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

fn u8_to_linear(v: u8) -> f32 {
    srgb_to_linear(v as f32 / 255.0)
}

fn linear_to_u8(l: f32) -> u8 {
    (linear_to_srgb(l) * 255.0).round().clamp(0.0, 255.0) as u8
}

/// The mean linear color of the ground pixels seen so far (pixels outside `visible` are not
/// ground and do not count).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GroundColor {
    sum: [f64; 3],
    pixels: u64,
}

impl GroundColor {
    /// Adds a frame's visible pixels. `visible` shorter than the image counts only its cells.
    pub fn add(&mut self, image: &RgbImage, visible: &[bool]) {
        let table: [f32; 256] = std::array::from_fn(|v| u8_to_linear(v as u8));
        for (p, _) in image.pixels().zip(visible).filter(|(_, v)| **v) {
            for (sum, &v) in self.sum.iter_mut().zip(&p.0) {
                *sum += table[v as usize] as f64;
            }
            self.pixels += 1;
        }
    }

    /// Adds everything `other` has seen.
    pub fn merge(&mut self, other: &GroundColor) {
        for (a, b) in self.sum.iter_mut().zip(other.sum) {
            *a += b;
        }
        self.pixels += other.pixels;
    }

    /// The mean linear RGB, `None` before any ground pixel or when a channel is black.
    pub fn mean(&self) -> Option<LinearRgb> {
        if self.pixels == 0 {
            return None;
        }
        let mean = self.sum.map(|s| (s / self.pixels as f64) as f32);
        mean.iter()
            .all(|&m| m > 0.0 && m.is_finite())
            .then_some(LinearRgb(mean))
    }
}

/// The mean linear color of each class's pixels, labelled or predicted. The ratio of one
/// class's color under two lights is the ratio of the lights whatever else the drives see, so
/// gains fitted class by class ([`ColorGains::toward_classes`]) do not move with the mix of
/// terrains the way a whole drive's mean does.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassColors(Vec<GroundColor>);

impl ClassColors {
    pub fn new(num_classes: usize) -> Self {
        Self(vec![GroundColor::default(); num_classes])
    }

    /// Adds each pixel of `image` to the class `classes` gives it (row-major; a value past
    /// the class count, such as the ignore label, is skipped).
    pub fn add(&mut self, image: &RgbImage, classes: &[u8]) {
        let table: [f32; 256] = std::array::from_fn(|v| u8_to_linear(v as u8));
        for (p, &class) in image.pixels().zip(classes) {
            let Some(color) = self.0.get_mut(class as usize) else {
                continue;
            };
            for (sum, &v) in color.sum.iter_mut().zip(&p.0) {
                *sum += table[v as usize] as f64;
            }
            color.pixels += 1;
        }
    }

    /// Each class's mean (`None` for a class with no pixel or a black channel).
    pub fn means(&self) -> Vec<Option<LinearRgb>> {
        self.0.iter().map(GroundColor::mean).collect()
    }
}

/// A mean color in linear light, [0, 1] per channel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinearRgb(pub [f32; 3]);

/// One gain per channel in linear light, applied to whole frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorGains([f32; 3]);

impl ColorGains {
    pub const IDENTITY: ColorGains = ColorGains([1.0; 3]);

    /// The gains that move a recording whose ground averages `recording` to `reference`.
    pub fn toward(reference: LinearRgb, recording: LinearRgb) -> Self {
        Self(std::array::from_fn(|c| {
            (reference.0[c] / recording.0[c]).clamp(1.0 / MAX_GAIN, MAX_GAIN)
        }))
    }

    /// The gains that move the classes seen in `recording` to their colors in `reference`:
    /// per channel the geometric mean of the classes' ratios, each class weighted by its pixels
    /// in `recording`. `None` when no class has a color in both.
    pub fn toward_classes(
        reference: &[Option<LinearRgb>],
        recording: &ClassColors,
    ) -> Option<Self> {
        let mut log_sum = [0f64; 3];
        let mut weight = 0f64;
        for (reference, seen) in reference.iter().zip(&recording.0) {
            let (Some(r), Some(m)) = (reference, seen.mean()) else {
                continue;
            };
            let w = seen.pixels as f64;
            for (c, sum) in log_sum.iter_mut().enumerate() {
                *sum += w * (r.0[c] as f64 / m.0[c] as f64).ln();
            }
            weight += w;
        }
        (weight > 0.0).then(|| {
            Self(log_sum.map(|s| ((s / weight).exp() as f32).clamp(1.0 / MAX_GAIN, MAX_GAIN)))
        })
    }

    /// These gains kept within `factor` of `center` either way, channel by channel.
    pub fn within(self, center: ColorGains, factor: f32) -> Self {
        Self(std::array::from_fn(|c| {
            self.0[c].clamp(center.0[c] / factor, center.0[c] * factor)
        }))
    }

    pub fn gains(&self) -> [f32; 3] {
        self.0
    }

    pub fn is_identity(&self) -> bool {
        *self == Self::IDENTITY
    }

    /// Scales `image` in place (through one 256-entry table per channel).
    pub fn apply(&self, image: &mut RgbImage) {
        if self.is_identity() {
            return;
        }
        let tables: [[u8; 256]; 3] = self
            .0
            .map(|g| std::array::from_fn(|v| linear_to_u8(u8_to_linear(v as u8) * g)));
        for p in image.pixels_mut() {
            for (c, v) in p.0.iter_mut().enumerate() {
                *v = tables[c][*v as usize];
            }
        }
    }

    /// `image` scaled, as a new image (the input unchanged).
    pub fn applied(&self, image: &RgbImage) -> RgbImage {
        let mut out = image.clone();
        self.apply(&mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn srgb_round_trips_every_value() {
        for v in 0..=255u8 {
            assert_eq!(linear_to_u8(u8_to_linear(v)), v);
        }
    }

    #[test]
    fn ground_color_averages_only_visible_pixels() {
        let image = RgbImage::from_fn(
            2,
            1,
            |x, _| if x == 0 { Rgb([255; 3]) } else { Rgb([0; 3]) },
        );
        let mut color = GroundColor::default();
        color.add(&image, &[true, false]);
        assert_eq!(color.mean(), Some(LinearRgb([1.0; 3])));
        let mut empty = GroundColor::default();
        empty.add(&image, &[false, false]);
        assert_eq!(empty.mean(), None);
        empty.merge(&color);
        assert_eq!(empty.mean(), color.mean());
    }

    #[test]
    fn gains_undo_a_global_linear_gain() {
        // A day frame, and the same frame under light 4 times dimmer and warmer.
        let day = RgbImage::from_fn(16, 16, |x, y| {
            Rgb([
                (40 + 9 * x) as u8,
                (60 + 8 * y) as u8,
                (90 + 4 * x + 3 * y) as u8,
            ])
        });
        let dim = [0.35f32, 0.26, 0.24];
        let mut dusk = day.clone();
        ColorGains(dim).apply(&mut dusk);
        let visible = vec![true; 256];
        let mean = |im: &RgbImage| {
            let mut c = GroundColor::default();
            c.add(im, &visible);
            c.mean().unwrap()
        };
        let gains = ColorGains::toward(mean(&day), mean(&dusk));
        for (g, d) in gains.gains().iter().zip(dim) {
            assert!((g * d - 1.0).abs() < 0.03, "gain {g} for dimming {d}");
        }
        let restored = gains.applied(&dusk);
        let worst = restored
            .pixels()
            .zip(day.pixels())
            .flat_map(|(a, b)| (0..3).map(move |c| (a.0[c] as i32 - b.0[c] as i32).abs()))
            .max()
            .unwrap();
        // 8-bit quantisation of the dim frame loses up to a few levels.
        assert!(worst <= 4, "worst channel error {worst}");
    }

    #[test]
    fn class_gains_undo_the_light_whatever_the_mix_of_classes() {
        // Two classes, dark and bright; the day drive sees mostly the dark one, the dusk drive
        // (a third of the light, bluer) mostly the bright one.
        let drive = |dark_share: f32, light: [f32; 3]| {
            let image = RgbImage::from_fn(10, 10, |x, _| {
                let base = if (x as f32) < 10.0 * dark_share {
                    [0.05f32, 0.06, 0.04]
                } else {
                    [0.5, 0.45, 0.3]
                };
                Rgb(std::array::from_fn(|c| linear_to_u8(base[c] * light[c])))
            });
            let classes: Vec<u8> = (0..100)
                .map(|i| u8::from((i % 10) as f32 >= 10.0 * dark_share))
                .collect();
            (image, classes)
        };
        let (day, day_classes) = drive(0.8, [1.0; 3]);
        let (dusk, dusk_classes) = drive(0.2, [0.3, 0.33, 0.4]);
        let mut reference = ClassColors::new(2);
        reference.add(&day, &day_classes);
        let mut seen = ClassColors::new(3);
        seen.add(&dusk, &dusk_classes);
        let gains = ColorGains::toward_classes(&reference.means(), &seen).unwrap();
        for (g, light) in gains.gains().iter().zip([0.3f32, 0.33, 0.4]) {
            assert!((g * light - 1.0).abs() < 0.05, "gain {g} for light {light}");
        }
        // A whole-drive mean reads the change of mix as a change of light.
        let mean = |im: &RgbImage| {
            let mut c = GroundColor::default();
            c.add(im, &[true; 100]);
            c.mean().unwrap()
        };
        let gray_world = ColorGains::toward(mean(&day), mean(&dusk));
        assert!((gray_world.gains()[0] * 0.3 - 1.0).abs() > 0.3);
        assert_eq!(ColorGains::toward_classes(&[None, None], &seen), None);
    }

    #[test]
    fn within_keeps_each_channel_near_its_center() {
        let center = ColorGains([1.0, 2.0, 4.0]);
        let kept = ColorGains([0.2, 2.5, 9.0]).within(center, 1.5);
        assert_eq!(kept.gains(), [1.0 / 1.5, 2.5, 6.0]);
    }

    #[test]
    fn gains_are_bounded_and_identity_leaves_frames_alone() {
        let g = ColorGains::toward(LinearRgb([0.5; 3]), LinearRgb([1e-6, 0.5, 1.0]));
        assert_eq!(g.gains(), [MAX_GAIN, 1.0, 0.5]);
        let image = RgbImage::from_fn(3, 3, |x, y| Rgb([x as u8 * 80, y as u8 * 80, 7]));
        assert_eq!(ColorGains::IDENTITY.applied(&image), image);
        assert!(ColorGains::toward(LinearRgb([0.2; 3]), LinearRgb([0.2; 3])).is_identity());
    }
}
