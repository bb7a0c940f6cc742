//! Training SE / SE-R on a recording's clips and triplets, saving and loading the result as a
//! model version folder, and embedding spectrograms with it.
//!
//! Inputs are normalised per band with [`NormStats`] fitted on the training spectrograms; the
//! statistics are part of the model (saved in `config.json`) so inference normalises as
//! training did. Each batch runs its anchors, positives and negatives through the encoder as
//! one batch of 3 × B spectrograms (so batch norm sees all three), and for SE-R decodes the
//! anchors (or all three, [`Reconstruct::All`]). On the CPU, with a fixed seed, training is
//! deterministic: the weights come from `tch::manual_seed`, the batch order from a seeded
//! ChaCha RNG.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use super::adadelta::AdaDelta;
use super::augment::{power_of, SpectrumAugmenter};
use super::input::InputView;
use super::loss::{combined_loss, reconstruction_loss, triplet_loss};
use super::model::{EmbeddingConfig, NetConfig, Reconstruct, SeModel};
use super::EmbeddingError;
use crate::audio::{NormStats, Spectrogram};
pub use crate::training::{NoProgress, TrainProgress, TrainingCurve};

/// Indices into the spectrogram list: (anchor, positive, negative).
pub use super::triplets::Triplet;
use super::triplets::{
    unit_rows, ClipTime, PositiveGap, TripletError, TripletFormer, TripletParams,
};

/// The triplets each epoch trains on.
#[derive(Clone, Copy)]
pub enum EpochTriplets<'a> {
    /// The same set every epoch (the experiments that study one fixed set).
    Fixed(&'a [Triplet]),
    /// `count` fresh draws from `former` every epoch, seeded by `seed + epoch`.
    Redrawn {
        former: &'a TripletFormer,
        count: usize,
        seed: u64,
    },
}

impl EpochTriplets<'_> {
    fn is_empty(&self) -> bool {
        match self {
            Self::Fixed(t) => t.is_empty(),
            Self::Redrawn { count, .. } => *count == 0,
        }
    }

    fn for_epoch(&self, epoch: usize) -> Result<Cow<'_, [Triplet]>, TripletError> {
        match *self {
            Self::Fixed(t) => Ok(Cow::Borrowed(t)),
            Self::Redrawn {
                former,
                count,
                seed,
            } => Ok(Cow::Owned(
                former.form(count, seed.wrapping_add(epoch as u64))?,
            )),
        }
    }
}

/// Spectrograms per inference batch.
const EMBED_BATCH: usize = 256;

pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const CONFIG_FILE: &str = "config.json";
pub const CURVE_FILE: &str = "curve.json";

/// Mean losses of one epoch (weighted by batch size): the total and its two parts before
/// weighting (the reconstruction part is 0 for SE).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLoss {
    pub epoch: usize,
    pub total: f64,
    pub triplet: f64,
    pub reconstruction: f64,
}

/// What `config.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SavedConfig {
    config: EmbeddingConfig,
    norm: NormStats,
}

/// A trained model: its weights, how it was made, its input normalisation and its curve.
#[derive(Debug)]
pub struct TrainedEmbedding {
    vs: nn::VarStore,
    model: SeModel,
    view: InputView,
    pub config: EmbeddingConfig,
    pub norm: NormStats,
    pub curve: TrainingCurve<EpochLoss>,
}

fn check_shapes(
    spectrograms: &[Spectrogram],
    config: &EmbeddingConfig,
) -> Result<(), EmbeddingError> {
    let (bands, frames) = (config.net.bands, config.net.frames);
    for (index, s) in spectrograms.iter().enumerate() {
        if s.bands != bands || s.frames != frames {
            return Err(EmbeddingError::Shape {
                index,
                bands: s.bands,
                frames: s.frames,
                expected_bands: bands,
                expected_frames: frames,
            });
        }
        if s.data.len() != bands * frames {
            return Err(EmbeddingError::DataLength {
                index,
                found: s.data.len(),
                expected: bands * frames,
            });
        }
    }
    Ok(())
}

