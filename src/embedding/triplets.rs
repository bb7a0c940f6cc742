//! Visual triplets: the self-supervision of the audio embedding (Zürn et al. 2020, §III-C).
//!
//! Each clip's audio is paired with the visual embedding of the terrain patch the wheel drove
//! over. An audio triplet `(anchor, positive, negative)` is formed in *visual* space: clips that
//! look alike should sound alike, clips that look different should sound different. The anchor
//! is drawn uniformly at random; how the positive and negative are chosen is the
//! [`TripletMechanism`], the paper's ablation. The names read "how the positive is chosen /
//! how the negative is chosen", where *distance* means by distance to the anchor in visual
//! embedding space and *cluster* means by membership of a visual k-means cluster:
//!
//! - `nearest_different_cluster` (the paper's best): positive = the anchor's nearest
//!   neighbour; negative = a random clip of a different visual cluster.
//! - `random`: positive and negative are random clips other than the anchor (the floor).
//! - `cluster_cluster`: positive random from the anchor's cluster, negative random from another.
//! - `distance_distance` (the default): positive = nearest neighbour; negative = random among
//!   the farthest decile of clips from the anchor (at least one). Our choice: the single
//!   farthest clip is nearly always one of a few outliers, which would make almost every
//!   negative the same clip. Why the default: a visual k-means that confuses two terrains
//!   makes one negative in ten or so share the anchor's terrain, and the triplet loss then
//!   pulls that terrain apart; the farthest decile almost never does (docs/embedding.md:
//!   SE-R 84.8 → 94.3 % clip accuracy on six worlds, the worst 72.6 → 81.0 %).
//! - `nearest_random`: positive = nearest neighbour; negative = any other clip at random. No
//!   visual k-means: every pair of terrains is contrasted, at the price of a negative of the
//!   anchor's own terrain about once in K draws (docs/embedding.md measures it).
//! - `cluster_distance`: positive random from the anchor's cluster; negative = the anchor's
//!   nearest clip outside its cluster (the hardest negative the clustering allows). Our reading
//!   of the paper: clusters decide *which* clips may be positive or negative, distance picks
//!   the negative among those allowed.
//! - `ground_truth`: positive random of the anchor's true class, negative random of another
//!   class. It needs labels and is for evaluation only: the upper bound of triplet quality.
//!
//! Clips without a visual embedding (no patch in view) take no part; the triplets name clips by
//! their index in the input. Sampling uses `rand_chacha::ChaCha8Rng` seeded per call, so the same
//! inputs and seed give the same triplets.

use std::borrow::Cow;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::clustering::nearest::nearest_in_row;
use crate::clustering::{fit_kmeans, ClusteringError, KMeansParams, NeighbourIndex};

/// How positives and negatives are chosen (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TripletMechanism {
    NearestDifferentCluster,
    Random,
    ClusterCluster,
    #[default]
    DistanceDistance,
    ClusterDistance,
    NearestRandom,
    GroundTruth,
}

impl TripletMechanism {
    /// Every mechanism, in the order of the paper's ablation.
    pub const ALL: [Self; 7] = [
        Self::NearestDifferentCluster,
        Self::Random,
        Self::ClusterCluster,
        Self::DistanceDistance,
        Self::ClusterDistance,
        Self::NearestRandom,
        Self::GroundTruth,
    ];

    /// The name used in parameters and reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::NearestDifferentCluster => "nearest_different_cluster",
            Self::Random => "random",
            Self::ClusterCluster => "cluster_cluster",
            Self::DistanceDistance => "distance_distance",
            Self::ClusterDistance => "cluster_distance",
            Self::NearestRandom => "nearest_random",
            Self::GroundTruth => "ground_truth",
        }
    }

    /// The mechanism of a name as [`TripletMechanism::name`] writes it.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Whether the mechanism groups clips by visual k-means cluster.
    pub fn uses_visual_clusters(self) -> bool {
        matches!(
            self,
            Self::NearestDifferentCluster | Self::ClusterCluster | Self::ClusterDistance
        )
    }

    /// Whether the mechanism picks a positive or negative by visual distance.
    pub fn uses_distances(self) -> bool {
        matches!(
            self,
            Self::NearestDifferentCluster
                | Self::DistanceDistance
                | Self::ClusterDistance
                | Self::NearestRandom
        )
    }

    fn positive_in_group(self) -> bool {
        matches!(
            self,
            Self::ClusterCluster | Self::ClusterDistance | Self::GroundTruth
        )
    }

    fn negative_outside_group(self) -> bool {
        self.uses_visual_clusters() || self == Self::GroundTruth
    }
}

