//! Scoring the service's outputs (clip assignments, masks, weak labels, the map, a route)
//! against one ground-truth folder, section by section, into one report.
//!
//! The clip matching comes first: masks, weak labels and the map are scored through the
//! cluster → class matching found on all scored clips. The purity ≥ 0.9 scores use their own
//! matching on those clips.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use super::ground_truth::{GreyImage, Truth, TruthError};
use super::metrics::{
    score_clustering, score_map, score_route, ClusteringScores, MapScores, Matching, MetricError,
    RouteScores, SegmentationAccumulator, SegmentationScores, WeakLabelScores,
};
use crate::planning::{ClassGrid, CostTable};

/// Clips of at least this purity form the "pure" subset.
pub const PURE_CLIP_THRESHOLD: f64 = 0.9;

/// One element of the contract's `GET /v1/clusterings/{id}/assignments`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assignment {
    pub recording_id: String,
    pub clip_index: usize,
    pub t_start: f64,
    pub t_end: f64,
    pub cluster: usize,
}

/// The contract's `POST /v1/routes` answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouteAnswer {
    pub path: Vec<[f64; 2]>,
    #[serde(default)]
    pub length_m: Option<f64>,
    #[serde(default)]
    pub cost: Option<f64>,
}

/// Why a section could not be scored.
#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error("the assignments hold {0} recordings ({1}); say which one the gt folder is for")]
    SeveralRecordings(usize, String),
    #[error("no assignment matches a ground-truth clip (recording {0:?})")]
    NoMatchingClips(Option<String>),
    #[error("assignment for clip {clip_index} appears twice")]
    DuplicateClip { clip_index: usize },
    #[error("frame {frame_index}: {source}")]
    Mask {
        frame_index: usize,
        source: MetricError,
    },
    #[error(
        "frame {frame_index}: the mask is {got_w} x {got_h}, the ground truth {want_w} x {want_h}"
    )]
    MaskSize {
        frame_index: usize,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("the ground truth has no dense masks (simulate with --dense-gt)")]
    NoDenseGt,
    #[error(transparent)]
    Truth(#[from] TruthError),
    #[error("frame {frame_index}: fetching the prediction: {source}")]
    Source {
        frame_index: usize,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(transparent)]
    Metric(#[from] MetricError),
}

/// Clip scores on all matched clips and on the pure ones.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClipReport {
    pub recording_id: Option<String>,
    pub all: ClusteringScores,
    pub pure: Option<ClusteringScores>,
    /// Ground-truth clips with no assignment (e.g. skipped by the service).
    pub missing_clips: usize,
    /// Assignments whose clip index the ground truth does not have.
    pub extra_assignments: usize,
}

/// Scores clip assignments of one recording against `gt/clips.csv` by clip index.
pub fn score_clips(
    gt: &Truth,
    assignments: &[Assignment],
    recording_id: Option<&str>,
) -> Result<ClipReport, EvaluateError> {
    let recording_id = match recording_id {
        Some(id) => Some(id.to_string()),
        None => single_recording(assignments)?,
    };
    let mut by_clip = BTreeMap::new();
    for a in assignments.iter().filter(|a| {
        recording_id
            .as_deref()
            .is_none_or(|id| a.recording_id == id)
    }) {
        if by_clip.insert(a.clip_index, a.cluster).is_some() {
            return Err(EvaluateError::DuplicateClip {
                clip_index: a.clip_index,
            });
        }
    }
    let num_classes = gt.classes().len();
    let (mut predicted, mut truth) = (Vec::new(), Vec::new());
    let (mut pure_predicted, mut pure_truth) = (Vec::new(), Vec::new());
    let mut missing_clips = 0;
    for clip in &gt.gt.clips {
        let Some(cluster) = by_clip.remove(&clip.clip_index) else {
            missing_clips += 1;
            continue;
        };
        predicted.push(cluster);
        truth.push(clip.class as usize);
        if clip.purity >= PURE_CLIP_THRESHOLD {
            pure_predicted.push(cluster);
            pure_truth.push(clip.class as usize);
        }
    }
    if predicted.is_empty() {
        return Err(EvaluateError::NoMatchingClips(recording_id));
    }
    let all = score_clustering(&predicted, &truth, num_classes)?;
    let pure = if pure_predicted.is_empty() {
        None
    } else {
        Some(score_clustering(&pure_predicted, &pure_truth, num_classes)?)
    };
    Ok(ClipReport {
        recording_id,
        all,
        pure,
        missing_clips,
        extra_assignments: by_clip.len(),
    })
}