fn check_triplets(triplets: &[Triplet], clips: usize) -> Result<(), EmbeddingError> {
    for (
        triplet,
        &Triplet {
            anchor: a,
            positive: p,
            negative: n,
        },
    ) in triplets.iter().enumerate()
    {
        if let Some(clip) = [a, p, n].into_iter().find(|&c| c >= clips) {
            return Err(EmbeddingError::TripletIndex {
                triplet,
                clip,
                clips,
            });
        }
    }
    Ok(())
}

/// The encoder's inputs for stored spectrograms: viewed (linear or mel), normalised, as one
/// N × 1 × bands × frames tensor.
pub(crate) fn model_inputs(
    stored: &[Spectrogram],
    view: &InputView,
    norm: &NormStats,
    device: Device,
) -> Result<Tensor, EmbeddingError> {
    input_tensor(&view.view_all(stored), norm, device)
}

/// The normalised spectrograms as one N × 1 × bands × frames tensor.
fn input_tensor(
    spectrograms: &[Spectrogram],
    norm: &NormStats,
    device: Device,
) -> Result<Tensor, EmbeddingError> {
    let (bands, frames) = match spectrograms.first() {
        Some(s) => (s.bands as i64, s.frames as i64),
        None => return Ok(Tensor::zeros([0], (Kind::Float, device))),
    };
    let mut flat = Vec::with_capacity(spectrograms.len() * (bands * frames) as usize);
    for s in spectrograms {
        let mut s = s.clone();
        norm.apply(&mut s);
        flat.extend_from_slice(&s.data);
    }
    Ok(Tensor::f_from_slice(&flat)?
        .f_view([spectrograms.len() as i64, 1, bands, frames])?
        .f_to_device(device)?)
}

/// Where each batch's encoder inputs come from: the views computed once, or, with the spectrum
/// augmentation on, views drawn afresh at a random frequency scale and gain.
enum BatchInputs {
    Fixed(Tensor),
    Augmented {
        /// Each stored spectrogram's power, its logarithm undone once rather than per batch.
        powers: Vec<Vec<f32>>,
        frames: usize,
        augmenter: SpectrumAugmenter,
        norm: NormStats,
        /// Its own stream, so the batch order is the same with and without augmentation
        /// (boxed: the generator's state would make every variant as large).
        rng: Box<ChaCha8Rng>,
        device: Device,
    },
}

impl BatchInputs {
    /// The N × 1 × bands × frames inputs of the clips `index`.
    fn gather(&mut self, index: &[i64]) -> Result<Tensor, EmbeddingError> {
        match self {
            BatchInputs::Fixed(inputs) => {
                let device = inputs.device();
                Ok(inputs.f_index_select(0, &Tensor::f_from_slice(index)?.f_to_device(device)?)?)
            }
            BatchInputs::Augmented {
                powers,
                frames,
                augmenter,
                norm,
                rng,
                device,
            } => {
                let views: Vec<Spectrogram> = index
                    .iter()
                    .map(|&i| augmenter.view(&powers[i as usize], *frames, rng))
                    .collect();
                input_tensor(&views, norm, *device)
            }
        }
    }
}

/// Batches of one epoch: triplets when the triplet loss is on, else single clips (a plain
/// autoencoder, β = 0), each as (anchor, positive, negative) index lists (positives and
/// negatives empty for clips).
fn epoch_batches(
    triplets: &[Triplet],
    clips: usize,
    beta: f64,
    batch_size: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<[Vec<i64>; 3]> {
    if beta > 0.0 {
        let mut order: Vec<usize> = (0..triplets.len()).collect();
        order.shuffle(rng);
        order
            .chunks(batch_size)
            .map(|chunk| {
                let pick = |f: fn(&Triplet) -> usize| -> Vec<i64> {
                    chunk.iter().map(|&i| f(&triplets[i]) as i64).collect()
                };
                [
                    pick(|t| t.anchor),
                    pick(|t| t.positive),
                    pick(|t| t.negative),
                ]
            })
            .collect()
    } else {
        let mut order: Vec<i64> = (0..clips as i64).collect();
        order.shuffle(rng);
        order
            .chunks(batch_size)
            .map(|chunk| [chunk.to_vec(), Vec::new(), Vec::new()])
            .collect()
    }
}

/// Encoder outputs as the embedding space sees them: L2-normalised rows when the net asks
/// for it, else as they are.
fn sphere(zs: &Tensor, net: &NetConfig) -> Tensor {
    if net.l2_normalize {
        // The epsilon keeps an all-zero output (possible at initialisation) finite.
        zs / zs.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-12)
    } else {
        zs.shallow_clone()
    }
}

