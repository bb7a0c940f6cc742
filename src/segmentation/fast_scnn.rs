//! Fast-SCNN (Poudel, Liwicki and Cipolla, BMVC 2019), the fast small net of issue 17's
//! architectures table: a learning-to-downsample branch to stride 8, a global feature
//! extractor of inverted-residual bottlenecks to stride 32 with pyramid pooling, their
//! fusion at stride 8 and a separable-convolution classifier. It has no ImageNet weights
//! here, so it trains from scratch on the weak labels (the EfficientNet encoder's
//! `frozen_blocks` and `pretrained` do not apply). Dropout before the classifier is left out,
//! as in the other two heads.

use tch::{nn, nn::Module, Tensor};

use super::model::{upsample_to, Project, SeparableConv};

/// Channels of the learning-to-downsample branch.
const DOWNSAMPLE_CHANNELS: [i64; 3] = [32, 48, 64];
/// The global feature extractor: (output channels, blocks, stride of the first block); each
/// bottleneck expands its input 6 times.
const BOTTLENECK_GROUPS: [(i64, usize, i64); 3] = [(64, 3, 2), (96, 3, 2), (128, 3, 1)];
const EXPANSION: i64 = 6;
/// Channels of the pyramid pooling, the fusion and the classifier.
const FEATURES: i64 = 128;
/// Output sizes of the pyramid pooling's average pools.
const PYRAMID_BINS: [i64; 4] = [1, 2, 3, 6];

fn no_bias(stride: i64, padding: i64, groups: i64) -> nn::ConvConfig {
    nn::ConvConfig {
        stride,
        padding,
        groups,
        bias: false,
        ..Default::default()
    }
}

/// 1×1 expansion, depthwise 3×3 (the block's stride), linear 1×1 projection; a residual
/// connection where the shape is kept.
#[derive(Debug)]
struct Bottleneck {
    expand: Project,
    depthwise: nn::Conv2D,
    bn_dw: nn::BatchNorm,
    project: nn::Conv2D,
    bn: nn::BatchNorm,
    residual: bool,
}

impl Bottleneck {
    fn new(p: nn::Path, c_in: i64, c_out: i64, stride: i64) -> Self {
        let hidden = c_in * EXPANSION;
        Self {
            expand: Project::new(&p / "expand", c_in, hidden),
            depthwise: nn::conv2d(
                &p / "depthwise",
                hidden,
                hidden,
                3,
                no_bias(stride, 1, hidden),
            ),
            bn_dw: nn::batch_norm2d(&p / "bn_dw", hidden, Default::default()),
            project: nn::conv2d(&p / "project", hidden, c_out, 1, no_bias(1, 0, 1)),
            bn: nn::batch_norm2d(&p / "bn", c_out, Default::default()),
            residual: stride == 1 && c_in == c_out,
        }
    }

    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let ys = self.expand.forward_t(xs, train);
        let ys = ys.apply(&self.depthwise).apply_t(&self.bn_dw, train).relu();
        let ys = ys.apply(&self.project).apply_t(&self.bn, train);
        if self.residual {
            ys + xs
        } else {
            ys
        }
    }
}

/// PSPNet's pyramid pooling: average pools to 1×1, 2×2, 3×3 and 6×6, each reduced to a
/// quarter of the channels and upsampled back, concatenated with the input and projected.
/// The pooled branches have a bias instead of BatchNorm, which a 1×1 map of a batch of one
/// could not normalise in training.
#[derive(Debug)]
struct PyramidPooling {
    branches: Vec<nn::Conv2D>,
    out: Project,
}

impl PyramidPooling {
    fn new(p: nn::Path, channels: i64) -> Self {
        Self {
            branches: PYRAMID_BINS
                .iter()
                .map(|bin| {
                    nn::conv2d(
                        &p / format!("bin{bin}"),
                        channels,
                        channels / 4,
                        1,
                        Default::default(),
                    )
                })
                .collect(),
            out: Project::new(&p / "out", 2 * channels, channels),
        }
    }

    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let mut maps = vec![xs.shallow_clone()];
        for (bin, conv) in PYRAMID_BINS.iter().zip(&self.branches) {
            let pooled = conv.forward(&xs.adaptive_avg_pool2d([*bin, *bin])).relu();
            maps.push(upsample_to(&pooled, xs));
        }
        self.out.forward_t(&Tensor::cat(&maps, 1), train)
    }
}

