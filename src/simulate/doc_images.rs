//! Figures of docs/simulator.md, made from a simulator run so a reader can see what it makes:
//! frames next to their dense BEV masks, a top view of the world with the drive, and a
//! spectrogram of each class's wheel sound (from a small STFT here, not the audio stage's).

use std::path::Path;

use image::{Rgb, RgbImage};

use super::drive::PlanarState;
use super::gt::{GroundTruth, UNSEEN};
use super::sound::class_sample;
use super::texture::flat_color;
use super::{SimError, SimParams, TerrainClass};
use crate::geometry::pose::Trajectory;
use rand::Rng;

/// An sRGB display color per class (the flat debug colors, gamma-encoded).
pub fn class_rgb(class: u8) -> Rgb<u8> {
    match TerrainClass::from_index(class) {
        Some(c) => Rgb(flat_color(c).map(|l| (255.0 * l.powf(1.0 / 2.2)).round() as u8)),
        None => Rgb([0, 0, 0]),
    }
}

fn image_err(path: &Path) -> impl FnOnce(image::ImageError) -> SimError + '_ {
    move |source| SimError::Image {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes every figure for the run in `out_dir` into `dir`; names carry the condition.
pub fn write_all(params: &SimParams, out_dir: &Path, dir: &Path) -> Result<(), SimError> {
    std::fs::create_dir_all(dir).map_err(|source| SimError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let gt = GroundTruth::load(&out_dir.join("gt"))?;
    let cond = params.condition.name();
    let n = gt.frames.len();
    let picks = [n / 3, (2 * n) / 3];
    for &k in picks.iter().filter(|&&k| k < n) {
        let src = out_dir.join("bundle").join(super::frame_file(k));
        let frame = image::open(&src).map_err(image_err(&src))?.into_rgb8();
        let path = dir.join(format!("frame_{cond}_{k:06}.png"));
        half_size(&frame).save(&path).map_err(image_err(&path))?;
        if let Some(mask) = gt.mask(k)? {
            let (w, h) = (gt.meta.bev.width() as u32, gt.meta.bev.height() as u32);
            let img = RgbImage::from_fn(w, h, |x, y| {
                let c = mask[(y * w + x) as usize];
                if c == UNSEEN {
                    Rgb([230, 230, 230])
                } else {
                    class_rgb(c)
                }
            });
            let path = dir.join(format!("mask_{cond}_{k:06}.png"));
            img.save(&path).map_err(image_err(&path))?;
        }
    }
    let poses_path = out_dir.join("gt").join("poses_true.tum");
    let text = std::fs::read_to_string(&poses_path).map_err(|source| SimError::Io {
        path: poses_path.clone(),
        source,
    })?;
    let trajectory = Trajectory::parse_tum(&text)?;
    let path = dir.join(format!("world_{cond}.png"));
    world_top_view(&gt, &trajectory)
        .save(&path)
        .map_err(image_err(&path))?;
    for (class, img) in class_views(params)? {
        let path = dir.join(format!("view_{cond}_{}.png", class.name()));
        half_size(&img).save(&path).map_err(image_err(&path))?;
    }
    // One dB scale for all classes, so that loudness compares across the figures.
    let spectra: Vec<(TerrainClass, Vec<f32>, usize)> = TerrainClass::ALL
        .iter()
        .map(|&class| {
            let (db, frames) = stft_db(&class_sample(
                class,
                0.6,
                3.0,
                params.seed,
                &super::campus::Campus::new(params.campus),
            ));
            (class, db, frames)
        })
        .collect();
    let max_db = spectra
        .iter()
        .flat_map(|(_, db, _)| db.iter().copied())
        .fold(f32::NEG_INFINITY, f32::max);
    for (class, db, frames) in &spectra {
        let path = dir.join(format!("spectrogram_{}.png", class.name()));
        spectrogram_image(db, *frames, max_db)
            .save(&path)
            .map_err(image_err(&path))?;
    }
    Ok(())
}

/// Frames at half size keep the docs' images small (a full PNG frame is about 500 kB).
fn half_size(img: &RgbImage) -> RgbImage {
    image::imageops::resize(
        img,
        img.width() / 2,
        img.height() / 2,
        image::imageops::FilterType::Triangle,
    )
}

/// One frame per class, from a spot of the run's world where at least 80% of the BEV grid
/// the camera sees is that class.
pub fn class_views(params: &SimParams) -> Result<Vec<(TerrainClass, RgbImage)>, SimError> {
    let world = super::world::generate(params.seed).keep_terrains(params.terrains);
    let manifest = super::example_manifest(0.0);
    let camera = manifest.camera_model();
    let setup = super::render::RenderSetup::new(&camera);
    let fields = super::render::fields_for(&world);
    let bev = manifest.bev.unwrap_or(super::gt::CONTRACT_BEV);
    let visible = bev.pixel_lookup(&camera);
    let seen = visible.iter().filter(|v| v.is_some()).count().max(1);
    let mut rng = super::rng::stream(params.seed, "doc", 0);
    let size = world.width as f64 * world.resolution;
    let mut out = Vec::new();
    for class in TerrainClass::ALL {
        for attempt in 0..20_000u32 {
            let state = PlanarState {
                t: 0.0,
                x: world.origin[0] + rng.random::<f64>() * size,
                y: world.origin[1] + rng.random::<f64>() * size,
                yaw: rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
                speed: 0.6,
                yaw_rate: 0.0,
            };
            if world.class_at(state.x, state.y) != class as u8 {
                continue;
            }
            let mask = super::gt::dense_mask(&world, &bev, &visible, &state);
            let share = mask.iter().filter(|&&c| c == class as u8).count() as f64 / seen as f64;
            if share >= 0.8 || attempt == 19_999 {
                let img = super::render::render_frame(
                    &world,
                    &fields,
                    &setup,
                    &state,
                    params.condition,
                    super::render::Shading::Textured(super::campus::Campus::new(params.campus)),
                    attempt,
                );
                out.push((class, img));
                break;
            }
        }
    }
    Ok(out)
}

/// The world raster, 4 cells to a pixel, with the true drive in white.
pub fn world_top_view(gt: &GroundTruth, trajectory: &Trajectory) -> RgbImage {
    const DOWN: usize = 4;
    let world = &gt.world;
    let (w, h) = (world.width / DOWN, world.height / DOWN);
    let mut img = RgbImage::from_fn(w as u32, h as u32, |x, y| {
        class_rgb(world.cells[(y as usize * DOWN) * world.width + x as usize * DOWN])
    });
    for p in trajectory.poses() {
        let t = p.pose.translation.vector;
        if let Some((row, col)) = world.cell_of(t.x, t.y) {
            let (px, py) = ((col / DOWN) as u32, (row / DOWN) as u32);
            if px < w as u32 && py < h as u32 {
                img.put_pixel(px, py, Rgb([255, 255, 255]));
            }
        }
    }
    img
}

/// In-place iterative radix-2 FFT of (re, im) of a power-of-two length.
fn fft(re: &mut [f32], im: &mut [f32]) {
    let n = re.len();
    let mut j = 0;
    for i in 1..n {
        let mut bit = n >> 1;
        while j & bit != 0 {
            j ^= bit;
            bit >>= 1;
        }
        j |= bit;
        if i < j {
            re.swap(i, j);
            im.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= n {
        let ang = -std::f32::consts::TAU / len as f32;
        for start in (0..n).step_by(len) {
            for k in 0..len / 2 {
                let (s, c) = (ang * k as f32).sin_cos();
                let (a, b) = (start + k, start + k + len / 2);
                let (xr, xi) = (re[b] * c - im[b] * s, re[b] * s + im[b] * c);
                re[b] = re[a] - xr;
                im[b] = im[a] - xi;
                re[a] += xr;
                im[a] += xi;
            }
        }
        len <<= 1;
    }
}

const STFT_N: usize = 1024;
const STFT_HOP: usize = 512;

/// Power spectra in dB of 1024-sample Hann windows at a hop of 512, frame-major; and the
/// number of frames.
pub fn stft_db(samples: &[f32]) -> (Vec<f32>, usize) {
    let frames = samples.len().saturating_sub(STFT_N) / STFT_HOP + 1;
    let bins = STFT_N / 2;
    let window: Vec<f32> = (0..STFT_N)
        .map(|i| 0.5 - 0.5 * (std::f32::consts::TAU * i as f32 / STFT_N as f32).cos())
        .collect();
    let mut db = vec![0.0f32; frames * bins];
    for f in 0..frames {
        let mut re: Vec<f32> = (0..STFT_N)
            .map(|i| samples.get(f * STFT_HOP + i).copied().unwrap_or(0.0) * window[i])
            .collect();
        let mut im = vec![0.0f32; STFT_N];
        fft(&mut re, &mut im);
        for b in 0..bins {
            db[f * bins + b] = 10.0 * (re[b] * re[b] + im[b] * im[b] + 1e-12).log10();
        }
    }
    (db, frames)
}

/// A spectrogram image of [`stft_db`] output: 0 to 11 kHz bottom to top, 70 dB below
/// `max_db` to `max_db`, two pixels per frame.
pub fn spectrogram_image(db: &[f32], frames: usize, max_db: f32) -> RgbImage {
    let bins = STFT_N / 2;
    let shown = bins / 2;
    RgbImage::from_fn((frames * 2) as u32, shown as u32, |x, y| {
        let b = shown - 1 - y as usize;
        let v = ((db[(x as usize / 2) * bins + b] - max_db + 70.0) / 70.0).clamp(0.0, 1.0);
        // A dark-blue → yellow ramp.
        Rgb([
            (255.0 * v.powf(0.8)) as u8,
            (255.0 * v.powf(1.6)) as u8,
            (255.0 * (0.5 * (1.0 - v) + 0.3 * v)) as u8,
        ])
    })
}
