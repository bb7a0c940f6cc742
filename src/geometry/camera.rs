//! The pinhole camera with plumb_bob distortion, mounted on the robot by `base_to_camera`.

use nalgebra::{Point3, Vector3};

use super::pose::Pose;

/// Plumb_bob (Brown–Conrady) coefficients `[k1, k2, p1, p2, k3]`, as in OpenCV and ROS.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    pub fn from_array([k1, k2, p1, p2, k3]: [f64; 5]) -> Self {
        Self { k1, k2, p1, p2, k3 }
    }

    pub fn is_zero(&self) -> bool {
        *self == Self::default()
    }

    /// Maps ideal normalised image coordinates to distorted ones.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Inverts [`Distortion::distort`] by Gauss–Newton with a numerical Jacobian. OpenCV's
    /// fixed-point iteration diverges for strong distortion far from the centre; this
    /// converges to 1e-12 in a few steps wherever the model is invertible.
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        if self.is_zero() {
            return (xd, yd);
        }
        let (mut x, mut y) = (xd, yd);
        const H: f64 = 1e-7;
        for _ in 0..20 {
            let (fx, fy) = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-13 && ey.abs() < 1e-13 {
                break;
            }
            let (ax, ay) = self.distort(x + H, y);
            let (bx, by) = self.distort(x, y + H);
            let (j11, j21, j12, j22) = ((ax - fx) / H, (ay - fy) / H, (bx - fx) / H, (by - fy) / H);
            let det = j11 * j22 - j12 * j21;
            if det.abs() < 1e-15 {
                break;
            }
            x -= (j22 * ex - j12 * ey) / det;
            y -= (-j21 * ex + j11 * ey) / det;
        }
        (x, y)
    }
}

/// Intrinsics, distortion and mounting of the camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
    /// Pose of the camera optical frame in `base_link`: `p_base = base_to_camera * p_camera`.
    pub base_to_camera: Pose,
}

