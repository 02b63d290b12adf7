//! Ego trajectories for synthetic drive logs.
//!
//! A trajectory is a road centreline (a planar curve parameterised by arc
//! length `s`, built from a seeded curvature profile) plus a lateral lane
//! offset `d(s)` and a speed profile `s(t)`. The scene generator builds the
//! road along the same centreline, so the ego always drives on the road.
//!
//! World frame: z up, x along the initial road direction, y left; the
//! centreline passes through the origin at s = 0 with heading 0. The base
//! frame (ROS base_link: x forward, y left, z up) sits on the ground.

use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::scene::Rng;

/// Lane width in metres; lanes are centred at odd multiples of half of it.
pub const LANE_WIDTH: f64 = 3.5;
/// Lateral offset (left positive) of the ego lane at the start: the inner
/// lane of the right-hand carriageway.
pub const START_LANE_OFFSET: f64 = -0.5 * LANE_WIDTH;

/// Centreline table spacing in metres.
const TABLE_STEP: f64 = 0.5;
/// First tabulated arc length; the road is straight before s = 0.
const TABLE_S_MIN: f64 = -400.0;

/// Shape of the ego motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TrajectoryKind {
    /// Straight road, constant speed.
    Straight,
    /// Alternating left and right bends, constant speed.
    Curve,
    /// Straight road, constant speed, lane change to the outer lane and back.
    LaneChange,
    /// Straight road, periodic stops (the ego stands still for a while).
    StopAndGo,
}

impl TrajectoryKind {
    pub const ALL: [TrajectoryKind; 4] = [
        TrajectoryKind::Straight,
        TrajectoryKind::Curve,
        TrajectoryKind::LaneChange,
        TrajectoryKind::StopAndGo,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            TrajectoryKind::Straight => "straight",
            TrajectoryKind::Curve => "curve",
            TrajectoryKind::LaneChange => "lane-change",
            TrajectoryKind::StopAndGo => "stop-and-go",
        }
    }
}

impl fmt::Display for TrajectoryKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TrajectoryKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TrajectoryKind::ALL
            .iter()
            .copied()
            .find(|kind| kind.name() == s)
            .ok_or_else(|| {
                format!("unknown trajectory '{s}' (expected one of: straight, curve, lane-change, stop-and-go)")
            })
    }
}

/// One bend of the road: curvature ramps smoothly from 0 to `curvature`
/// over `ramp` metres, holds for `hold` metres and ramps back.
#[derive(Debug, Clone, Copy)]
struct Bend {
    start_s: f64,
    ramp: f64,
    hold: f64,
    curvature: f64,
}

impl Bend {
    fn curvature_at(&self, s: f64) -> f64 {
        let x = s - self.start_s;
        let total = 2.0 * self.ramp + self.hold;
        if x <= 0.0 || x >= total {
            0.0
        } else if x < self.ramp {
            self.curvature * smoothstep(x / self.ramp)
        } else if x <= self.ramp + self.hold {
            self.curvature
        } else {
            self.curvature * smoothstep((total - x) / self.ramp)
        }
    }
}

/// One lane change: the lateral offset moves by `delta` over `length` metres.
#[derive(Debug, Clone, Copy)]
struct LaneShift {
    start_s: f64,
    length: f64,
    delta: f64,
}

/// Periodic stop-and-go speed profile (seconds per phase).
#[derive(Debug, Clone, Copy)]
struct StopAndGoProfile {
    cruise: f64,
    decel: f64,
    stopped: f64,
    accel: f64,
}

impl StopAndGoProfile {
    fn period(&self) -> f64 {
        self.cruise + self.decel + self.stopped + self.accel
    }

    /// Distance per period in units of the cruise speed (cosine ramps cover half their duration).
    fn distance_per_period(&self) -> f64 {
        self.cruise + 0.5 * self.decel + 0.5 * self.accel
    }

