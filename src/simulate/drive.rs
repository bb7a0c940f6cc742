//! The robot's drive: a planar unicycle following waypoints by pure pursuit, with a speed that
//! wanders between 0.2 and 1.0 m/s and slows in turns. Waypoints are picked one ahead at a
//! time, favouring the classes the robot has spent least time on, so that every class gets a
//! fair share and straight legs cross many boundaries. The true motion drives rendering, sound
//! and ground truth; the bundle gets it through SLAM-like noise, as a real robot's poses would.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;

use super::rng;
use super::world::WorldMap;
use super::TerrainClass;
use crate::geometry::pose::{Pose, StampedPose, Trajectory, TumError};

/// Integration step of the vehicle model, seconds.
pub const DRIVE_DT_S: f64 = 0.01;
pub const MIN_SPEED_M_S: f64 = 0.2;
pub const MAX_SPEED_M_S: f64 = 1.0;
/// Distance kept from the world's edge, so that even the top image rows see mapped ground.
const EDGE_MARGIN_M: f64 = 14.0;
const LOOKAHEAD_M: f64 = 1.5;
const MAX_YAW_RATE: f64 = 0.6;
const MAX_ACCEL_M_S2: f64 = 0.25;
/// Spacing of the densified path the pursuit follows.
const PATH_STEP_M: f64 = 0.1;

/// The true planar state of `base_link` at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarState {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Forward speed, m/s.
    pub speed: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate: f64,
}

impl PlanarState {
    /// Maps a ground point of `base_link` to the world.
    pub fn base_to_world(&self, bx: f64, by: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        (self.x + c * bx - s * by, self.y + s * bx + c * by)
    }

    pub fn pose(&self) -> Pose {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }
}

/// The true motion, sampled every [`DRIVE_DT_S`] from `t_start` to at least `t_end`.
#[derive(Debug, Clone)]
pub struct Drive {
    pub states: Vec<PlanarState>,
}

impl Drive {
    pub fn t_start(&self) -> f64 {
        self.states[0].t
    }

    pub fn t_end(&self) -> f64 {
        self.states[self.states.len() - 1].t
    }

    /// The state at time `t` (linear between samples, clamped to the span).
    pub fn state_at(&self, t: f64) -> PlanarState {
        let k = ((t - self.t_start()) / DRIVE_DT_S).floor();
        if k < 0.0 {
            return self.states[0];
        }
        let k = k as usize;
        if k + 1 >= self.states.len() {
            return self.states[self.states.len() - 1];
        }
        let (a, b) = (&self.states[k], &self.states[k + 1]);
        let s = ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0);
        let dyaw = wrap_angle(b.yaw - a.yaw);
        PlanarState {
            t,
            x: a.x + s * (b.x - a.x),
            y: a.y + s * (b.y - a.y),
            yaw: a.yaw + s * dyaw,
            speed: a.speed + s * (b.speed - a.speed),
            yaw_rate: a.yaw_rate + s * (b.yaw_rate - a.yaw_rate),
        }
    }

    /// The true trajectory as TUM-ready poses at `rate_hz` (for the ground-truth folder).
    pub fn true_trajectory(&self, rate_hz: f64) -> Result<Trajectory, TumError> {
        let n = ((self.t_end() - self.t_start()) * rate_hz).floor() as usize;
        let poses = (0..=n)
            .map(|k| {
                let t = self.t_start() + k as f64 / rate_hz;
                StampedPose {
                    t,
                    pose: self.state_at(t).pose(),
                }
            })
            .collect();
        Trajectory::new(poses)
    }
}

pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a < -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// The path ahead: densified waypoint legs with cumulative arc length.
struct Path {
    points: Vec<(f64, f64)>,
}

impl Path {
    fn push_leg(&mut self, to: (f64, f64)) {
        let from = self.points[self.points.len() - 1];
        let len = ((to.0 - from.0).powi(2) + (to.1 - from.1).powi(2)).sqrt();
        let n = (len / PATH_STEP_M).ceil().max(1.0) as usize;
        for k in 1..=n {
            let s = k as f64 / n as f64;
            self.points
                .push((from.0 + s * (to.0 - from.0), from.1 + s * (to.1 - from.1)));
        }
    }
}