impl CameraModel {
    /// Projects a point of `base_link` to a pixel `(u, v)`; `None` when it is not in front
    /// of the camera. The pixel may lie outside the image; see [`CameraModel::in_image`].
    pub fn project_base(&self, p_base: &Point3<f64>) -> Option<(f64, f64)> {
        let p = self.base_to_camera.inverse_transform_point(p_base);
        if p.z <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.distortion.distort(p.x / p.z, p.y / p.z);
        Some((self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// Whether a pixel lies in the image by the contract's rule: u in [−0.5, width − 0.5],
    /// v in [−0.5, height − 0.5].
    pub fn in_image(&self, u: f64, v: f64) -> bool {
        u >= -0.5 && u <= self.width as f64 - 0.5 && v >= -0.5 && v <= self.height as f64 - 0.5
    }

    /// The viewing ray of a pixel in `base_link`: origin (the camera centre) and unit direction.
    pub fn pixel_ray_base(&self, u: f64, v: f64) -> (Point3<f64>, Vector3<f64>) {
        let (x, y) = self
            .distortion
            .undistort((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        let direction = self.base_to_camera.rotation * Vector3::new(x, y, 1.0).normalize();
        (
            Point3::from(self.base_to_camera.translation.vector),
            direction,
        )
    }

    /// Where a pixel's ray meets the ground plane z = 0 of `base_link`; `None` at or above
    /// the horizon.
    pub fn pixel_to_ground(&self, u: f64, v: f64) -> Option<Point3<f64>> {
        let (origin, direction) = self.pixel_ray_base(u, v);
        if direction.z >= -1e-9 {
            return None;
        }
        let s = -origin.z / direction.z;
        Some(origin + direction * s)
    }

    /// The homography H (row-major 3×3) with `[u, v, 1]ᵀ ~ H · [x, y, 1]ᵀ` for ground points
    /// (x, y, 0) of `base_link`, ignoring distortion. Built from K [r1 r2 t] of the
    /// base-to-optical transform.
    pub fn ground_homography(&self) -> nalgebra::Matrix3<f64> {
        let cam_from_base = self.base_to_camera.inverse();
        let r = cam_from_base.rotation.to_rotation_matrix();
        let t = cam_from_base.translation.vector;
        let k = nalgebra::Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0);
        let m = nalgebra::Matrix3::from_columns(&[
            r.matrix().column(0).into_owned(),
            r.matrix().column(1).into_owned(),
            t,
        ]);
        k * m
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::pose::pose_from_xyzw;
    use approx::assert_relative_eq;

    /// The contract's example calibration: 0.8 m high, looking forward, 30° down.
    pub(crate) fn example_camera() -> CameraModel {
        CameraModel {
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
            distortion: Distortion::default(),
            base_to_camera: pose_from_xyzw(
                [0.3, 0.0, 0.8],
                [-0.612372, 0.612372, -0.353553, 0.353553],
            )
            .unwrap(),
        }
    }

    #[test]
    fn example_camera_looks_forward_and_down() {
        let cam = example_camera();
        // The optical axis (z of the camera) points forward and 30° below the horizon.
        let axis = cam.base_to_camera.rotation * Vector3::z();
        assert_relative_eq!(
            axis,
            Vector3::new(30f64.to_radians().cos(), 0.0, -30f64.to_radians().sin()),
            epsilon = 1e-5
        );
        // Image x (right) is the robot's -y.
        assert_relative_eq!(
            cam.base_to_camera.rotation * Vector3::x(),
            -Vector3::y(),
            epsilon = 1e-5
        );
        // The principal point sees the ground 0.8 / tan 30° ahead of the camera.
        let g = cam.pixel_to_ground(319.5, 239.5).unwrap();
        assert_relative_eq!(g.x, 0.3 + 0.8 / 30f64.to_radians().tan(), epsilon = 1e-4);
        assert_relative_eq!(g.y, 0.0, epsilon = 1e-9);
    }

    #[test]
    fn ground_pixel_ground_round_trip() {
        let mut cam = example_camera();
        for distortion in [
            Distortion::default(),
            Distortion::from_array([-0.28, 0.07, 0.001, -0.0005, 0.0]),
        ] {
            cam.distortion = distortion;
            for &(x, y) in &[(1.5, 0.0), (2.0, -1.0), (3.7, 1.2), (6.0, 0.5)] {
                let (u, v) = cam.project_base(&Point3::new(x, y, 0.0)).unwrap();
                let g = cam.pixel_to_ground(u, v).unwrap();
                assert!(
                    (g - Point3::new(x, y, 0.0)).norm() < 1e-6,
                    "{x},{y} -> {g:?}"
                );
            }
        }
    }

    #[test]
    fn homography_matches_projection_without_distortion() {
        let cam = example_camera();
        let h = cam.ground_homography();
        for &(x, y) in &[(1.5, 0.0), (2.0, -1.0), (4.0, 1.5)] {
            let p = h * Vector3::new(x, y, 1.0);
            let (u, v) = cam.project_base(&Point3::new(x, y, 0.0)).unwrap();
            assert_relative_eq!(p.x / p.z, u, epsilon = 1e-9);
            assert_relative_eq!(p.y / p.z, v, epsilon = 1e-9);
            // and back through the inverse homography
            let g = h.try_inverse().unwrap() * Vector3::new(u, v, 1.0);
            assert!((g.x / g.z - x).abs() < 1e-6 && (g.y / g.z - y).abs() < 1e-6);
        }
    }

    #[test]
    fn undistortion_inverts_distortion() {
        let d = Distortion::from_array([-0.3, 0.1, 0.002, -0.001, -0.02]);
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.6, 0.45)] {
            let (xd, yd) = d.distort(x, y);
            let (xu, yu) = d.undistort(xd, yd);
            assert_relative_eq!(xu, x, epsilon = 1e-10);
            assert_relative_eq!(yu, y, epsilon = 1e-10);
        }
    }

    #[test]
    fn points_behind_the_camera_do_not_project() {
        let cam = example_camera();
        assert!(cam.project_base(&Point3::new(-2.0, 0.0, 0.0)).is_none());
        // 30° tilt with a 25.6° half field of view: the top row still sees the ground, far away;
        // a ray 41° above the axis is above the horizon.
        assert!(cam.pixel_to_ground(319.5, 0.0).unwrap().x > 9.0);
        assert!(cam.pixel_to_ground(319.5, -200.0).is_none());
    }
}
