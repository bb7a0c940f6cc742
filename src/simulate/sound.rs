//! Wheel-terrain sound at 44.1 kHz, synthesised from the class under the audio contact point
//! and the speed, after the physics the paper relies on: rolling noise whose spectrum is the
//! class's and moves up with speed; impacts at the stone or tile pitch divided by speed on
//! cobblestone and pavers; dense crunch on gravel; a soft swish on grass (and on the grass
//! joints of pavers, so the two sound alike, as in the paper); a motor whine that follows speed
//! identically on every class; and disturbances (wind, distant construction, voices) at random
//! times, mixed at a chosen signal-to-noise ratio.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::campus::Campus;
use super::drive::Drive;
use super::rng;
use super::world::WorldMap;
use super::{SimParams, TerrainClass};

pub const SAMPLE_RATE_HZ: u32 = 44_100;
/// Control-rate block: class weights, speed and filters are updated once per block.
const BLOCK: usize = 64;
/// Cross-fade time constant between classes at a boundary, seconds.
const CLASS_FADE_S: f32 = 0.015;

const FS: f32 = SAMPLE_RATE_HZ as f32;
const TAU: f32 = std::f32::consts::TAU;

/// A biquad section (RBJ cookbook), direct form I.
#[derive(Debug, Clone, Copy, Default)]
struct Biquad {
    b: [f32; 3],
    a: [f32; 2],
    x: [f32; 2],
    y: [f32; 2],
}

impl Biquad {
    fn set(&mut self, kind: Kind, freq_hz: f32, q: f32) {
        let w = TAU * (freq_hz.clamp(20.0, 0.45 * FS) / FS);
        let (s, c) = w.sin_cos();
        let alpha = s / (2.0 * q);
        let (b, a0, a) = match kind {
            Kind::Low => {
                let k = (1.0 - c) / 2.0;
                ([k, 1.0 - c, k], 1.0 + alpha, [-2.0 * c, 1.0 - alpha])
            }
            Kind::High => {
                let k = (1.0 + c) / 2.0;
                ([k, -(1.0 + c), k], 1.0 + alpha, [-2.0 * c, 1.0 - alpha])
            }
            // Constant 0 dB peak gain.
            Kind::Band => ([alpha, 0.0, -alpha], 1.0 + alpha, [-2.0 * c, 1.0 - alpha]),
        };
        self.b = b.map(|v| v / a0);
        self.a = a.map(|v| v / a0);
    }

    #[inline]
    fn run(&mut self, x: f32) -> f32 {
        let y = self.b[0] * x + self.b[1] * self.x[0] + self.b[2] * self.x[1]
            - self.a[0] * self.y[0]
            - self.a[1] * self.y[1];
        self.x = [x, self.x[0]];
        self.y = [y, self.y[0]];
        y
    }
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Low,
    High,
    Band,
}

/// A two-pole resonator rung by impulses: one mode of a struck stone, tile or hammer.
#[derive(Debug, Clone, Copy, Default)]
struct Mode {
    c1: f32,
    c2: f32,
    y: [f32; 2],
}

impl Mode {
    fn new(freq_hz: f32, decay_s: f32) -> Self {
        let r = (-1.0 / (decay_s * FS)).exp();
        Self {
            c1: 2.0 * r * (TAU * freq_hz / FS).cos(),
            c2: -r * r,
            y: [0.0; 2],
        }
    }

    fn retune(&mut self, freq_hz: f32, decay_s: f32) {
        let y = self.y;
        *self = Self::new(freq_hz, decay_s);
        self.y = y;
    }

    #[inline]
    fn run(&mut self, x: f32) -> f32 {
        let y = self.c1 * self.y[0] + self.c2 * self.y[1] + x;
        self.y = [y, self.y[0]];
        y
    }
}

#[inline]
fn white(rng: &mut ChaCha8Rng) -> f32 {
    rng.random::<f32>() * 2.0 - 1.0
}

/// The wheel-terrain part of the sound: one voice per class, mixed by class weights.
pub struct TerrainSynth {
    rng: ChaCha8Rng,
    // Rolling noise bands per class.
    asphalt_low: Biquad,
    asphalt_mid: Biquad,
    swish: Biquad,
    swish_low: Biquad,
    swish_env: f32,
    cobble_roll: Biquad,
    cobble_modes: [Mode; 2],
    tile_mode: Mode,
    tile_click: Mode,
    gravel_band: Biquad,
    gravel_click_hp: Biquad,
    gravel_env: f32,
    // Distance travelled since the last stone / tile joint, and the next spacing.
    cobble_travel_m: f32,
    cobble_next_m: f32,
    tile_travel_m: f32,
    tile_next_m: f32,
    // Motor.
    motor_phase: f32,
    motor_speed: f32,
    campus: Campus,
}

