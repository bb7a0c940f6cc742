//! The SE encoder and the SE-R decoder, after the baseline spectral autoencoder of Engel et al.
//! 2017 (NSynth): stacked 2-D convolutions of stride 2 with batch norm and leaky ReLU, then a
//! fully connected layer down to the embedding; the decoder mirrors it with transposed
//! convolutions and crops its output to the input's shape.
//!
//! The encoder sees either the stored 513-bin log-power spectrogram ([`InputFeatures::Linear`])
//! or, by default, 64 log-mel bands pooled from it inside the embedding stage
//! ([`InputFeatures::Mel`], see [`super::input`]); the decoder is sized to whichever it is.
//! At the defaults (64 mel bands × 42 frames, channels 16-32-64-128-128, embedding 128):
//!
//! | layer | kernel / stride / pad | channels | output (bands × frames) |
//! | --- | --- | --- | --- |
//! | input (mel view of the stored 513 × 42) | | 1 | 64 × 42 |
//! | enc.0 conv + BN + leaky ReLU | 3 / 2 / 1 | 16 | 32 × 21 |
//! | enc.1 | 3 / 2 / 1 | 32 | 16 × 11 |
//! | enc.2 | 3 / 2 / 1 | 64 | 8 × 6 |
//! | enc.3 | 3 / 2 / 1 | 128 | 4 × 3 |
//! | enc.4 | 3 / 2 / 1 | 128 | 2 × 2 |
//! | enc.fc linear | | 512 → 128 | embedding |
//! | dec.fc linear + leaky ReLU | | 128 → 512 | 128 × 2 × 2 |
//! | dec.0 transposed conv + BN + leaky ReLU | 3 / 2 / 1, out-pad 1 | 128 | 4 × 4 |
//! | dec.1 | 3 / 2 / 1, out-pad 1 | 64 | 8 × 8 |
//! | dec.2 | 3 / 2 / 1, out-pad 1 | 32 | 16 × 16 |
//! | dec.3 | 3 / 2 / 1, out-pad 1 | 16 | 32 × 32 |
//! | dec.4 transposed conv (linear output) | 3 / 2 / 1, out-pad 1 | 1 | 64 × 64 → cropped 64 × 42 |
//!
//! With the linear input the same layers give 257 × 21, …, 17 × 2 and an fc of 4352 → 128,
//! and the decoder ends at 544 × 64, cropped to 513 × 42.
//!
//! Each stride-2 conv maps n to ⌈n / 2⌉ and each transposed conv doubles exactly
//! ((n − 1)·2 − 2 + 3 + 1 = 2n), so the decoder's output always covers the input and the crop
//! keeps its top-left corner. Leaky ReLUs have slope 0.01. Parameters: encoder 310,768 and
//! decoder 311,137 with the mel input; 802,288 and 806,497 with the linear one (about 70% of
//! each in its linear layer).

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use super::adadelta::AdaDeltaConfig;
use super::augment::SpectrumAugment;
use super::EmbeddingError;

/// What the networks see of a stored spectrogram.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
pub enum InputFeatures {
    /// The stored log-power spectrogram as it is (`bands` rows).
    Linear,
    /// Log-mel power in `bands` mel bands, pooled from the stored linear bins inside the
    /// embedding stage (see [`super::input`]); callers still pass the stored spectrograms.
    Mel { bands: usize },
}

/// The networks' shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetConfig {
    /// Bands (frequency bins) of the stored spectrograms the caller passes.
    pub bands: usize,
    /// Frames of the stored spectrograms.
    pub frames: usize,
    /// What the encoder sees: the default pools the 513 linear bins into 64 mel bands, which
    /// makes SE-R training several times faster (figures in docs/embedding.md).
    pub input: InputFeatures,
    /// Output channels of each stride-2 conv of the encoder; the decoder mirrors them.
    pub channels: Vec<i64>,
    pub embedding_dim: i64,
    /// Embeddings on the unit sphere: the triplet loss compares L2-normalised encoder outputs
    /// and [`super::TrainedEmbedding::embed`] returns them normalised (FaceNet's choice).
    /// Without it the encoder can meet any margin by scaling its outputs up, and the triplet
    /// loss stops teaching; the decoder of SE-R still sees the raw output.
    pub l2_normalize: bool,
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            bands: 513,
            frames: 42,
            input: InputFeatures::Mel { bands: 64 },
            channels: vec![16, 32, 64, 128, 128],
            embedding_dim: 128,
            l2_normalize: true,
        }
    }
}