/// Losses of one batch: (total, triplet, reconstruction), the last two detached.
fn batch_loss(
    model: &SeModel,
    inputs: &mut BatchInputs,
    batch: &[Vec<i64>; 3],
    config: &EmbeddingConfig,
) -> Result<(Tensor, f64, f64), EmbeddingError> {
    let index: Vec<i64> = batch.iter().flatten().copied().collect();
    let xs = inputs.gather(&index)?;
    let device = xs.device();
    let zs = model.encoder.forward_t(&xs, true);
    let beta = config.train.beta;
    let lt = if beta > 0.0 {
        let b = batch[0].len() as i64;
        let unit = sphere(&zs, &config.net);
        triplet_loss(
            &unit.narrow(0, 0, b),
            &unit.narrow(0, b, b),
            &unit.narrow(0, 2 * b, b),
            config.train.margin,
        )
    } else {
        Tensor::zeros([], (Kind::Float, device))
    };
    let reconstructed = match config.train.reconstruct {
        // Without triplets (β = 0) the batch is all anchors.
        Reconstruct::Anchors => batch[0].len() as i64,
        Reconstruct::All => index.len() as i64,
    };
    let lr = model.decoder.as_ref().map(|decoder| {
        let decoded = decoder.forward_t(&zs.narrow(0, 0, reconstructed), true);
        reconstruction_loss(&decoded, &xs.narrow(0, 0, reconstructed))
    });
    let total = combined_loss(&lt, lr.as_ref(), beta);
    let lr_value = match &lr {
        Some(t) => t.f_double_value(&[])?,
        None => 0.0,
    };
    Ok((total, lt.f_double_value(&[])?, lr_value))
}

/// Salt of the augmentation's random stream.
const AUGMENT_STREAM: u64 = 0x5045_4354_5255_4d00;

/// libtorch's generator is global: seeding and drawing the initial weights under one lock keeps
/// trainings on other threads from interleaving their draws (nothing later in training draws).
static INIT_LOCK: Mutex<()> = Mutex::new(());

fn seeded_model(config: &EmbeddingConfig, device: Device) -> (nn::VarStore, SeModel) {
    let _guard = INIT_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    tch::manual_seed(config.train.seed as i64);
    let vs = nn::VarStore::new(device);
    let model = SeModel::new(&vs.root(), config);
    (vs, model)
}

