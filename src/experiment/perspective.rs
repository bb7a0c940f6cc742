//! The camera's own view for issue 17's "perspective vs bird's-eye view" (the paper: 41.89
//! against 56.53 mIoU): the same net trained on the same weak labels, drawn in the camera
//! image instead of the BEV grid. A pixel takes the label of the grid cell its ground point
//! falls in (`BevGrid::cell_lookup`), so both views learn from the same labelled ground; a
//! perspective prediction is read back at each cell's pixel (`BevGrid::pixel_lookup`), so
//! both are scored cell for cell on the same held-out BEV truth.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use image::imageops::FilterType;
use image::RgbImage;
use serde::Serialize;

use super::drives::{bundle_input, ExperimentError, PreparedDrive};
use super::segmentation::{bev_image, visibility};
use crate::geometry::{BevGrid, CameraModel};
use crate::preprocess::Artifacts;
use crate::segmentation::{Prediction, IGNORE};

/// Where a model sees a drive's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum View {
    /// The BEV grid the pipeline trains and serves in.
    #[default]
    Bev,
    /// The camera image, downscaled by [`PERSPECTIVE_DOWNSCALE`] on each side.
    Perspective,
}

/// The camera image's downscale per side in the perspective view: the contract camera's
/// 640 × 480 becomes 320 × 240, about twice the BEV's 200 × 200 pixels, so that a net's
/// cost per frame stays comparable while a far cell still gets a pixel of its own.
pub const PERSPECTIVE_DOWNSCALE: u32 = 2;

/// One drive's frames as a [`View`] shows them: images, labels and visibility in the view,
/// predictions back in the BEV grid.
pub(crate) struct DriveView {
    bev_visible: Arc<[bool]>,
    perspective: Option<Perspective>,
}

struct Perspective {
    size: (u32, u32),
    /// Per pixel, the visible BEV cell it sees.
    cell_of_pixel: Vec<Option<usize>>,
    /// Per BEV cell, the pixel holding its centre.
    pixel_of_cell: Vec<Option<usize>>,
    visible: Arc<[bool]>,
    /// The camera frames by frame index.
    frames: HashMap<usize, PathBuf>,
}

impl DriveView {
    pub(crate) fn new(
        view: View,
        drive: &PreparedDrive,
        artifacts: &Artifacts,
    ) -> Result<Self, ExperimentError> {
        let bev_visible = visibility(artifacts)?;
        let perspective = match view {
            View::Bev => None,
            View::Perspective => Some(Perspective::new(drive, artifacts, &bev_visible)?),
        };
        Ok(Self {
            bev_visible,
            perspective,
        })
    }

    /// Which of the view's pixels see labelled ground (and are predicted).
    pub(crate) fn visible(&self) -> Arc<[bool]> {
        match &self.perspective {
            None => self.bev_visible.clone(),
            Some(p) => p.visible.clone(),
        }
    }

    /// A kept frame's image in the view.
    pub(crate) fn image(
        &self,
        artifacts: &Artifacts,
        frame: usize,
    ) -> Result<RgbImage, ExperimentError> {
        let Some(p) = &self.perspective else {
            return bev_image(artifacts, frame);
        };
        let path = p.frames.get(&frame).ok_or_else(|| {
            ExperimentError::Other(format!("frame {frame}: not in the bundle's frames.csv"))
        })?;
        let camera = image::open(path)
            .map_err(|e| ExperimentError::Other(format!("{}: {e}", path.display())))?
            .into_rgb8();
        let (w, h) = p.size;
        Ok(image::imageops::resize(&camera, w, h, FilterType::Triangle))
    }

    /// A frame's BEV label image drawn in the view.
    pub(crate) fn labels(&self, bev_labels: Vec<u8>) -> Vec<u8> {
        match &self.perspective {
            None => bev_labels,
            Some(p) => p
                .cell_of_pixel
                .iter()
                .map(|cell| {
                    cell.and_then(|c| bev_labels.get(c).copied())
                        .unwrap_or(IGNORE)
                })
                .collect(),
        }
    }

    /// A prediction in the view as a BEV mask: each visible cell takes the class (and
    /// confidence) of the pixel holding its centre.
    pub(crate) fn to_bev(&self, prediction: Prediction, bev_size: (u32, u32)) -> Prediction {
        let Some(p) = &self.perspective else {
            return prediction;
        };
        let read = |cell: usize, visible: bool| match (visible, p.pixel_of_cell[cell]) {
            (true, Some(pixel)) => (prediction.classes[pixel], prediction.confidence[pixel]),
            _ => (IGNORE, 0.0),
        };
        let (classes, confidence) = self
            .bev_visible
            .iter()
            .enumerate()
            .map(|(cell, &visible)| read(cell, visible))
            .unzip();
        Prediction {
            width: bev_size.0,
            height: bev_size.1,
            classes,
            confidence,
        }
    }
}

