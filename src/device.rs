//! Choosing the torch device that workers train and infer on, the memory layout its
//! convolutions run fastest in, and the number format its inference runs in.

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
    #[error("{PRECISION_ENV}={0:?} is not a precision; expected auto, f32 or bf16")]
    UnknownPrecision(String),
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
    /// The device, after checking [`PRECISION_ENV`] so that a wrong value stops a command at
    /// its start rather than falling back to f32 in silence.
    pub fn resolve(self) -> Result<tch::Device, DeviceError> {
        Precision::from_env()?;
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

/// Environment variable that overrides [`Precision::for_inference`]: `auto` (the default),
/// `f32` or `bf16`.
pub const PRECISION_ENV: &str = "TERRASENSE_INFERENCE_PRECISION";

/// The number format a frozen network infers in. Training always runs in f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F32,
    /// bfloat16 weights and activations; oneDNN accumulates the dot products in f32.
    Bf16,
}

impl Precision {
    pub fn kind(self) -> tch::Kind {
        match self {
            Self::F32 => tch::Kind::Float,
            Self::Bf16 => tch::Kind::BFloat16,
        }
    }

    /// The name [`Self::parse`] reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }

    /// Converts every floating-point variable of `vs` to this precision.
    pub fn apply(self, vs: &mut tch::nn::VarStore) {
        match self {
            Self::F32 => vs.float(),
            Self::Bf16 => vs.bfloat16(),
        }
    }

    /// What [`PRECISION_ENV`] asks for: `None` for `auto` or when unset.
    pub fn from_env() -> Result<Option<Self>, DeviceError> {
        std::env::var(PRECISION_ENV).map_or(Ok(None), |v| Self::parse(&v))
    }

    /// A value of [`PRECISION_ENV`]: `None` for `auto`.
    pub fn parse(value: &str) -> Result<Option<Self>, DeviceError> {
        match value {
            "auto" => Ok(None),
            "f32" => Ok(Some(Self::F32)),
            "bf16" => Ok(Some(Self::Bf16)),
            other => Err(DeviceError::UnknownPrecision(other.to_string())),
        }
    }

    /// The precision inference on `device` runs in: [`PRECISION_ENV`] when set, else bf16 on
    /// a CPU whose vector units multiply bf16 natively (AVX512-BF16, which CPUs with AMX have too), where the
    /// EfficientNet-Lite0 encoder infers about 3 × as fast as in f32 (docs/benchmarks.md), and
    /// f32 elsewhere (emulated bf16 is slower; CUDA not measured). The `serve` and `worker`
    /// commands check the variable when they resolve their device ([`DeviceChoice::resolve`]), so an invalid value stops them there; here it means f32.
    pub fn for_inference(device: tch::Device) -> Self {
        match Self::from_env() {
            Ok(Some(chosen)) => chosen,
            Ok(None) if device == tch::Device::Cpu && cpu_multiplies_bf16() => Self::Bf16,
            Ok(None) | Err(_) => Self::F32,
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn cpu_multiplies_bf16() -> bool {
    // Every x86 CPU with AMX-BF16 also has AVX512-BF16 (whose detection is stable).
    std::arch::is_x86_feature_detected!("avx512bf16")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_multiplies_bf16() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precision_values_parse_and_a_wrong_one_is_named() {
        assert_eq!(Precision::parse("auto").unwrap(), None);
        assert_eq!(Precision::parse("f32").unwrap(), Some(Precision::F32));
        assert_eq!(Precision::parse("bf16").unwrap(), Some(Precision::Bf16));
        let err = Precision::parse("fp16").unwrap_err().to_string();
        assert!(
            err.contains(PRECISION_ENV) && err.contains("\"fp16\""),
            "{err}"
        );
        assert_eq!(Precision::Bf16.kind(), tch::Kind::BFloat16);
    }

    #[test]
    fn cuda_infers_in_f32_unless_asked() {
        if std::env::var_os(PRECISION_ENV).is_none() {
            assert_eq!(
                Precision::for_inference(tch::Device::Cuda(0)),
                Precision::F32
            );
        }
    }
}
