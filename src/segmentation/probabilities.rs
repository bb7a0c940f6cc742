//! Per-class softmax probabilities of a frame, for the map's Bayesian fusion (which needs the
//! whole distribution, not only the predicted class and its confidence).

use image::RgbImage;
use tch::{Device, Kind, Tensor};

use super::augment::normalise_image;
use super::{SegmentationError, SegmentationModel};

impl SegmentationModel {
    /// Softmax over the K classes of every pixel, class-major (K × H × W, row-major).
    pub fn class_probabilities(
        &self,
        image: &RgbImage,
        visible: &[bool],
    ) -> Result<Vec<f32>, SegmentationError> {
        let (w, h) = image.dimensions();
        if w == 0 || h == 0 {
            return Err(SegmentationError::EmptyImage {
                width: w,
                height: h,
            });
        }
        if visible.len() != (w * h) as usize {
            return Err(SegmentationError::VisibilitySize {
                width: w,
                height: h,
                visible: visible.len(),
            });
        }
        let chw = normalise_image(image, visible);
        tch::no_grad(|| {
            let xs = self.input(
                Tensor::f_from_slice(&chw)?
                    .f_view([1, 3, h as i64, w as i64])?
                    .f_to_device(self.device())?,
            )?;
            let probs = self.net.forward_t(&xs, false).f_softmax(1, Kind::Float)?;
            Ok(Vec::try_from(
                probs.f_to_device(Device::Cpu)?.f_flatten(0, -1)?,
            )?)
        })
    }
}