/// Up to this many embedded clips, the farthest decile of every clip is computed once instead
/// of at every draw (redrawn triplets would otherwise recompute every distance every epoch).
const FARTHEST_CACHE_MAX_POINTS: usize = 6000;

/// Three clip indices: the anchor, a clip that should sound like it, one that should not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Triplet {
    pub anchor: usize,
    pub positive: usize,
    pub negative: usize,
}

/// Parameters of triplet forming.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TripletParams {
    pub mechanism: TripletMechanism,
    /// Number of triplets to form (per epoch when they are redrawn).
    pub count: usize,
    /// Draw fresh triplets every epoch (seeded by `seed` and the epoch) instead of training on
    /// one fixed set: on a fixed set of one triplet per clip the triplet loss reached exactly 0
    /// by epoch 40 of 100 (docs/results/clustering-15min-se-r.md), after which it taught nothing.
    pub redraw_each_epoch: bool,
    /// Seed of the anchor, positive and negative draws.
    pub seed: u64,
    /// The visual k-means (used by the cluster-based mechanisms); `k` is the dataset's K.
    pub kmeans: KMeansParams,
    /// A nearest-neighbour positive must have been heard at least this long before or after
    /// its anchor (clips of other recordings always qualify); 0 (the default, the paper's)
    /// allows any clip. The nearest patch is usually the next clip, driven at the same speed;
    /// a gap of 5 s decorrelates their speeds but did not raise the clustering accuracy on
    /// four drives (docs/embedding.md), so it is an option, not the default.
    pub positive_min_gap_s: f64,
    /// Compare patch features by direction: L2-normalise them before the visual k-means and
    /// the nearest neighbours (the default; absent in versions saved before it, which did not).
    #[serde(default)]
    pub normalize_visual: bool,
    /// A nearest-neighbour positive must have been driven at a speed at least this far from
    /// its anchor's (m/s); 0 (the default) allows any. The wheel's sound moves with speed, so
    /// positives at other speeds teach the embedding to hear the ground, not the speed.
    pub positive_min_speed_diff_m_s: f64,
}

impl Default for TripletParams {
    fn default() -> Self {
        Self {
            mechanism: TripletMechanism::default(),
            count: 10_000,
            redraw_each_epoch: true,
            seed: 0,
            kmeans: KMeansParams::default(),
            positive_min_gap_s: 0.0,
            normalize_visual: NORMALIZE_VISUAL,
            positive_min_speed_diff_m_s: 0.0,
        }
    }
}

/// Whether patch features are L2-normalised for triplet forming by default: EfficientNet's
/// pooled features differ in length more than in direction between looks of one terrain, and
/// the visual k-means on raw features merged asphalt with gravel on two of three new worlds,
/// so those terrains were never each other's negatives (docs/embedding.md).
pub const NORMALIZE_VISUAL: bool = true;

/// The embeddings scaled to unit length (a zero vector stays zero).
pub fn unit_rows(embeddings: &[Option<Vec<f32>>]) -> Vec<Option<Vec<f32>>> {
    embeddings
        .iter()
        .map(|e| {
            e.as_ref().map(|v| {
                let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                if norm > 0.0 {
                    v.iter().map(|x| x / norm).collect()
                } else {
                    v.clone()
                }
            })
        })
        .collect()
}

/// When a clip was heard: its recording (any index that tells recordings apart), the middle
/// of its span, seconds, and the robot's ground speed over it when odometry gave one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClipTime {
    pub recording: usize,
    pub t_mid_s: f64,
    pub speed_m_s: Option<f64>,
}

impl ClipTime {
    /// Whether `other` may be `self`'s positive under `gap`: heard at least `min_gap_s` apart
    /// and driven at speeds at least `min_speed_diff_m_s` apart (unknown speeds never are).
    fn apart(&self, other: &ClipTime, gap: &PositiveGap) -> bool {
        let in_time = self.recording != other.recording
            || (self.t_mid_s - other.t_mid_s).abs() >= gap.min_gap_s;
        let in_speed = gap.min_speed_diff_m_s <= 0.0
            || matches!((self.speed_m_s, other.speed_m_s),
                (Some(a), Some(b)) if (a - b).abs() >= gap.min_speed_diff_m_s);
        in_time && in_speed
    }
}