fn single_recording(assignments: &[Assignment]) -> Result<Option<String>, EvaluateError> {
    let ids: BTreeSet<&str> = assignments
        .iter()
        .map(|a| a.recording_id.as_str())
        .collect();
    match ids.len() {
        0 => Ok(None),
        1 => Ok(ids.first().map(|s| s.to_string())),
        n => Err(EvaluateError::SeveralRecordings(
            n,
            ids.into_iter().collect::<Vec<_>>().join(", "),
        )),
    }
}

/// Segmentation scores plus how many ground-truth masks had no prediction.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MaskReport {
    #[serde(flatten)]
    pub scores: SegmentationScores,
    pub missing_masks: usize,
}

/// Where predicted per-frame masks come from: `Ok(None)` when there is none for a frame.
pub trait MaskSource {
    type Error: std::error::Error + Send + Sync + 'static;
    fn mask(&mut self, frame_index: usize) -> Result<Option<GreyImage>, Self::Error>;
}

/// Scores every frame's predicted mask against its dense ground-truth mask.
pub fn score_masks<S: MaskSource>(
    gt: &Truth,
    matching: &Matching,
    source: &mut S,
) -> Result<MaskReport, EvaluateError> {
    let mut acc = SegmentationAccumulator::new(matching.clone());
    let mut missing = 0;
    let mut any_truth = false;
    for (position, frame) in gt.frames().iter().enumerate() {
        let Some(truth) = gt.mask(position)? else {
            continue;
        };
        any_truth = true;
        let Some(predicted) = fetch(source, frame.frame_index)? else {
            missing += 1;
            continue;
        };
        check_size(frame.frame_index, &predicted, &truth)?;
        acc.add(&predicted.pixels, &truth.pixels)
            .map_err(|source| EvaluateError::Mask {
                frame_index: frame.frame_index,
                source,
            })?;
    }
    if !any_truth {
        return Err(EvaluateError::NoDenseGt);
    }
    Ok(MaskReport {
        scores: acc.finish(),
        missing_masks: missing,
    })
}

/// Scores weak (path) label masks against the dense ground truth.
pub fn score_weak_labels<S: MaskSource>(
    gt: &Truth,
    matching: &Matching,
    source: &mut S,
) -> Result<WeakLabelScores, EvaluateError> {
    let mut scores = WeakLabelScores::default();
    let mut any_truth = false;
    for (position, frame) in gt.frames().iter().enumerate() {
        let Some(truth) = gt.mask(position)? else {
            continue;
        };
        any_truth = true;
        let Some(labels) = fetch(source, frame.frame_index)? else {
            continue;
        };
        check_size(frame.frame_index, &labels, &truth)?;
        scores
            .add(&labels.pixels, &truth.pixels, matching)
            .map_err(|source| EvaluateError::Mask {
                frame_index: frame.frame_index,
                source,
            })?;
    }
    if !any_truth {
        return Err(EvaluateError::NoDenseGt);
    }
    Ok(scores)
}

fn fetch<S: MaskSource>(
    source: &mut S,
    frame_index: usize,
) -> Result<Option<GreyImage>, EvaluateError> {
    source.mask(frame_index).map_err(|e| EvaluateError::Source {
        frame_index,
        source: Box::new(e),
    })
}