/// Trains SE (β = 1), SE-R (0 < β < 1) or a plain autoencoder (β = 0) on `spectrograms`, with
/// `triplets` indexing into them, on `device`.
pub fn train(
    spectrograms: &[Spectrogram],
    triplets: EpochTriplets<'_>,
    config: &EmbeddingConfig,
    device: Device,
    progress: &dyn TrainProgress<EpochLoss>,
) -> Result<TrainedEmbedding, EmbeddingError> {
    config.validate()?;
    if spectrograms.is_empty() {
        return Err(EmbeddingError::NoSpectrograms);
    }
    check_shapes(spectrograms, config)?;
    let beta = config.train.beta;
    if beta > 0.0 && triplets.is_empty() {
        return Err(EmbeddingError::NoTriplets);
    }
    let view = InputView::new(&config.net);
    let viewed = view.view_all(spectrograms);
    let norm = NormStats::fit(&viewed).ok_or(EmbeddingError::NoSpectrograms)?;
    let mut inputs = if config.train.augment.is_active() {
        BatchInputs::Augmented {
            powers: spectrograms.iter().map(power_of).collect(),
            frames: config.net.frames,
            augmenter: SpectrumAugmenter::new(&config.train.augment, &config.net),
            norm: norm.clone(),
            rng: Box::new(ChaCha8Rng::seed_from_u64(
                config.train.seed ^ AUGMENT_STREAM,
            )),
            device,
        }
    } else {
        BatchInputs::Fixed(input_tensor(&viewed, &norm, device)?)
    };
    drop(viewed);

    let (vs, model) = seeded_model(config, device);
    let mut optimiser = AdaDelta::new(&vs, config.train.optimiser.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(config.train.seed);
    let mut curve = TrainingCurve::default();
    let epochs = config.train.epochs;
    for epoch in 0..epochs {
        if progress.cancelled() {
            return Err(EmbeddingError::Cancelled { epoch });
        }
        let epoch_triplets = if beta > 0.0 {
            let t = triplets.for_epoch(epoch)?;
            check_triplets(&t, spectrograms.len())?;
            t
        } else {
            Cow::Borrowed(&[][..])
        };
        let batches = epoch_batches(
            &epoch_triplets,
            spectrograms.len(),
            beta,
            config.train.batch_size,
            &mut rng,
        );
        let (mut sums, mut count) = ([0.0f64; 3], 0usize);
        for batch in &batches {
            let (total, lt, lr) = batch_loss(&model, &mut inputs, batch, config)?;
            optimiser.zero_grad();
            total.f_backward()?;
            optimiser.step();
            let n = batch[0].len();
            let parts = [total.f_double_value(&[])?, lt, lr];
            for (s, v) in sums.iter_mut().zip(parts) {
                *s += v * n as f64;
            }
            count += n;
        }
        let [total, triplet, reconstruction] = sums.map(|s| s / count as f64);
        if !total.is_finite() {
            return Err(EmbeddingError::NotFinite { epoch });
        }
        let loss = EpochLoss {
            epoch,
            total,
            triplet,
            reconstruction,
        };
        progress.epoch_done(epoch + 1, epochs, &loss);
        curve.epochs.push(loss);
    }
    Ok(TrainedEmbedding {
        vs,
        model,
        view,
        config: config.clone(),
        norm,
        curve,
    })
}

/// Forms the triplets `params` asks for from the clips' visual embeddings (`visual[c]`: clip
/// `c`'s patch feature, `None` without a patch) and trains on them: the visual side's
/// self-supervision (paper §III-C) and the training in one call, as the `train_audio` job runs
/// it. `times[c]` is when clip `c` was heard (positives are kept `params.positive_min_gap_s`
/// from their anchors). A plain autoencoder (β = 0) forms none. Returns the model and the
/// triplets per epoch.
pub fn train_from_visual(
    spectrograms: &[Spectrogram],
    visual: &[Option<Vec<f32>>],
    times: &[ClipTime],
    params: &TripletParams,
    config: &EmbeddingConfig,
    device: Device,
    progress: &dyn TrainProgress<EpochLoss>,
) -> Result<(TrainedEmbedding, usize), EmbeddingError> {
    if config.train.beta <= 0.0 {
        let model = train(
            spectrograms,
            EpochTriplets::Fixed(&[]),
            config,
            device,
            progress,
        )?;
        return Ok((model, 0));
    }
    let gap = PositiveGap {
        times: times.to_vec(),
        min_gap_s: params.positive_min_gap_s,
        min_speed_diff_m_s: params.positive_min_speed_diff_m_s,
    };
    let visual = if params.normalize_visual {
        std::borrow::Cow::Owned(unit_rows(visual))
    } else {
        std::borrow::Cow::Borrowed(visual)
    };
    let former = TripletFormer::apart(&visual, None, params.mechanism, &params.kmeans, &gap)?;
    let fixed = if params.redraw_each_epoch {
        Vec::new()
    } else {
        former.form(params.count, params.seed)?
    };
    let triplets = if params.redraw_each_epoch {
        EpochTriplets::Redrawn {
            former: &former,
            count: params.count,
            seed: params.seed,
        }
    } else {
        EpochTriplets::Fixed(&fixed)
    };
    let model = train(spectrograms, triplets, config, device, progress)?;
    Ok((model, params.count))
}

fn write_json<T: Serialize>(path: PathBuf, value: &T) -> Result<(), EmbeddingError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| EmbeddingError::Json {
        path: path.clone(),
        source,
    })?;
    std::fs::write(&path, text).map_err(|source| EmbeddingError::Io { path, source })
}

