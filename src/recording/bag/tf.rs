//! The transform tree of a bag's `/tf` and `/tf_static`, and the poses it composes.
//!
//! Each frame has one parent (as in tf2). A dynamic link is interpolated at a time as the
//! contract interpolates poses (linear in position, slerp in rotation) and held at its first
//! or last transform outside its span, so a slowly changing `map → odom` published at 1 Hz
//! composes with an `odom → base_link` stream at every one of its stamps.

use std::collections::{BTreeSet, HashMap};

use crate::geometry::pose::{pose_from_xyzw, Pose, StampedPose, Trajectory};

use super::msgs::TransformStamped;

/// Why the tree gives no answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TfError {
    #[error("frame {child:?} has two parents in the transforms, {first:?} and {second:?}")]
    TwoParents {
        child: String,
        first: String,
        second: String,
    },
    #[error("transform {parent:?} → {child:?} has a zero quaternion")]
    ZeroQuaternion { parent: String, child: String },
    #[error(
        "no transform chain from {from:?} to {to:?}; the chain up from {to:?} is {found}; frames in the transforms: {frames}"
    )]
    NoChain {
        from: String,
        to: String,
        found: String,
        frames: String,
    },
    #[error("the chain from {world:?} to {base:?} gives too few poses: {detail}")]
    TooFewPoses {
        world: String,
        base: String,
        detail: String,
    },
    #[error("the last link of the chain, {parent:?} → {child:?}, is static: it gives no poses over time")]
    StaticLastLink { parent: String, child: String },
}

/// One parent → child edge and its transforms in time order (one for a static edge).
#[derive(Debug, Clone)]
struct Link {
    parent: String,
    is_static: bool,
    samples: Vec<StampedPose>,
}

impl Link {
    /// The transform at `t`, held at the ends of its span.
    fn at(&self, t: f64, trajectory: Option<&Trajectory>) -> Pose {
        match trajectory {
            Some(tr) => tr
                .pose_at(t.clamp(tr.start_time(), tr.end_time()))
                .unwrap_or(self.samples[0].pose),
            None => self.samples[0].pose,
        }
    }
}

/// The transforms of a bag, by child frame.
#[derive(Debug, Default)]
pub struct TfTree {
    links: HashMap<String, Link>,
}

impl TfTree {
    /// Adds the transforms of one `TFMessage`; `is_static` for `/tf_static`.
    pub fn add(&mut self, transforms: &[TransformStamped], is_static: bool) -> Result<(), TfError> {
        for ts in transforms {
            let (parent, child) = (
                strip_slash(&ts.header.frame_id),
                strip_slash(&ts.child_frame_id),
            );
            let tr = ts.transform;
            let pose = pose_from_xyzw(
                [tr.translation.x, tr.translation.y, tr.translation.z],
                [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w],
            )
            .ok_or_else(|| TfError::ZeroQuaternion {
                parent: parent.to_string(),
                child: child.to_string(),
            })?;
            let sample = StampedPose {
                t: ts.header.stamp.seconds(),
                pose,
            };
            let link = self.links.entry(child.to_string()).or_insert_with(|| Link {
                parent: parent.to_string(),
                is_static,
                samples: Vec::new(),
            });
            if link.parent != parent {
                return Err(TfError::TwoParents {
                    child: child.to_string(),
                    first: link.parent.clone(),
                    second: parent.to_string(),
                });
            }
            if link.is_static {
                // A static transform published again replaces the earlier one.
                link.samples = vec![sample];
            } else {
                link.samples.push(sample);
            }
        }
        Ok(())
    }

    /// Every frame named by a transform, sorted.
    pub fn frames(&self) -> BTreeSet<&str> {
        self.links
            .iter()
            .flat_map(|(child, link)| [child.as_str(), link.parent.as_str()])
            .collect()
    }

    /// Whether a frame appears in the transforms.
    pub fn knows(&self, frame: &str) -> bool {
        self.frames().contains(frame)
    }

    /// The links from `to` up to `from`, nearest `to` first.
    fn chain<'a>(
        &'a self,
        from: &str,
        to: &'a str,
        static_only: bool,
    ) -> Result<Vec<(&'a str, &'a Link)>, TfError> {
        let mut chain = Vec::new();
        let mut frame = to;
        let mut path = vec![to.to_string()];
        while frame != from {
            let link = self
                .links
                .get(frame)
                .filter(|l| !static_only || l.is_static)
                .filter(|_| chain.len() <= self.links.len());
            let Some(link) = link else {
                return Err(TfError::NoChain {
                    from: from.to_string(),
                    to: to.to_string(),
                    found: path.join(" ← "),
                    frames: self.frames().into_iter().collect::<Vec<_>>().join(", "),
                });
            };
            chain.push((frame, link));
            frame = &link.parent;
            path.push(frame.to_string());
        }
        Ok(chain)
    }

    /// The static transform of `child` in `parent` (`p_parent = T · p_child`), composed over
    /// `/tf_static` links only, as a camera mounting is.
    pub fn static_transform(&self, parent: &str, child: &str) -> Result<Pose, TfError> {
        let chain = self.chain(parent, child, true)?;
        Ok(chain.iter().rev().fold(Pose::identity(), |acc, (_, link)| {
            acc * link.samples[0].pose
        }))
    }

    /// The poses of `base` in `world`, one per transform of the chain's last link (the one
    /// whose child is `base`), sorted by time with repeated stamps dropped.
    pub fn poses(&self, world: &str, base: &str) -> Result<Vec<StampedPose>, TfError> {
        let chain = self.chain(world, base, false)?;
        let Some(&(child, last)) = chain.first() else {
            return Ok(Vec::new());
        };
        if last.is_static {
            return Err(TfError::StaticLastLink {
                parent: last.parent.clone(),
                child: child.to_string(),
            });
        }
        let sorted: Vec<Vec<StampedPose>> = chain
            .iter()
            .map(|(_, l)| sorted_unique(&l.samples))
            .collect();
        let trajectories: Vec<Option<Trajectory>> = sorted
            .iter()
            .map(|s| Trajectory::new(s.clone()).ok())
            .collect();
        Ok(sorted[0]
            .iter()
            .map(|sample| {
                let t = sample.t;
                let pose = chain
                    .iter()
                    .zip(&trajectories)
                    .rev()
                    .fold(Pose::identity(), |acc, ((_, link), tr)| {
                        acc * link.at(t, tr.as_ref())
                    });
                StampedPose { t, pose }
            })
            .collect())
    }
}