/// Training hyper-parameters (paper §IV: AdaDelta, 100 epochs, α = 1, β = 0.5 for SE-R).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Triplets per batch (each batch runs 3 × this many spectrograms through the encoder).
    pub batch_size: usize,
    /// Weight of the triplet loss: L = β·L_t + (1 − β)·L_r; 1 is SE (no decoder), 0 a plain
    /// autoencoder.
    pub beta: f64,
    /// Margin α of the triplet loss.
    pub margin: f64,
    /// Seeds the weight initialisation and the shuffling.
    pub seed: u64,
    pub optimiser: AdaDeltaConfig,
    /// Random frequency scale and gain of each training view.
    pub augment: SpectrumAugment,
    /// Which members of a triplet SE-R's decoder reconstructs.
    pub reconstruct: Reconstruct,
}

/// The spectrograms of a batch that SE-R's reconstruction loss is taken on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Reconstruct {
    /// The anchors only. Every clip with a patch anchors one triplet per epoch, so each is
    /// reconstructed once an epoch, as in an autoencoder's epoch; the decoder, about five
    /// times the encoder's multiply-accumulates, runs on a third of the batch.
    #[default]
    Anchors,
    /// Anchors, positives and negatives (before the nineteenth session): clips that are
    /// often someone's nearest neighbour are reconstructed more often.
    All,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 100,
            batch_size: 32,
            beta: 0.5,
            margin: 1.0,
            seed: 0,
            optimiser: AdaDeltaConfig::default(),
            augment: SpectrumAugment::default(),
            reconstruct: Reconstruct::default(),
        }
    }
}

/// Everything a model version records of how it was made, saved as `config.json`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EmbeddingConfig {
    pub net: NetConfig,
    pub train: TrainConfig,
}

fn config_error(field: &'static str, message: impl Into<String>) -> EmbeddingError {
    EmbeddingError::Config {
        field,
        message: message.into(),
    }
}

impl EmbeddingConfig {
    /// SE-R has a decoder; SE (β = 1) does not.
    pub fn has_decoder(&self) -> bool {
        self.train.beta < 1.0
    }

    pub fn validate(&self) -> Result<(), EmbeddingError> {
        let (net, train) = (&self.net, &self.train);
        if net.bands == 0 || net.frames == 0 {
            return Err(config_error(
                "net.bands",
                "and net.frames must be at least 1",
            ));
        }
        if let InputFeatures::Mel { bands } = net.input {
            if bands == 0 || bands > net.bands {
                return Err(config_error(
                    "net.input.bands",
                    format!("must be in [1, net.bands = {}]", net.bands),
                ));
            }
            if net.bands < 2 {
                return Err(config_error(
                    "net.bands",
                    "must be at least 2 for mel input (bins 0 to Nyquist)",
                ));
            }
        }
        if net.channels.is_empty() || net.channels.iter().any(|&c| c < 1) {
            return Err(config_error(
                "net.channels",
                "must list at least one positive channel count",
            ));
        }
        if net.embedding_dim < 1 {
            return Err(config_error("net.embedding_dim", "must be at least 1"));
        }
        if train.epochs == 0 {
            return Err(config_error("train.epochs", "must be at least 1"));
        }
        if train.batch_size == 0 {
            return Err(config_error("train.batch_size", "must be at least 1"));
        }
        if !(0.0..=1.0).contains(&train.beta) {
            return Err(config_error("train.beta", "must be in [0, 1]"));
        }
        if !(train.margin.is_finite() && train.margin >= 0.0) {
            return Err(config_error(
                "train.margin",
                "must be finite and non-negative",
            ));
        }
        if let Some((field, message)) = train.augment.problem() {
            return Err(config_error(field, message));
        }
        train.optimiser.validate()
    }
}

impl NetConfig {
    /// The encoder's input (and the decoder's output): (bands, frames).
    pub fn input_shape(&self) -> (usize, usize) {
        match self.input {
            InputFeatures::Linear => (self.bands, self.frames),
            InputFeatures::Mel { bands } => (bands, self.frames),
        }
    }
}