/// Random points of each class, at least `EDGE_MARGIN_M` inside the world: waypoint candidates.
fn class_points(world: &WorldMap, rng: &mut impl Rng) -> Vec<Vec<(f64, f64)>> {
    let mut points = vec![Vec::new(); TerrainClass::COUNT];
    let size_x = world.width as f64 * world.resolution;
    let size_y = world.height as f64 * world.resolution;
    for _ in 0..40_000 {
        let x = world.origin[0] + rng.random::<f64>() * size_x;
        let y = world.origin[1] + rng.random::<f64>() * size_y;
        if world.contains_with_margin(x, y, EDGE_MARGIN_M) {
            let c = world.class_at(x, y) as usize;
            if points[c].len() < 2_000 {
                points[c].push((x, y));
            }
        }
    }
    points
}

/// Picks the next waypoint: among candidates 8–25 m ahead (50 m for a needed class) that keep inside the world and do
/// not double back, mostly points of the least-driven class, the one whose leg covers the most
/// under-represented classes.
fn next_waypoint(
    world: &WorldMap,
    rng: &mut impl Rng,
    candidates_by_class: &[Vec<(f64, f64)>],
    from: (f64, f64),
    heading: f64,
    time_per_class: &[f64; TerrainClass::COUNT],
) -> (f64, f64) {
    // Only the classes the world has: a world of fewer terrains has no waypoints of the others.
    let present: Vec<usize> = (0..TerrainClass::COUNT)
        .filter(|&c| !candidates_by_class[c].is_empty())
        .collect();
    let total: f64 = time_per_class.iter().sum::<f64>().max(1e-9);
    let share = 1.0 / present.len().max(1) as f64;
    let deficit = time_per_class.map(|t| share - t / total);
    let neediest = present
        .iter()
        .copied()
        .max_by(|&a, &b| deficit[a].total_cmp(&deficit[b]))
        .unwrap_or(0);
    let mut best: Option<((f64, f64), f64)> = None;
    for attempt in 0..96 {
        let max_turn = if attempt < 64 {
            2.0
        } else {
            std::f64::consts::PI
        };
        let pool = &candidates_by_class[neediest];
        let from_pool = attempt % 2 == 0 && !pool.is_empty();
        let p = if from_pool {
            pool[rng.random_range(0..pool.len())]
        } else {
            let dir = heading + rng.random_range(-max_turn..max_turn);
            let dist = rng.random_range(8.0..25.0);
            (from.0 + dist * dir.cos(), from.1 + dist * dir.sin())
        };
        let (dx, dy) = (p.0 - from.0, p.1 - from.1);
        let dist = (dx * dx + dy * dy).sqrt();
        let turn = wrap_angle(dy.atan2(dx) - heading).abs();
        let max_dist = if from_pool { 50.0 } else { 25.0 };
        if !(8.0..=max_dist).contains(&dist)
            || turn > max_turn
            || !world.contains_with_margin(p.0, p.1, EDGE_MARGIN_M)
        {
            continue;
        }
        // Score the leg by the deficit of the classes along it, weighted to its far half
        // (where the robot will be once the pursuit has cut the corner).
        // Boundaries crossed earn a little too: the method learns from transitions.
        let mut score = 0.0;
        let mut previous = world.class_at(from.0, from.1);
        for k in 1..=20 {
            let s = k as f64 / 20.0;
            let c = world.class_at(from.0 + s * dx, from.1 + s * dy);
            score += deficit[c as usize] * (0.5 + s);
            if c != previous {
                score += 0.01;
            }
            previous = c;
        }
        score += 0.02 * rng.random::<f64>();
        if best.is_none_or(|(_, b)| score > b) {
            best = Some((p, score));
        }
    }
    // The world centre is always reachable when every candidate fell outside.
    best.map(|(p, _)| p).unwrap_or((
        world.origin[0] + world.width as f64 * world.resolution / 2.0,
        world.origin[1] + world.height as f64 * world.resolution / 2.0,
    ))
}

/// A second waypoint that keeps the robot on the class it just reached for a while: a point
/// of that class 6–20 m on whose leg lies mostly on the class (along a path, across a yard).
fn linger_waypoint(
    world: &WorldMap,
    rng: &mut impl Rng,
    candidates_by_class: &[Vec<(f64, f64)>],
    at: (f64, f64),
    heading: f64,
) -> Option<(f64, f64)> {
    let class = world.class_at(at.0, at.1);
    let pool = &candidates_by_class[class as usize];
    if pool.is_empty() {
        return None;
    }
    for _ in 0..60 {
        let q = pool[rng.random_range(0..pool.len())];
        let (dx, dy) = (q.0 - at.0, q.1 - at.1);
        let dist = (dx * dx + dy * dy).sqrt();
        if !(6.0..=20.0).contains(&dist) || wrap_angle(dy.atan2(dx) - heading).abs() > 2.0 {
            continue;
        }
        let on_class = (1..=20)
            .filter(|k| {
                let s = *k as f64 / 20.0;
                world.class_at(at.0 + s * dx, at.1 + s * dy) == class
            })
            .count();
        if on_class >= 15 {
            return Some(q);
        }
    }
    None
}