/// Positives kept apart from their anchors in time and in speed: `times[c]` is clip `c`'s.
#[derive(Debug, Clone, PartialEq)]
pub struct PositiveGap {
    pub times: Vec<ClipTime>,
    pub min_gap_s: f64,
    /// 0 allows any speed.
    pub min_speed_diff_m_s: f64,
}

impl PositiveGap {
    fn is_active(&self) -> bool {
        self.min_gap_s > 0.0 || self.min_speed_diff_m_s > 0.0
    }
}

impl TripletParams {
    /// The pipeline's triplets for clips whose visual embeddings are `visual` and a dataset of
    /// `k` terrains: the default mechanism and seed, one triplet per clip with a patch per
    /// epoch, the visual k-means at K = `k`.
    pub fn for_clips(visual: &[Option<Vec<f32>>], k: usize) -> Self {
        let defaults = Self::default();
        Self {
            count: visual.iter().filter(|v| v.is_some()).count().max(1),
            kmeans: KMeansParams {
                seed: defaults.seed,
                ..KMeansParams::with_k(k)
            },
            ..defaults
        }
    }
}

/// Why triplets cannot be formed or scored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TripletError {
    #[error("no clip has a visual embedding")]
    NoEmbeddings,
    #[error("clip {clip}: visual embedding has {found} dimensions, expected {expected}")]
    RaggedEmbedding {
        clip: usize,
        expected: usize,
        found: usize,
    },
    #[error("clip {clip}: visual embedding has zero dimensions")]
    ZeroDimensions { clip: usize },
    #[error("clip {clip}: visual embedding has a non-finite value at dimension {dim}")]
    NonFinite { clip: usize, dim: usize },
    #[error("{labels} ground-truth labels for {clips} clips")]
    LabelCount { labels: usize, clips: usize },
    #[error("{times} clip times for {clips} clips")]
    TimeCount { times: usize, clips: usize },
    #[error("the positive gap must be finite and at least 0 s, not {0}")]
    InvalidGap(f64),
    #[error("the positive speed difference must be finite and at least 0 m/s, not {0}")]
    InvalidSpeedDiff(f64),
    #[error("mechanism `{}` needs ground-truth labels", mechanism.name())]
    MissingLabels { mechanism: TripletMechanism },
    #[error("mechanism `{}` has no eligible anchor: {reason}", mechanism.name())]
    NoEligibleAnchor {
        mechanism: TripletMechanism,
        reason: &'static str,
    },
    #[error("triplet {triplet} names clip {clip}, but there are {labels} labels")]
    ClipOutOfRange {
        triplet: usize,
        clip: usize,
        labels: usize,
    },
    #[error("no triplets to score")]
    NoTriplets,
    #[error("visual clustering: {0}")]
    Clustering(#[from] ClusteringError),
}

/// What an anchor's positive and negative draws need, computed once per distinct anchor.
#[derive(Debug, Clone, Default)]
struct AnchorNeighbours {
    nearest: Option<usize>,
    /// Farthest decile, excluding the nearest neighbour.
    farthest: Vec<usize>,
    nearest_outside_group: Option<usize>,
}

/// Forms triplets of one mechanism over one set of clips. Building it does the expensive,
/// seed-independent work once (the visual k-means, the neighbour index), so several triplet
/// counts or seeds can be drawn from it.
#[derive(Debug, Clone)]
pub struct TripletFormer {
    mechanism: TripletMechanism,
    /// Clip index of each embedded point.
    clips: Vec<usize>,
    num_clips: usize,
    index: NeighbourIndex,
    /// Group (visual cluster or true class) of each point, when the mechanism groups.
    groups: Option<Vec<usize>>,
    /// Points of each group.
    members: Vec<Vec<usize>>,
    /// Neighbour data of every point, computed once when it is small (one or two indices a
    /// point): triplets redrawn every epoch then cost no new distance computations.
    cached: Option<Vec<AnchorNeighbours>>,
    /// Times of the points (not clips) when positives must be apart from their anchors.
    gap: Option<(Vec<ClipTime>, PositiveGap)>,
}

