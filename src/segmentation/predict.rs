//! Inference: a BEV image (any size) in, per pixel the most likely cluster and its softmax
//! probability out, [`IGNORE`] / 0 where the camera does not see the ground; and the PNGs the
//! service returns: the contract's mask (8-bit grey, W × H, cluster index, 255 unseen), a
//! color overlay for people and a confidence image (max softmax × 255).

use std::io::Cursor;

use image::{GrayImage, ImageFormat, Rgb, RgbImage};
use tch::{Device, Kind, Tensor};

use super::augment::normalise_image;
use super::labels::IGNORE;
use super::train::SegmentationModel;
use super::SegmentationError;
use crate::vision::BevImage;

/// A predicted mask.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    pub width: u32,
    pub height: u32,
    /// Row-major cluster index, [`IGNORE`] where not visible.
    pub classes: Vec<u8>,
    /// Row-major max softmax probability, 0 where not visible.
    pub confidence: Vec<f32>,
}

fn check_input(image: &RgbImage, visible: &[bool]) -> Result<(), SegmentationError> {
    let (width, height) = image.dimensions();
    if width == 0 || height == 0 {
        return Err(SegmentationError::EmptyImage { width, height });
    }
    if visible.len() != (width * height) as usize {
        return Err(SegmentationError::VisibilitySize {
            width,
            height,
            visible: visible.len(),
        });
    }
    Ok(())
}

impl SegmentationModel {
    /// The mask of one BEV image; pixels outside `visible` are [`IGNORE`].
    pub fn predict(
        &self,
        image: &RgbImage,
        visible: &[bool],
    ) -> Result<Prediction, SegmentationError> {
        let mut out = self.predict_batch(&[(image, visible)])?;
        out.pop().ok_or(SegmentationError::NoSamples)
    }

    /// The mask of a warped frame.
    pub fn predict_bev(&self, bev: &BevImage) -> Result<Prediction, SegmentationError> {
        self.predict(&bev.rgb, &bev.visible)
    }

    /// The median wall time of one frame's prediction, in ms: `runs` timed batches of
    /// `batch` frames each (taken in turn from `frames`) after `warmup` untimed ones. The
    /// speed benchmark and the experiments time a net by this one rule.
    pub fn median_ms_per_frame(
        &self,
        frames: &[(&RgbImage, &[bool])],
        batch: usize,
        (warmup, runs): (usize, usize),
    ) -> Result<f64, SegmentationError> {
        if frames.is_empty() || batch == 0 || runs == 0 {
            return Err(SegmentationError::NoSamples);
        }
        let mut next = frames.iter().copied().cycle();
        let mut times_ms = Vec::with_capacity(runs);
        for run in 0..warmup + runs {
            let inputs: Vec<(&RgbImage, &[bool])> = next.by_ref().take(batch).collect();
            let start = std::time::Instant::now();
            std::hint::black_box(self.predict_batch(&inputs)?);
            if run >= warmup {
                times_ms.push(start.elapsed().as_secs_f64() * 1e3 / batch as f64);
            }
        }
        times_ms.sort_by(f64::total_cmp);
        Ok(times_ms[times_ms.len() / 2])
    }

    /// Masks of several images of one size, run as one batch.
    pub fn predict_batch(
        &self,
        inputs: &[(&RgbImage, &[bool])],
    ) -> Result<Vec<Prediction>, SegmentationError> {
        let Some(&(first, _)) = inputs.first() else {
            return Ok(Vec::new());
        };
        let (w, h) = first.dimensions();
        let mut chw = Vec::with_capacity(inputs.len() * 3 * (w * h) as usize);
        for (index, &(image, visible)) in inputs.iter().enumerate() {
            check_input(image, visible)?;
            if image.dimensions() != (w, h) {
                return Err(SegmentationError::SampleSize {
                    index,
                    width: image.width(),
                    height: image.height(),
                    labels: visible.len(),
                    expected_width: w,
                    expected_height: h,
                });
            }
            chw.extend(normalise_image(image, visible));
        }
        let n = inputs.len() as i64;
        let (confidence, classes) = tch::no_grad(|| -> Result<_, SegmentationError> {
            let xs = self.input(
                Tensor::f_from_slice(&chw)?
                    .f_view([n, 3, h as i64, w as i64])?
                    .f_to_device(self.device())?,
            )?;
            let probs = self.net.forward_t(&xs, false).f_softmax(1, Kind::Float)?;
            let (conf, classes) = probs.f_max_dim(1, false)?;
            let conf: Vec<f32> = Vec::try_from(conf.f_to_device(Device::Cpu)?.f_flatten(0, -1)?)?;
            let classes: Vec<i64> =
                Vec::try_from(classes.f_to_device(Device::Cpu)?.f_flatten(0, -1)?)?;
            Ok((conf, classes))
        })?;
        let per = (w * h) as usize;
        Ok(inputs
            .iter()
            .enumerate()
            .map(|(i, &(_, visible))| {
                let range = i * per..(i + 1) * per;
                let mut p = Prediction {
                    width: w,
                    height: h,
                    classes: classes[range.clone()].iter().map(|&c| c as u8).collect(),
                    confidence: confidence[range].to_vec(),
                };
                for (j, _) in visible.iter().enumerate().filter(|(_, v)| !**v) {
                    p.classes[j] = IGNORE;
                    p.confidence[j] = 0.0;
                }
                p
            })
            .collect())
    }
}

