//! Robot poses: `base_link` in `world`, read from TUM files and interpolated in time.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A rigid transform; for trajectories, the pose of `base_link` in `world`
/// (`p_world = pose * p_base`).
pub type Pose = Isometry3<f64>;

/// Builds a pose from a translation and an `[x, y, z, w]` quaternion, normalising it.
/// Returns `None` for a quaternion of (near) zero norm.
pub fn pose_from_xyzw(translation: [f64; 3], rotation_xyzw: [f64; 4]) -> Option<Pose> {
    let [x, y, z, w] = rotation_xyzw;
    let q = Quaternion::new(w, x, y, z);
    let norm = q.norm();
    if !norm.is_finite() || norm < 1e-9 {
        return None;
    }
    let rotation = UnitQuaternion::from_quaternion(q / norm);
    Some(Isometry3::from_parts(
        Translation3::from(Vector3::from(translation)),
        rotation,
    ))
}

/// One timestamped pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedPose {
    pub t: f64,
    pub pose: Pose,
}

/// Why a TUM trajectory was rejected; `line` is 1-based in the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TumError {
    #[error(
        "line {line}: expected 8 numbers `timestamp tx ty tz qx qy qz qw`, found {found} fields"
    )]
    FieldCount { line: usize, found: usize },
    #[error("line {line}: field {field} is not a finite number: {value:?}")]
    NotANumber {
        line: usize,
        field: &'static str,
        value: String,
    },
    #[error("line {line}: quaternion has zero norm")]
    ZeroQuaternion { line: usize },
    #[error("line {line}: timestamp {t} does not increase (previous {previous})")]
    NotIncreasing { line: usize, t: f64, previous: f64 },
    #[error("the trajectory has {0} poses; at least 2 are needed")]
    TooShort(usize),
}

const TUM_FIELDS: [&str; 8] = ["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"];

/// A time-ordered trajectory with strictly increasing timestamps and at least two poses.
#[derive(Debug, Clone)]
pub struct Trajectory {
    poses: Vec<StampedPose>,
}

impl Trajectory {
    /// Validates the ordering; use [`Trajectory::parse_tum`] for files.
    pub fn new(poses: Vec<StampedPose>) -> Result<Self, TumError> {
        if poses.len() < 2 {
            return Err(TumError::TooShort(poses.len()));
        }
        for (i, pair) in poses.windows(2).enumerate() {
            if pair[1].t.partial_cmp(&pair[0].t) != Some(std::cmp::Ordering::Greater) {
                return Err(TumError::NotIncreasing {
                    line: i + 2,
                    t: pair[1].t,
                    previous: pair[0].t,
                });
            }
        }
        Ok(Self { poses })
    }