    /// (distance, speed) after `t` seconds, both in units of the cruise speed.
    fn distance_and_speed(&self, t: f64) -> (f64, f64) {
        if t <= 0.0 {
            return (t, 1.0);
        }
        let period = self.period();
        let cycles = (t / period).floor();
        let mut tau = t - cycles * period;
        let mut distance = cycles * self.distance_per_period();
        if tau < self.cruise {
            return (distance + tau, 1.0);
        }
        distance += self.cruise;
        tau -= self.cruise;
        if tau < self.decel {
            let phase = PI * tau / self.decel;
            let covered = 0.5 * (tau + self.decel / PI * phase.sin());
            return (distance + covered, 0.5 * (1.0 + phase.cos()));
        }
        distance += 0.5 * self.decel;
        tau -= self.decel;
        if tau < self.stopped {
            return (distance, 0.0);
        }
        tau -= self.stopped;
        let phase = PI * tau / self.accel;
        let covered = 0.5 * (tau - self.accel / PI * phase.sin());
        (distance + covered, 0.5 * (1.0 - phase.cos()))
    }
}

/// Ego trajectory over an infinite road centreline (tabulated far enough for
/// several minutes of driving, straight beyond the table).
#[derive(Debug, Clone)]
pub struct Trajectory {
    kind: TrajectoryKind,
    speed_mps: f64,
    seed: u64,
    lane_shifts: Vec<LaneShift>,
    stop_and_go: Option<StopAndGoProfile>,
    /// Centreline heading (rad), position and curvature at s = TABLE_S_MIN + i * TABLE_STEP.
    table_heading: Vec<f64>,
    table_xy: Vec<[f64; 2]>,
    table_curvature: Vec<f64>,
}

impl Trajectory {
    /// Seeded trajectory of the given kind; `speed_mps` is the cruise speed.
    pub fn new(kind: TrajectoryKind, speed_mps: f64, seed: u64) -> Trajectory {
        let speed_mps = if speed_mps.is_finite() {
            speed_mps.max(0.0)
        } else {
            0.0
        };
        let mut rng = Rng::new(seed ^ 0x7261_6a65_6374_6f72);
        // Lengths scale with speed so manoeuvres happen within the first seconds at any speed.
        let metres_per_second = speed_mps.max(2.0);
        // Enough road for five minutes of driving.
        let s_max = 2000.0_f64.max(300.0 * metres_per_second + 500.0);

        let mut bends = Vec::new();
        if kind == TrajectoryKind::Curve {
            // Each bend turns to a new target heading within +-50 degrees of
            // the initial direction, alternating sides, so the road always
            // advances along world x and never folds back onto itself.
            let mut s = rng.range(10.0, 25.0);
            let mut heading: f64 = 0.0;
            let mut side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            while s < s_max {
                let target = side * rng.range(15.0, 50.0).to_radians();
                let turn = target - heading;
                let radius = rng.range(50.0, 120.0);
                // A bend turns by curvature * (hold + ramp).
                let arc = turn.abs() * radius;
                let ramp = rng.range(15.0, 25.0).min(0.5 * arc);
                let bend = Bend {
                    start_s: s,
                    ramp,
                    hold: arc - ramp,
                    curvature: turn.signum() / radius,
                };
                s += 2.0 * bend.ramp + bend.hold + rng.range(10.0, 40.0);
                bends.push(bend);
                heading = target;
                side = -side;
            }
        }

        let mut lane_shifts = Vec::new();
        if kind == TrajectoryKind::LaneChange {
            // Into the outer lane after 1-2 s (taking ~3 s), back ~10 s later, repeating.
            let mut s = metres_per_second * rng.range(1.0, 2.0);
            let mut delta = -LANE_WIDTH;
            while s < s_max {
                let length = metres_per_second * rng.range(2.5, 3.5);
                lane_shifts.push(LaneShift {
                    start_s: s,
                    length,
                    delta,
                });
                s += length + metres_per_second * rng.range(7.0, 10.0);
                delta = -delta;
            }
        }

        let stop_and_go = (kind == TrajectoryKind::StopAndGo).then(|| StopAndGoProfile {
            cruise: rng.range(1.0, 2.0),
            decel: rng.range(2.0, 3.0),
            stopped: rng.range(1.0, 2.0),
            accel: rng.range(2.0, 3.0),
        });

        let n = ((s_max - TABLE_S_MIN) / TABLE_STEP).ceil() as usize + 1;
        let i_origin = (-TABLE_S_MIN / TABLE_STEP).round() as usize;
        let curvature_at = |s: f64| bends.iter().map(|b| b.curvature_at(s)).sum::<f64>();
        let table_curvature: Vec<f64> = (0..n)
            .map(|i| curvature_at(TABLE_S_MIN + i as f64 * TABLE_STEP))
            .collect();
        let mut table_heading = vec![0.0; n];
        let mut table_xy = vec![[0.0; 2]; n];
        // Straight before the origin (no bend starts before s = 0).
        for (i, xy) in table_xy.iter_mut().enumerate().take(i_origin + 1) {
            *xy = [TABLE_S_MIN + i as f64 * TABLE_STEP, 0.0];
        }
        table_xy[i_origin] = [0.0, 0.0];
        for i in i_origin..n - 1 {
            // Trapezoid for heading, midpoint heading for position: exactly what
            // `road_pose` interpolates, so table and interpolation agree at the knots.
            let heading_next =
                table_heading[i] + 0.5 * TABLE_STEP * (table_curvature[i] + table_curvature[i + 1]);
            let heading_mid = 0.5 * (table_heading[i] + heading_next);
            table_heading[i + 1] = heading_next;
            table_xy[i + 1] = [
                table_xy[i][0] + TABLE_STEP * heading_mid.cos(),
                table_xy[i][1] + TABLE_STEP * heading_mid.sin(),
            ];
        }

        Trajectory {
            kind,
            speed_mps,
            seed,
            lane_shifts,
            stop_and_go,
            table_heading,
            table_xy,
            table_curvature,
        }
    }