#[derive(Debug)]
pub(super) struct FastScnn {
    stem: nn::Conv2D,
    bn_stem: nn::BatchNorm,
    downsample: [SeparableConv; 2],
    bottlenecks: Vec<Bottleneck>,
    pyramid: PyramidPooling,
    fuse_depthwise: nn::Conv2D,
    fuse_bn_dw: nn::BatchNorm,
    fuse_low: nn::Conv2D,
    fuse_bn_low: nn::BatchNorm,
    fuse_high: nn::Conv2D,
    fuse_bn_high: nn::BatchNorm,
    classify: [SeparableConv; 2],
    classifier: nn::Conv2D,
}

impl FastScnn {
    pub(super) fn new(p: nn::Path, num_classes: i64) -> Self {
        let [c1, c2, c3] = DOWNSAMPLE_CHANNELS;
        let mut bottlenecks = Vec::new();
        let mut c_in = c3;
        for (group, &(c_out, blocks, stride)) in BOTTLENECK_GROUPS.iter().enumerate() {
            for b in 0..blocks {
                let s = if b == 0 { stride } else { 1 };
                bottlenecks.push(Bottleneck::new(
                    &p / format!("bottleneck{group}_{b}"),
                    c_in,
                    c_out,
                    s,
                ));
                c_in = c_out;
            }
        }
        let f = FEATURES;
        Self {
            stem: nn::conv2d(&p / "stem", 3, c1, 3, no_bias(2, 1, 1)),
            bn_stem: nn::batch_norm2d(&p / "bn_stem", c1, Default::default()),
            downsample: [
                SeparableConv::strided(&p / "downsample1", c1, c2, 2, 1),
                SeparableConv::strided(&p / "downsample2", c2, c3, 2, 1),
            ],
            bottlenecks,
            pyramid: PyramidPooling::new(&p / "pyramid", c_in),
            fuse_depthwise: nn::conv2d(&p / "fuse_depthwise", f, f, 3, no_bias(1, 1, f)),
            fuse_bn_dw: nn::batch_norm2d(&p / "fuse_bn_dw", f, Default::default()),
            fuse_low: nn::conv2d(&p / "fuse_low", f, f, 1, no_bias(1, 0, 1)),
            fuse_bn_low: nn::batch_norm2d(&p / "fuse_bn_low", f, Default::default()),
            fuse_high: nn::conv2d(&p / "fuse_high", c3, f, 1, no_bias(1, 0, 1)),
            fuse_bn_high: nn::batch_norm2d(&p / "fuse_bn_high", f, Default::default()),
            classify: [
                SeparableConv::new(&p / "classify1", f, f),
                SeparableConv::new(&p / "classify2", f, f),
            ],
            classifier: nn::conv2d(&p / "classifier", f, num_classes, 1, Default::default()),
        }
    }

    /// Stride-8 logits of an N×3×H×W batch.
    pub(super) fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let x = xs.apply(&self.stem).apply_t(&self.bn_stem, train).relu();
        let high = self
            .downsample
            .iter()
            .fold(x, |x, conv| conv.forward_t(&x, train));
        let low = self
            .bottlenecks
            .iter()
            .fold(high.shallow_clone(), |x, block| block.forward_t(&x, train));
        let low = self.pyramid.forward_t(&low, train);
        let low = upsample_to(&low, &high)
            .apply(&self.fuse_depthwise)
            .apply_t(&self.fuse_bn_dw, train)
            .relu()
            .apply(&self.fuse_low)
            .apply_t(&self.fuse_bn_low, train);
        let high = high
            .apply(&self.fuse_high)
            .apply_t(&self.fuse_bn_high, train);
        let fused = (low + high).relu();
        let x = self
            .classify
            .iter()
            .fold(fused, |x, conv| conv.forward_t(&x, train));
        self.classifier.forward(&x)
    }
}