fn check_size(
    frame_index: usize,
    predicted: &GreyImage,
    truth: &GreyImage,
) -> Result<(), EvaluateError> {
    if (predicted.width, predicted.height) == (truth.width, truth.height) {
        return Ok(());
    }
    Err(EvaluateError::MaskSize {
        frame_index,
        got_w: predicted.width,
        got_h: predicted.height,
        want_w: truth.width,
        want_h: truth.height,
    })
}

/// Map accuracy on known cells against the ground-truth world raster.
pub fn score_predicted_map(gt: &Truth, map: &ClassGrid, matching: &Matching) -> MapScores {
    score_map(map, &gt.world, matching)
}

/// A route's ground-truth cost over the ground-truth optimum with per-class costs.
pub fn score_route_answer(
    gt: &Truth,
    route: &RouteAnswer,
    class_costs: &CostTable,
) -> Result<RouteScores, EvaluateError> {
    Ok(score_route(&route.path, &gt.world, class_costs)?)
}

/// Everything that was scored; sections not given are absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Report {
    pub gt: String,
    pub classes: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clips: Option<ClipReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub masks: Option<MaskReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weak_labels: Option<WeakLabelScores>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map: Option<MapScores>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub route: Option<RouteScores>,
}

impl Report {
    /// A plain-text table of the scores, one metric per line.
    pub fn to_table(&self) -> String {
        let mut rows: Vec<(String, String)> = Vec::new();
        let pct = |v: f64| format!("{:.2} %", 100.0 * v);
        if let Some(c) = &self.clips {
            rows.push(("clips scored".into(), c.all.clips.to_string()));
            rows.push(("clip accuracy (Hungarian)".into(), pct(c.all.accuracy)));
            rows.push(("clip NMI (arithmetic)".into(), format!("{:.4}", c.all.nmi)));
            if let Some(p) = &c.pure {
                rows.push((
                    format!("clips with purity >= {PURE_CLIP_THRESHOLD}"),
                    p.clips.to_string(),
                ));
                rows.push(("  accuracy".into(), pct(p.accuracy)));
                rows.push(("  NMI".into(), format!("{:.4}", p.nmi)));
            }
            let matching: Vec<String> = c
                .all
                .matching
                .cluster_to_class
                .iter()
                .enumerate()
                .map(|(k, class)| {
                    let name = class
                        .and_then(|i| self.classes.get(i))
                        .map_or("-", String::as_str);
                    format!("{k}->{name}")
                })
                .collect();
            rows.push(("cluster -> class".into(), matching.join(" ")));
        }
        if let Some(m) = &self.masks {
            rows.push(("masks scored".into(), m.scores.masks.to_string()));
            rows.push(("mask pixel accuracy".into(), pct(m.scores.pixel_accuracy)));
            rows.push(("mIoU".into(), pct(m.scores.miou)));
            for (i, iou) in m.scores.per_class_iou.iter().enumerate() {
                let name = self
                    .classes
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| i.to_string());
                rows.push((format!("  IoU {name}"), iou.map_or_else(|| "-".into(), pct)));
            }
        }
        if let Some(w) = &self.weak_labels {
            rows.push(("weak-label recall".into(), pct(w.recall)));
        }
        if let Some(m) = &self.map {
            rows.push(("map accuracy (known cells)".into(), pct(m.accuracy)));
            rows.push(("map coverage".into(), pct(m.coverage)));
        }
        if let Some(r) = &self.route {
            let not_traversable = || "not traversable".to_string();
            rows.push((
                "route GT cost".into(),
                r.route_cost
                    .map_or_else(not_traversable, |c| format!("{c:.3}")),
            ));
            rows.push(("optimal GT cost".into(), format!("{:.3}", r.optimal_cost)));
            rows.push((
                "route cost ratio".into(),
                r.ratio.map_or_else(|| "-".into(), |v| format!("{v:.4}")),
            ));
        }
        let width = rows
            .iter()
            .map(|(k, _)| k.chars().count())
            .max()
            .unwrap_or(0);
        let mut out = format!("evaluation against {}\n", self.gt);
        for (k, v) in rows {
            out.push_str(&format!("{k:<width$}  {v}\n"));
        }
        out
    }
}
