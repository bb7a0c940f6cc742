//! Choosing the torch device that workers train and infer on, and the memory layout its
//! convolutions run fastest in.

use std::str::FromStr;

/// `--device`: `auto` picks CUDA when libtorch sees a GPU, else the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    #[default]
    Auto,
    Cpu,
    Cuda,
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("unknown device {0:?}; expected auto, cpu or cuda")]
    Unknown(String),
    #[error("--device cuda was asked for, but libtorch finds no CUDA device")]
    CudaUnavailable,
}

impl FromStr for DeviceChoice {
    type Err = DeviceError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            other => Err(DeviceError::Unknown(other.to_string())),
        }
    }
}

impl DeviceChoice {
    pub fn resolve(self) -> Result<tch::Device, DeviceError> {
        match self {
            Self::Cpu => Ok(tch::Device::Cpu),
            Self::Auto => Ok(tch::Device::cuda_if_available()),
            Self::Cuda if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
            Self::Cuda => Err(DeviceError::CudaUnavailable),
        }
    }
}

/// The same N×C×H×W values laid out channels-last (NHWC strides); other ranks unchanged.
/// libtorch's oneDNN convolutions take their faster NHWC kernels when an input or a weight is
/// so laid out, and each layer's output keeps the layout, so one conversion at a network's
/// entrance serves it all: segmentation training ran 1.45 × as fast on this machine
/// (docs/benchmarks.md). Values and shapes are unchanged.
pub fn channels_last(xs: &tch::Tensor) -> tch::Tensor {
    match xs.size()[..] {
        // One channel is contiguous either way; only its stride tells libtorch the layout.
        [n, 1, h, w] => xs
            .contiguous()
            .as_strided([n, 1, h, w], [h * w, 1, w, 1], None),
        [_, _, _, _] => xs.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]),
        _ => xs.shallow_clone(),
    }
}
