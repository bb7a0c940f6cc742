//! Map self-training labels ([`PseudoLabels::Map`]): the model's predictions on a
//! recording's training frames are fused into that recording's map, and every frame is
//! labelled again from it, so one world cell has one label in all the frames that see it. A
//! cell seen up close by some frames thereby corrects the far, blurred views of others, which
//! a frame's own confident predictions cannot.
//!
//! Each recording gets a map of its own (its poses are in its own world frame), fused with
//! confidence-weighted votes (Bayes fusion needs the full softmax, which training does not
//! keep, so it is fused by confidence instead). Weak labels keep their pixels; frames without
//! a pose keep only their weak labels.
//!
//! [`PseudoLabels::Map`]: crate::segmentation::PseudoLabels::Map

use std::collections::HashMap;

use nalgebra::Point3;

use super::fusion::{bev_pixel_ground, FrameLabels, Fusion, MapBuilder, MapError, MapParams};
use crate::geometry::BevGrid;
use crate::planning::{ClassGrid, UNKNOWN_CLASS};
use crate::segmentation::{
    ConfidentPredictions, Prediction, PseudoLabeller, PseudoLabels, SegSample, SegmentationError,
    SelfTraining, IGNORE,
};

/// A [`PseudoLabeller`] that labels every seen pixel with its world cell's class in the map
/// fused from the recording's predictions.
#[derive(Debug)]
pub struct MapConsensus {
    params: MapParams,
    bev: BevGrid,
    num_classes: usize,
    /// `base_link` ground position of every BEV pixel centre, row-major.
    pixel_ground: Vec<(f64, f64)>,
    builders: HashMap<usize, MapBuilder>,
    maps: HashMap<usize, ClassGrid>,
}

fn map_error(e: MapError) -> SegmentationError {
    SegmentationError::PseudoLabels(format!("map: {e}"))
}

impl MapConsensus {
    /// A labeller for frames on `bev` whose predictions have `num_classes` classes; the maps
    /// are fused with `params` (Bayes fusion by confidence).
    pub fn new(params: MapParams, bev: &BevGrid, num_classes: usize) -> Result<Self, MapError> {
        let params = MapParams {
            fusion: match params.fusion {
                Fusion::Bayes => Fusion::Confidence,
                other => other,
            },
            ..params
        };
        // Checks the parameters, the grid and the class count once, up front.
        MapBuilder::new(params, bev, num_classes)?;
        Ok(Self {
            params,
            bev: *bev,
            num_classes,
            pixel_ground: bev_pixel_ground(bev),
            builders: HashMap::new(),
            maps: HashMap::new(),
        })
    }

    /// Finishes the recordings' maps once every prediction is in.
    fn finish_maps(&mut self) -> Result<(), SegmentationError> {
        for (recording, builder) in self.builders.drain() {
            self.maps
                .insert(recording, builder.finish().map_err(map_error)?.grid);
        }
        Ok(())
    }
}

impl PseudoLabeller for MapConsensus {
    fn observe(
        &mut self,
        _: usize,
        sample: &SegSample,
        prediction: &Prediction,
    ) -> Result<(), SegmentationError> {
        let Some(pose) = &sample.pose else {
            return Ok(());
        };
        let builder = match self.builders.entry(sample.recording) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(
                MapBuilder::new(self.params, &self.bev, self.num_classes).map_err(map_error)?,
            ),
        };
        builder
            .add_frame(
                pose,
                FrameLabels {
                    mask: &prediction.classes,
                    probabilities: None,
                    confidence: Some(&prediction.confidence),
                },
            )
            .map_err(map_error)
    }

    fn labels(&mut self, _: usize, sample: &SegSample) -> Result<Vec<u8>, SegmentationError> {
        if !self.builders.is_empty() {
            self.finish_maps()?;
        }
        let (Some(pose), Some(map)) = (&sample.pose, self.maps.get(&sample.recording)) else {
            return Ok(sample.labels.clone());
        };
        let georef = map.georef();
        let labels = sample
            .labels
            .iter()
            .zip(sample.visible.iter())
            .zip(&self.pixel_ground)
            .map(|((&weak, &visible), &(x, y))| {
                if weak != IGNORE || !visible {
                    return weak;
                }
                let world = pose * Point3::new(x, y, 0.0);
                match georef.cell_at(world.x, world.y).map(|cell| map.class(cell)) {
                    Some(class) if class != UNKNOWN_CLASS => class,
                    _ => IGNORE,
                }
            })
            .collect();
        Ok(labels)
    }
}