    pub fn kind(&self) -> TrajectoryKind {
        self.kind
    }

    /// Cruise speed given at construction.
    pub fn cruise_speed(&self) -> f64 {
        self.speed_mps
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Arc length along the road centreline travelled after `t_s` seconds (s(0) = 0).
    pub fn arc_length(&self, t_s: f64) -> f64 {
        match &self.stop_and_go {
            Some(profile) => self.speed_mps * profile.distance_and_speed(t_s).0,
            None => self.speed_mps * t_s,
        }
    }

    /// ds/dt at `t_s`.
    pub fn arc_speed(&self, t_s: f64) -> f64 {
        match &self.stop_and_go {
            Some(profile) => self.speed_mps * profile.distance_and_speed(t_s).1,
            None => self.speed_mps,
        }
    }

    /// Centreline point (x, y) and heading (rad, from world x towards y) at arc length `s`.
    pub fn road_pose(&self, s: f64) -> ([f64; 2], f64) {
        let last = self.table_heading.len() - 1;
        let s_last = TABLE_S_MIN + last as f64 * TABLE_STEP;
        let along = |xy: [f64; 2], heading: f64, ds: f64| {
            [xy[0] + ds * heading.cos(), xy[1] + ds * heading.sin()]
        };
        if s <= TABLE_S_MIN {
            let heading = self.table_heading[0];
            return (along(self.table_xy[0], heading, s - TABLE_S_MIN), heading);
        }
        if s >= s_last {
            let heading = self.table_heading[last];
            return (along(self.table_xy[last], heading, s - s_last), heading);
        }
        let x = (s - TABLE_S_MIN) / TABLE_STEP;
        let i = (x.floor() as usize).min(last - 1);
        let ds = s - (TABLE_S_MIN + i as f64 * TABLE_STEP);
        let heading_at = |offset: f64| {
            self.table_heading[i]
                + (self.table_heading[i + 1] - self.table_heading[i]) * offset / TABLE_STEP
        };
        (
            along(self.table_xy[i], heading_at(0.5 * ds), ds),
            heading_at(ds),
        )
    }

    /// Signed curvature of the centreline at `s` (positive turns left).
    pub fn curvature(&self, s: f64) -> f64 {
        let x = (s - TABLE_S_MIN) / TABLE_STEP;
        let last = self.table_curvature.len() - 1;
        if x <= 0.0 || x >= last as f64 {
            return 0.0;
        }
        let i = (x.floor() as usize).min(last - 1);
        let frac = x - i as f64;
        self.table_curvature[i] * (1.0 - frac) + self.table_curvature[i + 1] * frac
    }

    /// Lateral offset of the ego path from the centreline (left positive) and its derivative d/ds.
    pub fn lane_offset(&self, s: f64) -> (f64, f64) {
        let mut offset = START_LANE_OFFSET;
        let mut slope = 0.0;
        for shift in &self.lane_shifts {
            let x = (s - shift.start_s) / shift.length;
            offset += shift.delta * smootherstep(x);
            slope += shift.delta * smootherstep_derivative(x) / shift.length;
        }
        (offset, slope)
    }

    /// Ego pose: base_link on the ground, yaw only, heading along the path tangent.
    pub fn world_from_base(&self, t_s: f64) -> Isometry3<f64> {
        let s = self.arc_length(t_s);
        let (centre, road_heading) = self.road_pose(s);
        let (offset, slope) = self.lane_offset(s);
        // Left normal of the centreline.
        let normal = [-road_heading.sin(), road_heading.cos()];
        let x = centre[0] + offset * normal[0];
        let y = centre[1] + offset * normal[1];
        // Offset-curve tangent: (1 - kappa d) T + d' N.
        let heading = road_heading + slope.atan2(1.0 - self.curvature(s) * offset);
        Isometry3::from_parts(
            Translation3::new(x, y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading),
        )
    }

    /// Ground speed of the base origin (m/s) at `t_s`.
    pub fn speed(&self, t_s: f64) -> f64 {
        let s = self.arc_length(t_s);
        let (offset, slope) = self.lane_offset(s);
        let along = 1.0 - self.curvature(s) * offset;
        self.arc_speed(t_s) * (along * along + slope * slope).sqrt()
    }
}

/// C1 ramp from 0 (x <= 0) to 1 (x >= 1).
fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// C2 ramp from 0 (x <= 0) to 1 (x >= 1), so heading changes smoothly too.
fn smootherstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * x * (x * (6.0 * x - 15.0) + 10.0)
}