    /// Parses `timestamp tx ty tz qx qy qz qw` lines; blank lines and `#` comments are skipped.
    pub fn parse_tum(text: &str) -> Result<Self, TumError> {
        let mut poses: Vec<StampedPose> = Vec::new();
        for (index, raw) in text.lines().enumerate() {
            let line = index + 1;
            let trimmed = raw.trim();
            if trimmed.is_empty() || trimmed.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = trimmed.split_whitespace().collect();
            if fields.len() != 8 {
                return Err(TumError::FieldCount {
                    line,
                    found: fields.len(),
                });
            }
            let mut v = [0.0f64; 8];
            for (k, field) in fields.iter().enumerate() {
                v[k] = field
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| TumError::NotANumber {
                        line,
                        field: TUM_FIELDS[k],
                        value: field.to_string(),
                    })?;
            }
            if let Some(previous) = poses.last() {
                if v[0] <= previous.t {
                    return Err(TumError::NotIncreasing {
                        line,
                        t: v[0],
                        previous: previous.t,
                    });
                }
            }
            let pose = pose_from_xyzw([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]])
                .ok_or(TumError::ZeroQuaternion { line })?;
            poses.push(StampedPose { t: v[0], pose });
        }
        Self::new(poses)
    }

    /// Writes TUM lines (no header), the inverse of [`Trajectory::parse_tum`]: times and
    /// positions to the microsecond and micrometre, quaternions to 9 decimals.
    pub fn to_tum(&self) -> String {
        self.to_tum_with_decimals(6)
    }

    /// [`Trajectory::to_tum`] with times and positions to `decimals` places.
    pub fn to_tum_with_decimals(&self, decimals: usize) -> String {
        let mut out = String::with_capacity(self.poses.len() * (72 + 4 * decimals));
        for p in &self.poses {
            let t = p.pose.translation.vector;
            let q = p.pose.rotation.quaternion();
            out.push_str(&format!(
                "{:.d$} {:.d$} {:.d$} {:.d$} {:.9} {:.9} {:.9} {:.9}\n",
                p.t,
                t.x,
                t.y,
                t.z,
                q.i,
                q.j,
                q.k,
                q.w,
                d = decimals
            ));
        }
        out
    }

    pub fn poses(&self) -> &[StampedPose] {
        &self.poses
    }

    pub fn start_time(&self) -> f64 {
        self.poses[0].t
    }

    pub fn end_time(&self) -> f64 {
        self.poses[self.poses.len() - 1].t
    }

    /// Whether `t` lies in the closed time span of the trajectory.
    pub fn covers(&self, t: f64) -> bool {
        t >= self.start_time() && t <= self.end_time()
    }

    /// The pose at time `t`: linear in position, slerp in rotation; `None` outside the span.
    pub fn pose_at(&self, t: f64) -> Option<Pose> {
        if !self.covers(t) {
            return None;
        }
        // Index of the first pose with time > t, so poses[upper - 1].t <= t.
        let upper = self.poses.partition_point(|p| p.t <= t);
        if upper == self.poses.len() {
            return Some(self.poses[upper - 1].pose);
        }
        let (a, b) = (&self.poses[upper - 1], &self.poses[upper]);
        if a.t == t {
            return Some(a.pose);
        }
        let s = (t - a.t) / (b.t - a.t);
        let translation = a
            .pose
            .translation
            .vector
            .lerp(&b.pose.translation.vector, s);
        let rotation = a.pose.rotation.slerp(&b.pose.rotation, s);
        Some(Isometry3::from_parts(
            Translation3::from(translation),
            rotation,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn yaw(theta: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta)
    }

    fn two_pose_trajectory() -> Trajectory {
        let a = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.0), yaw(0.0));
        let b = Isometry3::from_parts(Translation3::new(2.0, 4.0, 0.0), yaw(1.0));
        Trajectory::new(vec![
            StampedPose { t: 10.0, pose: a },
            StampedPose { t: 12.0, pose: b },
        ])
        .unwrap()
    }

    #[test]
    fn interpolation_hits_samples_exactly() {
        let traj = two_pose_trajectory();
        assert_eq!(traj.pose_at(10.0).unwrap(), traj.poses()[0].pose);
        assert_eq!(traj.pose_at(12.0).unwrap(), traj.poses()[1].pose);
    }

    #[test]
    fn interpolation_between_samples_is_linear_and_slerp() {
        let traj = two_pose_trajectory();
        let mid = traj.pose_at(10.5).unwrap();
        assert_relative_eq!(
            mid.translation.vector,
            Vector3::new(0.5, 1.0, 0.0),
            epsilon = 1e-12
        );
        assert_relative_eq!(mid.rotation.angle(), 0.25, epsilon = 1e-12);
    }

    #[test]
    fn outside_the_span_is_none() {
        let traj = two_pose_trajectory();
        assert!(traj.pose_at(9.999).is_none());
        assert!(traj.pose_at(12.001).is_none());
    }

    #[test]
    fn tum_parses_comments_and_normalises_quaternions() {
        let text = "# t tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 2\n\n2.0 1 0 0 0 0 0 1\n";
        let traj = Trajectory::parse_tum(text).unwrap();
        assert_eq!(traj.poses().len(), 2);
        assert_relative_eq!(traj.poses()[0].pose.rotation.quaternion().w, 1.0);
    }

    #[test]
    fn tum_errors_name_the_line() {
        assert_eq!(
            Trajectory::parse_tum("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n").unwrap_err(),
            TumError::NotIncreasing {
                line: 2,
                t: 1.0,
                previous: 1.0
            }
        );
        assert!(matches!(
            Trajectory::parse_tum("1 0 0 0 0 0 0 1\n2 0 x 0 0 0 0 1\n").unwrap_err(),
            TumError::NotANumber {
                line: 2,
                field: "ty",
                ..
            }
        ));
        assert!(matches!(
            Trajectory::parse_tum("1 0 0\n").unwrap_err(),
            TumError::FieldCount { line: 1, found: 3 }
        ));
        assert!(matches!(
            Trajectory::parse_tum("1 0 0 0 0 0 0 0\n2 0 0 0 0 0 0 1\n").unwrap_err(),
            TumError::ZeroQuaternion { line: 1 }
        ));
    }

    #[test]
    fn tum_round_trip() {
        let traj = two_pose_trajectory();
        let back = Trajectory::parse_tum(&traj.to_tum()).unwrap();
        assert_relative_eq!(
            back.pose_at(11.0).unwrap(),
            traj.pose_at(11.0).unwrap(),
            epsilon = 1e-6
        );
    }
}