/// The clusters' colors: the maps' palette (cycling after twelve), so that a mask, a map and
/// the dashboard color a cluster alike.
pub fn palette(cluster: u8) -> [u8; 3] {
    crate::palette::cluster_color(cluster as usize)
}

/// The contract's mask PNG: 8-bit grey, W × H, cluster index per pixel, 255 unseen.
pub fn mask_png(p: &Prediction) -> Result<Vec<u8>, SegmentationError> {
    grey_png(p.width, p.height, p.classes.clone())
}

/// Max softmax × 255 as 8-bit grey (0 unseen).
pub fn confidence_png(p: &Prediction) -> Result<Vec<u8>, SegmentationError> {
    let pixels = p
        .confidence
        .iter()
        .map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    grey_png(p.width, p.height, pixels)
}

/// The clusters' colors, half blended over `base` (the BEV image) when given; black unseen.
pub fn color_png(p: &Prediction, base: Option<&RgbImage>) -> Result<Vec<u8>, SegmentationError> {
    let base = base.filter(|b| b.dimensions() == (p.width, p.height));
    let image = RgbImage::from_fn(p.width, p.height, |x, y| {
        let i = (y * p.width + x) as usize;
        let c = p.classes[i];
        if c == IGNORE {
            return Rgb([0, 0, 0]);
        }
        let color = palette(c);
        match base {
            Some(b) => {
                let under = b.get_pixel(x, y).0;
                Rgb([0, 1, 2].map(|k| ((color[k] as u16 + under[k] as u16) / 2) as u8))
            }
            None => Rgb(color),
        }
    });
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, ImageFormat::Png)?;
    Ok(out.into_inner())
}

fn grey_png(width: u32, height: u32, pixels: Vec<u8>) -> Result<Vec<u8>, SegmentationError> {
    let n = pixels.len();
    let image =
        GrayImage::from_raw(width, height, pixels).ok_or(SegmentationError::VisibilitySize {
            width,
            height,
            visible: n,
        })?;
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, ImageFormat::Png)?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prediction() -> Prediction {
        Prediction {
            width: 3,
            height: 2,
            classes: vec![0, 1, IGNORE, 2, 4, IGNORE],
            confidence: vec![0.5, 1.0, 0.0, 0.25, 0.9, 0.0],
        }
    }

    #[test]
    fn mask_png_is_grey_w_by_h_with_the_class_indices() {
        let png = mask_png(&prediction()).unwrap();
        let image = image::load_from_memory(&png).unwrap();
        assert_eq!(image.color(), image::ColorType::L8);
        assert_eq!((image.width(), image.height()), (3, 2));
        assert_eq!(image.into_luma8().into_raw(), prediction().classes);
    }

    #[test]
    fn confidence_and_color_pngs_decode() {
        let conf = image::load_from_memory(&confidence_png(&prediction()).unwrap())
            .unwrap()
            .into_luma8();
        assert_eq!(conf.into_raw(), vec![128, 255, 0, 64, 230, 0]);
        let color = image::load_from_memory(&color_png(&prediction(), None).unwrap())
            .unwrap()
            .into_rgb8();
        assert_eq!(color.get_pixel(1, 0).0, palette(1));
        assert_eq!(color.get_pixel(2, 0).0, [0, 0, 0]);
    }
}