impl TripletFormer {
    /// `embeddings[c]` is clip `c`'s visual embedding, `None` without a patch; `labels[c]` is
    /// its true class, needed only by [`TripletMechanism::GroundTruth`].
    pub fn new(
        embeddings: &[Option<Vec<f32>>],
        labels: Option<&[usize]>,
        mechanism: TripletMechanism,
        kmeans: &KMeansParams,
    ) -> Result<Self, TripletError> {
        Self::build(embeddings, labels, mechanism, kmeans, None)
    }

    /// As [`TripletFormer::new`], with nearest-neighbour positives at least `gap.min_gap_s`
    /// from their anchors in time; an anchor with no such clip takes its plain nearest.
    pub fn apart(
        embeddings: &[Option<Vec<f32>>],
        labels: Option<&[usize]>,
        mechanism: TripletMechanism,
        kmeans: &KMeansParams,
        gap: &PositiveGap,
    ) -> Result<Self, TripletError> {
        if gap.times.len() != embeddings.len() {
            return Err(TripletError::TimeCount {
                times: gap.times.len(),
                clips: embeddings.len(),
            });
        }
        if !(gap.min_gap_s.is_finite() && gap.min_gap_s >= 0.0) {
            return Err(TripletError::InvalidGap(gap.min_gap_s));
        }
        if !(gap.min_speed_diff_m_s.is_finite() && gap.min_speed_diff_m_s >= 0.0) {
            return Err(TripletError::InvalidSpeedDiff(gap.min_speed_diff_m_s));
        }
        Self::build(embeddings, labels, mechanism, kmeans, Some(gap))
    }

    fn build(
        embeddings: &[Option<Vec<f32>>],
        labels: Option<&[usize]>,
        mechanism: TripletMechanism,
        kmeans: &KMeansParams,
        gap: Option<&PositiveGap>,
    ) -> Result<Self, TripletError> {
        if let Some(labels) = labels {
            if labels.len() != embeddings.len() {
                return Err(TripletError::LabelCount {
                    labels: labels.len(),
                    clips: embeddings.len(),
                });
            }
        }
        let (clips, points) = embedded_points(embeddings)?;
        let index = NeighbourIndex::new(&points)?;
        let groups = if mechanism.uses_visual_clusters() {
            Some(fit_kmeans(&points, kmeans)?.assignments)
        } else if mechanism == TripletMechanism::GroundTruth {
            let labels = labels.ok_or(TripletError::MissingLabels { mechanism })?;
            Some(clips.iter().map(|&c| labels[c]).collect())
        } else {
            None
        };
        let mut members: Vec<Vec<usize>> = Vec::new();
        for (point, &g) in groups.iter().flatten().enumerate() {
            if members.len() <= g {
                members.resize(g + 1, Vec::new());
            }
            members[g].push(point);
        }
        let mut former = Self {
            mechanism,
            clips,
            num_clips: embeddings.len(),
            index,
            groups,
            members,
            cached: None,
            gap: None,
        };
        former.gap = gap.filter(|g| g.is_active()).map(|g| {
            (
                former.clips.iter().map(|&c| g.times[c]).collect(),
                PositiveGap {
                    times: Vec::new(),
                    ..g.clone()
                },
            )
        });
        // The farthest decile is n / 10 indices a point: kept for drives of a few thousand
        // clips (29 MB at the bound), computed per draw for bigger datasets.
        if mechanism.uses_distances()
            && (mechanism != TripletMechanism::DistanceDistance
                || former.index.len() <= FARTHEST_CACHE_MAX_POINTS)
        {
            let all: Vec<usize> = (0..former.index.len()).collect();
            former.cached = Some(former.compute_neighbours(&all));
        }
        Ok(former)
    }

    pub fn mechanism(&self) -> TripletMechanism {
        self.mechanism
    }

    /// Visual k-means cluster of each clip (`None` without an embedding), for the
    /// cluster-based mechanisms.
    pub fn visual_clusters(&self) -> Option<Vec<Option<usize>>> {
        if !self.mechanism.uses_visual_clusters() {
            return None;
        }
        let groups = self.groups.as_ref()?;
        let mut per_clip = vec![None; self.num_clips];
        for (&clip, &g) in self.clips.iter().zip(groups) {
            per_clip[clip] = Some(g);
        }
        Some(per_clip)
    }