/// The labeller `self_training` asks for, for frames on `bev` (map labels fused with the
/// default map parameters).
pub fn self_training_labeller(
    self_training: &SelfTraining,
    bev: &BevGrid,
    num_classes: i64,
) -> Result<Box<dyn PseudoLabeller>, MapError> {
    Ok(match self_training.labels {
        PseudoLabels::Confident => {
            Box::new(ConfidentPredictions::new(self_training.min_confidence))
        }
        PseudoLabels::Map => {
            let k = usize::try_from(num_classes).map_err(|_| MapError::BadNumClasses(0))?;
            Box::new(MapConsensus::new(MapParams::default(), bev, k)?)
        }
    })
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use image::RgbImage;

    use super::*;
    use crate::geometry::Pose;

    /// A 10 × 10 BEV of 0.1 m ahead of the robot (x 0–1 m, y ±0.5 m).
    fn bev() -> BevGrid {
        BevGrid {
            x_min_m: 0.0,
            x_max_m: 1.0,
            y_min_m: -0.5,
            y_max_m: 0.5,
            resolution_m: 0.1,
        }
    }

    fn sample(labels: Vec<u8>, pose: Option<Pose>) -> SegSample {
        SegSample {
            image: RgbImage::new(10, 10),
            labels,
            visible: vec![true; 100].into(),
            recording: 0,
            pose,
        }
    }

    fn prediction(classes: Vec<u8>, confidence: f32) -> Prediction {
        Prediction {
            width: 10,
            height: 10,
            confidence: vec![confidence; classes.len()],
            classes,
        }
    }

    fn params() -> MapParams {
        MapParams {
            resolution_m: 0.1,
            ..MapParams::default()
        }
    }

    #[test]
    fn a_cell_gets_the_label_of_the_surer_frame_in_every_frame_that_sees_it() {
        let mut consensus = MapConsensus::new(params(), &bev(), 2).unwrap();
        let at = |x: f64| Some(Pose::translation(x, 0.0, 0.0));
        // Frame 0 at the origin predicts class 1 everywhere, surely; frame 1, 0.5 m on, sees
        // the far half of frame 0's ground (and 0.5 m more) as class 0, unsurely.
        let weak = vec![IGNORE; 100];
        let frames = [
            (sample(weak.clone(), at(0.0)), prediction(vec![1; 100], 0.9)),
            (sample(weak.clone(), at(0.5)), prediction(vec![0; 100], 0.6)),
        ];
        for (i, (s, p)) in frames.iter().enumerate() {
            consensus.observe(i, s, p).unwrap();
        }
        let first = consensus.labels(0, &frames[0].0).unwrap();
        let second = consensus.labels(1, &frames[1].0).unwrap();
        // Frame 0 keeps its own class everywhere; frame 1 takes class 1 on the ground both
        // saw (its BEV rows 5–9: x 0–0.5 m ahead of it) and keeps class 0 beyond.
        assert!(first.iter().all(|&l| l == 1), "{first:?}");
        for (pixel, &label) in second.iter().enumerate() {
            let row = pixel / 10;
            assert_eq!(label, if row >= 5 { 1 } else { 0 }, "pixel {pixel}");
        }
    }

    #[test]
    fn weak_labels_unseen_pixels_and_frames_without_pose_keep_their_labels() {
        let mut consensus = MapConsensus::new(params(), &bev(), 3).unwrap();
        let mut weak = vec![IGNORE; 100];
        weak[55] = 2;
        let mut s = sample(weak.clone(), Some(Pose::identity()));
        let mut visible = vec![true; 100];
        visible[0] = false;
        s.visible = Arc::from(visible);
        let mut p = prediction(vec![1; 100], 0.95);
        p.classes[0] = IGNORE;
        let no_pose = sample(weak.clone(), None);
        consensus.observe(0, &s, &p).unwrap();
        consensus.observe(1, &no_pose, &p).unwrap();
        let labels = consensus.labels(0, &s).unwrap();
        assert_eq!(labels[55], 2, "the weak label stays");
        assert_eq!(labels[0], IGNORE, "an unseen pixel stays unlabelled");
        assert_eq!(labels.iter().filter(|&&l| l == 1).count(), 98);
        assert_eq!(consensus.labels(1, &no_pose).unwrap(), weak);
    }
}
