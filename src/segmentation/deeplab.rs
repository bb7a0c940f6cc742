//! DeepLabv3+'s head (Chen et al., ECCV 2018) on the EfficientNet-Lite0 encoder, one of the
//! architectures of issue 17's table: atrous spatial pyramid pooling (ASPP) on the stride-32
//! map — a 1×1 branch, three atrous depthwise-separable 3×3 branches and image pooling,
//! concatenated and projected — then the decoder: upsampled to stride 4, concatenated with
//! the projected stride-4 features and refined by two separable 3×3 convolutions.

use tch::{nn, nn::Module, Tensor};

use super::model::{upsample_to, Project, SegNetConfig, SeparableConv};
use crate::vision::efficientnet::FEATURE_CHANNELS;

/// Atrous rates of the ASPP's 3×3 branches: DeepLab's output-stride-16 rates (6, 12, 18 on a
/// 33×33 map) scaled to the 7×7 stride-32 map of the contract's 200-pixel BEV frames.
const ASPP_RATES: [i64; 3] = [1, 2, 4];

#[derive(Debug)]
pub(super) struct DeepLabV3PlusHead {
    aspp_1x1: Project,
    aspp_atrous: Vec<SeparableConv>,
    /// Image pooling: a 1×1 convolution with a bias and no BatchNorm, which a 1×1 map of a
    /// batch of one could not normalise in training.
    aspp_pool: nn::Conv2D,
    aspp_project: Project,
    low_level: Project,
    fuse: SeparableConv,
    refine: SeparableConv,
    classifier: nn::Conv2D,
}

impl DeepLabV3PlusHead {
    pub(super) fn new(p: nn::Path, config: &SegNetConfig) -> Self {
        let [c4, _, _, c32] = FEATURE_CHANNELS;
        let (d, s) = (config.decoder_channels, config.skip_channels);
        let branches = 2 + ASPP_RATES.len() as i64;
        Self {
            aspp_1x1: Project::new(&p / "aspp_1x1", c32, d),
            aspp_atrous: ASPP_RATES
                .iter()
                .map(|&rate| {
                    SeparableConv::strided(&p / format!("aspp_rate{rate}"), c32, d, 1, rate)
                })
                .collect(),
            aspp_pool: nn::conv2d(&p / "aspp_pool", c32, d, 1, Default::default()),
            aspp_project: Project::new(&p / "aspp_project", branches * d, d),
            low_level: Project::new(&p / "low_level", c4, s),
            fuse: SeparableConv::new(&p / "fuse", d + s, d),
            refine: SeparableConv::new(&p / "refine", d, d),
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
    pub(super) fn forward_t(&self, maps: &[Tensor], train: bool) -> Tensor {
        let (f4, f32) = (&maps[0], &maps[3]);
        let mut branches = vec![self.aspp_1x1.forward_t(f32, train)];
        branches.extend(self.aspp_atrous.iter().map(|b| b.forward_t(f32, train)));
        let pooled = self
            .aspp_pool
            .forward(&f32.adaptive_avg_pool2d([1, 1]))
            .relu();
        branches.push(upsample_to(&pooled, f32));
        let aspp = self
            .aspp_project
            .forward_t(&Tensor::cat(&branches, 1), train);
        let x4 = Tensor::cat(
            &[upsample_to(&aspp, f4), self.low_level.forward_t(f4, train)],
            1,
        );
        let x4 = self
            .refine
            .forward_t(&self.fuse.forward_t(&x4, train), train);
        self.classifier.forward(&x4)
    }
}