/// ⌈n / 2⌉: a 3-wide conv of stride 2 and padding 1.
fn halve(n: i64) -> i64 {
    (n + 1) / 2
}

/// The encoder's last feature map, (bands, frames).
fn bottleneck_shape(net: &NetConfig) -> (i64, i64) {
    let (bands, frames) = net.input_shape();
    net.channels
        .iter()
        .fold((bands as i64, frames as i64), |(h, w), _| {
            (halve(h), halve(w))
        })
}

/// Leaky ReLU of slope 0.01 (libtorch's default). tch exposes no other slope, and building
/// one as max(x, s·x) made SE-R training about 25% slower here.
fn leaky(xs: &Tensor) -> Tensor {
    xs.leaky_relu()
}

#[derive(Debug)]
struct ConvBlock {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
}

/// The encoder f: spectrogram batch (N × 1 × bands × frames) → embeddings (N × dim).
#[derive(Debug)]
pub struct SpectrogramEncoder {
    blocks: Vec<ConvBlock>,
    fc: nn::Linear,
}

impl SpectrogramEncoder {
    pub fn new(p: &nn::Path, net: &NetConfig) -> Self {
        let conv_cfg = nn::ConvConfig {
            stride: 2,
            padding: 1,
            bias: false,
            ..Default::default()
        };
        let mut c_in = 1;
        let blocks = net
            .channels
            .iter()
            .enumerate()
            .map(|(i, &c_out)| {
                let q = p / i;
                let block = ConvBlock {
                    conv: nn::conv2d(&q / "conv", c_in, c_out, 3, conv_cfg),
                    bn: nn::batch_norm2d(&q / "bn", c_out, Default::default()),
                };
                c_in = c_out;
                block
            })
            .collect();
        let (h, w) = bottleneck_shape(net);
        let fc = nn::linear(
            p / "fc",
            c_in * h * w,
            net.embedding_dim,
            Default::default(),
        );
        Self { blocks, fc }
    }

    pub fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let mut ys = xs.shallow_clone();
        for block in &self.blocks {
            ys = leaky(&ys.apply(&block.conv).apply_t(&block.bn, train));
        }
        ys.flatten(1, -1).apply(&self.fc)
    }
}

#[derive(Debug)]
struct DeconvBlock {
    deconv: nn::ConvTranspose2D,
    /// Absent on the output layer, which is linear.
    bn: Option<nn::BatchNorm>,
}

/// The decoder g of SE-R: embeddings (N × dim) → spectrograms (N × 1 × bands × frames).
#[derive(Debug)]
pub struct SpectrogramDecoder {
    fc: nn::Linear,
    blocks: Vec<DeconvBlock>,
    /// The bottleneck map: channels, bands, frames.
    map: (i64, i64, i64),
    out: (i64, i64),
}

impl SpectrogramDecoder {
    pub fn new(p: &nn::Path, net: &NetConfig) -> Self {
        let (h, w) = bottleneck_shape(net);
        let c_last = *net.channels.last().unwrap_or(&1);
        let fc = nn::linear(
            p / "fc",
            net.embedding_dim,
            c_last * h * w,
            Default::default(),
        );
        let cfg = nn::ConvTransposeConfig {
            stride: 2,
            padding: 1,
            output_padding: 1,
            ..Default::default()
        };
        // Mirror of the encoder: c_L → c_{L−1} → … → c_1 → 1.
        let mut outs: Vec<i64> = net.channels.iter().rev().skip(1).copied().collect();
        outs.push(1);
        let mut c_in = c_last;
        let last = outs.len() - 1;
        let blocks = outs
            .iter()
            .enumerate()
            .map(|(i, &c_out)| {
                let q = p / i;
                let block = DeconvBlock {
                    deconv: nn::conv_transpose2d(&q / "deconv", c_in, c_out, 3, cfg),
                    bn: (i < last).then(|| nn::batch_norm2d(&q / "bn", c_out, Default::default())),
                };
                c_in = c_out;
                block
            })
            .collect();
        Self {
            fc,
            blocks,
            map: (c_last, h, w),
            out: {
                let (bands, frames) = net.input_shape();
                (bands as i64, frames as i64)
            },
        }
    }