/// Simulates the drive over [t_start, t_end].
pub fn simulate_drive(world: &WorldMap, seed: u64, t_start: f64, t_end: f64) -> Drive {
    let mut rng = rng::stream(seed, "drive", 0);
    let mut speed_rng = rng::stream(seed, "speed", 0);
    let half = world.width as f64 * world.resolution / 2.0 - EDGE_MARGIN_M - 10.0;
    let cx = world.origin[0] + world.width as f64 * world.resolution / 2.0;
    let cy = world.origin[1] + world.height as f64 * world.resolution / 2.0;
    let mut x = cx + rng.random_range(-half..half);
    let mut y = cy + rng.random_range(-half..half);
    let mut yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
    let mut time_per_class = [0.0f64; TerrainClass::COUNT];
    let candidates = class_points(world, &mut rng);

    let mut path = Path {
        points: vec![(x, y)],
    };
    let first = next_waypoint(world, &mut rng, &candidates, (x, y), yaw, &time_per_class);
    path.push_leg(first);
    let mut last_waypoint = first;
    let mut last_heading = (first.1 - y).atan2(first.0 - x);
    // Index of the path point nearest the robot; the carrot is LOOKAHEAD_M further on.
    let mut nearest = 0usize;

    let mut speed: f64 = 0.5;
    let mut cruise_speed: f64 = speed_rng.random_range(MIN_SPEED_M_S..MAX_SPEED_M_S);
    let mut cruise_left_s = speed_rng.random_range(4.0..15.0);

    let n_steps = ((t_end - t_start) / DRIVE_DT_S).ceil() as usize + 1;
    let mut states = Vec::with_capacity(n_steps);
    for step in 0..n_steps {
        let t = t_start + step as f64 * DRIVE_DT_S;
        // Keep at least 12 m of path ahead.
        while path.points.len() - nearest < (12.0 / PATH_STEP_M) as usize {
            let w = next_waypoint(
                world,
                &mut rng,
                &candidates,
                last_waypoint,
                last_heading,
                &time_per_class,
            );
            last_heading = (w.1 - last_waypoint.1).atan2(w.0 - last_waypoint.0);
            path.push_leg(w);
            last_waypoint = w;
            let linger = rng.random::<f64>() < 0.4;
            if let Some(q) = linger
                .then(|| linger_waypoint(world, &mut rng, &candidates, w, last_heading))
                .flatten()
            {
                last_heading = (q.1 - w.1).atan2(q.0 - w.0);
                path.push_leg(q);
                last_waypoint = q;
            }
        }
        // Advance the nearest point along the path (never backwards).
        let d2 = |p: &(f64, f64)| (p.0 - x).powi(2) + (p.1 - y).powi(2);
        let window_end = (nearest + 60).min(path.points.len());
        if let Some((i, _)) = path.points[nearest..window_end]
            .iter()
            .enumerate()
            .min_by(|a, b| d2(a.1).total_cmp(&d2(b.1)))
        {
            nearest += i;
        }
        let carrot = path.points
            [(nearest + (LOOKAHEAD_M / PATH_STEP_M) as usize).min(path.points.len() - 1)];
        let alpha = wrap_angle((carrot.1 - y).atan2(carrot.0 - x) - yaw);
        let curvature = 2.0 * alpha.sin() / LOOKAHEAD_M;

        // Speed: cruise targets that change every few seconds, slower in tight turns.
        cruise_left_s -= DRIVE_DT_S;
        if cruise_left_s <= 0.0 {
            cruise_speed = speed_rng.random_range(MIN_SPEED_M_S..MAX_SPEED_M_S);
            cruise_left_s = speed_rng.random_range(4.0..15.0);
        }
        let turn_limit = (MAX_YAW_RATE / curvature.abs().max(1e-6)).max(MIN_SPEED_M_S);
        let target = cruise_speed.min(turn_limit);
        let dv = (target - speed).clamp(-MAX_ACCEL_M_S2 * DRIVE_DT_S, MAX_ACCEL_M_S2 * DRIVE_DT_S);
        speed = (speed + dv).clamp(MIN_SPEED_M_S, MAX_SPEED_M_S);
        let yaw_rate = (speed * curvature).clamp(-MAX_YAW_RATE, MAX_YAW_RATE);

        states.push(PlanarState {
            t,
            x,
            y,
            yaw,
            speed,
            yaw_rate,
        });
        time_per_class[world.class_at(x, y) as usize] += DRIVE_DT_S;

        yaw = wrap_angle(yaw + yaw_rate * DRIVE_DT_S);
        x += speed * yaw.cos() * DRIVE_DT_S;
        y += speed * yaw.sin() * DRIVE_DT_S;
    }
    Drive { states }
}