impl Perspective {
    fn new(
        drive: &PreparedDrive,
        artifacts: &Artifacts,
        bev_visible: &[bool],
    ) -> Result<Self, ExperimentError> {
        let input = bundle_input(&drive.bundle_dir())?;
        let frames = input
            .frames
            .into_iter()
            .map(|f| (f.index, f.path))
            .collect();
        Ok(Self::from_geometry(
            &artifacts.manifest.bev,
            &input.manifest.camera_model(),
            bev_visible,
            frames,
        ))
    }

    fn from_geometry(
        grid: &BevGrid,
        camera: &CameraModel,
        bev_visible: &[bool],
        frames: HashMap<usize, PathBuf>,
    ) -> Self {
        let size = (
            camera.width / PERSPECTIVE_DOWNSCALE,
            camera.height / PERSPECTIVE_DOWNSCALE,
        );
        let cell_of_pixel: Vec<Option<usize>> = grid
            .cell_lookup(camera, size)
            .into_iter()
            .map(|cell| cell.filter(|&c| bev_visible.get(c).copied().unwrap_or(false)))
            .collect();
        let pixel_of_cell = grid
            .pixel_lookup(camera)
            .into_iter()
            .map(|pixel| pixel.map(|(u, v)| downscaled_pixel(u, v, size)))
            .collect();
        let visible = cell_of_pixel.iter().map(Option::is_some).collect();
        Self {
            size,
            cell_of_pixel,
            pixel_of_cell,
            visible,
            frames,
        }
    }
}

/// The row-major index of the pixel of a `size` image downscaled by
/// [`PERSPECTIVE_DOWNSCALE`] that holds the camera position (u, v).
fn downscaled_pixel(u: f64, v: f64, (width, height): (u32, u32)) -> usize {
    let s = PERSPECTIVE_DOWNSCALE as f64;
    let col = (((u + 0.5) / s).floor().max(0.0) as u32).min(width - 1);
    let row = (((v + 0.5) / s).floor().max(0.0) as u32).min(height - 1);
    (row * width + col) as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::tests::example_camera;
    use crate::simulate::gt::CONTRACT_BEV;

    #[test]
    fn labels_drawn_in_perspective_come_back_to_their_cells() {
        let (grid, camera) = (CONTRACT_BEV, example_camera());
        let visible: Vec<bool> = grid
            .pixel_lookup(&camera)
            .iter()
            .map(Option::is_some)
            .collect();
        let view = DriveView {
            bev_visible: visible.clone().into(),
            perspective: Some(Perspective::from_geometry(
                &grid,
                &camera,
                &visible,
                HashMap::new(),
            )),
        };
        // Stripes of five classes across the grid, four cells wide: what a path's labels
        // and a terrain's edges look like at the scale of a cell.
        let w = grid.width();
        let bev: Vec<u8> = (0..w * grid.height())
            .map(|c| match visible[c] {
                true => ((c % w / 4) % 5) as u8,
                false => IGNORE,
            })
            .collect();
        let drawn = view.labels(bev.clone());
        assert_eq!(drawn.len(), 320 * 240);
        let seen = view.visible();
        assert!(drawn
            .iter()
            .zip(seen.iter())
            .all(|(&l, &s)| (l != IGNORE) == s));
        // A net that predicts the drawn labels exactly, read back in the grid.
        let prediction = Prediction {
            width: 320,
            height: 240,
            confidence: drawn.iter().map(|&l| f32::from(l != IGNORE)).collect(),
            classes: drawn,
        };
        let back = view.to_bev(prediction, (w as u32, grid.height() as u32));
        let (mut same, mut scored) = (0, 0);
        for (b, t) in back.classes.iter().zip(&bev) {
            if *t != IGNORE && *b != IGNORE {
                scored += 1;
                same += usize::from(b == t);
            }
        }
        let cells = bev.iter().filter(|&&t| t != IGNORE).count();
        assert!(
            scored as f64 > 0.99 * cells as f64,
            "{scored} of {cells} cells read back"
        );
        assert!(
            same as f64 > 0.9 * scored as f64,
            "{same} of {scored} cells kept their label"
        );
    }

    #[test]
    fn a_camera_position_falls_in_the_downscaled_pixel_that_covers_it() {
        let size = (320, 240);
        // Camera pixel centres 0 and 1 are halves of downscaled pixel 0; 2 starts pixel 1.
        assert_eq!(downscaled_pixel(0.0, 0.0, size), 0);
        assert_eq!(downscaled_pixel(1.0, 1.0, size), 0);
        assert_eq!(downscaled_pixel(2.0, 0.0, size), 1);
        assert_eq!(downscaled_pixel(0.0, 2.0, size), 320);
        // The contract's edges (−0.5 and width − 0.5) stay inside.
        assert_eq!(downscaled_pixel(-0.5, -0.5, size), 0);
        assert_eq!(downscaled_pixel(639.5, 479.5, size), 320 * 240 - 1);
    }
}
