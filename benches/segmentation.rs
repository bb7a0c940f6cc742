//! Segmentation inference speed: 200 × 200 BEV frames one at a time and in batches of 8
//! (normalise, network, softmax, argmax), in f32 and, where the CPU multiplies bf16 natively,
//! in the bf16 the service infers in; the median of `--runs` timed batches after a warm-up,
//! on `--threads` libtorch threads. `--out DIR` also writes the model's weights, the input frame and its
//! prediction so `scripts/segmentation_reference.py` checks it runs the same network and times
//! it in PyTorch eager (`scripts/bench_segmentation.sh` alternates the two).
//!
//!     cargo bench --profile dev --bench segmentation -- --threads 1 --runs 20 --out target/seg-bench
//!
//! `--architectures skip-decoder,deeplabv3-plus,fast-scnn` times each network side by side
//! (issue 17's architectures table) and prints its parameters; `--out` and `--train-frozen`
//! concern the first.

use std::path::PathBuf;

use std::sync::Arc;

use clap::ValueEnum;
use image::{Rgb, RgbImage};
use tch::Device;
use terrasense::segmentation::{
    train, Architecture, Lineage, NoProgress, SegNetConfig, SegSample, SegmentationConfig,
    SegmentationModel, SelfTraining, TrainConfig,
};
use terrasense::vision::efficientnet::weights_path;

struct Args {
    threads: i32,
    runs: usize,
    side: u32,
    out: Option<PathBuf>,
    /// Time training steps (batch 8, this many frozen encoder blocks) instead of inference.
    train_frozen: Option<usize>,
    architectures: Vec<Architecture>,
}

fn parse_args() -> Args {
    let mut args = Args {
        threads: 1,
        runs: 20,
        side: 200,
        out: None,
        train_frozen: None,
        architectures: vec![Architecture::default()],
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_default();
        match flag.as_str() {
            "--threads" => args.threads = value().parse().unwrap_or(1),
            "--runs" => args.runs = value().parse().unwrap_or(20),
            "--side" => args.side = value().parse().unwrap_or(200),
            "--out" => args.out = Some(PathBuf::from(value())),
            "--train-frozen" => args.train_frozen = value().parse().ok(),
            "--architectures" => {
                args.architectures = value()
                    .split(',')
                    .filter_map(|name| Architecture::from_str(name, true).ok())
                    .collect()
            }
            _ => {} // cargo bench passes --bench
        }
    }
    args
}

/// A deterministic frame: smooth color fields plus a hashed texture.
fn frame(side: u32) -> RgbImage {
    RgbImage::from_fn(side, side, |x, y| {
        let h = (x.wrapping_mul(2_654_435_761) ^ y.wrapping_mul(40_503)) >> 7;
        Rgb([
            ((x * 255 / side) as u8).wrapping_add((h & 31) as u8),
            ((y * 255 / side) as u8).wrapping_add(((h >> 5) & 31) as u8),
            (((x + y) * 127 / side) as u8).wrapping_add(((h >> 10) & 31) as u8),
        ])
    })
}

/// Seconds per training frame: `runs` epochs of 16 frames in batches of 8, median epoch.
fn bench_training(
    image: &RgbImage,
    frozen_blocks: usize,
    runs: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    let n = (image.width() * image.height()) as usize;
    let visible: Arc<[bool]> = vec![true; n].into();
    let samples: Vec<SegSample> = (0..16u8)
        .map(|i| SegSample {
            image: image.clone(),
            labels: (0..n).map(|p| ((p / 997 + i as usize) % 5) as u8).collect(),
            visible: visible.clone(),
            recording: 0,
            pose: None,
        })
        .collect();
    let config = SegmentationConfig {
        net: SegNetConfig::default(),
        train: TrainConfig {
            epochs: runs,
            batch_size: 8,
            frozen_blocks,
            // Timed per epoch: no self-training epochs after the timed ones.
            self_training: SelfTraining::off(),
            ..TrainConfig::default()
        },
        class_weights: Vec::new(),
        lineage: Lineage::default(),
        color_reference: None,
        class_colors: None,
    };
    let model = train(&samples, &config, None, Device::Cpu, &NoProgress)?;
    let per_frame: Vec<f64> = model
        .curve
        .epochs
        .iter()
        .map(|e| e.seconds / samples.len() as f64)
        .collect();
    println!(
        "tch segmentation training {}x{}, {} frozen blocks, {} thread(s): median {:.3} s per frame ({:?})",
        image.width(),
        image.height(),
        frozen_blocks,
        tch::get_num_threads(),
        median(per_frame.clone()),
        per_frame
    );
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = parse_args();
    tch::set_num_threads(args.threads);
    let image = frame(args.side);
    if let Some(frozen_blocks) = args.train_frozen {
        return bench_training(&image, frozen_blocks, args.runs);
    }
    let weights = weights_path();
    for (index, &architecture) in args.architectures.iter().enumerate() {
        let net = SegNetConfig {
            architecture,
            ..SegNetConfig::default()
        };
        let model = SegmentationModel::untrained(&net, Some(&weights), 7, Device::Cpu)?;
        println!("{architecture:?}: {} parameters", model.parameters());
        bench_inference(&model, &image, &args)?;
        if let (0, Some(out)) = (index, &args.out) {
            model.save(out)?;
            image.save(out.join("input.png"))?;
            let visible = vec![true; (args.side * args.side) as usize];
            let p = model.predict(&image, &visible)?;
            std::fs::write(out.join("classes.u8"), &p.classes)?;
            let conf: Vec<u8> = p.confidence.iter().flat_map(|c| c.to_le_bytes()).collect();
            std::fs::write(out.join("confidence.f32"), conf)?;
        }
    }
    Ok(())
}

/// f32 and, where the CPU has it, bf16, in batches of 1 and 8.
fn bench_inference(
    model: &SegmentationModel,
    image: &RgbImage,
    args: &Args,
) -> Result<(), Box<dyn std::error::Error>> {
    let visible = vec![true; (args.side * args.side) as usize];
    let bf16 = model.inference_copy()?;
    let mut nets = vec![("f32", model)];
    if let Some(m) = &bf16 {
        nets.push(("bf16", m));
    }
    let reference = model.predict(image, &visible)?;
    for (name, net) in nets {
        for batch in [1, 8] {
            let ms = net.median_ms_per_frame(&[(image, &visible[..])], batch, (3, args.runs))?;
            let agree = net
                .predict(image, &visible)?
                .classes
                .iter()
                .zip(&reference.classes)
                .filter(|(a, b)| a == b)
                .count() as f64
                / reference.classes.len() as f64;
            println!(
                "tch segmentation inference {0}x{0}, {1} thread(s), {name}, batch {batch}: \
                 median {ms:.1} ms per frame over {2} batches (classes as f32 on {3:.2} % of pixels)",
                args.side,
                args.threads,
                args.runs,
                agree * 100.0
            );
        }
    }
    Ok(())
}
