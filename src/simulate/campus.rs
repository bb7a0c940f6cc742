//! Campuses: how each terrain class looks and sounds. Campus 0 is the home campus, the look
//! and sound every earlier figure of the project was measured on. Any other number draws
//! another campus from it: the classes keep their kind (asphalt rolls, setts knock, gravel
//! crunches, paver joints brush like grass) but their colours, tile and sett sizes, pitches
//! and levels differ, so a default can be checked on textures and sounds it was not tuned on,
//! as the project's held-out evaluation (another campus) does.

use rand::Rng;

use super::rng;
use super::TerrainClass;

const N: usize = TerrainClass::COUNT;

/// The terrain's look and sound; index arrays by [`TerrainClass`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Campus {
    /// The number it was drawn from; 0 is home.
    pub id: u64,
    /// Factor on the frequencies of each class's rolling noise, resonances and clicks.
    pub pitch: [f32; N],
    /// Factor on each class's sound level.
    pub level: [f32; N],
    /// Linear-RGB gain on each class's ground colour.
    pub tint: [[f32; 3]; N],
    /// Side of a paver tile (parking lot), metres: the tiles drawn and the joints heard.
    pub tile_m: f32,
    /// Width and length of a sett (cobblestone), metres, seen; the length is also heard.
    pub sett_m: [f32; 2],
    /// How loudly the grass in the paver joints brushes the tyre, as a share of grass's swish.
    pub paver_swish: f32,
    /// Pebble impacts per metre driven on gravel.
    pub pebbles_per_m: f32,
}

impl Campus {
    pub const HOME: Campus = Campus {
        id: 0,
        pitch: [1.0; N],
        level: [1.0; N],
        tint: [[1.0; 3]; N],
        tile_m: 0.20,
        sett_m: [0.11, 0.10],
        paver_swish: 0.9,
        pebbles_per_m: 450.0,
    };

    /// Campus `id`: home for 0, else drawn from `id` (the same number, the same campus).
    pub fn new(id: u64) -> Self {
        if id == 0 {
            return Self::HOME;
        }
        let mut r = rng::stream(id, "campus", 0);
        // Log-uniform factor in [1 / max, max].
        let mut factor = |max: f32| max.powf(r.random_range(-1.0f32..=1.0));
        let pitch = std::array::from_fn(|_| factor(1.35));
        let level = std::array::from_fn(|_| factor(1.45));
        let tint = std::array::from_fn(|_| {
            let brightness = factor(1.25);
            std::array::from_fn(|_| brightness * factor(1.2))
        });
        let mut r = rng::stream(id, "campus", 1);
        let sett_length_m = r.random_range(0.08..=0.14);
        Self {
            id,
            pitch,
            level,
            tint,
            tile_m: r.random_range(0.14..=0.30),
            sett_m: [1.1 * sett_length_m, sett_length_m],
            paver_swish: r.random_range(0.6..=1.0),
            pebbles_per_m: r.random_range(300.0..=650.0),
        }
    }

    pub fn pitch_of(&self, class: TerrainClass) -> f32 {
        self.pitch[class as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn home_is_campus_zero_and_others_differ_within_bounds() {
        assert_eq!(Campus::new(0), Campus::HOME);
        assert_eq!(Campus::new(7), Campus::new(7));
        assert_ne!(Campus::new(7), Campus::new(8));
        for id in 1..50 {
            let c = Campus::new(id);
            assert!(c.pitch.iter().all(|p| (1.0 / 1.35..=1.35).contains(p)));
            assert!(c.level.iter().all(|l| (1.0 / 1.45..=1.45).contains(l)));
            assert!(c.tint.iter().flatten().all(|t| (0.66..=1.5).contains(t)));
            assert!((0.14..=0.30).contains(&c.tile_m) && (0.08..=0.14).contains(&c.sett_m[1]));
        }
    }
}
