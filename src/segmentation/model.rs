//! The segmentation network. The default ([`Architecture::SkipDecoder`]): EfficientNet-Lite0
//! (ImageNet weights) as encoder and a light decoder in the spirit of DeepLabv3+ / AdapNet++'s
//! skip refinement. The stride-32 head and the stride-16 features are projected to
//! `decoder_channels` and summed, then the result is upsampled and fused twice with projected
//! skip features, at stride 8 and at stride 4, each time by a depthwise-separable 3×3
//! convolution (cheap enough for 2 CPU cores), and the stride-4 logits are upsampled bilinearly
//! to the input size. Every upsampling goes to the skip map's actual size, so any input size
//! works (no padding needed). The alternatives of issue 17's architectures table:
//! [`Architecture::Deeplabv3Plus`] (the same encoder, DeepLabv3+'s ASPP head, [`super::deeplab`])
//! and [`Architecture::FastScnn`] (a small net of its own, trained from scratch,
//! [`super::fast_scnn`]).

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, nn::ModuleT, Tensor};

use super::deeplab::DeepLabV3PlusHead;
use super::fast_scnn::FastScnn;
use super::SegmentationError;
use crate::vision::efficientnet::{EfficientNetLite0Net, FEATURE_CHANNELS};

/// Variable-name prefix of the encoder inside the model's VarStore.
pub const ENCODER: &str = "encoder";

/// Which network segments the frames (docs/segmentation.md, "Architectures").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Architecture {
    /// EfficientNet-Lite0 and the light skip decoder above.
    #[default]
    SkipDecoder,
    /// EfficientNet-Lite0 and DeepLabv3+'s head: ASPP on the stride-32 map, then a decoder
    /// with the stride-4 features.
    Deeplabv3Plus,
    /// Fast-SCNN (Poudel et al. 2019): its own two-branch net, no ImageNet encoder.
    FastScnn,
}

impl Architecture {
    /// Whether the net has the EfficientNet-Lite0 encoder (ImageNet weights, frozen blocks).
    pub fn has_encoder(self) -> bool {
        !matches!(self, Architecture::FastScnn)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegNetConfig {
    /// K: output classes (clusters).
    pub num_classes: i64,
    /// Channels of the decoder's fused maps (the skip decoder's and DeepLabv3+'s head's).
    pub decoder_channels: i64,
    /// Channels the stride-4 and stride-8 skip features are projected to.
    pub skip_channels: i64,
    /// Models saved before the choice existed are the skip decoder.
    #[serde(default)]
    pub architecture: Architecture,
}

impl Default for SegNetConfig {
    fn default() -> Self {
        Self {
            num_classes: 5,
            decoder_channels: 64,
            skip_channels: 32,
            architecture: Architecture::default(),
        }
    }
}

impl SegNetConfig {
    pub fn validate(&self) -> Result<(), SegmentationError> {
        let check = |field, v: i64, max: i64| {
            if (1..=max).contains(&v) {
                Ok(())
            } else {
                Err(SegmentationError::Config {
                    field,
                    message: format!("must be in 1..={max}, got {v}"),
                })
            }
        };
        check("net.num_classes", self.num_classes, 254)?;
        check("net.decoder_channels", self.decoder_channels, 1024)?;
        check("net.skip_channels", self.skip_channels, 1024)
    }
}

/// 1×1 convolution, BatchNorm, ReLU.
#[derive(Debug)]
pub(super) struct Project {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
}

impl Project {
    pub(super) fn new(p: nn::Path, c_in: i64, c_out: i64) -> Self {
        let cfg = nn::ConvConfig {
            bias: false,
            ..Default::default()
        };
        Self {
            conv: nn::conv2d(&p / "conv", c_in, c_out, 1, cfg),
            bn: nn::batch_norm2d(&p / "bn", c_out, Default::default()),
        }
    }

    pub(super) fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        xs.apply(&self.conv).apply_t(&self.bn, train).relu()
    }
}

/// Depthwise 3×3 + BN + ReLU, then pointwise 1×1 + BN + ReLU.
#[derive(Debug)]
pub(super) struct SeparableConv {
    depthwise: nn::Conv2D,
    bn_dw: nn::BatchNorm,
    pointwise: Project,
}

impl SeparableConv {
    pub(super) fn new(p: nn::Path, c_in: i64, c_out: i64) -> Self {
        Self::strided(p, c_in, c_out, 1, 1)
    }

