//! Procedural ground shading per terrain class, evaluated at a world point. Textures vary within
//! a class (color, scale, wear, patches) and asphalt and gravel are deliberately alike, as the
//! paper found them hardest to tell apart by eye. Every noise band fades out once a pixel's
//! ground footprint exceeds its wavelength, so that far, grazing ground blurs instead of aliasing.

use super::campus::Campus;
use super::rng::{hash2, hash2_unit};
use super::TerrainClass;

/// `floor` without the libm call (the hot path of every noise lookup); |x| < 2³¹.
#[inline]
pub fn fast_floor(x: f32) -> f32 {
    let i = x as i32 as f32;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// Value noise in [0, 1] on the unit lattice, smoothstep-interpolated.
#[inline]
pub fn value_noise(x: f32, y: f32, salt: u32) -> f32 {
    let (xf, yf) = (fast_floor(x), fast_floor(y));
    let (xi, yi) = (xf as i32, yf as i32);
    let (tx, ty) = (x - xf, y - yf);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash2_unit(xi, yi, salt);
    let b = hash2_unit(xi + 1, yi, salt);
    let c = hash2_unit(xi, yi + 1, salt);
    let d = hash2_unit(xi + 1, yi + 1, salt);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Fractal sum of `octaves` value-noise octaves, normalised to [0, 1].
pub fn fbm(x: f32, y: f32, octaves: u32, salt: u32) -> f32 {
    let (mut sum, mut norm, mut amp, mut freq) = (0.0, 0.0, 1.0, 1.0);
    for k in 0..octaves {
        sum += amp * value_noise(x * freq, y * freq, salt.wrapping_add(k * 7919));
        norm += amp;
        amp *= 0.5;
        freq *= 2.03;
    }
    sum / norm
}

/// How much of a band of wavelength `scale_m` survives a pixel footprint of `footprint_m`:
/// 1 when the band is well resolved, 0 beyond the pixel's Nyquist limit.
#[inline]
fn resolved(scale_m: f32, footprint_m: f32) -> f32 {
    (2.0 - 2.0 * footprint_m / scale_m).clamp(0.0, 1.0)
}

/// Zero-mean noise band in [−0.5, 0.5] of wavelength `scale_m`, faded by the footprint.
#[inline]
fn band(x: f32, y: f32, scale_m: f32, salt: u32, footprint_m: f32) -> f32 {
    let w = resolved(scale_m, footprint_m);
    if w <= 0.0 {
        return 0.0;
    }
    w * (value_noise(x / scale_m, y / scale_m, salt) - 0.5)
}

fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn scale3(a: [f32; 3], k: f32) -> [f32; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

/// The flat debug color of each class (linear RGB), for geometry tests and figures.
pub fn flat_color(class: TerrainClass) -> [f32; 3] {
    match class {
        TerrainClass::Asphalt => [0.05, 0.05, 0.05],
        TerrainClass::Grass => [0.05, 0.6, 0.05],
        TerrainClass::Cobblestone => [0.7, 0.1, 0.05],
        TerrainClass::ParkingLot => [0.05, 0.1, 0.8],
        TerrainClass::Gravel => [0.8, 0.7, 0.1],
    }
}

/// The slowly varying (metre-scale) parts of the shading at a point: they are sampled from a
/// precomputed [`GroundFields`] raster while rendering, which is several times cheaper than
/// evaluating their noise octaves per pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slow {
    /// Wear and dirt, shared in spirit by every class, in [−0.5, 0.5].
    pub wear: f32,
    /// Light: 1 in the open, down to 0.45 in world-fixed shade.
    pub light: f32,
    /// Asphalt repair patches (noise, thresholded in the shader).
    pub patch: f32,
    /// Grass dryness and bare-soil noise, and the lay direction of the blades.
    pub dryness: f32,
    pub bare: f32,
    pub lay: f32,
}

/// [`Slow`] evaluated directly at a point.
pub fn slow_at(x: f32, y: f32) -> Slow {
    Slow {
        wear: fbm(x * 0.25, y * 0.25, 3, 11) - 0.5,
        light: sunlight(x, y),
        patch: value_noise(x * 0.4, y * 0.4, 21),
        dryness: fbm(x * 0.35, y * 0.35, 3, 41),
        bare: fbm(x * 0.5, y * 0.5, 2, 42),
        lay: value_noise(x * 0.8, y * 0.8, 43),
    }
}

/// [`Slow`] on a 12.5 cm lattice over a square region, bilinearly interpolated.
#[derive(Debug, Clone)]
pub struct GroundFields {
    origin: [f32; 2],
    side: usize,
    cells: Vec<[u16; 6]>,
}

const FIELD_STEP_M: f32 = 0.125;

impl GroundFields {
    /// Lattice over [x0, x0 + size] x [y0, y0 + size]; points outside clamp to the edge.
    pub fn new(x0: f32, y0: f32, size_m: f32) -> Self {
        use rayon::prelude::*;
        let side = (size_m / FIELD_STEP_M).ceil() as usize + 1;
        let q = |v: f32| (v.clamp(0.0, 1.0) * 65535.0 + 0.5) as u16;
        let cells = (0..side * side)
            .into_par_iter()
            .map(|i| {
                let (x, y) = (
                    x0 + (i % side) as f32 * FIELD_STEP_M,
                    y0 + (i / side) as f32 * FIELD_STEP_M,
                );
                let s = slow_at(x, y);
                [
                    q(s.wear + 0.5),
                    q(s.light),
                    q(s.patch),
                    q(s.dryness),
                    q(s.bare),
                    q(s.lay),
                ]
            })
            .collect();
        Self {
            origin: [x0, y0],
            side,
            cells,
        }
    }

    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> Slow {
        let max = (self.side - 1) as f32 - 1e-3;
        let gx = ((x - self.origin[0]) / FIELD_STEP_M).clamp(0.0, max);
        let gy = ((y - self.origin[1]) / FIELD_STEP_M).clamp(0.0, max);
        let (ix, iy) = (gx as usize, gy as usize);
        let (tx, ty) = (gx - ix as f32, gy - iy as f32);
        let i = iy * self.side + ix;
        let (a, b, c, d) = (
            &self.cells[i],
            &self.cells[i + 1],
            &self.cells[i + self.side],
            &self.cells[i + self.side + 1],
        );
        let mut v = [0.0f32; 6];
        for k in 0..6 {
            let top = a[k] as f32 + (b[k] as f32 - a[k] as f32) * tx;
            let bottom = c[k] as f32 + (d[k] as f32 - c[k] as f32) * tx;
            v[k] = (top + (bottom - top) * ty) * (1.0 / 65535.0);
        }
        Slow {
            wear: v[0] - 0.5,
            light: v[1],
            patch: v[2],
            dryness: v[3],
            bare: v[4],
            lay: v[5],
        }
    }
}

/// Linear-RGB albedo of the ground of `class` on `campus` at world point (x, y), for a pixel
/// whose ground footprint is `footprint_m`, with the point's slow fields.
pub fn albedo(
    class: TerrainClass,
    x: f32,
    y: f32,
    footprint_m: f32,
    slow: &Slow,
    campus: &Campus,
) -> [f32; 3] {
    let c = match class {
        TerrainClass::Asphalt => asphalt(x, y, footprint_m, slow),
        TerrainClass::Gravel => gravel(x, y, footprint_m, slow.wear),
        TerrainClass::Grass => grass(x, y, footprint_m, slow),
        TerrainClass::Cobblestone => cobblestone(x, y, footprint_m, slow.wear, campus.sett_m),
        TerrainClass::ParkingLot => parking_lot(x, y, footprint_m, slow, campus.tile_m),
    };
    let tint = campus.tint[class as usize];
    [c[0] * tint[0], c[1] * tint[1], c[2] * tint[2]]
}

fn asphalt(x: f32, y: f32, f: f32, slow: &Slow) -> [f32; 3] {
    let base = [0.070, 0.072, 0.078];
    let mut k = 1.0 + 0.45 * slow.wear;
    // Patched repairs: darker, smoother tar.
    let patch = smoothstep(0.62, 0.66, slow.patch);
    k *= 1.0 - 0.35 * patch;
    let grain = 0.55 * band(x, y, 0.006, 22, f) + 0.35 * band(x, y, 0.018, 23, f);
    k *= 1.0 + grain * (1.0 - 0.7 * patch);
    // Light aggregate showing through the binder.
    let w = resolved(0.01, f);
    if w > 0.0
        && hash2(
            fast_floor(x * 160.0) as i32,
            fast_floor(y * 160.0) as i32,
            24,
        ) % 100
            < 6
    {
        k *= 1.0 + 0.9 * w;
    }
    scale3(base, k.max(0.05))
}

fn gravel(x: f32, y: f32, f: f32, wear: f32) -> [f32; 3] {
    // Same mean brightness as asphalt, slightly warmer: the pair the paper found confusable.
    let base = [0.078, 0.075, 0.070];
    let mut k = 1.0 + 0.4 * wear;
    // Pebbles: a lattice of about 1.6 cm warped by noise of the same scale, so the stones are
    // irregular; each has its own brightness and tint and a darker rim.
    let w = resolved(0.016, f);
    if w <= 0.0 {
        // Pebbles below the pixel size: what follows would reduce to this.
        return scale3(base, (k * (1.0 + 0.3 * band(x, y, 0.05, 34, f))).max(0.05));
    }
    let warp_x = value_noise(x * 45.0, y * 45.0, 35) - 0.5;
    let warp_y = value_noise(x * 45.0, y * 45.0, 36) - 0.5;
    let (sx, sy) = (x / 0.016 + 1.2 * warp_x, y / 0.016 + 1.2 * warp_y);
    let (fx0, fy0) = (fast_floor(sx), fast_floor(sy));
    let (ix, iy) = (fx0 as i32, fy0 as i32);
    let stone = hash2_unit(ix, iy, 32) - 0.5;
    let tint = hash2_unit(ix, iy, 33) - 0.5;
    let (fx, fy) = (sx - fx0 - 0.5, sy - fy0 - 0.5);
    let rim = smoothstep(0.12, 0.25, fx * fx + fy * fy);
    k *= 1.0 + w * (0.6 * stone - 0.3 * rim + 0.15);
    k *= 1.0 + 0.3 * band(x, y, 0.05, 34, f);
    let c = [
        base[0] * (1.0 + 0.15 * tint * w),
        base[1],
        base[2] * (1.0 - 0.15 * tint * w),
    ];
    scale3(c, k.max(0.05))
}

fn grass(x: f32, y: f32, f: f32, slow: &Slow) -> [f32; 3] {
    let lush = [0.040, 0.095, 0.020];
    let dry = [0.110, 0.100, 0.040];
    let soil = [0.070, 0.050, 0.030];
    let dryness = smoothstep(0.45, 0.75, slow.dryness + 0.3 * slow.wear);
    let mut c = lerp3(lush, dry, dryness * 0.8);
    let bare = smoothstep(0.70, 0.78, slow.bare);
    c = lerp3(c, soil, bare * 0.7);
    // Blades: fine, high-contrast speckle stretched along a local lay direction.
    let lay = slow.lay * 3.0;
    let (s, co) = lay.sin_cos();
    let (u, v) = (co * x + s * y, -s * x + co * y);
    let blades = 0.9 * band(u, v * 0.35, 0.004, 44, f) + 0.5 * band(x, y, 0.012, 45, f);
    let clumps = 0.3 * band(x, y, 0.08, 46, f);
    scale3(c, (1.0 + blades + clumps).max(0.1))
}

/// Running-bond stone or tile layout: (cell index, position inside the cell in [0, 1)²).
fn bond(x: f32, y: f32, w: f32, h: f32) -> ((i32, i32), (f32, f32)) {
    let row = fast_floor(y / h);
    let odd = (row as i32 & 1) as f32;
    let shifted = x / w + 0.5 * odd;
    let col = fast_floor(shifted);
    ((col as i32, row as i32), (shifted - col, y / h - row))
}

fn cobblestone(x: f32, y: f32, f: f32, wear: f32, sett_m: [f32; 2]) -> [f32; 3] {
    let grey = [0.11, 0.105, 0.10];
    let brown = [0.13, 0.10, 0.075];
    let w = resolved(0.05, f);
    if w <= 0.0 {
        // Setts below the pixel size: only the far mean color (below) would remain.
        let far = lerp3(
            scale3(lerp3(grey, brown, 0.5), 0.85),
            [0.025, 0.023, 0.02],
            0.15,
        );
        return scale3(far, (1.0 + 0.35 * wear).max(0.05));
    }
    // Setts (at home about 11 x 10 cm) in running bond, their outlines wobbling by a few
    // millimetres.
    let (wx, wy) = (
        x + 0.008 * (value_noise(x * 25.0, y * 25.0, 55) - 0.5),
        y + 0.008 * (value_noise(x * 25.0, y * 25.0, 56) - 0.5),
    );
    let ((ix, iy), (u, v)) = bond(wx, wy, sett_m[0], sett_m[1]);
    let stone = hash2_unit(ix, iy, 51);
    let tint = hash2_unit(ix, iy, 52);
    let mut c = scale3(lerp3(grey, brown, tint), 0.65 + 0.7 * stone);
    // Domed stones with rounded corners: darker towards the joints; joints dark, a little moss.
    let (du, dv) = ((u - 0.5).abs() * 2.0, (v - 0.5).abs() * 2.0);
    let edge = (du.powi(4) + dv.powi(4)).sqrt().sqrt();
    let joint = smoothstep(0.82, 0.92, edge);
    let dome = 1.0 - 0.4 * edge * edge;
    c = scale3(c, 1.0 + w * (dome - 1.0));
    let moss = 0.35 * value_noise(x * 3.0, y * 3.0, 53);
    let joint_color = lerp3([0.025, 0.023, 0.02], [0.03, 0.05, 0.02], moss);
    // Far away the joints blend into the area-weighted mean color.
    let stone_mean = scale3(lerp3(grey, brown, 0.5), 0.85);
    c = lerp3(c, joint_color, joint * w);
    c = lerp3(c, lerp3(stone_mean, joint_color, 0.15), 1.0 - w);
    let grain = 0.35 * band(x, y, 0.006, 54, f);
    scale3(c, (1.0 + 0.35 * wear + grain).max(0.05))
}

fn parking_lot(x: f32, y: f32, f: f32, slow: &Slow, tile_m: f32) -> [f32; 3] {
    let wear = slow.wear;
    // Grass pavers: concrete tiles (20 cm at home) with grass in the joints.
    let ((ix, iy), (u, v)) = bond(x, y, tile_m, tile_m);
    let tile = hash2_unit(ix, iy, 61);
    let concrete = [0.20, 0.195, 0.18];
    let mut c = scale3(concrete, 0.8 + 0.3 * tile);
    let (du, dv) = ((u - 0.5).abs() * 2.0, (v - 0.5).abs() * 2.0);
    let joint = smoothstep(0.82, 0.88, du.max(dv));
    let w = resolved(0.04, f);
    c = scale3(
        c,
        1.0 + 0.5 * band(x, y, 0.005, 62, f) + 0.2 * band(x, y, 0.05, 63, f),
    );
    // The grass only where it shows: in the joints, and far away in the area-weighted mix of
    // concrete and grass (most near pixels are plain tile).
    if joint * w > 0.0 || w < 1.0 {
        let turf = grass(x, y, f, slow);
        c = lerp3(c, turf, joint * w);
        let mean = lerp3(scale3(concrete, 0.95), turf, 0.28);
        c = lerp3(c, mean, 1.0 - w);
    }
    scale3(c, (1.0 + 0.5 * wear).max(0.05))
}

/// World-fixed shade of trees and buildings: 1 in the open, down to 0.45 in full shadow.
pub fn sunlight(x: f32, y: f32) -> f32 {
    let canopy = fbm(x * 0.12, y * 0.12, 4, 71);
    let shade = smoothstep(0.60, 0.64, canopy);
    // Dappled light under the canopy.
    let dapple = value_noise(x * 1.5, y * 1.5, 72);
    1.0 - 0.55 * shade * (0.75 + 0.25 * dapple)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mean_luma(class: TerrainClass) -> f32 {
        let n = 200;
        let mut sum = 0.0;
        for i in 0..n {
            for j in 0..n {
                let (x, y) = (i as f32 * 0.013 + 3.1, j as f32 * 0.017 - 7.2);
                let c = albedo(class, x, y, 0.003, &slow_at(x, y), &Campus::HOME);
                sum += 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
            }
        }
        sum / (n * n) as f32
    }

    #[test]
    fn asphalt_and_gravel_are_alike_and_tiles_are_bright() {
        let (a, g) = (
            mean_luma(TerrainClass::Asphalt),
            mean_luma(TerrainClass::Gravel),
        );
        assert!((a / g - 1.0).abs() < 0.2, "asphalt {a} gravel {g}");
        assert!(mean_luma(TerrainClass::ParkingLot) > 1.5 * a);
    }

    #[test]
    fn the_field_raster_matches_direct_evaluation() {
        let fields = GroundFields::new(-5.0, -5.0, 10.0);
        for k in 0..200 {
            let (x, y) = (-4.0 + k as f32 * 0.041, 3.0 - k as f32 * 0.033);
            let (a, b) = (fields.sample(x, y), slow_at(x, y));
            assert!((a.light - b.light).abs() < 0.03, "{a:?} {b:?}");
            assert!((a.wear - b.wear).abs() < 0.02 && (a.dryness - b.dryness).abs() < 0.02);
        }
    }

    #[test]
    fn value_noise_is_continuous_and_bounded() {
        for k in 0..1000 {
            let x = k as f32 * 0.0371;
            let (a, b) = (value_noise(x, 0.3, 5), value_noise(x + 1e-4, 0.3, 5));
            assert!((0.0..=1.0).contains(&a));
            assert!((a - b).abs() < 1e-2);
        }
    }
}