    /// Draws `count` triplets with `seed`.
    pub fn form(&self, count: usize, seed: u64) -> Result<Vec<Triplet>, TripletError> {
        let eligible = self.eligible_anchors()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let anchors: Vec<usize> = (0..count)
            .map(|_| eligible[rng.random_range(0..eligible.len())])
            .collect();
        let neighbours = self.anchor_neighbours(&anchors);
        anchors
            .iter()
            .map(|&a| {
                let (positive, negative) = self.draw_pair(a, &neighbours[a], &mut rng);
                Ok(Triplet {
                    anchor: self.clips[a],
                    positive: self.clips[positive],
                    negative: self.clips[negative],
                })
            })
            .collect()
    }

    fn group_of(&self, point: usize) -> usize {
        self.groups.as_ref().map_or(0, |g| g[point])
    }

    /// Points that can be anchors: their group must hold another point when the positive
    /// comes from it, and some point must lie outside it when the negative does.
    fn eligible_anchors(&self) -> Result<Vec<usize>, TripletError> {
        let n = self.index.len();
        let mechanism = self.mechanism;
        let none = |reason| Err(TripletError::NoEligibleAnchor { mechanism, reason });
        if n < 3 {
            return none("fewer than 3 clips have a visual embedding");
        }
        let eligible: Vec<usize> = (0..n)
            .filter(|&p| {
                let size = self.members[..].get(self.group_of(p)).map_or(n, Vec::len);
                (!mechanism.positive_in_group() || size >= 2)
                    && (!mechanism.negative_outside_group() || size < n)
            })
            .collect();
        if eligible.is_empty() {
            return none("no group has both a second member and a clip outside it");
        }
        Ok(eligible)
    }

    /// Neighbour data for each distinct anchor (indexed by point; empty for non-anchors).
    fn anchor_neighbours(&self, anchors: &[usize]) -> Cow<'_, [AnchorNeighbours]> {
        if let Some(cached) = &self.cached {
            return Cow::Borrowed(cached);
        }
        Cow::Owned(self.compute_neighbours(anchors))
    }

    fn compute_neighbours(&self, anchors: &[usize]) -> Vec<AnchorNeighbours> {
        let mut out = vec![AnchorNeighbours::default(); self.index.len()];
        if !self.mechanism.uses_distances() {
            return out;
        }
        let mut distinct = anchors.to_vec();
        distinct.sort_unstable();
        distinct.dedup();
        let computed = self
            .index
            .map_queries(&distinct, |a, dists| self.neighbours_of(a, dists));
        for (&a, n) in distinct.iter().zip(computed) {
            out[a] = n;
        }
        out
    }

    /// `dists` are the squared distances from `a` to every point.
    fn neighbours_of(&self, a: usize, dists: &[f32]) -> AnchorNeighbours {
        use TripletMechanism as M;
        let mut out = AnchorNeighbours::default();
        if matches!(
            self.mechanism,
            M::NearestDifferentCluster | M::DistanceDistance | M::NearestRandom
        ) {
            out.nearest = self
                .gap
                .as_ref()
                .and_then(|(times, gap)| {
                    nearest_in_row(a, dists, |j| times[a].apart(&times[j], gap))
                })
                .or_else(|| nearest_in_row(a, dists, |_| true))
                .map(|n| n.index);
        }
        if self.mechanism == M::DistanceDistance {
            let mut others: Vec<usize> = (0..dists.len())
                .filter(|&j| j != a && Some(j) != out.nearest)
                .collect();
            // Farthest first; ties by index so the set does not depend on the sort.
            others.sort_by(|&i, &j| dists[j].total_cmp(&dists[i]).then(i.cmp(&j)));
            let decile = (dists.len() - 1).div_ceil(10).max(1).min(others.len());
            others.truncate(decile);
            out.farthest = others;
        }
        if self.mechanism == M::ClusterDistance {
            let g = self.group_of(a);
            out.nearest_outside_group =
                nearest_in_row(a, dists, |j| self.group_of(j) != g).map(|n| n.index);
        }
        out
    }

    fn draw_pair(
        &self,
        a: usize,
        neighbours: &AnchorNeighbours,
        rng: &mut ChaCha8Rng,
    ) -> (usize, usize) {
        use TripletMechanism as M;
        let n = self.index.len();
        // Eligibility guarantees each `unwrap_or` fallback is never needed; they keep the
        // draw total without panicking.
        let positive = match self.mechanism {
            M::NearestDifferentCluster | M::DistanceDistance | M::NearestRandom => {
                neighbours.nearest.unwrap_or(a)
            }
            M::Random => random_except(n, &[a], rng),
            M::ClusterCluster | M::ClusterDistance | M::GroundTruth => self.random_in_group(a, rng),
        };
        let negative = match self.mechanism {
            M::Random | M::NearestRandom => random_except(n, &[a, positive], rng),
            M::DistanceDistance => neighbours
                .farthest
                .get(rng.random_range(0..neighbours.farthest.len().max(1)))
                .copied()
                .unwrap_or(a),
            M::ClusterDistance => neighbours.nearest_outside_group.unwrap_or(a),
            M::NearestDifferentCluster | M::ClusterCluster | M::GroundTruth => {
                self.random_outside_group(a, rng)
            }
        };
        (positive, negative)
    }

    /// A uniformly random other point of `a`'s group (which holds at least two).
    fn random_in_group(&self, a: usize, rng: &mut ChaCha8Rng) -> usize {
        let group = &self.members[self.group_of(a)];
        let last = group.len() - 1;
        // Draw among all but the last member; if that is `a`, the last stands in for it.
        let pick = group[rng.random_range(0..last)];
        if pick == a {
            group[last]
        } else {
            pick
        }
    }

    /// A uniformly random point outside `a`'s group (which is not everything).
    fn random_outside_group(&self, a: usize, rng: &mut ChaCha8Rng) -> usize {
        let g = self.group_of(a);
        let outside = self.index.len() - self.members[g].len();
        let mut r = rng.random_range(0..outside);
        for (h, group) in self.members.iter().enumerate() {
            if h == g {
                continue;
            }
            if r < group.len() {
                return group[r];
            }
            r -= group.len();
        }
        a
    }
}