fn smootherstep_derivative(x: f64) -> f64 {
    if x <= 0.0 || x >= 1.0 {
        return 0.0;
    }
    30.0 * x * x * (x - 1.0) * (x - 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaw_of(pose: &Isometry3<f64>) -> f64 {
        let forward = pose.rotation * Vector3::x();
        forward.y.atan2(forward.x)
    }

    fn angle_difference(a: f64, b: f64) -> f64 {
        let d = (a - b).rem_euclid(2.0 * PI);
        d.min(2.0 * PI - d)
    }

    #[test]
    fn kind_names_round_trip() {
        for kind in TrajectoryKind::ALL {
            assert_eq!(kind.to_string().parse::<TrajectoryKind>(), Ok(kind));
        }
        assert!("zigzag".parse::<TrajectoryKind>().is_err());
    }

    #[test]
    fn starts_at_origin_in_the_ego_lane() {
        for kind in TrajectoryKind::ALL {
            let trajectory = Trajectory::new(kind, 10.0, 3);
            let start = trajectory.world_from_base(0.0);
            assert!((start.translation.x).abs() < 1e-9);
            assert!(
                (start.translation.y - START_LANE_OFFSET).abs() < 1e-9,
                "{kind}"
            );
            assert!(yaw_of(&start).abs() < 1e-9, "{kind}");
        }
    }

    #[test]
    fn continuous_and_heading_follows_velocity() {
        for kind in TrajectoryKind::ALL {
            for seed in 0..4 {
                let trajectory = Trajectory::new(kind, 12.0, seed);
                let mut t = 0.0;
                while t < 40.0 {
                    let a = trajectory.world_from_base(t);
                    let b = trajectory.world_from_base(t + 1e-3);
                    let step = b.translation.vector - a.translation.vector;
                    // At most speed * dt (+ margin) per millisecond.
                    assert!(
                        step.norm() < 12.0 * 1e-3 * 1.2 + 1e-9,
                        "{kind} t={t} jump {}",
                        step.norm()
                    );
                    assert!(
                        angle_difference(yaw_of(&a), yaw_of(&b)) < 1e-3,
                        "{kind} t={t}"
                    );
                    assert_eq!(a.translation.z, 0.0);
                    let speed_fd = step.norm() / 1e-3;
                    assert!(
                        (speed_fd - trajectory.speed(t)).abs() < 0.05,
                        "{kind} t={t}: {speed_fd} vs {}",
                        trajectory.speed(t)
                    );
                    if step.norm() > 1e-6 {
                        let velocity_yaw = step.y.atan2(step.x);
                        assert!(
                            angle_difference(velocity_yaw, yaw_of(&a)) < 2e-3,
                            "{kind} seed {seed} t={t}: velocity {velocity_yaw} heading {}",
                            yaw_of(&a)
                        );
                    }
                    t += 0.37;
                }
            }
        }
    }

    #[test]
    fn curve_turns_and_straight_does_not() {
        let curve = Trajectory::new(TrajectoryKind::Curve, 10.0, 1);
        let max_yaw = (0..300)
            .map(|i| yaw_of(&curve.world_from_base(i as f64 * 0.1)).abs())
            .fold(0.0, f64::max);
        assert!(max_yaw > 0.2, "curve should turn, max yaw {max_yaw}");
        for seed in 0..20 {
            let curve = Trajectory::new(TrajectoryKind::Curve, 15.0, seed);
            for i in 0..3000 {
                let (_, heading) = curve.road_pose(i as f64);
                assert!(
                    heading.abs() < 50.5_f64.to_radians(),
                    "seed {seed} s {i}: heading {heading}"
                );
            }
        }
        let straight = Trajectory::new(TrajectoryKind::Straight, 10.0, 1);
        let end = straight.world_from_base(30.0);
        assert!((end.translation.x - 300.0).abs() < 1e-6);
        assert!(yaw_of(&end).abs() < 1e-12);
    }

    #[test]
    fn stop_and_go_stops_and_moves_again() {
        let trajectory = Trajectory::new(TrajectoryKind::StopAndGo, 10.0, 5);
        let speeds: Vec<f64> = (0..200)
            .map(|i| trajectory.speed(i as f64 * 0.05))
            .collect();
        assert!((speeds[0] - 10.0).abs() < 1e-9);
        let stop = speeds
            .iter()
            .position(|v| *v < 1e-6)
            .expect("stands still within 10 s");
        assert!(
            speeds[stop..].iter().any(|v| *v > 9.0),
            "drives again after the stop"
        );
        // Standing still means the pose does not change.
        let t_stop = stop as f64 * 0.05;
        let a = trajectory.world_from_base(t_stop);
        let b = trajectory.world_from_base(t_stop + 0.2);
        assert!((a.translation.vector - b.translation.vector).norm() < 0.05);
        // Arc length never decreases.
        let lengths: Vec<f64> = (0..400)
            .map(|i| trajectory.arc_length(i as f64 * 0.05))
            .collect();
        assert!(lengths.windows(2).all(|w| w[1] >= w[0] - 1e-12));
    }

    #[test]
    fn lane_change_shifts_one_lane() {
        for seed in 0..5 {
            let trajectory = Trajectory::new(TrajectoryKind::LaneChange, 10.0, seed);
            let start_y = trajectory.world_from_base(0.0).translation.y;
            let shifted_y = trajectory.world_from_base(6.0).translation.y;
            assert!(
                ((start_y - shifted_y) - LANE_WIDTH).abs() < 1e-6,
                "seed {seed}: {start_y} -> {shifted_y}"
            );
            let max_yaw = (0..60)
                .map(|i| yaw_of(&trajectory.world_from_base(i as f64 * 0.1)).abs())
                .fold(0.0, f64::max);
            assert!(
                max_yaw > 0.05 && max_yaw < 0.3,
                "seed {seed}: lane change yaw {max_yaw}"
            );
        }
    }

    #[test]
    fn same_seed_same_path_different_seed_differs() {
        let a = Trajectory::new(TrajectoryKind::Curve, 10.0, 7);
        let b = Trajectory::new(TrajectoryKind::Curve, 10.0, 7);
        let c = Trajectory::new(TrajectoryKind::Curve, 10.0, 8);
        let pa = a.world_from_base(20.0);
        assert_eq!(pa, b.world_from_base(20.0));
        assert!((pa.translation.vector - c.world_from_base(20.0).translation.vector).norm() > 0.1);
    }
}
