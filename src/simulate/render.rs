//! Camera frames by per-pixel ray casting: each pixel's ray meets the ground plane of
//! `base_link` at a point that is the same in every frame (the camera is rigid on a planar
//! robot), so the rays are cast once through [`CameraModel::pixel_to_ground`] and each frame
//! only moves those points into the world by the robot's pose and shades them. Dusk adds a
//! darker, color-cast exposure, sensor noise and motion blur along each pixel's image motion.

use image::RgbImage;
use nalgebra::Point3;

use super::campus::Campus;
use super::drive::PlanarState;
use super::rng::mix64;
use super::texture::{albedo, flat_color, GroundFields};
use super::world::WorldMap;
use super::{Condition, TerrainClass};
use crate::geometry::camera::CameraModel;

/// How ground is shaded: the textured look of a campus, or one flat color per class
/// (geometry checks).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shading {
    Textured(Campus),
    FlatClass,
}

/// The slow shading fields over the whole world, computed once per run.
pub fn fields_for(world: &WorldMap) -> GroundFields {
    GroundFields::new(
        world.origin[0] as f32,
        world.origin[1] as f32,
        (world.width as f64 * world.resolution) as f32,
    )
}

/// Per-pixel quantities that are the same for every frame.
#[derive(Debug, Clone)]
pub struct RenderSetup {
    pub width: usize,
    pub height: usize,
    /// Ground point of each pixel in `base_link` (x, y); NaN above the horizon.
    ground: Vec<[f32; 2]>,
    /// Ground length one pixel spans (the larger of its two sides), metres.
    footprint_m: Vec<f32>,
    vignette: Vec<f32>,
    /// Image motion of each pixel per metre driven forward and per radian turned left.
    flow_forward: Vec<[f32; 2]>,
    flow_yaw: Vec<[f32; 2]>,
}

impl RenderSetup {
    pub fn new(camera: &CameraModel) -> Self {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let n = w * h;
        let mut setup = Self {
            width: w,
            height: h,
            ground: Vec::with_capacity(n),
            footprint_m: Vec::with_capacity(n),
            vignette: Vec::with_capacity(n),
            flow_forward: Vec::with_capacity(n),
            flow_yaw: Vec::with_capacity(n),
        };
        let diag2 = (camera.cx * camera.cx + camera.cy * camera.cy).max(1.0);
        for v in 0..h {
            for u in 0..w {
                let (uf, vf) = (u as f64, v as f64);
                let ground = camera.pixel_to_ground(uf, vf);
                let r2 = ((uf - camera.cx).powi(2) + (vf - camera.cy).powi(2)) / diag2;
                setup.vignette.push((1.0 - 0.35 * r2) as f32);
                let Some(g) = ground else {
                    setup.ground.push([f32::NAN; 2]);
                    setup.footprint_m.push(f32::INFINITY);
                    setup.flow_forward.push([0.0; 2]);
                    setup.flow_yaw.push([0.0; 2]);
                    continue;
                };
                setup.ground.push([g.x as f32, g.y as f32]);
                let side = |du: f64, dv: f64| {
                    camera
                        .pixel_to_ground(uf + du, vf + dv)
                        .map(|p| (p - g).norm())
                        .unwrap_or(f64::INFINITY)
                };
                setup
                    .footprint_m
                    .push(side(1.0, 0.0).max(side(0.0, 1.0)) as f32);
                setup.flow_forward.push(flow(
                    camera,
                    &g,
                    (uf, vf),
                    |p| Point3::new(p.x - 1e-3, p.y, 0.0),
                    1e-3,
                ));
                setup.flow_yaw.push(flow(
                    camera,
                    &g,
                    (uf, vf),
                    |p| {
                        let (s, c) = (-1e-4f64).sin_cos();
                        Point3::new(c * p.x - s * p.y, s * p.x + c * p.y, 0.0)
                    },
                    1e-4,
                ));
            }
        }
        setup
    }

    /// The ground point of pixel (u, v) in `base_link`, if it sees the ground.
    pub fn ground_of(&self, u: usize, v: usize) -> Option<(f64, f64)> {
        let g = self.ground[v * self.width + u];
        (!g[0].is_nan()).then_some((g[0] as f64, g[1] as f64))
    }
}

/// Pixel motion per unit of robot motion `eps`, where `moved` maps a ground point of the old
/// `base_link` into the new one.
fn flow(
    camera: &CameraModel,
    g: &Point3<f64>,
    pixel: (f64, f64),
    moved: impl Fn(&Point3<f64>) -> Point3<f64>,
    eps: f64,
) -> [f32; 2] {
    match camera.project_base(&moved(g)) {
        Some((u, v)) => [((u - pixel.0) / eps) as f32, ((v - pixel.1) / eps) as f32],
        None => [0.0; 2],
    }
}

/// Exposure and sensor of a lighting condition.
struct Look {
    gain: [f32; 3],
    /// How much of the world-fixed shadow shows (low sun at dusk: diffuse light).
    shadow: f32,
    noise_sigma: f32,
    exposure_s: f32,
}

fn look(condition: Condition) -> Look {
    match condition {
        Condition::Day => Look {
            gain: [3.0, 3.0, 2.9],
            shadow: 1.0,
            noise_sigma: 0.010,
            exposure_s: 0.004,
        },
        Condition::Dusk => Look {
            gain: [1.05, 0.78, 0.70],
            shadow: 0.4,
            noise_sigma: 0.035,
            exposure_s: 0.04,
        },
    }
}

/// Linear [0, 1] → sRGB 8-bit, through a table.
struct Srgb([u8; 4096]);

