//! Proves the EfficientNet-Lite0 port against the plain PyTorch reference
//! (`scripts/efficientnet_reference.py`, whose output is the committed fixture) and on a
//! photo of a cat. Regenerate the fixture with
//! `.venv/bin/python scripts/efficientnet_reference.py`.

use std::path::Path;

use tch::{Device, Kind, Tensor};
use terrasense::device::Precision;
use terrasense::vision::efficientnet::{
    preprocess_patch, weights_path, EfficientNetLite0, VisionError, FEATURE_CHANNELS, FEATURE_DIM,
};

const FIXTURE: &str = "tests/fixtures/efficientnet_reference.safetensors";
const CHELSEA: &str = "tests/fixtures/chelsea.png";
/// ImageNet's domestic cats: tabby, tiger cat, Persian, Siamese, Egyptian cat.
const CAT_CLASSES: std::ops::RangeInclusive<i64> = 281..=285;

/// The model in f32, as the reference computes; the test fails, naming the file, when the
/// weights are absent.
fn model() -> EfficientNetLite0 {
    match EfficientNetLite0::load_in(weights_path(), Device::Cpu, Precision::F32) {
        Ok(model) => model,
        // A missing prerequisite is a test failure, never a silent pass.
        Err(e @ VisionError::WeightsMissing { .. }) => {
            panic!("{e}: the ImageNet weights are this test's prerequisite; `make setup` installs them")
        }
        Err(e) => panic!("{e}"),
    }
}

fn fixture(name: &str) -> Tensor {
    let tensors = Tensor::read_safetensors(FIXTURE).expect("reading the reference fixture");
    tensors
        .into_iter()
        .find(|(n, _)| n == name)
        .map(|(_, t)| t)
        .unwrap_or_else(|| panic!("{name} not in {FIXTURE}"))
}

