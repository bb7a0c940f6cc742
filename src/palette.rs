//! The clusters' colors: one palette for every picture of a clustering's classes (scatters,
//! masks, maps and the dashboard), so that a cluster looks the same everywhere. None is grey,
//! magenta, white or black, the colors of unknown cells and of routes.

/// Colors of clusters 0, 1, ... (repeating past the end).
pub const PALETTE: [[u8; 3]; 12] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [188, 189, 34],
    [23, 190, 207],
    [255, 187, 120],
    [152, 223, 138],
    [174, 199, 232],
    [96, 64, 0],
];

/// The color of a cluster index.
pub fn cluster_color(cluster: usize) -> [u8; 3] {
    PALETTE[cluster % PALETTE.len()]
}