impl Srgb {
    fn new() -> Self {
        let mut t = [0u8; 4096];
        for (k, out) in t.iter_mut().enumerate() {
            let l = k as f64 / 4095.0;
            let s = if l <= 0.003_130_8 {
                12.92 * l
            } else {
                1.055 * l.powf(1.0 / 2.4) - 0.055
            };
            *out = (s * 255.0).round().clamp(0.0, 255.0) as u8;
        }
        Self(t)
    }

    #[inline]
    fn encode(&self, linear: f32) -> f32 {
        self.0[(linear.clamp(0.0, 1.0) * 4095.0) as usize] as f32
    }
}

/// Triangular noise in about [−1.7, 1.7] for the three channels of a pixel, from one 64-bit
/// hash of the pixel index and the frame's salt (two 10-bit uniforms per channel).
#[inline]
fn pixel_noise(index: u32, salt: u32) -> [f32; 3] {
    let h = mix64(((salt as u64) << 32) | index as u64);
    let u = |k: u32| ((h >> (10 * k)) & 0x3FF) as f32 * (1.0 / 1023.0);
    [
        (u(0) + u(1) - 1.0) * 1.7,
        (u(2) + u(3) - 1.0) * 1.7,
        (u(4) + u(5) - 1.0) * 1.7,
    ]
}

/// Renders one frame seen from `state`. `noise_salt` seeds the sensor noise of this frame.
pub fn render_frame(
    world: &WorldMap,
    fields: &GroundFields,
    setup: &RenderSetup,
    state: &PlanarState,
    condition: Condition,
    shading: Shading,
    noise_salt: u32,
) -> RgbImage {
    let look = look(condition);
    let (w, h) = (setup.width, setup.height);
    let (s, c) = state.yaw.sin_cos();
    // Linear color of pixel i.
    let shade = |i: usize| -> [f32; 3] {
        let g = setup.ground[i];
        if g[0].is_nan() {
            return [0.3, 0.35, 0.45];
        }
        let (bx, by) = (g[0] as f64, g[1] as f64);
        let (wx, wy) = (state.x + c * bx - s * by, state.y + s * bx + c * by);
        let class = TerrainClass::from_index(world.class_at(wx, wy)).unwrap_or(TerrainClass::Grass);
        match &shading {
            Shading::FlatClass => flat_color(class),
            Shading::Textured(campus) => {
                let (xf, yf) = (wx as f32, wy as f32);
                let slow = fields.sample(xf, yf);
                let a = albedo(class, xf, yf, setup.footprint_m[i], &slow, campus);
                let light = 1.0 + look.shadow * (slow.light - 1.0);
                let k = light * setup.vignette[i];
                [
                    a[0] * k * look.gain[0],
                    a[1] * k * look.gain[1],
                    a[2] * k * look.gain[2],
                ]
            }
        }
    };
    let srgb = Srgb::new();
    let noise_scale = if matches!(shading, Shading::Textured(_)) {
        255.0 * look.noise_sigma
    } else {
        0.0
    };
    let encode = |px: &mut image::Rgb<u8>, lin: [f32; 3], i: usize| {
        let noise = pixel_noise(i as u32, noise_salt);
        for (ch, &l) in lin.iter().enumerate() {
            let v = srgb.encode(l) + noise_scale * noise[ch];
            px.0[ch] = (v + 0.5).clamp(0.0, 255.0) as u8;
        }
    };
    let mut img = RgbImage::new(w as u32, h as u32);
    if matches!(shading, Shading::Textured(_)) && look.exposure_s > 0.01 {
        // Blur needs the whole linear frame first.
        let linear: Vec<[f32; 3]> = (0..w * h).map(shade).collect();
        let blurred = motion_blur(setup, &linear, state, look.exposure_s);
        for (i, (px, lin)) in img.pixels_mut().zip(blurred).enumerate() {
            encode(px, lin, i);
        }
    } else {
        for (i, px) in img.pixels_mut().enumerate() {
            encode(px, shade(i), i);
        }
    }
    img
}

/// Averages each pixel over its image motion during the exposure (5 taps).
fn motion_blur(
    setup: &RenderSetup,
    linear: &[[f32; 3]],
    state: &PlanarState,
    exposure_s: f32,
) -> Vec<[f32; 3]> {
    const TAPS: usize = 5;
    let (w, h) = (setup.width as i32, setup.height as i32);
    let fwd = state.speed as f32 * exposure_s;
    let turn = state.yaw_rate as f32 * exposure_s;
    let mut out = Vec::with_capacity(linear.len());
    for (i, _) in linear.iter().enumerate() {
        let (u, v) = ((i as i32 % w) as f32, (i as i32 / w) as f32);
        let ff = setup.flow_forward[i];
        let fy = setup.flow_yaw[i];
        let (du, dv) = (fwd * ff[0] + turn * fy[0], fwd * ff[1] + turn * fy[1]);
        let mut acc = [0.0f32; 3];
        for k in 0..TAPS {
            let s = k as f32 / (TAPS - 1) as f32 - 0.5;
            // Truncation after +0.5 rounds: the coordinates are clamped to the image anyway.
            let tu = ((u + s * du + 0.5).max(0.0) as i32).min(w - 1);
            let tv = ((v + s * dv + 0.5).max(0.0) as i32).min(h - 1);
            let p = linear[(tv * w + tu) as usize];
            acc[0] += p[0];
            acc[1] += p[1];
            acc[2] += p[2];
        }
        out.push(acc.map(|a| a / TAPS as f32));
    }
    out
}

/// JPEG bytes of a frame, quality 90.
pub fn encode_jpeg(img: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    let mut buf = Vec::with_capacity(120_000);
    let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 90);
    img.write_with_encoder(encoder)?;
    Ok(buf)
}