/// The reference script's 2×3×224×224 input: a 64-bit integer hash of the flat index, its
/// top 24 bits scaled to [-2, 2), so both sides produce the same floats exactly.
fn hash_input() -> Tensor {
    let values: Vec<f32> = (0..2u64 * 3 * 224 * 224)
        .map(|i| {
            let mut x = i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            x ^= x >> 33;
            x = x.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
            x ^= x >> 33;
            ((x >> 40) as f32) / (1u32 << 24) as f32 * 4.0 - 2.0
        })
        .collect();
    Tensor::from_slice(&values).view([2, 3, 224, 224])
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

fn chelsea() -> image::RgbImage {
    image::open(Path::new(CHELSEA))
        .expect("reading chelsea.png")
        .to_rgb8()
}

#[test]
fn logits_match_pytorch_reference() {
    let model = model();
    let input = hash_input();
    let head = fixture("hash_input_head");
    assert_eq!(
        max_abs_diff(&input.view([-1]).narrow(0, 0, 16), &head),
        0.0,
        "inputs differ"
    );
    let expected = fixture("hash_logits");
    let logits = tch::no_grad(|| model.forward_logits(&input));
    assert_eq!(logits.size(), [2, 1000]);
    let diff = max_abs_diff(&logits, &expected);
    eprintln!("max |logits - PyTorch| on the hash input: {diff:.2e}");
    assert!(diff < 1e-3, "max abs difference {diff}");
}

#[test]
fn chelsea_is_a_cat_like_in_pytorch() {
    let model = model();
    let photo = chelsea();
    assert_eq!(photo.dimensions(), (224, 224));
    let xs = preprocess_patch(&photo).unsqueeze(0);
    let logits = tch::no_grad(|| model.forward_logits(&xs));
    let top1 = logits.argmax(1, false).int64_value(&[0]);
    assert!(
        CAT_CLASSES.contains(&top1),
        "top-1 class {top1} is not a cat"
    );
    let expected = fixture("chelsea_logits");
    assert_eq!(
        expected.argmax(1, false).int64_value(&[0]),
        top1,
        "PyTorch's top-1 differs"
    );
    let diff = max_abs_diff(&logits, &expected);
    assert!(diff < 1e-3, "max abs difference to PyTorch {diff}");
}

#[test]
fn features_are_what_the_classifier_sees() {
    let model = model();
    let xs = preprocess_patch(&chelsea()).unsqueeze(0);
    let (features, logits) = tch::no_grad(|| (model.features(&xs), model.forward_logits(&xs)));
    assert_eq!(features.size(), [1, FEATURE_DIM as i64]);
    let refit = tch::no_grad(|| model.net().classify(&features));
    assert!(max_abs_diff(&refit, &logits) < 1e-5);
    // Pooled after ReLU6: every component lies in [0, 6].
    assert!(features.min().double_value(&[]) >= 0.0 && features.max().double_value(&[]) <= 6.0);
}

#[test]
fn embed_patches_matches_features_and_batches_agree() {
    let model = model();
    let photo = chelsea();
    // A smaller patch exercises the resize path; the photo itself needs none.
    let small = image::imageops::resize(&photo, 96, 96, image::imageops::FilterType::Triangle);
    let patches = vec![photo.clone(), small, photo.clone()];
    let one_by_one = model.embed_patches(&patches, 1).expect("embedding");
    let batched = model.embed_patches(&patches, 2).expect("embedding");
    assert_eq!(one_by_one.len(), 3);
    let direct = tch::no_grad(|| model.features(&preprocess_patch(&photo).unsqueeze(0)));
    let direct = Vec::<f32>::try_from(direct.view([-1])).expect("features to vec");
    for (a, b) in one_by_one.iter().zip(&batched) {
        let d = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(d < 1e-4, "batch of 1 vs 2 differ by {d}");
    }
    let d = one_by_one[0]
        .iter()
        .zip(&direct)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(d < 1e-5, "embed_patches vs features differ by {d}");
    // The resized cat stays near the cat, far from noise: cosine similarity.
    let cos = |a: &[f32], b: &[f32]| {
        let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let n = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        dot / (n(a) * n(b))
    };
    assert!(cos(&one_by_one[0], &one_by_one[1]) > 0.8);
    assert!(matches!(
        model.embed_patches(&patches, 0),
        Err(VisionError::ZeroBatch)
    ));
    let empty = vec![image::RgbImage::new(0, 5)];
    assert!(matches!(
        model.embed_patches(&empty, 4),
        Err(VisionError::EmptyPatch {
            index: 0,
            width: 0,
            height: 5
        })
    ));
}

/// bf16 inference (the default on CPUs that multiply bf16 natively) keeps the patch features
/// the triplets and the merge by look compare: each patch's features point where the f32
/// ones do, and the nearest patch stays the nearest. bf16 runs on any CPU (emulated where the
/// instructions are missing), so this runs everywhere.
#[test]
fn bf16_patch_features_keep_their_direction_and_neighbours() {
    let photo = chelsea();
    let patches: Vec<image::RgbImage> = (0..12u32)
        .map(|i| image::imageops::crop_imm(&photo, (i % 4) * 40, (i / 4) * 50, 60, 60).to_image())
        .collect();
    let f32_model = model();
    let bf16_model =
        EfficientNetLite0::load_in(weights_path(), Device::Cpu, Precision::Bf16).expect("weights");
    assert_eq!(bf16_model.precision(), Precision::Bf16);
    let exact = f32_model.embed_patches(&patches, 4).expect("f32 features");
    let rounded = bf16_model
        .embed_patches(&patches, 4)
        .expect("bf16 features");
    let cos = |a: &[f32], b: &[f32]| {
        let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let n = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        dot / (n(a) * n(b))
    };
    let nearest = |all: &[[f32; FEATURE_DIM]], i: usize| {
        (0..all.len())
            .filter(|&j| j != i)
            .max_by(|&a, &b| cos(&all[i], &all[a]).total_cmp(&cos(&all[i], &all[b])))
    };
    for i in 0..patches.len() {
        let c = cos(&exact[i], &rounded[i]);
        assert!(
            c > 0.995,
            "patch {i}: cosine between f32 and bf16 features {c}"
        );
        assert_eq!(nearest(&exact, i), nearest(&rounded, i), "patch {i}");
    }
    // The logits still see the cat.
    let xs = preprocess_patch(&photo).unsqueeze(0);
    let top1 = tch::no_grad(|| bf16_model.forward_logits(&xs)).argmax(1, false);
    assert!(CAT_CLASSES.contains(&top1.int64_value(&[0])));
}

#[test]
fn feature_maps_have_strides_4_8_16_32() {
    let model = model();
    // 200 is not a multiple of 32: "SAME" padding rounds each stride-2 stage up.
    let xs = Tensor::zeros([1, 3, 200, 200], (Kind::Float, Device::Cpu));
    let maps = tch::no_grad(|| model.forward_features(&xs));
    let sides: Vec<i64> = maps.iter().map(|m| m.size()[3]).collect();
    let channels: Vec<i64> = maps.iter().map(|m| m.size()[1]).collect();
    assert_eq!(sides, [50, 25, 13, 7]);
    assert_eq!(channels, FEATURE_CHANNELS);
}

#[test]
fn missing_weights_name_the_path_and_the_fix() {
    let err = EfficientNetLite0::load("/nonexistent/lite0.safetensors", Device::Cpu).unwrap_err();
    let message = err.to_string();
    assert!(message.contains("/nonexistent/lite0.safetensors") && message.contains("make setup"));
}

/// The device that `TERRASENSE_DEVICE` (`auto|cpu|cuda`, default cpu) names.
fn chosen_device() -> Device {
    let choice = std::env::var("TERRASENSE_DEVICE").unwrap_or_else(|_| "cpu".into());
    let choice: terrasense::device::DeviceChoice = choice.parse().expect("TERRASENSE_DEVICE");
    choice.resolve().expect("resolving the device")
}

/// The port on the chosen device (run on a GPU machine with
/// `TERRASENSE_DEVICE=cuda cargo test --test efficientnet on_device -- --ignored --nocapture`).
#[test]
#[ignore = "device check; run by hand"]
fn on_device_logits_and_cat() {
    let device = chosen_device();
    let model = EfficientNetLite0::load(weights_path(), device).expect("weights");
    let logits = tch::no_grad(|| model.forward_logits(&hash_input().to_device(device)));
    let diff = max_abs_diff(&logits.to_device(Device::Cpu), &fixture("hash_logits"));
    let photo = preprocess_patch(&chelsea()).unsqueeze(0).to_device(device);
    let top1 = tch::no_grad(|| model.forward_logits(&photo))
        .argmax(1, false)
        .int64_value(&[0]);
    eprintln!("{device:?}: max |logits - PyTorch CPU| {diff:.2e}, chelsea top-1 {top1}");
    assert!(CAT_CLASSES.contains(&top1));
}

/// Patches per second of `embed_patches` (64×64 patches, so the resize is timed too), 1 and 2
/// torch threads alternated, 5 runs each, medians:
/// `cargo test --test efficientnet bench -- --ignored --nocapture`.
#[test]
#[ignore = "benchmark; run by hand"]
fn bench_embed_patches() {
    let device = chosen_device();
    let model = EfficientNetLite0::load(weights_path(), device).expect("weights");
    let photo = chelsea();
    let patches: Vec<image::RgbImage> = (0..64u32)
        .map(|i| image::imageops::crop_imm(&photo, (i % 8) * 20, (i / 8) * 20, 64, 64).to_image())
        .collect();
    let batch = 32;
    model
        .embed_patches(&patches[..batch], batch)
        .expect("warm-up");
    let thread_counts: &[i32] = if device == Device::Cpu { &[1, 2] } else { &[1] };
    let mut rates: Vec<Vec<f64>> = vec![Vec::new(); thread_counts.len()];
    for _ in 0..5 {
        for (k, &threads) in thread_counts.iter().enumerate() {
            tch::set_num_threads(threads);
            let start = std::time::Instant::now();
            let out = model.embed_patches(&patches, batch).expect("embedding");
            if device != Device::Cpu {
                tch::Cuda::synchronize(0);
            }
            rates[k].push(out.len() as f64 / start.elapsed().as_secs_f64());
        }
    }
    for (k, &threads) in thread_counts.iter().enumerate() {
        rates[k].sort_by(f64::total_cmp);
        eprintln!(
            "{device:?}, {threads} thread(s), batch {batch}: median {:.1} patches/s (runs {:?})",
            rates[k][2],
            rates[k]
                .iter()
                .map(|r| format!("{r:.1}"))
                .collect::<Vec<_>>()
        );
    }
}
