//! Warping a camera frame into its BEV grid: each cell centre is projected into the image
//! (pinhole + plumb_bob, so distortion is handled exactly, no undistorted intermediate image)
//! and the image is sampled bilinearly there. The projection is the same for every frame of
//! a recording, so it is computed once.

use image::{Rgb, RgbImage};

use crate::geometry::{BevGrid, CameraModel};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WarpError {
    #[error("image is {found_w} x {found_h}, the camera is {want_w} x {want_h}")]
    ImageSize {
        found_w: u32,
        found_h: u32,
        want_w: u32,
        want_h: u32,
    },
}

/// The precomputed warp of one camera into one BEV grid.
#[derive(Debug, Clone)]
pub struct BevWarp {
    width: usize,
    height: usize,
    image_size: (u32, u32),
    /// Per cell (row-major), the image position of its centre, or `None` when unseen.
    lookup: Vec<Option<(f32, f32)>>,
}

/// A frame in its BEV grid: colors (black where unseen) and the visibility mask.
#[derive(Debug, Clone)]
pub struct BevImage {
    pub rgb: RgbImage,
    pub visible: Vec<bool>,
}

impl BevWarp {
    pub fn new(grid: &BevGrid, camera: &CameraModel) -> Self {
        let lookup = grid
            .pixel_lookup(camera)
            .into_iter()
            .map(|p| p.map(|(u, v)| (u as f32, v as f32)))
            .collect();
        Self {
            width: grid.width(),
            height: grid.height(),
            image_size: (camera.width, camera.height),
            lookup,
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Which cells the camera sees (the same for every frame).
    pub fn visibility(&self) -> Vec<bool> {
        self.lookup.iter().map(Option::is_some).collect()
    }

    pub fn warp(&self, image: &RgbImage) -> Result<BevImage, WarpError> {
        let (w, h) = image.dimensions();
        if (w, h) != self.image_size {
            let (want_w, want_h) = self.image_size;
            return Err(WarpError::ImageSize {
                found_w: w,
                found_h: h,
                want_w,
                want_h,
            });
        }
        let mut rgb = RgbImage::new(self.width as u32, self.height as u32);
        for (index, entry) in self.lookup.iter().enumerate() {
            if let Some((u, v)) = *entry {
                let pixel = sample_bilinear(image, u, v);
                rgb.put_pixel(
                    (index % self.width) as u32,
                    (index / self.width) as u32,
                    pixel,
                );
            }
        }
        Ok(BevImage {
            rgb,
            visible: self.visibility(),
        })
    }
}

/// Bilinear sample at (u, v), pixel centres at integers; positions within half a pixel of the
/// border clamp to the edge pixels.
fn sample_bilinear(image: &RgbImage, u: f32, v: f32) -> Rgb<u8> {
    let (w, h) = (image.width() as i64, image.height() as i64);
    let (u0, v0) = (u.floor(), v.floor());
    let (fu, fv) = (u - u0, v - v0);
    let clamp_x = |x: i64| x.clamp(0, w - 1) as u32;
    let clamp_y = |y: i64| y.clamp(0, h - 1) as u32;
    let (x0, y0) = (u0 as i64, v0 as i64);
    let p = |x: i64, y: i64| image.get_pixel(clamp_x(x), clamp_y(y)).0;
    let (a, b, c, d) = (p(x0, y0), p(x0 + 1, y0), p(x0, y0 + 1), p(x0 + 1, y0 + 1));
    let mut out = [0u8; 3];
    for k in 0..3 {
        let top = a[k] as f32 * (1.0 - fu) + b[k] as f32 * fu;
        let bottom = c[k] as f32 * (1.0 - fu) + d[k] as f32 * fu;
        out[k] = (top * (1.0 - fv) + bottom * fv).round().clamp(0.0, 255.0) as u8;
    }
    Rgb(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::Distortion;
    use crate::geometry::pose::pose_from_xyzw;

    fn camera() -> CameraModel {
        CameraModel {
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 50.0,
            cx: 31.5,
            cy: 23.5,
            distortion: Distortion::default(),
            base_to_camera: pose_from_xyzw(
                [0.3, 0.0, 0.8],
                [-0.612372, 0.612372, -0.353553, 0.353553],
            )
            .unwrap(),
        }
    }

    #[test]
    fn bilinear_sampling_interpolates_between_centres() {
        let mut img = RgbImage::new(2, 1);
        img.put_pixel(0, 0, Rgb([0, 0, 0]));
        img.put_pixel(1, 0, Rgb([100, 200, 50]));
        assert_eq!(sample_bilinear(&img, 0.25, 0.0), Rgb([25, 50, 13]));
        assert_eq!(sample_bilinear(&img, -0.5, 0.0), Rgb([0, 0, 0]));
        assert_eq!(sample_bilinear(&img, 1.5, 0.4), Rgb([100, 200, 50]));
    }

    #[test]
    fn a_ground_pattern_lands_where_the_geometry_says() {
        // Paint each image pixel by the ground point its ray hits: red for x < 2.5 m, else blue.
        let cam = camera();
        let img = RgbImage::from_fn(64, 48, |u, v| {
            match cam.pixel_to_ground(u as f64, v as f64) {
                Some(g) if g.x < 2.5 => Rgb([255, 0, 0]),
                Some(_) => Rgb([0, 0, 255]),
                None => Rgb([0, 255, 0]),
            }
        });
        let grid = BevGrid {
            x_min_m: 1.0,
            x_max_m: 4.0,
            y_min_m: -1.0,
            y_max_m: 1.0,
            resolution_m: 0.05,
        };
        let bev = BevWarp::new(&grid, &cam).warp(&img).unwrap();
        let (mut agree, mut seen) = (0, 0);
        for row in 0..grid.height() {
            for col in 0..grid.width() {
                if !bev.visible[row * grid.width() + col] {
                    continue;
                }
                seen += 1;
                let (x, _) = grid.cell_centre(crate::geometry::BevCell { row, col });
                let want = if x < 2.5 {
                    Rgb([255, 0, 0])
                } else {
                    Rgb([0, 0, 255])
                };
                let got = *bev.rgb.get_pixel(col as u32, row as u32);
                // Cells near the boundary blend the two colors.
                if (x - 2.5).abs() > 0.15 {
                    agree += (got == want) as usize;
                } else {
                    agree += 1;
                }
            }
        }
        assert!(seen > 500, "{seen}");
        assert_eq!(agree, seen);
    }

    #[test]
    fn wrong_image_size_is_an_error() {
        let grid = BevGrid {
            x_min_m: 1.0,
            x_max_m: 4.0,
            y_min_m: -1.0,
            y_max_m: 1.0,
            resolution_m: 0.05,
        };
        let err = BevWarp::new(&grid, &camera())
            .warp(&RgbImage::new(10, 10))
            .unwrap_err();
        assert!(matches!(err, WarpError::ImageSize { found_w: 10, .. }));
    }
}