impl TerrainSynth {
    pub fn new(seed: u64, campus: &Campus) -> Self {
        let p = |class| campus.pitch_of(class);
        let mut s = Self {
            rng: rng::stream(seed, "sound.terrain", 0),
            asphalt_low: Biquad::default(),
            asphalt_mid: Biquad::default(),
            swish: Biquad::default(),
            swish_low: Biquad::default(),
            swish_env: 0.0,
            cobble_roll: Biquad::default(),
            cobble_modes: [
                Mode::new(700.0 * p(TerrainClass::Cobblestone), 0.008),
                Mode::new(2200.0 * p(TerrainClass::Cobblestone), 0.004),
            ],
            tile_mode: Mode::new(140.0 * p(TerrainClass::ParkingLot), 0.012),
            tile_click: Mode::new(1400.0 * p(TerrainClass::ParkingLot), 0.002),
            gravel_band: Biquad::default(),
            gravel_click_hp: Biquad::default(),
            gravel_env: 0.0,
            cobble_travel_m: 0.0,
            cobble_next_m: campus.sett_m[1],
            tile_travel_m: 0.0,
            tile_next_m: campus.tile_m,
            motor_phase: 0.0,
            motor_speed: 0.5,
            campus: *campus,
        };
        s.gravel_click_hp
            .set(Kind::High, 1800.0 * p(TerrainClass::Gravel), 0.7);
        s
    }

    /// Fills `out` for a block driven at `speed` m/s over ground whose class mix is `weights`.
    pub fn process_block(
        &mut self,
        out: &mut [f32],
        speed: f32,
        weights: &[f32; TerrainClass::COUNT],
    ) {
        let v = speed.max(0.05);
        // Spectra move up with speed: contact excitation scales with the rate of surface features.
        let k = 0.6 + 0.6 * v;
        let c = self.campus;
        let kc = |class| k * c.pitch_of(class);
        self.asphalt_low
            .set(Kind::Low, 260.0 * kc(TerrainClass::Asphalt), 0.7);
        self.asphalt_mid
            .set(Kind::Band, 900.0 * kc(TerrainClass::Asphalt), 0.8);
        self.swish
            .set(Kind::Band, 3800.0 * kc(TerrainClass::Grass), 0.6);
        self.swish_low
            .set(Kind::Low, 180.0 * kc(TerrainClass::Grass), 0.7);
        self.cobble_roll
            .set(Kind::Band, 650.0 * kc(TerrainClass::Cobblestone), 1.0);
        self.gravel_band
            .set(Kind::Band, 2600.0 * kc(TerrainClass::Gravel), 0.7);
        let level = v.powf(0.8);
        let [w_asphalt, w_grass, w_cobble, w_tile, w_gravel] =
            std::array::from_fn(|i| weights[i] * c.level[i]);
        let w_swish = w_grass + c.paver_swish * w_tile;
        let dx = v / FS;
        let gravel_rate = c.pebbles_per_m * v / FS;
        for o in out.iter_mut() {
            let n = white(&mut self.rng);
            let mut y = 0.0;
            if w_asphalt > 1e-3 {
                y += w_asphalt
                    * level
                    * (0.9 * self.asphalt_low.run(n) + 0.25 * self.asphalt_mid.run(n));
            }
            if w_swish > 1e-3 {
                // Blades brushing the tyre: band noise under a slowly fluttering envelope.
                let flutter = 0.5 + 0.5 * white(&mut self.rng);
                self.swish_env += (flutter - self.swish_env) * (25.0 * v / FS);
                y += w_swish
                    * level
                    * (0.55 * (0.4 + self.swish_env) * self.swish.run(n)
                        + 0.3 * self.swish_low.run(n));
            }
            if w_cobble > 1e-3 {
                self.cobble_travel_m += dx;
                let mut hit = 0.0;
                if self.cobble_travel_m >= self.cobble_next_m {
                    self.cobble_travel_m = 0.0;
                    self.cobble_next_m = c.sett_m[1] * (0.8 + 0.4 * self.rng.random::<f32>());
                    hit = 0.12 * v.powf(0.7) * (0.7 + 0.6 * self.rng.random::<f32>());
                    let f0 = (550.0 + 300.0 * self.rng.random::<f32>())
                        * c.pitch_of(TerrainClass::Cobblestone);
                    self.cobble_modes[0].retune(f0, 0.008);
                    self.cobble_modes[1].retune(f0 * 3.1, 0.004);
                }
                let ring = self.cobble_modes[0].run(hit) + 0.6 * self.cobble_modes[1].run(hit);
                y += w_cobble * (0.4 * level * self.cobble_roll.run(n) + ring);
            }
            if w_tile > 1e-3 {
                self.tile_travel_m += dx;
                let mut hit = 0.0;
                if self.tile_travel_m >= self.tile_next_m {
                    self.tile_travel_m = 0.0;
                    self.tile_next_m = c.tile_m * (0.95 + 0.1 * self.rng.random::<f32>());
                    hit = 0.006 * v.powf(0.7) * (0.7 + 0.6 * self.rng.random::<f32>());
                }
                // Soft: the grass in the joints damps the tile edges.
                y += w_tile * (self.tile_mode.run(hit) + 0.15 * self.tile_click.run(hit));
            }
            if w_gravel > 1e-3 {
                if self.rng.random::<f32>() < gravel_rate {
                    let a = self.rng.random::<f32>();
                    self.gravel_env += 0.5 * a * a * v.powf(0.6);
                }
                self.gravel_env *= 0.985;
                let crunch = self
                    .gravel_click_hp
                    .run(self.gravel_env * white(&mut self.rng));
                y += w_gravel * (crunch + 0.3 * level * self.gravel_band.run(n));
            }
            *o = y;
        }
        self.add_motor(out, speed);
    }