    /// With the depthwise convolution's stride and dilation.
    pub(super) fn strided(p: nn::Path, c_in: i64, c_out: i64, stride: i64, dilation: i64) -> Self {
        let cfg = nn::ConvConfig {
            stride,
            padding: dilation,
            dilation,
            groups: c_in,
            bias: false,
            ..Default::default()
        };
        Self {
            depthwise: nn::conv2d(&p / "depthwise", c_in, c_in, 3, cfg),
            bn_dw: nn::batch_norm2d(&p / "bn_dw", c_in, Default::default()),
            pointwise: Project::new(&p / "pointwise", c_in, c_out),
        }
    }

    pub(super) fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let ys = xs.apply(&self.depthwise).apply_t(&self.bn_dw, train).relu();
        self.pointwise.forward_t(&ys, train)
    }
}

pub(super) fn upsample_to(xs: &Tensor, like: &Tensor) -> Tensor {
    let size = like.size();
    let (h, w) = (size[size.len() - 2], size[size.len() - 1]);
    xs.upsample_bilinear2d([h, w], false, None, None)
}

#[derive(Debug)]
struct Decoder {
    head32: Project,
    head16: Project,
    skip8: Project,
    fuse8: SeparableConv,
    skip4: Project,
    fuse4: SeparableConv,
    refine4: SeparableConv,
    classifier: nn::Conv2D,
}

impl Decoder {
    fn new(p: nn::Path, config: &SegNetConfig) -> Self {
        let [c4, c8, c16, c32] = FEATURE_CHANNELS;
        let (d, s) = (config.decoder_channels, config.skip_channels);
        Self {
            head32: Project::new(&p / "head32", c32, d),
            head16: Project::new(&p / "head16", c16, d),
            skip8: Project::new(&p / "skip8", c8, s),
            fuse8: SeparableConv::new(&p / "fuse8", d + s, d),
            skip4: Project::new(&p / "skip4", c4, s),
            fuse4: SeparableConv::new(&p / "fuse4", d + s, d),
            refine4: SeparableConv::new(&p / "refine4", d, d),
            classifier: nn::conv2d(
                &p / "classifier",
                d,
                config.num_classes,
                1,
                Default::default(),
            ),
        }
    }

    /// Stride-4 logits from the encoder's maps at strides 4, 8, 16, 32.
    fn forward_t(&self, maps: &[Tensor], train: bool) -> Tensor {
        let (f4, f8, f16, f32) = (&maps[0], &maps[1], &maps[2], &maps[3]);
        let x16 = self.head16.forward_t(f16, train)
            + upsample_to(&self.head32.forward_t(f32, train), f16);
        let x8 = Tensor::cat(&[upsample_to(&x16, f8), self.skip8.forward_t(f8, train)], 1);
        let x8 = self.fuse8.forward_t(&x8, train);
        let x4 = Tensor::cat(&[upsample_to(&x8, f4), self.skip4.forward_t(f4, train)], 1);
        let x4 = self
            .refine4
            .forward_t(&self.fuse4.forward_t(&x4, train), train);
        self.classifier.forward(&x4)
    }
}

/// What follows the encoder.
#[derive(Debug)]
enum Head {
    Skip(Box<Decoder>),
    DeepLab(Box<DeepLabV3PlusHead>),
}

#[derive(Debug)]
enum Body {
    Encoded {
        encoder: Box<EfficientNetLite0Net>,
        head: Head,
    },
    FastScnn(Box<FastScnn>),
}