    pub fn forward_t(&self, zs: &Tensor, train: bool) -> Tensor {
        let (c, h, w) = self.map;
        let mut ys = leaky(&zs.apply(&self.fc)).view([-1, c, h, w]);
        for block in &self.blocks {
            ys = ys.apply(&block.deconv);
            if let Some(bn) = &block.bn {
                ys = leaky(&ys.apply_t(bn, train));
            }
        }
        ys.narrow(2, 0, self.out.0).narrow(3, 0, self.out.1)
    }
}

/// SE (encoder only) or SE-R (encoder and decoder), under the sub-paths `encoder` and
/// `decoder` of one VarStore.
#[derive(Debug)]
pub struct SeModel {
    pub encoder: SpectrogramEncoder,
    pub decoder: Option<SpectrogramDecoder>,
}

impl SeModel {
    pub fn new(p: &nn::Path, config: &EmbeddingConfig) -> Self {
        Self {
            encoder: SpectrogramEncoder::new(&(p / "encoder"), &config.net),
            decoder: config
                .has_decoder()
                .then(|| SpectrogramDecoder::new(&(p / "decoder"), &config.net)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    fn trainable_count(vs: &nn::VarStore, prefix: &str) -> i64 {
        // Running means and variances are not trainable and not counted.
        vs.variables()
            .iter()
            .filter(|(name, t)| name.starts_with(prefix) && t.requires_grad())
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }

    fn check_round_trip(config: &EmbeddingConfig, encoder: i64, decoder: i64) {
        let vs = nn::VarStore::new(Device::Cpu);
        let model = SeModel::new(&vs.root(), config);
        let (bands, frames) = config.net.input_shape();
        let xs = Tensor::randn(
            [2, 1, bands as i64, frames as i64],
            (Kind::Float, Device::Cpu),
        );
        let zs = model.encoder.forward_t(&xs, false);
        assert_eq!(zs.size(), [2, 128]);
        let decoder_net = model.decoder.as_ref().unwrap();
        assert_eq!(
            decoder_net.forward_t(&zs, false).size(),
            [2, 1, bands as i64, frames as i64]
        );
        assert_eq!(trainable_count(&vs, "encoder."), encoder);
        assert_eq!(trainable_count(&vs, "decoder."), decoder);
    }

    #[test]
    fn linear_shapes_follow_the_layer_table() {
        let mut config = EmbeddingConfig::default();
        config.net.input = InputFeatures::Linear;
        assert_eq!(bottleneck_shape(&config.net), (17, 2));
        check_round_trip(&config, 802_288, 806_497);
    }

    #[test]
    fn default_mel_shapes_follow_the_mel_table() {
        let config = EmbeddingConfig::default();
        assert_eq!(config.net.input_shape(), (64, 42));
        assert_eq!(bottleneck_shape(&config.net), (2, 2));
        check_round_trip(&config, 310_768, 311_137);
    }

    #[test]
    fn odd_tiny_shapes_round_trip() {
        let config = EmbeddingConfig {
            net: NetConfig {
                bands: 13,
                frames: 5,
                input: InputFeatures::Linear,
                channels: vec![2, 3],
                embedding_dim: 4,
                l2_normalize: true,
            },
            train: TrainConfig::default(),
        };
        config.validate().unwrap();
        let vs = nn::VarStore::new(Device::Cpu);
        let model = SeModel::new(&vs.root(), &config);
        let xs = Tensor::randn([3, 1, 13, 5], (Kind::Float, Device::Cpu));
        let zs = model.encoder.forward_t(&xs, true);
        assert_eq!(zs.size(), [3, 4]);
        let ys = model.decoder.as_ref().unwrap().forward_t(&zs, true);
        assert_eq!(ys.size(), [3, 1, 13, 5]);
    }

    #[test]
    fn se_has_no_decoder_and_bad_fields_are_named() {
        let mut config = EmbeddingConfig::default();
        config.train.beta = 1.0;
        let vs = nn::VarStore::new(Device::Cpu);
        assert!(SeModel::new(&vs.root(), &config).decoder.is_none());
        config.train.beta = 1.5;
        let err = config.validate().unwrap_err();
        assert!(err.to_string().contains("train.beta"), "{err}");
        config.train.beta = 0.5;
        config.net.channels.clear();
        assert!(config
            .validate()
            .unwrap_err()
            .to_string()
            .contains("net.channels"));
    }
}