    /// The drive motor's whine: pitch follows speed, the same over every class.
    fn add_motor(&mut self, out: &mut [f32], speed: f32) {
        for o in out.iter_mut() {
            self.motor_speed += (speed - self.motor_speed) * 0.001;
            let f = 160.0 + 640.0 * self.motor_speed;
            self.motor_phase = (self.motor_phase + f / FS).fract();
            let p = TAU * self.motor_phase;
            *o += 0.02 * (p.sin() + 0.5 * (2.0 * p).sin() + 0.25 * (3.0 * p).sin());
        }
    }
}

/// A disturbance of the recording, active over [start, start + duration) in samples.
#[derive(Debug, Clone, Copy)]
struct Event {
    kind: EventKind,
    start: usize,
    len: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum EventKind {
    Wind,
    Construction,
    Voices,
}

fn schedule_events(rng: &mut ChaCha8Rng, n_samples: usize) -> Vec<Event> {
    let mut events = Vec::new();
    for kind in [EventKind::Wind, EventKind::Construction, EventKind::Voices] {
        let mut t = 0.0f64;
        loop {
            // About one event of each kind every 50 s.
            t += -50.0 * (1.0 - rng.random::<f64>()).ln();
            let start = (t * FS as f64) as usize;
            if start >= n_samples {
                break;
            }
            let dur_s = match kind {
                EventKind::Wind => rng.random_range(5.0..25.0),
                EventKind::Construction => rng.random_range(8.0..30.0),
                EventKind::Voices => rng.random_range(2.0..8.0),
            };
            events.push(Event {
                kind,
                start,
                len: (dur_s * FS as f64) as usize,
            });
            t += dur_s;
        }
    }
    events
}

/// Background and disturbances: everything that is not the wheel on the ground.
fn noise_track(seed: u64, n_samples: usize) -> Vec<f32> {
    let mut rng = rng::stream(seed, "sound.noise", 0);
    let mut out = vec![0.0f32; n_samples];
    // Steady background: pink-ish ambience.
    let mut lp = Biquad::default();
    lp.set(Kind::Low, 900.0, 0.6);
    for o in out.iter_mut() {
        let n = white(&mut rng);
        *o = 0.5 * lp.run(n) + 0.05 * n;
    }
    let mut event_rng = rng::stream(seed, "sound.events", 0);
    for event in schedule_events(&mut event_rng, n_samples) {
        let end = (event.start + event.len).min(n_samples);
        let span = &mut out[event.start..end];
        let mut rng = rng::stream(seed, "sound.event", event.start as u64);
        match event.kind {
            EventKind::Wind => add_wind(span, &mut rng),
            EventKind::Construction => add_construction(span, &mut rng),
            EventKind::Voices => add_voices(span, &mut rng),
        }
    }
    out
}

/// Fade-in and fade-out over the event so it never clicks on.
fn event_envelope(i: usize, len: usize) -> f32 {
    let ramp = (0.5 * FS) as usize;
    let a = (i as f32 / ramp as f32).min(1.0);
    let b = ((len - i) as f32 / ramp as f32).min(1.0);
    a.min(b)
}

fn add_wind(span: &mut [f32], rng: &mut ChaCha8Rng) {
    let mut lp = Biquad::default();
    lp.set(Kind::Low, 120.0, 0.7);
    let mut gust = 0.5f32;
    let len = span.len();
    for (i, o) in span.iter_mut().enumerate() {
        gust += (rng.random::<f32>() - gust) * 2e-4;
        *o += 6.0 * gust * event_envelope(i, len) * lp.run(white(rng));
    }
}

fn add_construction(span: &mut [f32], rng: &mut ChaCha8Rng) {
    let f0 = rng.random_range(250.0..600.0);
    let mut modes = [Mode::new(f0, 0.03), Mode::new(f0 * 2.7, 0.015)];
    let mut lp = Biquad::default();
    // Distant: the air takes the highs.
    lp.set(Kind::Low, 1500.0, 0.7);
    let period = (FS / rng.random_range(1.5..3.0)) as usize;
    let len = span.len();
    for (i, o) in span.iter_mut().enumerate() {
        let hit = if i % period == 0 {
            0.04 * (0.7 + 0.6 * rng.random::<f32>())
        } else {
            0.0
        };
        let x = modes[0].run(hit) + 0.5 * modes[1].run(hit);
        *o += event_envelope(i, len) * lp.run(x);
    }
}

fn add_voices(span: &mut [f32], rng: &mut ChaCha8Rng) {
    // Vowel formant pairs (Hz).
    const VOWELS: [(f32, f32); 5] = [
        (730.0, 1090.0),
        (270.0, 2290.0),
        (530.0, 1840.0),
        (570.0, 840.0),
        (300.0, 870.0),
    ];
    let pitch = rng.random_range(100.0..240.0);
    let syllable = (FS / rng.random_range(3.0..5.0)) as usize;
    let (mut f1, mut f2) = (Biquad::default(), Biquad::default());
    let mut phase = 0.0f32;
    let len = span.len();
    for (i, o) in span.iter_mut().enumerate() {
        let pos = i % syllable;
        if pos == 0 {
            let (a, b) = VOWELS[rng.random_range(0..VOWELS.len())];
            f1.set(Kind::Band, a, 6.0);
            f2.set(Kind::Band, b, 8.0);
        }
        let vibrato = 1.0 + 0.03 * (TAU * 5.0 * i as f32 / FS).sin();
        phase = (phase + pitch * vibrato / FS).fract();
        let glottal = 2.0 * phase - 1.0;
        let env = (std::f32::consts::PI * pos as f32 / syllable as f32)
            .sin()
            .powi(2);
        *o += 0.5 * event_envelope(i, len) * env * (f1.run(glottal) + 0.6 * f2.run(glottal));
    }
}

/// The recording's samples (16-bit mono) for `n_samples` from `t_start`, the terrain taken
/// under `contact_point` (in `base_link`) of the drive, sounding as on the campus of `params`,
/// noise mixed at its SNR.
pub fn synthesize(
    world: &WorldMap,
    drive: &Drive,
    params: &SimParams,
    t_start: f64,
    n_samples: usize,
    contact_point: [f64; 2],
) -> Vec<i16> {
    let seed = params.seed;
    let mut synth = TerrainSynth::new(seed, &Campus::new(params.campus));
    let mut signal = vec![0.0f32; n_samples];
    let mut weights = [0.0f32; TerrainClass::COUNT];
    let fade = 1.0 - (-(BLOCK as f32) / (CLASS_FADE_S * FS)).exp();
    for (b, block) in signal.chunks_mut(BLOCK).enumerate() {
        let t = t_start + (b * BLOCK) as f64 / FS as f64;
        let state = drive.state_at(t);
        let (wx, wy) = state.base_to_world(contact_point[0], contact_point[1]);
        let class = world.class_at(wx, wy) as usize;
        for (k, w) in weights.iter_mut().enumerate() {
            let target = if k == class { 1.0 } else { 0.0 };
            *w += (target - *w) * fade;
        }
        synth.process_block(block, state.speed as f32, &weights);
    }
    let noise = noise_track(seed, n_samples);
    mix(&signal, &noise, params.snr_db)
}

/// Scales the noise to `snr_db` below the signal's power, adds, and normalises to 16 bit.
fn mix(signal: &[f32], noise: &[f32], snr_db: f64) -> Vec<i16> {
    let power =
        |x: &[f32]| x.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / x.len().max(1) as f64;
    let (ps, pn) = (power(signal), power(noise).max(1e-20));
    let g = (ps / (pn * 10f64.powf(snr_db / 10.0))).sqrt() as f32;
    let peak = signal
        .iter()
        .zip(noise)
        .map(|(s, n)| (s + g * n).abs())
        .fold(1e-9f32, f32::max);
    let scale = 0.89 * 32767.0 / peak;
    signal
        .iter()
        .zip(noise)
        .map(|(s, n)| ((s + g * n) * scale).round().clamp(-32768.0, 32767.0) as i16)
        .collect()
}

/// `seconds` of one class of `campus` at a constant speed, without noise: for figures and
/// tests.
pub fn class_sample(
    class: TerrainClass,
    speed: f32,
    seconds: f32,
    seed: u64,
    campus: &Campus,
) -> Vec<f32> {
    let mut synth = TerrainSynth::new(seed, campus);
    let mut out = vec![0.0f32; (seconds * FS) as usize];
    let mut weights = [0.0f32; TerrainClass::COUNT];
    weights[class as usize] = 1.0;
    for block in out.chunks_mut(BLOCK) {
        synth.process_block(block, speed, &weights);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Share of power above 2 kHz, by a crude first difference (a high-pass).
    fn high_share(x: &[f32]) -> f64 {
        let total: f64 = x.iter().map(|&v| (v as f64).powi(2)).sum();
        let diff: f64 = x.windows(2).map(|w| ((w[1] - w[0]) as f64).powi(2)).sum();
        diff / total.max(1e-20)
    }

    #[test]
    fn classes_differ_and_grass_is_close_to_parking_lot() {
        let s = |c| high_share(&class_sample(c, 0.6, 2.0, 1, &Campus::HOME));
        let (asphalt, grass, cobble, tile, gravel) = (
            s(TerrainClass::Asphalt),
            s(TerrainClass::Grass),
            s(TerrainClass::Cobblestone),
            s(TerrainClass::ParkingLot),
            s(TerrainClass::Gravel),
        );
        assert!(gravel > 2.0 * asphalt, "gravel {gravel} asphalt {asphalt}");
        assert!(grass > 2.0 * asphalt, "grass {grass} asphalt {asphalt}");
        assert!((grass / tile - 1.0).abs() < (grass / cobble - 1.0).abs());
    }

    #[test]
    fn louder_when_faster() {
        let rms = |v| {
            let x = class_sample(TerrainClass::Cobblestone, v, 2.0, 3, &Campus::HOME);
            (x.iter().map(|&s| s * s).sum::<f32>() / x.len() as f32).sqrt()
        };
        assert!(rms(1.0) > 1.3 * rms(0.2));
    }

    #[test]
    fn snr_sets_the_noise_power() {
        let signal: Vec<f32> = (0..10_000).map(|i| (i as f32 * 0.1).sin()).collect();
        let noise: Vec<f32> = (0..10_000)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let mixed = mix(&signal, &noise, 10.0);
        let s: f64 = signal.iter().map(|&v| (v as f64).powi(2)).sum();
        // Recover the noise part: mixed/scale − signal; its power is 10 dB below the signal's.
        let scale = mixed
            .iter()
            .zip(&signal)
            .map(|(&m, &s)| (m as f64, s as f64))
            .fold((0.0, 0.0), |(a, b), (m, s)| (a + m * s, b + s * s));
        let k = scale.0 / scale.1;
        let resid: f64 = mixed
            .iter()
            .zip(&signal)
            .map(|(&m, &s)| (m as f64 / k - s as f64).powi(2))
            .sum();
        let snr = 10.0 * (s / resid).log10();
        assert!((snr - 10.0).abs() < 0.5, "{snr}");
    }
}