/// The network over one `nn::Path`: variables `encoder.*` named as the ImageNet state dict,
/// then `decoder.*` (the skip decoder), `deeplab.*` or, alone, `fast_scnn.*`.
#[derive(Debug)]
pub struct SegNet {
    body: Body,
}

impl SegNet {
    pub fn new(p: &nn::Path, config: &SegNetConfig) -> Self {
        // The encoder is drawn before its head, as before the choice existed: one seed gives
        // the skip decoder the initial weights it always had.
        let encoder = || Box::new(EfficientNetLite0Net::new(&(p / ENCODER)));
        let body = match config.architecture {
            Architecture::SkipDecoder => {
                let encoder = encoder();
                let head = Head::Skip(Box::new(Decoder::new(p / "decoder", config)));
                Body::Encoded { encoder, head }
            }
            Architecture::Deeplabv3Plus => {
                let encoder = encoder();
                let head = Head::DeepLab(Box::new(DeepLabV3PlusHead::new(p / "deeplab", config)));
                Body::Encoded { encoder, head }
            }
            Architecture::FastScnn => {
                Body::FastScnn(Box::new(FastScnn::new(p / "fast_scnn", config.num_classes)))
            }
        };
        Self { body }
    }

    /// N×K×H×W logits of an N×3×H×W ImageNet-normalised batch.
    pub fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let logits = match &self.body {
            Body::Encoded { encoder, head } => {
                let maps = encoder.forward_features_t(xs, train);
                match head {
                    Head::Skip(decoder) => decoder.forward_t(&maps, train),
                    Head::DeepLab(head) => head.forward_t(&maps, train),
                }
            }
            Body::FastScnn(net) => net.forward_t(xs, train),
        };
        upsample_to(&logits, xs)
    }
}

impl ModuleT for SegNet {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        SegNet::forward_t(self, xs, train)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn logits_have_the_input_size_for_odd_sizes_too_with_every_architecture() {
        for architecture in [
            Architecture::SkipDecoder,
            Architecture::Deeplabv3Plus,
            Architecture::FastScnn,
        ] {
            let vs = nn::VarStore::new(Device::Cpu);
            let config = SegNetConfig {
                num_classes: 3,
                decoder_channels: 8,
                skip_channels: 4,
                architecture,
            };
            let net = SegNet::new(&vs.root(), &config);
            for (h, w) in [(64, 64), (50, 37)] {
                for train in [true, false] {
                    let xs = Tensor::rand([2, 3, h, w], (Kind::Float, Device::Cpu));
                    let ys = tch::no_grad(|| net.forward_t(&xs, train));
                    assert_eq!(ys.size(), vec![2, 3, h, w], "{architecture:?}");
                }
            }
            let names: Vec<String> = vs.variables().into_keys().collect();
            let in_encoder = names.iter().any(|n| n.starts_with(ENCODER));
            assert_eq!(in_encoder, architecture.has_encoder(), "{architecture:?}");
        }
    }

    #[test]
    fn configs_saved_before_the_architecture_choice_read_as_the_skip_decoder() {
        let old = r#"{"num_classes": 4, "decoder_channels": 64, "skip_channels": 32}"#;
        let config: SegNetConfig = serde_json::from_str(old).unwrap();
        assert_eq!(config.architecture, Architecture::SkipDecoder);
        let named = r#"{"num_classes": 4, "decoder_channels": 64, "skip_channels": 32,
            "architecture": "fast_scnn"}"#;
        let config: SegNetConfig = serde_json::from_str(named).unwrap();
        assert_eq!(config.architecture, Architecture::FastScnn);
    }

    #[test]
    fn config_rejects_zero_classes() {
        let config = SegNetConfig {
            num_classes: 0,
            ..Default::default()
        };
        assert!(matches!(
            config.validate(),
            Err(SegmentationError::Config {
                field: "net.num_classes",
                ..
            })
        ));
    }
}