fn read_json<T: for<'de> Deserialize<'de>>(path: PathBuf) -> Result<T, EmbeddingError> {
    let text = std::fs::read_to_string(&path).map_err(|source| EmbeddingError::Io {
        path: path.clone(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| EmbeddingError::Json { path, source })
}

/// `config.json` of a version folder. Versions saved before `net.l2_normalize` existed
/// embedded without normalising: a missing field reads as `false` for them, so their stored
/// centroids keep matching their embeddings (the default for new models is `true`).
fn read_saved_config(path: PathBuf) -> Result<SavedConfig, EmbeddingError> {
    let mut value: serde_json::Value = read_json(path.clone())?;
    if let Some(net) = value
        .get_mut("config")
        .and_then(|c| c.get_mut("net"))
        .and_then(serde_json::Value::as_object_mut)
    {
        net.entry("l2_normalize")
            .or_insert(serde_json::Value::Bool(false));
    }
    serde_json::from_value(value).map_err(|source| EmbeddingError::Json { path, source })
}

impl TrainedEmbedding {
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// Writes the version folder: `weights.safetensors`, `config.json` (hyper-parameters and
    /// NormStats), `curve.json`. The folder is created if missing.
    pub fn save(&self, dir: &Path) -> Result<(), EmbeddingError> {
        std::fs::create_dir_all(dir).map_err(|source| EmbeddingError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let weights = dir.join(WEIGHTS_FILE);
        self.vs
            .save(&weights)
            .map_err(|source| EmbeddingError::Weights {
                path: weights,
                source,
            })?;
        let saved = SavedConfig {
            config: self.config.clone(),
            norm: self.norm.clone(),
        };
        write_json(dir.join(CONFIG_FILE), &saved)?;
        write_json(dir.join(CURVE_FILE), &self.curve)
    }

    /// Reads a version folder written by [`TrainedEmbedding::save`] onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, EmbeddingError> {
        let saved = read_saved_config(dir.join(CONFIG_FILE))?;
        saved.config.validate()?;
        let curve: TrainingCurve<EpochLoss> = read_json(dir.join(CURVE_FILE))?;
        let mut vs = nn::VarStore::new(device);
        let model = SeModel::new(&vs.root(), &saved.config);
        let weights = dir.join(WEIGHTS_FILE);
        vs.load(&weights)
            .map_err(|source| EmbeddingError::Weights {
                path: weights,
                source,
            })?;
        Ok(Self {
            vs,
            model,
            view: InputView::new(&saved.config.net),
            config: saved.config,
            norm: saved.norm,
            curve,
        })
    }

    /// Embeddings of `spectrograms` (normalised with the model's statistics), in eval mode.
    pub fn embed(&self, spectrograms: &[Spectrogram]) -> Result<Vec<Vec<f32>>, EmbeddingError> {
        check_shapes(spectrograms, &self.config)?;
        let dim = self.config.net.embedding_dim as usize;
        let mut out = Vec::with_capacity(spectrograms.len());
        let _guard = tch::no_grad_guard();
        for chunk in spectrograms.chunks(EMBED_BATCH) {
            let xs = model_inputs(chunk, &self.view, &self.norm, self.device())?;
            let zs = sphere(&self.model.encoder.forward_t(&xs, false), &self.config.net);
            let flat: Vec<f32> = Vec::try_from(zs.f_to_device(Device::Cpu)?.f_flatten(0, -1)?)?;
            out.extend(flat.chunks(dim).map(<[f32]>::to_vec));
        }
        Ok(out)
    }

    /// The networks, for fine-tuning (the clustering baselines).
    pub(crate) fn model(&self) -> &SeModel {
        &self.model
    }

    /// The encoder's inputs for `spectrograms`, as training and [`Self::embed`] see them.
    pub(crate) fn inputs(&self, spectrograms: &[Spectrogram]) -> Result<Tensor, EmbeddingError> {
        check_shapes(spectrograms, &self.config)?;
        model_inputs(spectrograms, &self.view, &self.norm, self.device())
    }

    /// Decoder outputs (normalised units of the encoder's input view) for SE-R; `None` for SE.
    pub fn reconstruct(
        &self,
        spectrograms: &[Spectrogram],
    ) -> Result<Option<Tensor>, EmbeddingError> {
        check_shapes(spectrograms, &self.config)?;
        let Some(decoder) = &self.model.decoder else {
            return Ok(None);
        };
        let _guard = tch::no_grad_guard();
        let xs = model_inputs(spectrograms, &self.view, &self.norm, self.device())?;
        Ok(Some(decoder.forward_t(
            &self.model.encoder.forward_t(&xs, false),
            false,
        )))
    }
}