/// One axis of SLAM error: an Ornstein–Uhlenbeck drift of standard deviation `sigma` and
/// correlation time `tau_s`, plus white jitter.
struct SlamError {
    sigma: f64,
    tau_s: f64,
    jitter: f64,
    value: f64,
}

impl SlamError {
    fn step(&mut self, rng: &mut impl Rng, dt: f64) -> f64 {
        let a = (-dt / self.tau_s).exp();
        let n: f64 = rng.sample(StandardNormal);
        self.value = a * self.value + self.sigma * (1.0 - a * a).sqrt() * n;
        let j: f64 = rng.sample(StandardNormal);
        self.value + self.jitter * j
    }
}

/// The bundle's poses: the true motion at `rate_hz` over [t_start, t_end] seen through SLAM
/// error of a few centimetres and a fraction of a degree.
pub fn slam_trajectory(
    drive: &Drive,
    seed: u64,
    rate_hz: f64,
    t_start: f64,
    t_end: f64,
) -> Result<Trajectory, TumError> {
    let mut rng = rng::stream(seed, "slam", 0);
    let dt = 1.0 / rate_hz;
    let deg = std::f64::consts::PI / 180.0;
    let err = |sigma, jitter| SlamError {
        sigma,
        tau_s: 4.0,
        jitter,
        value: 0.0,
    };
    let mut ex = err(0.025, 0.001);
    let mut ey = err(0.025, 0.001);
    let mut ez = err(0.01, 0.001);
    let mut eyaw = err(0.3 * deg, 0.05 * deg);
    let mut eroll = err(0.15 * deg, 0.05 * deg);
    let mut epitch = err(0.15 * deg, 0.05 * deg);
    let n = ((t_end - t_start) * rate_hz).ceil() as usize;
    let poses = (0..=n)
        .map(|k| {
            let t = t_start + k as f64 * dt;
            let s = drive.state_at(t);
            let rotation = UnitQuaternion::from_euler_angles(
                eroll.step(&mut rng, dt),
                epitch.step(&mut rng, dt),
                s.yaw + eyaw.step(&mut rng, dt),
            );
            let translation = Translation3::new(
                s.x + ex.step(&mut rng, dt),
                s.y + ey.step(&mut rng, dt),
                ez.step(&mut rng, dt),
            );
            StampedPose {
                t,
                pose: Isometry3::from_parts(translation, rotation),
            }
        })
        .collect();
    Trajectory::new(poses)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulate::world;

    #[test]
    fn the_drive_stays_inside_is_smooth_and_covers_every_class() {
        let world = world::generate(2);
        let drive = simulate_drive(&world, 2, 0.0, 240.0);
        let mut time = [0.0; TerrainClass::COUNT];
        let mut transitions = 0;
        let mut prev = None;
        for pair in drive.states.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            assert!(world.contains_with_margin(a.x, a.y, 8.0), "{a:?}");
            assert!((MIN_SPEED_M_S..=MAX_SPEED_M_S).contains(&a.speed));
            assert!(wrap_angle(b.yaw - a.yaw).abs() <= MAX_YAW_RATE * DRIVE_DT_S + 1e-9);
            let c = world.class_at(a.x, a.y);
            time[c as usize] += DRIVE_DT_S;
            if prev.is_some_and(|p| p != c) {
                transitions += 1;
            }
            prev = Some(c);
        }
        for (k, t) in time.iter().enumerate() {
            assert!(*t > 0.06 * 240.0, "class {k}: {t} s of 240 s ({time:?})");
        }
        assert!(transitions >= 15, "{transitions} transitions");
    }

    #[test]
    fn slam_error_is_a_few_centimetres() {
        let world = world::generate(2);
        let drive = simulate_drive(&world, 2, 0.0, 60.0);
        let traj = slam_trajectory(&drive, 2, 30.0, 0.0, 60.0).unwrap();
        let mut max_err: f64 = 0.0;
        for p in traj.poses() {
            let s = drive.state_at(p.t);
            let d = p.pose.translation.vector - Vector3::new(s.x, s.y, 0.0);
            max_err = max_err.max(d.norm());
        }
        assert!(max_err > 0.005 && max_err < 0.15, "{max_err}");
    }
}