/// A uniformly random point in `0..n` not in `except` (which leaves at least one).
fn random_except(n: usize, except: &[usize], rng: &mut ChaCha8Rng) -> usize {
    loop {
        let pick = rng.random_range(0..n);
        if !except.contains(&pick) {
            return pick;
        }
    }
}

/// Splits the clips with an embedding from those without, checking the embeddings.
fn embedded_points(
    embeddings: &[Option<Vec<f32>>],
) -> Result<(Vec<usize>, Vec<Vec<f32>>), TripletError> {
    let mut clips = Vec::new();
    let mut points = Vec::new();
    for (clip, e) in embeddings.iter().enumerate() {
        let Some(e) = e else { continue };
        let expected = points.first().map_or(e.len(), Vec::len);
        if e.is_empty() {
            return Err(TripletError::ZeroDimensions { clip });
        }
        if e.len() != expected {
            return Err(TripletError::RaggedEmbedding {
                clip,
                expected,
                found: e.len(),
            });
        }
        if let Some(dim) = e.iter().position(|v| !v.is_finite()) {
            return Err(TripletError::NonFinite { clip, dim });
        }
        clips.push(clip);
        points.push(e.clone());
    }
    if points.is_empty() {
        return Err(TripletError::NoEmbeddings);
    }
    Ok((clips, points))
}

/// Forms `params.count` triplets of `params.mechanism` (see [`TripletFormer::new`]).
pub fn form_triplets(
    embeddings: &[Option<Vec<f32>>],
    labels: Option<&[usize]>,
    params: &TripletParams,
) -> Result<Vec<Triplet>, TripletError> {
    TripletFormer::new(embeddings, labels, params.mechanism, &params.kmeans)?
        .form(params.count, params.seed)
}

/// Share of correctly formed triplets: positive of the anchor's true class and negative of
/// another. `labels[c]` is clip `c`'s true class.
pub fn correct_share(triplets: &[Triplet], labels: &[usize]) -> Result<f64, TripletError> {
    if triplets.is_empty() {
        return Err(TripletError::NoTriplets);
    }
    let label = |triplet, clip: usize| {
        labels
            .get(clip)
            .copied()
            .ok_or(TripletError::ClipOutOfRange {
                triplet,
                clip,
                labels: labels.len(),
            })
    };
    let mut correct = 0usize;
    for (i, t) in triplets.iter().enumerate() {
        let a = label(i, t.anchor)?;
        if label(i, t.positive)? == a && label(i, t.negative)? != a {
            correct += 1;
        }
    }
    Ok(correct as f64 / triplets.len() as f64)
}