/// tf2 frame ids carry no leading slash; ROS 1 habits sometimes add one.
fn strip_slash(frame: &str) -> &str {
    frame.strip_prefix('/').unwrap_or(frame)
}

/// Samples in time order, the last of each repeated stamp kept.
fn sorted_unique(samples: &[StampedPose]) -> Vec<StampedPose> {
    let mut sorted = samples.to_vec();
    sorted.sort_by(|a, b| a.t.total_cmp(&b.t));
    let mut out: Vec<StampedPose> = Vec::with_capacity(sorted.len());
    for s in sorted {
        match out.last_mut() {
            Some(last) if last.t == s.t => *last = s,
            _ => out.push(s),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::bag::msgs::{Header, Quaternion, Time, Transform, Vector3};
    use approx::assert_relative_eq;
    use nalgebra::{UnitQuaternion, Vector3 as V3};

    fn ts(parent: &str, child: &str, t: f64, xyz: [f64; 3], yaw: f64) -> TransformStamped {
        let q = UnitQuaternion::from_axis_angle(&V3::z_axis(), yaw);
        TransformStamped {
            header: Header {
                stamp: Time {
                    sec: t.floor() as i32,
                    nanosec: ((t - t.floor()) * 1e9).round() as u32,
                },
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3 {
                    x: xyz[0],
                    y: xyz[1],
                    z: xyz[2],
                },
                rotation: Quaternion {
                    x: q.i,
                    y: q.j,
                    z: q.k,
                    w: q.w,
                },
            },
        }
    }

    #[test]
    fn map_odom_base_composes_at_every_odom_stamp_with_map_odom_interpolated() {
        let mut tree = TfTree::default();
        tree.add(
            &[
                ts("map", "odom", 10.0, [1.0, 0.0, 0.0], 0.0),
                ts("map", "odom", 12.0, [3.0, 0.0, 0.0], 0.0),
            ],
            false,
        )
        .unwrap();
        for (t, x) in [(9.0, 0.0), (11.0, 1.0), (13.0, 2.0)] {
            tree.add(&[ts("odom", "base_link", t, [x, 1.0, 0.0], 0.0)], false)
                .unwrap();
        }
        let poses = tree.poses("map", "base_link").unwrap();
        let xs: Vec<f64> = poses.iter().map(|p| p.pose.translation.x).collect();
        // map→odom is held before 10 s (1), interpolated at 11 s (2) and held after 12 s (3).
        assert_relative_eq!(xs[0], 1.0, epsilon = 1e-12);
        assert_relative_eq!(xs[1], 3.0, epsilon = 1e-12);
        assert_relative_eq!(xs[2], 5.0, epsilon = 1e-12);
        assert_eq!(poses.len(), 3);
    }

    #[test]
    fn a_rotated_parent_rotates_the_child_translation() {
        let mut tree = TfTree::default();
        tree.add(
            &[ts(
                "map",
                "odom",
                0.0,
                [0.0; 3],
                std::f64::consts::FRAC_PI_2,
            )],
            false,
        )
        .unwrap();
        tree.add(&[ts("odom", "base_link", 0.0, [1.0, 0.0, 0.0], 0.0)], false)
            .unwrap();
        let p = tree.poses("map", "base_link").unwrap()[0].pose;
        assert_relative_eq!(p.translation.x, 0.0, epsilon = 1e-12);
        assert_relative_eq!(p.translation.y, 1.0, epsilon = 1e-12);
    }

    #[test]
    fn a_static_camera_chain_composes_and_a_missing_frame_names_the_candidates() {
        let mut tree = TfTree::default();
        tree.add(
            &[
                ts("base_link", "camera_link", 0.0, [0.3, 0.0, 0.8], 0.0),
                ts(
                    "/camera_link",
                    "camera_optical_frame",
                    0.0,
                    [0.0, 0.1, 0.0],
                    0.0,
                ),
            ],
            true,
        )
        .unwrap();
        let p = tree
            .static_transform("base_link", "camera_optical_frame")
            .unwrap();
        assert_relative_eq!(p.translation.y, 0.1, epsilon = 1e-12);
        assert_relative_eq!(p.translation.z, 0.8, epsilon = 1e-12);
        let err = tree.static_transform("base_link", "lidar").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("camera_optical_frame"), "{text}");
        assert!(matches!(err, TfError::NoChain { .. }));
    }

    #[test]
    fn no_chain_to_the_base_and_a_second_parent_are_errors() {
        let mut tree = TfTree::default();
        tree.add(&[ts("map", "odom", 0.0, [0.0; 3], 0.0)], false)
            .unwrap();
        assert!(matches!(
            tree.poses("map", "base_link"),
            Err(TfError::NoChain { .. })
        ));
        let second = tree.add(&[ts("world", "odom", 0.0, [0.0; 3], 0.0)], false);
        assert!(matches!(second, Err(TfError::TwoParents { .. })));
    }
}
