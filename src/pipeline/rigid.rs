//! Rig-rigid poses: when the model was given the rig calibration, the
//! cameras of one timestep are one rigid body, so their K pose estimates are
//! K estimates of one rig pose. Each frame's estimate of the rig pose
//! (`ref_from_cam * cam_from_rig`) is fused (chordal mean of rotations,
//! median of centres, trigger skew taken out) and every calibrated camera
//! is placed from the fused rig pose. Same-timestep camera pairs then keep the calibrated baselines,
//! and the ego motion is averaged over every camera that saw it. Points
//! stay where the model put them in the window's frame.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::geometry::chordal_mean;
use crate::rig::RigWindow;
use crate::util::stats::median;

use super::decode::{DecodedFrame, WindowCameras};
use super::photometric::{
    best_step_factors, best_step_turns, best_stretch, best_yaw_rate, step_motion, unmoved_blocks,
    window_frame, GreyImage, PhotoView, PosedFrames, StepMotion, UnmovedBlocks,
    GROUND_CAMERA_HEIGHT_M, MIN_TURN_STEP_S,
};

/// Places the calibrated cameras of each timestep from their fused rig pose.
/// Only frames whose rig raymap the model was given and whose metric
/// mounting is known take part, and only in a metric window (the mounting
/// is in metres).
///
/// The fused rig trajectory is stretched about the reference frame's
/// timestep: with `photometric`, by the stretch that makes the window's
/// frames of different timesteps agree best in the images
/// (`photometric::best_stretch`; the calibration's intrinsics, which the
/// model was given with the rig); else, or where the images do not settle
/// it, by `ego_gain`, a model's measured shrink of the ego motion
/// (`EgoGain`; 1 leaves it). With the road's depth (`PhotoDepth::Ground`)
/// each step between timesteps is then given its own length by the images
/// (`photometric::best_step_factors`).
///
/// With `turn_up` (the window frame's vertical), the fused rig is first
/// turned about it at the yaw rate whose images agree best through the
/// model's depth (`photometric::best_yaw_rate`): the small models' rigs
/// barely turn between timesteps, on a curve too (docs/design-notes.md,
/// "The rig's turn from the images"). After the length, each step between
/// timesteps gets its own turn the same way (`photometric::best_step_turns`:
/// a lane change turns one way and back). With the road's depth, which
/// comes with the vehicle's base frame, each step then points along the
/// base's forward axis at its middle heading, keeping its length (a car
/// moves along its heading).
///
/// With `standstills`, steps between timesteps whose cameras see their
/// images again are placed at length 0 first, whatever sets the length
/// (`photometric::step_motion`; docs/design-notes.md, "Standstills").
///
/// With `previous_speed` (the run's window before, `Placement::speed`), the
/// road's step lengths are then held to speeds a car can reach from it
/// ([`with_speed_continued`]).
pub fn fuse_rig_timesteps(
    cameras: &mut WindowCameras,
    window: &RigWindow,
    ego_gain: f64,
    photometric: Option<PhotoDepth>,
    turn_up: Option<Vector3<f64>>,
    standstills: bool,
    previous_speed: Option<RigSpeed>,
) -> Placement {
    if !cameras.metric {
        return Placement::default();
    }
    let mounting: BTreeMap<(usize, usize), Isometry3<f64>> = window
        .frames
        .iter()
        .filter(|f| f.metadata.rig_raymap.is_some())
        .filter_map(|f| Some(((f.timestep, f.camera), f.ref_from_cam_rig?)))
        .collect();
    let views = photometric.map(|depth| calibrated_views(cameras, window, depth));
    // The images alone, without depth or intrinsics: a standstill needs nothing else.
    let greys: Option<Vec<Option<GreyImage>>> = standstills.then(|| {
        cameras
            .frames
            .iter()
            .map(|decoded| window_frame(window, decoded).and_then(GreyImage::of))
            .collect()
    });
    // Rotations do not depend on depth, so the model's own depth serves the turn
    // whatever sets the length (the length's own views where they are the model's).
    let length_views_are_the_models = matches!(photometric, Some(PhotoDepth::Model));
    let turn_views = turn_up
        .filter(|_| !length_views_are_the_models)
        .map(|_| calibrated_views(cameras, window, PhotoDepth::Model));
    // The road's depth sets the trajectory's length; the model's points are
    // scaled so that its own road lies there too.
    let depth_scale = match photometric {
        Some(PhotoDepth::Ground(road_from_ref)) => {
            let scale = ground_depth_scale(&cameras.frames, |decoded| {
                Some(road_from_ref * mounting.get(&(decoded.timestep, decoded.camera))?)
            });
            if let Some(scale) = scale {
                for frame in &mut cameras.frames {
                    for p in &mut frame.points_cam {
                        p.iter_mut().for_each(|c| *c *= scale as f32);
                    }
                }
            }
            scale
        }
        _ => None,
    };
    // Only the road's depth is metric enough to set each step: the model's own
    // makes them worse (docs/design-notes.md, "Step lengths from the road").
    let search_steps = matches!(photometric, Some(PhotoDepth::Ground(_)));
    // The base's forward axis in the rig's frame (the reference camera's), where
    // the road gives the base: a car moves along its heading.
    let forward_in_rig = match photometric {
        Some(PhotoDepth::Ground(road_from_ref)) => {
            Some(road_from_ref.rotation.inverse() * Vector3::x())
        }
        _ => None,
    };
    Placement {
        depth_scale,
        ..place_from_rig(
            &mut cameras.frames,
            &mounting,
            ego_gain,
            views.as_deref(),
            greys.as_deref(),
            search_steps,
            turn_up.zip(turn_views.as_deref().or(views.as_deref())),
            previous_speed,
            forward_in_rig,
        )
    }
}

/// Each decoded frame's view for the photometric choices, with the
/// calibration's intrinsics (the model was given them with the rig) and the
/// depth `depth` says; None where the frame has no image or calibration.
fn calibrated_views(
    cameras: &WindowCameras,
    window: &RigWindow,
    depth: PhotoDepth,
) -> Vec<Option<PhotoView>> {
    cameras
        .frames
        .iter()
        .map(|decoded| {
            let frame = window_frame(window, decoded)?;
            let intrinsics = frame.model_intrinsics.clone()?;
            match depth {
                PhotoDepth::Model => PhotoView::new(frame, decoded, intrinsics),
                PhotoDepth::Ground(road_from_ref) => PhotoView::on_ground(
                    frame,
                    intrinsics,
                    &(road_from_ref * frame.ref_from_cam_rig?),
                ),
            }
        })
        .collect()
}

/// Rays at least this far below the horizon (degrees) mostly end on the road
/// a few metres ahead, not on a facade: where `ground_depth_scale` reads the
/// model's road.
const GROUND_SCALE_DEPRESSION_DEG: f64 = 12.0;

/// Fewest road points for a frame to count in `ground_depth_scale`.
const GROUND_SCALE_MIN_POINTS: usize = 30;

/// The factor that puts the model's road (its points at least
/// `GROUND_SCALE_DEPRESSION_DEG` below the horizon, in the frame's own
/// camera) at the calibrated camera height above the road: the median over
/// frames of calibrated height over the points' median height below the
/// camera. `mounting` gives each frame's calibrated `road_from_cam` (the
/// road at z = 0). None when no frame shows enough road.
pub fn ground_depth_scale(
    frames: &[DecodedFrame],
    mounting: impl Fn(&DecodedFrame) -> Option<Isometry3<f64>>,
) -> Option<f64> {
    let min_sin = GROUND_SCALE_DEPRESSION_DEG.to_radians().sin();
    let mut ratios: Vec<f64> = frames
        .iter()
        .filter_map(|frame| {
            let road_from_cam = mounting(frame)?;
            let height = road_from_cam.translation.z;
            if !GROUND_CAMERA_HEIGHT_M.contains(&height) {
                return None;
            }
            let up = road_from_cam.rotation.inverse() * Vector3::z();
            let mut drops: Vec<f64> = frame
                .points_cam
                .iter()
                .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .filter(|p| p.iter().all(|c| c.is_finite()) && p.norm() > 1e-9)
                .filter_map(|p| {
                    let drop = -up.dot(&p);
                    (drop >= min_sin * p.norm()).then_some(drop)
                })
                .collect();
            if drops.len() < GROUND_SCALE_MIN_POINTS {
                return None;
            }
            drops.sort_by(|a, b| a.total_cmp(b));
            let predicted = drops[drops.len() / 2];
            (predicted > 1e-9).then(|| height / predicted)
        })
        .collect();
    if ratios.is_empty() {
        return None;
    }
    ratios.sort_by(|a, b| a.total_cmp(b));
    Some(ratios[ratios.len() / 2])
}

/// The vertical of a rig without a vehicle frame (a discovered rig), in
/// the reference camera's frame: the mean of its cameras' up axes (-y in
/// the camera convention) through their mountings. Cameras on a vehicle
/// are mounted about level whichever way they look, so their tilts
/// average out (docs/design-notes.md, "The rig's turn from the images").
/// None without a mounting, or where the up axes cancel.
pub fn level_cameras_up(ref_from_cam: &[Option<Isometry3<f64>>]) -> Option<Vector3<f64>> {
    let sum: Vector3<f64> = ref_from_cam
        .iter()
        .flatten()
        .map(|mounting| mounting.rotation * -Vector3::y())
        .sum();
    (sum.norm() > 0.5).then(|| sum.normalize())
}

/// Where the photometric choice of a window's trajectory length takes each
/// pixel's depth from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PhotoDepth {
    /// The model's pointmap (`EgoLength::Images`).
    Model,
    /// A flat road at z = 0 of the road frame; `road_from_ref`, the
    /// reference camera's mounting above the road (`EgoLength::Ground`).
    Ground(Isometry3<f64>),
}

/// The members' poses with the trajectory stretched by `stretch` about
/// `anchor`, for the photometric choice.
fn stretched_poses(groups: &[RigTimestep], anchor: Vector3<f64>, stretch: f64) -> PosedFrames {
    let mut poses = Vec::new();
    for (g, group) in groups.iter().enumerate() {
        let position = anchor + (group.position - anchor) * stretch;
        let velocity = group.velocity * stretch;
        for ((index, rig_from_cam), (t, _)) in group.members.iter().zip(&group.estimates) {
            let dt = t - group.time;
            let ref_from_rig = Isometry3::from_parts(
                Translation3::from(position + velocity * dt),
                group.rotation * UnitQuaternion::from_scaled_axis(group.omega * dt),
            );
            poses.push((g, *index, ref_from_rig * rig_from_cam));
        }
    }
    poses
}

/// `fuse_rig_timesteps` on decoded frames, with each taking part frame's
/// metric rig_from_cam keyed by (timestep, camera).
///
/// Cameras of one timestep fire up to tens of ms apart (trigger skew), and
/// the rig moves ~0.3 m in 30 ms at 10 m/s, so each timestep's rig is
/// modelled as moving at a velocity estimated from the neighbouring
/// timesteps' fused poses: camera i is placed from the rig at its own time
/// t_i, position `P + v (t_i - mean t)` and rotation `R exp(w (t_i - mean t))`
/// (a 20 deg/s turn is 0.5 deg in 25 ms).
#[allow(clippy::too_many_arguments)]
fn place_from_rig(
    frames: &mut [DecodedFrame],
    mounting: &BTreeMap<(usize, usize), Isometry3<f64>>,
    ego_gain: f64,
    views: Option<&[Option<PhotoView>]>,
    greys: Option<&[Option<GreyImage>]>,
    search_steps: bool,
    turn: Option<(Vector3<f64>, &[Option<PhotoView>])>,
    previous_speed: Option<RigSpeed>,
    forward_in_rig: Option<Vector3<f64>>,
) -> Placement {
    // Per timestep: (frame index, rig_from_cam) of the frames that take part.
    let mut timesteps: BTreeMap<usize, Vec<(usize, Isometry3<f64>)>> = BTreeMap::new();
    for (index, frame) in frames.iter().enumerate() {
        if let Some(rig_from_cam) = mounting.get(&(frame.timestep, frame.camera)) {
            timesteps
                .entry(frame.timestep)
                .or_default()
                .push((index, *rig_from_cam));
        }
    }
    // Each camera's estimate of the rig pose, at the camera's time (seconds
    // from the window's first frame: absolute ns do not fit an f64 exactly).
    let first_ns = frames.iter().map(|f| f.timestamp_ns).min().unwrap_or(0);
    let seconds = |index: usize| (frames[index].timestamp_ns - first_ns) as f64 * 1e-9;
    let mut groups: Vec<RigTimestep> = Vec::new();
    for members in timesteps.values() {
        if members.len() < 2 {
            continue;
        }
        let estimates: Vec<(f64, Isometry3<f64>)> = members
            .iter()
            .map(|(index, rig_from_cam)| {
                (
                    seconds(*index),
                    frames[*index].ref_from_cam * rig_from_cam.inverse(),
                )
            })
            .collect();
        let rotations: Vec<UnitQuaternion<f64>> =
            estimates.iter().map(|(_, e)| e.rotation).collect();
        let Ok(rotation) = chordal_mean(&rotations, None) else {
            continue;
        };
        let time = estimates.iter().map(|(t, _)| t).sum::<f64>() / estimates.len() as f64;
        let positions: Vec<Vector3<f64>> = estimates
            .iter()
            .map(|(_, e)| e.translation.vector)
            .collect();
        let Some(position) = median_vector(&positions) else {
            continue;
        };
        groups.push(RigTimestep {
            members: members.clone(),
            estimates,
            rotation,
            time,
            position,
            velocity: Vector3::zeros(),
            omega: Vector3::zeros(),
        });
    }
    // Linear and angular velocity from the first fusion, by the derivative
    // of the quadratic through three neighbouring timesteps (centred inside,
    // one-sided at the ends; linear with two); then each timestep is fused
    // again with every estimate moved to the timestep's mean time.
    let velocities: Vec<(Vector3<f64>, Vector3<f64>)> = (0..groups.len())
        .map(|k| rig_velocity(&groups, k))
        .collect();
    for (group, (velocity, omega)) in groups.iter_mut().zip(velocities) {
        group.velocity = velocity;
        group.omega = omega;
        let turn = |dt: f64| UnitQuaternion::from_scaled_axis(omega * dt);
        let rotations: Vec<UnitQuaternion<f64>> = group
            .estimates
            .iter()
            .map(|(t, e)| e.rotation * turn(group.time - t))
            .collect();
        if let Ok(rotation) = chordal_mean(&rotations, None) {
            group.rotation = rotation;
        }
        let at_mean_time: Vec<Vector3<f64>> = group
            .estimates
            .iter()
            .map(|(t, e)| e.translation.vector - velocity * (t - group.time))
            .collect();
        if let Some(position) = median_vector(&at_mean_time) {
            group.position = position;
        }
    }
    // The reference frame (the window's first) keeps its place: the pointmap
    // is predicted in its frame.
    let anchor_group = groups
        .iter()
        .position(|g| g.members.iter().any(|(index, _)| *index == 0))
        .unwrap_or(0);
    // A rig that stood still between two timesteps has a step of 0, which no
    // stretch of the model's step reaches (docs/design-notes.md, "Standstills").
    let blocks: Vec<UnmovedBlocks> = match greys {
        Some(greys) => unmoved_per_step(&groups, frames, greys),
        None => vec![UnmovedBlocks::default(); groups.len()],
    };
    // Steps whose images barely moved are slow: the road's search starts them short.
    let motion: Vec<StepMotion> = blocks.iter().map(|b| step_motion(*b)).collect();
    // At 10 Hz a car creeping at 1 m/s moves 10 cm a step and may look
    // standing step by step: a run of standing steps must stand end to end.
    let motion = match greys {
        Some(greys) => split_still_runs(&motion, |start, end| {
            unmoved_between(&groups, frames, greys, start, end)
        }),
        None => motion,
    };
    let still: Vec<bool> = motion.iter().map(|&m| m == StepMotion::Still).collect();
    let steps_still = still.iter().filter(|&&s| s).count();
    if steps_still > 0 {
        let factors: Vec<f64> = still.iter().map(|&s| if s { 0.0 } else { 1.0 }).collect();
        groups = with_standstills_held(
            &with_step_factors(&groups, anchor_group, &factors),
            anchor_group,
            &still,
        );
    }
    let anchor = groups.get(anchor_group).map(|g| g.position);
    // The turn is searched at the gain's length: where the images then choose
    // the length, they do so on the turned trajectory.
    let turn_clock = std::time::Instant::now();
    let step_seconds: Vec<f64> = groups.windows(2).map(|w| w[1].time - w[0].time).collect();
    let window_turn = window_turn_views(turn, views.filter(|_| search_steps), &step_seconds);
    let yaw_rate = match (window_turn, anchor) {
        (Some((up, turn_views)), Some(anchor)) if groups.len() > 1 => best_yaw_rate(
            |rate| {
                stretched_poses(
                    &turned_groups(&groups, anchor_group, &up, rate, &still),
                    anchor,
                    ego_gain,
                )
            },
            turn_views,
            // groups are in timestep order
            groups[groups.len() - 1].time - groups[0].time,
        )
        .map(|rate| (up, rate)),
        _ => None,
    };
    if let Some((up, rate)) = yaw_rate {
        groups = turned_groups(&groups, anchor_group, &up, rate, &still);
    }
    let turn_s = turn_clock.elapsed().as_secs_f64();
    let photometric = match (views, anchor) {
        (Some(views), Some(anchor)) if groups.len() > 1 => best_stretch(
            |stretch| stretched_poses(&groups, anchor, stretch),
            views,
            ego_gain,
        ),
        _ => None,
    };
    let Some(anchor) = anchor else {
        return Placement::default();
    };
    let stretch = photometric.unwrap_or(ego_gain);
    // Then each step's own length, outwards from the anchor (factor k scales
    // the step between timesteps k - 1 and k).
    let (mut steps_searched, mut steps_set) = (0, 0);
    let steps_clock = std::time::Instant::now();
    let road_views = views.filter(|_| search_steps && groups.len() > 1);
    // The groups with each step at the length the road's images choose, and
    // how many steps they set.
    let with_road_steps = |groups: &[RigTimestep], road_views: &[Option<PhotoView>]| {
        let (factors, set) = best_step_factors(
            |factors| {
                stretched_poses(
                    &with_step_factors(groups, anchor_group, factors),
                    anchor,
                    stretch,
                )
            },
            road_views,
            groups.len(),
            anchor_group,
            &motion,
        );
        (with_step_factors(groups, anchor_group, &factors), set)
    };
    if let Some(road_views) = road_views {
        steps_searched = groups.len() - 1;
        (groups, steps_set) = with_road_steps(&groups, road_views);
    }
    // Then each step's own turn (turn k is the heading's change over the step
    // between timesteps k - 1 and k), searched as each timestep's heading: a
    // lane change turns one way and back within one window, which no single
    // yaw rate follows. The turn's own views: rotations hardly depend on depth.
    let mut turn_steps_searched = 0;
    let mut turn_steps_set = 0;
    if let Some((up, turn_views)) = turn.filter(|_| groups.len() > 1) {
        // A standing step is not searched: it keeps its heading.
        let durations: Vec<f64> = (0..groups.len())
            .map(|k| match k {
                0 => 0.0,
                _ if still[k] => 0.0,
                _ => groups[k].time - groups[k - 1].time,
            })
            .collect();
        let (turns, set) = best_step_turns(
            |turns| {
                stretched_poses(
                    &with_step_turns(&groups, anchor_group, &up, turns, &still),
                    anchor,
                    stretch,
                )
            },
            turn_views,
            &durations,
            anchor_group,
        );
        if set > 0 {
            groups = with_step_turns(&groups, anchor_group, &up, &turns, &still);
        }
        turn_steps_searched = durations
            .iter()
            .skip(1)
            .filter(|&&d| d >= MIN_TURN_STEP_S)
            .count();
        turn_steps_set = set;
    }
    // A car moves along its heading, so each step between timesteps is turned
    // to the base's forward axis at its middle heading, now that the headings
    // are the images' (docs/design-notes.md, "Steps along the heading").
    if let Some(forward) = forward_in_rig {
        groups = with_steps_along(&groups, anchor_group, &forward);
    }
    // Then the steps' lengths once more where headings were set: lengths
    // searched along the window's one rate took up some of its heading
    // error (docs/design-notes.md, "Each step's turn").
    if let Some(road_views) = road_views.filter(|_| turn_steps_set > 0) {
        let (again, set) = with_road_steps(&groups, road_views);
        groups = again;
        // The report gives the pass that set more steps (each returns a count).
        steps_set = steps_set.max(set);
    }
    // A car's speed changes at most so fast: the road's steps are held to what
    // it can reach from the window before, or in a log's first window from
    // the window's own median (docs/design-notes.md, "Speed carried between
    // windows").
    let (speed, steps_held) = match road_views {
        Some(_) => {
            let held;
            // Where no window before set a speed lately (a log's first, or
            // after a gap), the window's own median says which of its steps
            // are possible.
            let reference = speed_reference(previous_speed, &groups, &still, stretch, first_ns);
            (groups, held) =
                with_speed_continued(&groups, anchor_group, &still, stretch, first_ns, reference);
            (median_speed(&groups, &still, stretch, first_ns), held)
        }
        None => (None, 0),
    };
    // A step beside a standstill starts or ends one: at most what braking or
    // pulling away covers in it, whatever the searches chose.
    if steps_still > 0 {
        groups = with_ramps_capped(&groups, anchor_group, &still, stretch);
    }
    let search_s = turn_s + steps_clock.elapsed().as_secs_f64();
    let poses = stretched_poses(&groups, anchor, stretch);
    for (_, index, ref_from_cam) in &poses {
        move_frame(&mut frames[*index], *ref_from_cam);
    }
    Placement {
        frames: poses.len(),
        photometric_stretch: photometric,
        depth_scale: None,
        yaw_rate: yaw_rate.map(|(_, rate)| rate),
        search_s,
        steps_searched,
        steps_set,
        steps_still,
        turn_steps_searched,
        turn_steps_set,
        speed,
        steps_held,
    }
}

/// The views the window's one yaw rate is searched through: the road's
/// (`road_views`, where the road sets the steps) for a window whose steps
/// are all shorter than [`MIN_TURN_STEP_S`] (10 Hz: too short for their own
/// turn), else the turn's own (the model's depth). Such a window turns so
/// little that the model's depth, a few percent off, tilts its turn: through
/// it the 10 Hz sample log's heading drifted 37 degrees to the left in 15 s.
/// The road's depth is right where the road is flat, and its pixels overlap
/// from one short step to the next; over 2 Hz steps the model's depth turns
/// better (docs/design-notes.md, "A short window's turn through the road").
fn window_turn_views<'a>(
    turn: Option<(Vector3<f64>, &'a [Option<PhotoView>])>,
    road_views: Option<&'a [Option<PhotoView>]>,
    step_seconds: &[f64],
) -> Option<(Vector3<f64>, &'a [Option<PhotoView>])> {
    let short_steps = step_seconds.iter().all(|&s| s < MIN_TURN_STEP_S);
    match (turn, road_views) {
        (Some((up, _)), Some(road_views)) if short_steps => Some((up, road_views)),
        _ => turn,
    }
}

/// The largest acceleration (m/s^2) of a car braking to a standstill or
/// pulling away from one, for the steps beside a standstill: about half a
/// g, harder than ordinary braking and gentler than an emergency stop
/// (docs/design-notes.md, "Standstills"). The speed carried between
/// windows changes at most this fast too ([`with_speed_continued`]).
pub const RAMP_ACCEL: f64 = 5.0;

/// `groups` with the steps on either side of each standstill (`still`)
/// no longer than a car covers pulling away from rest or braking to it: at
/// most a t^2 / 2 from the standstill's end (or to its start) after t
/// seconds, with a = [`RAMP_ACCEL`]. The trajectory is stretched by
/// `stretch` when posed.
fn with_ramps_capped(
    groups: &[RigTimestep],
    anchor: usize,
    still: &[bool],
    stretch: f64,
) -> Vec<RigTimestep> {
    let n = groups.len();
    let reach = |seconds: f64| 0.5 * RAMP_ACCEL * seconds * seconds;
    // lengths[k]: the step from timestep k - 1 to k, as posed.
    let lengths: Vec<f64> = (0..n)
        .map(|k| match k {
            0 => 0.0,
            _ => step_length(groups, k, stretch),
        })
        .collect();
    let mut capped = lengths.clone();
    // Pulling away: from the end of each standstill forwards.
    let mut rest: Option<(f64, f64)> = None; // (time at rest, distance since)
    for k in 1..n {
        if is_still(still, k) {
            rest = Some((groups[k].time, 0.0));
        } else if let Some((at, since)) = rest.as_mut() {
            capped[k] = capped[k].min((reach(groups[k].time - *at) - *since).max(0.0));
            *since += capped[k];
        }
    }
    // Braking: from the start of each standstill backwards.
    let mut rest: Option<(f64, f64)> = None;
    for k in (1..n).rev() {
        if is_still(still, k) {
            rest = Some((groups[k - 1].time, 0.0));
        } else if let Some((at, since)) = rest.as_mut() {
            capped[k] = capped[k].min((reach(*at - groups[k - 1].time) - *since).max(0.0));
            *since += capped[k];
        }
    }
    let factors: Vec<f64> = lengths
        .iter()
        .zip(&capped)
        .map(|(&length, &capped)| {
            if length > capped {
                capped / length
            } else {
                1.0
            }
        })
        .collect();
    with_step_factors(groups, anchor, &factors)
}

/// The length of the step from timestep k - 1 to k (k >= 1), as posed with
/// the trajectory stretched by `stretch`.
fn step_length(groups: &[RigTimestep], k: usize, stretch: f64) -> f64 {
    (groups[k].position - groups[k - 1].position).norm() * stretch
}

/// The speed slack (m/s) of [`with_speed_continued`] beyond what
/// [`RAMP_ACCEL`] reaches: the window before's own speed is an estimate.
pub const SPEED_SLACK: f64 = 1.0;

/// How long (s) the window before's speed still tells anything.
const SPEED_MEMORY_S: f64 = 3.0;

/// Per step k (timesteps `groups[k - 1]` to `groups[k]`, stretched by
/// `stretch`): its middle time (seconds from the window's first frame) and
/// speed (m/s); None for index 0, standing steps and steps of no duration.
fn step_speeds(groups: &[RigTimestep], still: &[bool], stretch: f64) -> Vec<Option<(f64, f64)>> {
    (0..groups.len())
        .map(|k| {
            if k == 0 || is_still(still, k) {
                return None;
            }
            let duration = groups[k].time - groups[k - 1].time;
            (duration > 0.0).then(|| {
                (
                    0.5 * (groups[k].time + groups[k - 1].time),
                    step_length(groups, k, stretch) / duration,
                )
            })
        })
        .collect()
}

/// `groups` with each moving step's speed held within what a car reaches
/// from `previous` (the window before's speed) at [`RAMP_ACCEL`] in the
/// time between them, plus [`SPEED_SLACK`]; and how many steps it held. A
/// window's road search can settle on a length a few times off where its
/// curve has two minima (docs/design-notes.md, "Speed carried between
/// windows"); the car's speed a second before says which is possible.
/// Nothing is held without `previous` or where it is more than
/// [`SPEED_MEMORY_S`] away.
fn with_speed_continued(
    groups: &[RigTimestep],
    anchor: usize,
    still: &[bool],
    stretch: f64,
    first_ns: u64,
    previous: Option<RigSpeed>,
) -> (Vec<RigTimestep>, usize) {
    let Some(previous) = previous else {
        return (groups.to_vec(), 0);
    };
    let mut factors = vec![1.0; groups.len()];
    let mut held = 0;
    for (k, step) in step_speeds(groups, still, stretch).into_iter().enumerate() {
        let Some((middle, speed)) = step else {
            continue;
        };
        let at_ns = first_ns as f64 + middle * 1e9;
        let apart_s = ((at_ns - previous.timestamp_ns as f64) * 1e-9).abs();
        if apart_s > SPEED_MEMORY_S || speed <= 1e-9 {
            continue;
        }
        let reach = RAMP_ACCEL * apart_s + SPEED_SLACK;
        let possible = speed.clamp(
            (previous.metres_per_s - reach).max(0.0),
            previous.metres_per_s + reach,
        );
        if possible != speed {
            factors[k] = possible / speed;
            held += 1;
        }
    }
    if held == 0 {
        return (groups.to_vec(), 0);
    }
    (with_step_factors(groups, anchor, &factors), held)
}

/// Moving steps a window needs for its own median speed to say which of
/// them are possible: of two, the median is their mean.
const OWN_SPEED_MIN_STEPS: usize = 3;

/// The speed [`with_speed_continued`] holds a window to: the window
/// before's where it is at most [`SPEED_MEMORY_S`] from this window's first
/// timestep, else the window's [`own_speed`] (a log's first window, or the
/// first after a gap in the recording).
fn speed_reference(
    previous: Option<RigSpeed>,
    groups: &[RigTimestep],
    still: &[bool],
    stretch: f64,
    first_ns: u64,
) -> Option<RigSpeed> {
    let start_ns = first_ns as f64 + groups.first()?.time * 1e9;
    previous
        .filter(|p| ((start_ns - p.timestamp_ns as f64) * 1e-9).abs() <= SPEED_MEMORY_S)
        .or_else(|| own_speed(groups, still, stretch, first_ns))
}

/// The window's own [`median_speed`], the reference of
/// [`with_speed_continued`] where no window before is near
/// ([`speed_reference`]); None with fewer
/// than [`OWN_SPEED_MIN_STEPS`] moving steps. A window's road search can set
/// one step a few times too long, and the first window has nothing else to
/// hold it to (held-out log 113: its first step 3.5 times the others).
fn own_speed(
    groups: &[RigTimestep],
    still: &[bool],
    stretch: f64,
    first_ns: u64,
) -> Option<RigSpeed> {
    let speeds = step_speeds(groups, still, stretch);
    let moving = speeds.iter().flatten().count();
    (moving >= OWN_SPEED_MIN_STEPS)
        .then(|| median_of_steps(&speeds, groups, still, first_ns))
        .flatten()
}

/// The median speed over a window's steps (standing ones at 0) at the
/// window's middle; None with fewer than two timesteps.
fn median_speed(
    groups: &[RigTimestep],
    still: &[bool],
    stretch: f64,
    first_ns: u64,
) -> Option<RigSpeed> {
    median_of_steps(
        &step_speeds(groups, still, stretch),
        groups,
        still,
        first_ns,
    )
}

/// [`median_speed`] from the window's [`step_speeds`].
fn median_of_steps(
    speeds: &[Option<(f64, f64)>],
    groups: &[RigTimestep],
    still: &[bool],
    first_ns: u64,
) -> Option<RigSpeed> {
    let speeds = speeds
        .iter()
        .enumerate()
        .skip(1)
        .filter_map(|(k, step)| match step {
            Some((_, speed)) => Some(*speed),
            None if is_still(still, k) => Some(0.0),
            None => None,
        });
    let metres_per_s = median(speeds)?;
    let middle = 0.5 * (groups.first()?.time + groups.last()?.time);
    Some(RigSpeed {
        timestamp_ns: first_ns + (middle * 1e9).round() as u64,
        metres_per_s,
    })
}

/// Per step between timesteps (index k: from k - 1 to k; index 0 is no
/// step), how many of the textured blocks of each camera's frames at both
/// timesteps did not move ([`unmoved_between`]): what
/// `photometric::step_motion` reads.
fn unmoved_per_step(
    groups: &[RigTimestep],
    frames: &[DecodedFrame],
    greys: &[Option<GreyImage>],
) -> Vec<UnmovedBlocks> {
    (0..groups.len())
        .map(|k| match k {
            0 => UnmovedBlocks::default(),
            _ => unmoved_between(groups, frames, greys, k - 1, k),
        })
        .collect()
}

/// How many of the textured blocks of each camera's frames at timesteps
/// `start` and `end` (indices into `groups`) did not move between them
/// (`photometric::unmoved_blocks`, summed over the cameras).
fn unmoved_between(
    groups: &[RigTimestep],
    frames: &[DecodedFrame],
    greys: &[Option<GreyImage>],
    start: usize,
    end: usize,
) -> UnmovedBlocks {
    let view = |index: usize| greys.get(index).and_then(Option::as_ref);
    let mut blocks = UnmovedBlocks::default();
    let (Some(before), Some(after)) = (groups.get(start), groups.get(end)) else {
        return blocks;
    };
    for (before, _) in &before.members {
        for (after, _) in &after.members {
            if frames[*before].camera != frames[*after].camera {
                continue;
            }
            if let Some(counts) = view(*before)
                .zip(view(*after))
                .and_then(|(a, b)| unmoved_blocks(a, b))
            {
                blocks += counts;
            }
        }
    }
    blocks
}

/// `motion` (index k: the step from timestep k - 1 to k) with each run of
/// two or more standing steps checked end to end: a car creeping a few
/// centimetres a step looks standing step by step, and only over several
/// steps do its images move. `unmoved(start, end)` compares the images of
/// timesteps `start` and `end` (`photometric::step_motion` reads it). Where
/// a run's ends do not stand, the longest stretch of it whose ends do keeps
/// standing (of equally long ones, the one with the larger unmoved share)
/// and the run's other steps are slow: the road's search then starts them
/// short.
fn split_still_runs(
    motion: &[StepMotion],
    unmoved: impl Fn(usize, usize) -> UnmovedBlocks,
) -> Vec<StepMotion> {
    // The unmoved share of a stretch that stands, else None.
    let standing_share = |start: usize, end: usize| {
        let blocks = unmoved(start, end);
        (step_motion(blocks) == StepMotion::Still)
            .then(|| blocks.unmoved as f64 / blocks.textured as f64)
    };
    let mut split = motion.to_vec();
    let mut k = 1;
    while k < motion.len() {
        if motion[k] != StepMotion::Still {
            k += 1;
            continue;
        }
        // The run covers timesteps first..=last (steps first + 1..=last).
        let first = k - 1;
        let mut last = k;
        while last + 1 < motion.len() && motion[last + 1] == StepMotion::Still {
            last += 1;
        }
        k = last + 1;
        if last - first < 2 || standing_share(first, last).is_some() {
            continue;
        }
        // The longest stretch that stands; each single step did.
        let mut standing = None;
        for length in (1..last - first).rev() {
            let mut best: Option<(f64, usize)> = None;
            for start in first..=last - length {
                if let Some(share) = standing_share(start, start + length) {
                    if best.is_none_or(|(most, _)| share > most) {
                        best = Some((share, start));
                    }
                }
            }
            if let Some((_, start)) = best {
                standing = Some((start, start + length));
                break;
            }
        }
        let standing = standing.unwrap_or((first, first + 1));
        for (step, motion) in split.iter_mut().enumerate().take(last + 1).skip(first + 1) {
            if step <= standing.0 || step > standing.1 {
                *motion = StepMotion::Slow;
            }
        }
    }
    split
}

/// `groups` with the heading changed by `turns[k]` radians about `up` over
/// the step between timesteps k - 1 and k (missing ones are 0): the anchor
/// stays, each timestep's rig turns by the turns of the steps between it and
/// the anchor, and each step by the turn at its middle (the timestep before
/// it plus half its own), so that the motion keeps its direction in the rig.
/// Velocities are taken again from the new positions, and the rate of the
/// heading's change is added to each timestep's angular velocity, except
/// where the rig is at rest (`still`, as `with_standstills_held`): the rate
/// there is its moving neighbours'.
fn with_step_turns(
    groups: &[RigTimestep],
    anchor: usize,
    up: &Vector3<f64>,
    turns: &[f64],
    still: &[bool],
) -> Vec<RigTimestep> {
    let turn = |k: usize| turns.get(k).copied().unwrap_or(0.0);
    let n = groups.len();
    // The heading's change at each timestep, from the anchor's.
    let mut heading = vec![0.0; n];
    for k in anchor + 1..n {
        heading[k] = heading[k - 1] + turn(k);
    }
    for j in (0..anchor.min(n)).rev() {
        heading[j] = heading[j + 1] - turn(j + 1);
    }
    let about_up = |angle: f64| UnitQuaternion::from_scaled_axis(up * angle);
    let mut turned = groups.to_vec();
    rebuild_steps(groups, &mut turned, anchor, |j, k, step| {
        about_up(0.5 * (heading[j] + heading[k])) * step
    });
    for (group, &angle) in turned.iter_mut().zip(&heading) {
        group.rotation = about_up(angle) * group.rotation;
    }
    let rates: Vec<(Vector3<f64>, f64)> = (0..n)
        .map(|k| {
            let (velocity, _) = rig_velocity(&turned, k);
            let rate = if at_rest(still, k) {
                0.0
            } else {
                heading_rate(groups, &heading, k)
            };
            (velocity, rate)
        })
        .collect();
    for (group, (velocity, rate)) in turned.iter_mut().zip(rates) {
        group.velocity = velocity;
        // omega is in the rig's frame.
        group.omega += group.rotation.inverse() * (up * rate);
    }
    turned
}

/// The derivative at timestep k of `heading` over the groups' times, by the
/// stencil `rig_velocity` uses; 0 where it has none.
fn heading_rate(groups: &[RigTimestep], heading: &[f64], k: usize) -> f64 {
    derivative_stencil(groups, k).map_or(0.0, |(stencil, weights)| {
        stencil
            .iter()
            .zip(weights)
            .map(|(&j, w)| heading[j] * w)
            .sum()
    })
}

/// The timesteps and weights of the derivative at timestep k: the quadratic
/// through three neighbouring timesteps (centred inside, one-sided at the
/// ends), linear with two; None with fewer or with coinciding times.
fn derivative_stencil(groups: &[RigTimestep], k: usize) -> Option<(Vec<usize>, Vec<f64>)> {
    let n = groups.len();
    let stencil: Vec<usize> = match n {
        0 | 1 => return None,
        2 => vec![0, 1],
        _ => {
            let first = k.saturating_sub(1).min(n - 3);
            vec![first, first + 1, first + 2]
        }
    };
    let times: Vec<f64> = stencil.iter().map(|&j| groups[j].time).collect();
    let weights = derivative_weights(&times, groups[k].time)?;
    Some((stencil, weights))
}

/// `groups` with the step between timesteps k - 1 and k scaled by
/// `factors[k]` (missing factors are 1): the anchor stays, and each
/// timestep's velocity is taken again from the new positions (it takes out
/// the trigger skew, which a slowing rig's old velocity would get wrong).
fn with_step_factors(groups: &[RigTimestep], anchor: usize, factors: &[f64]) -> Vec<RigTimestep> {
    let factor = |k: usize| factors.get(k).copied().unwrap_or(1.0);
    let mut scaled = groups.to_vec();
    rebuild_steps(groups, &mut scaled, anchor, |_, k, step| step * factor(k));
    retake_velocities(&mut scaled);
    scaled
}

/// Each timestep's velocity taken again from the groups' positions.
fn retake_velocities(groups: &mut [RigTimestep]) {
    let velocities: Vec<Vector3<f64>> = (0..groups.len())
        .map(|k| rig_velocity(groups, k).0)
        .collect();
    for (group, velocity) in groups.iter_mut().zip(velocities) {
        group.velocity = velocity;
    }
}

/// `groups` with each step between timesteps pointing along `forward` (a
/// direction in the rig's frame) turned to the step's middle heading, the
/// slerp halfway between its timesteps' rotations; each keeps its length,
/// and its sign along that direction (a car reversing). The anchor stays,
/// and each timestep's velocity is taken again from the new positions.
fn with_steps_along(
    groups: &[RigTimestep],
    anchor: usize,
    forward: &Vector3<f64>,
) -> Vec<RigTimestep> {
    let mut along = groups.to_vec();
    rebuild_steps(groups, &mut along, anchor, |j, k, step| {
        let direction = groups[j].rotation.slerp(&groups[k].rotation, 0.5) * forward.normalize();
        let sign = if step.dot(&direction) < 0.0 {
            -1.0
        } else {
            1.0
        };
        direction * (sign * step.norm())
    });
    retake_velocities(&mut along);
    along
}

/// What `fuse_rig_timesteps` did to a window.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Placement {
    /// Frames placed from their timestep's fused rig pose.
    pub frames: usize,
    /// The trajectory's stretch, where the images chose it (else the ego
    /// gain was used).
    pub photometric_stretch: Option<f64>,
    /// With the road's depth (`PhotoDepth::Ground`): the factor the points
    /// were scaled by ([`ground_depth_scale`]).
    pub depth_scale: Option<f64>,
    /// The yaw rate (rad/s) the rig was turned at, where the images chose one.
    pub yaw_rate: Option<f64>,
    /// Seconds the searches of the turn and of each step's length took
    /// (refinements by the images, timed apart from the fusion).
    pub search_s: f64,
    /// Steps between timesteps whose own length the road's images were
    /// asked for (`PhotoDepth::Ground`, `photometric::best_step_factors`),
    /// and those they set (the rest keep the window's stretch).
    pub steps_searched: usize,
    pub steps_set: usize,
    /// Steps between timesteps whose images say the rig stood still (set to
    /// length 0 before any search; with or without the road).
    pub steps_still: usize,
    /// Steps between timesteps whose own turn the images were asked for
    /// (`photometric::best_step_turns`), and those they set.
    pub turn_steps_searched: usize,
    pub turn_steps_set: usize,
    /// Where the road set the steps: the window's median speed over its
    /// steps (standing ones at 0), for the next window
    /// ([`with_speed_continued`]).
    pub speed: Option<RigSpeed>,
    /// Steps whose length the speed of the window before held.
    pub steps_held: usize,
}

/// A rig's speed at a time: what one window tells the next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigSpeed {
    /// Log time, ns.
    pub timestamp_ns: u64,
    /// m/s.
    pub metres_per_s: f64,
}

/// `groups` turned about `up` (the window frame's vertical) at `rate` rad/s
/// from the time of `groups[anchor]`, which stays: each timestep's rig
/// turns about its own position by `rate` times its time from the anchor,
/// its velocity with it, and each step between neighbouring timesteps by
/// the turn at its middle, so that the motion keeps its direction in the
/// rig (a car moves along its heading).
fn turned_groups(
    groups: &[RigTimestep],
    anchor: usize,
    up: &Vector3<f64>,
    rate: f64,
    still: &[bool],
) -> Vec<RigTimestep> {
    // A car does not turn standing: the turn's clock stops over standstills.
    let clock = moving_times(groups, still);
    let Some(t0) = clock.get(anchor).copied() else {
        return groups.to_vec();
    };
    let turn = |t: f64| UnitQuaternion::from_scaled_axis(up * (rate * (t - t0)));
    let mut turned = groups.to_vec();
    rebuild_steps(groups, &mut turned, anchor, |j, k, step| {
        turn(0.5 * (clock[j] + clock[k])) * step
    });
    for (k, group) in turned.iter_mut().enumerate() {
        let rotation = turn(clock[k]);
        group.rotation = rotation * group.rotation;
        group.velocity = rotation * group.velocity;
        // omega is in the rig's frame; the turn adds the rate about the vertical.
        if !at_rest(still, k) {
            group.omega += group.rotation.inverse() * (up * rate);
        }
    }
    turned
}

/// Each timestep's time (seconds, as `RigTimestep::time`) with the steps
/// that stood still (`still[k]`: the step from timestep k - 1 to k) taken
/// out: the clock of a turn.
fn moving_times(groups: &[RigTimestep], still: &[bool]) -> Vec<f64> {
    let mut clock = Vec::with_capacity(groups.len());
    for (k, group) in groups.iter().enumerate() {
        let time = match k {
            0 => group.time,
            _ if is_still(still, k) => clock[k - 1],
            _ => clock[k - 1] + group.time - groups[k - 1].time,
        };
        clock.push(time);
    }
    clock
}

/// Whether the step from timestep k - 1 to k is a standstill (`still[k]`;
/// steps beyond `still` are not).
fn is_still(still: &[bool], k: usize) -> bool {
    still.get(k).copied().unwrap_or(false)
}

/// Whether timestep k begins or ends a standstill: the rig is at rest there.
fn at_rest(still: &[bool], k: usize) -> bool {
    is_still(still, k) || is_still(still, k + 1)
}

/// `groups` with each standstill's timestep farther from `anchor` given the
/// nearer one's rotation (its position is the same already: the step's
/// length is 0), and no angular velocity where the rig is at rest: the
/// model's rotations differ a little from timestep to timestep wherever the
/// rig is, and a car does not turn standing.
fn with_standstills_held(
    groups: &[RigTimestep],
    anchor: usize,
    still: &[bool],
) -> Vec<RigTimestep> {
    let mut held = groups.to_vec();
    for k in anchor + 1..held.len() {
        if is_still(still, k) {
            held[k].rotation = held[k - 1].rotation;
        }
    }
    for j in (0..anchor.min(held.len())).rev() {
        if is_still(still, j + 1) {
            held[j].rotation = held[j + 1].rotation;
        }
    }
    let omegas: Vec<Vector3<f64>> = (0..held.len()).map(|k| rig_velocity(&held, k).1).collect();
    for (k, (group, omega)) in held.iter_mut().zip(omegas).enumerate() {
        group.omega = if at_rest(still, k) {
            Vector3::zeros()
        } else {
            omega
        };
    }
    held
}

/// Places `rebuilt`'s timesteps outwards from `anchor` (which stays) by the
/// steps of `groups` between neighbouring timesteps j = k - 1 and k, each
/// changed by `new_step(j, k, step)`.
fn rebuild_steps(
    groups: &[RigTimestep],
    rebuilt: &mut [RigTimestep],
    anchor: usize,
    new_step: impl Fn(usize, usize, Vector3<f64>) -> Vector3<f64>,
) {
    for k in anchor + 1..groups.len() {
        let step = groups[k].position - groups[k - 1].position;
        rebuilt[k].position = rebuilt[k - 1].position + new_step(k - 1, k, step);
    }
    for j in (0..anchor.min(groups.len())).rev() {
        let step = groups[j + 1].position - groups[j].position;
        rebuilt[j].position = rebuilt[j + 1].position - new_step(j, j + 1, step);
    }
}

/// Gives a frame a new pose. The pointmap is predicted in the window's
/// frame, not from the pose: each point stays where the model put it.
pub(super) fn move_frame(frame: &mut DecodedFrame, ref_from_cam: Isometry3<f64>) {
    let new_from_old = ref_from_cam.inverse() * frame.ref_from_cam;
    for p in &mut frame.points_cam {
        let moved = new_from_old * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        *p = [moved.x as f32, moved.y as f32, moved.z as f32];
    }
    frame.ref_from_cam = ref_from_cam;
}

/// (velocity, body-frame angular velocity) of timestep `k` of the first
/// fusion. Rotations are differentiated in the tangent space at `k`:
/// `R_j = R_k exp(phi_j)`, so `R(t) ~ R_k exp(omega (t - t_k))`.
fn rig_velocity(groups: &[RigTimestep], k: usize) -> (Vector3<f64>, Vector3<f64>) {
    let Some((stencil, weights)) = derivative_stencil(groups, k) else {
        return (Vector3::zeros(), Vector3::zeros());
    };
    let mut velocity = Vector3::zeros();
    let mut omega = Vector3::zeros();
    let at_k = groups[k].rotation.inverse();
    for (&j, w) in stencil.iter().zip(weights) {
        velocity += groups[j].position * w;
        omega += (at_k * groups[j].rotation).scaled_axis() * w;
    }
    (velocity, omega)
}

/// Weights of the derivative at `at` of the polynomial through samples at
/// `times` (2 or 3 of them, distinct); None when two times coincide.
pub(super) fn derivative_weights(times: &[f64], at: f64) -> Option<Vec<f64>> {
    let distinct = |a: f64, b: f64| (a - b).abs() > 1e-12;
    match times {
        [t0, t1] if distinct(*t0, *t1) => Some(vec![-1.0 / (t1 - t0), 1.0 / (t1 - t0)]),
        [t0, t1, t2] if distinct(*t0, *t1) && distinct(*t0, *t2) && distinct(*t1, *t2) => {
            Some(vec![
                (2.0 * at - t1 - t2) / ((t0 - t1) * (t0 - t2)),
                (2.0 * at - t0 - t2) / ((t1 - t0) * (t1 - t2)),
                (2.0 * at - t0 - t1) / ((t2 - t0) * (t2 - t1)),
            ])
        }
        _ => None,
    }
}

/// One timestep's fused rig: members (frame index, rig_from_cam), their
/// (time s, ref_from_rig) estimates, and the rig's rotation, mean time,
/// position at that time, velocity and body-frame angular velocity.
#[derive(Debug, Clone)]
struct RigTimestep {
    members: Vec<(usize, Isometry3<f64>)>,
    estimates: Vec<(f64, Isometry3<f64>)>,
    rotation: UnitQuaternion<f64>,
    time: f64,
    position: Vector3<f64>,
    velocity: Vector3<f64>,
    omega: Vector3<f64>,
}

/// Per-axis median (robust to one camera that is far off); None when an
/// axis has no finite value.
pub(super) fn median_vector(values: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    let axis_median = |axis: usize| median(values.iter().map(|v| v[axis]));
    Some(Vector3::new(
        axis_median(0)?,
        axis_median(1)?,
        axis_median(2)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::test_util::{assert_poses_near, frame, pose};

    /// A camera 1.6 m above the road, looking ahead and 10 degrees down
    /// (camera x right, y down, z ahead; road x ahead, z up).
    fn over_the_road() -> Isometry3<f64> {
        let ahead = nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let rotation = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), 10f64.to_radians())
            * nalgebra::Rotation3::from_matrix_unchecked(ahead);
        Isometry3::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, 1.6),
            nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    /// The frame's points where its pixels' rays meet the road, times
    /// `depth_error` (rays that miss the road end 50 m out).
    fn road_points(road_from_cam: &Isometry3<f64>, depth_error: f64) -> Vec<[f32; 3]> {
        let k = crate::camera::Intrinsics::centered(64, 64, 40.0, 40.0);
        let mut points = Vec::new();
        for v in 0..64 {
            for u in 0..64 {
                let ray = k.ray_at(u as f64 + 0.5, v as f64 + 0.5).normalize();
                let down = -(road_from_cam.rotation * ray).z;
                let depth = if down > 1e-3 { 1.6 / down } else { 50.0 };
                let p = ray * depth.min(50.0) * depth_error;
                points.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
        points
    }

    #[test]
    fn the_ground_scale_puts_the_model_road_at_the_calibrated_height() {
        let road_from_cam = over_the_road();
        // The "model" puts everything 1.4 times too deep, in both frames.
        let frames: Vec<DecodedFrame> = (0..2)
            .map(|t| {
                let mut f = frame(t, 0, Isometry3::identity());
                f.points_cam = road_points(&road_from_cam, 1.4);
                f
            })
            .collect();
        let scale = ground_depth_scale(&frames, |_| Some(road_from_cam)).expect("road seen");
        assert!((scale - 1.0 / 1.4).abs() < 1e-4, "scale {scale}");
        // Without a mounting, or with the camera 0.1 m up (the base frame is
        // not on the road), or looking only at the sky: no scale.
        assert_eq!(ground_depth_scale(&frames, |_| None), None);
        let low = Isometry3::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, 0.1),
            road_from_cam.rotation,
        );
        assert_eq!(ground_depth_scale(&frames, |_| Some(low)), None);
        let mut sky = frame(0, 0, Isometry3::identity());
        sky.points_cam = vec![[0.0, -5.0, 20.0]; 500];
        assert_eq!(ground_depth_scale(&[sky], |_| Some(road_from_cam)), None);
    }

    #[test]
    fn cameras_of_a_timestep_keep_the_calibrated_mounting_and_average_the_rig_pose() {
        let rig_from_cam = [
            Isometry3::identity(),
            pose(0.5, 1.2, 0.1, 0.0, 0.3, 1.5),
            pose(-0.4, -1.1, 0.0, 0.1, -0.2, -1.6),
            pose(-2.0, 0.1, 0.2, 0.0, 0.0, 3.1),
        ];
        let ref_from_rig = [Isometry3::identity(), pose(0.0, 0.0, 5.0, 0.0, 0.05, 0.0)];
        // Each camera's estimate is off by its own small error; the errors
        // of one timestep cancel in pairs.
        let noise = |camera: usize| {
            let sign = if camera.is_multiple_of(2) { 1.0 } else { -1.0 };
            pose(
                0.05 * sign,
                -0.03 * sign,
                0.04 * sign,
                0.0,
                0.01 * sign,
                0.0,
            )
        };
        let mut frames = Vec::new();
        let mut mounting = BTreeMap::new();
        for (t, rig) in ref_from_rig.iter().enumerate() {
            for (c, mount) in rig_from_cam.iter().enumerate() {
                frames.push(frame(t, c, rig * noise(c) * mount));
                mounting.insert((t, c), *mount);
            }
        }
        let point_in_window = frames[1].ref_from_cam * Point3::new(1.0, 2.0, 10.0);
        frames[1].points_cam = vec![[1.0, 2.0, 10.0]];
        // A camera without mounting keeps its own estimate.
        let loner = pose(9.0, 9.0, 9.0, 0.0, 0.0, 0.0);
        frames.push(frame(0, 7, loner));
        assert_eq!(placed_without_images(&mut frames, &mounting, 1.0), 8);
        assert_eq!(frames[8].ref_from_cam, loner);
        for f in &frames[..8] {
            let expected = ref_from_rig[f.timestep] * rig_from_cam[f.camera];
            let error = expected.inverse() * f.ref_from_cam;
            // The pair-cancelling translation errors vanish; the rotation
            // error (a small pitch, +-) averages to the chordal mean.
            assert!(error.translation.vector.norm() < 0.02, "{error}");
            assert!(error.rotation.angle() < 1e-3, "{}", error.rotation.angle());
        }
        let p = frames[1].points_cam[0];
        let moved = frames[1].ref_from_cam * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        assert!(
            (moved - point_in_window).norm() < 1e-5,
            "points stay in the window frame"
        );
        // Same-timestep relative poses are the calibration's exactly.
        let relative = frames[0].ref_from_cam.inverse() * frames[1].ref_from_cam;
        let calibrated = rig_from_cam[0].inverse() * rig_from_cam[1];
        assert!((relative.translation.vector - calibrated.translation.vector).norm() < 1e-12);
        assert!(relative.rotation.angle_to(&calibrated.rotation) < 1e-12);
    }

    #[test]
    fn an_ego_gain_stretches_the_trajectory_about_the_reference_frame() {
        let rig_from_cam = [Isometry3::identity(), pose(0.5, 1.2, 0.1, 0.0, 0.3, 1.5)];
        let rig_at = |t: f64| pose(0.0, 0.0, 10.0 * t, 0.0, 0.1 * t, 0.0);
        let mut frames = Vec::new();
        let mut mounting = BTreeMap::new();
        // Timestep 1 first: the reference frame need not be the earliest.
        for timestep in [1, 0, 2] {
            for (camera, mount) in rig_from_cam.iter().enumerate() {
                let mut f = frame(timestep, camera, rig_at(timestep as f64 * 0.5) * mount);
                f.timestamp_ns = timestep as u64 * 500_000_000;
                frames.push(f);
                mounting.insert((timestep, camera), *mount);
            }
        }
        let before: Vec<Isometry3<f64>> = frames.iter().map(|f| f.ref_from_cam).collect();
        assert_eq!(placed_without_images(&mut frames, &mounting, 2.0), 6);
        let distance = |a: &Isometry3<f64>, b: &Isometry3<f64>| {
            (a.translation.vector - b.translation.vector).norm()
        };
        // The reference frame and its timestep's mounting stay; every distance
        // between timesteps doubles.
        assert!(distance(&frames[0].ref_from_cam, &before[0]) < 1e-9);
        assert!(
            (distance(&frames[0].ref_from_cam, &frames[1].ref_from_cam)
                - distance(&before[0], &before[1]))
            .abs()
                < 1e-9
        );
        for (i, j) in [(0, 2), (0, 4), (2, 4)] {
            let ratio = distance(&frames[i].ref_from_cam, &frames[j].ref_from_cam)
                / distance(&before[i], &before[j]);
            assert!((ratio - 2.0).abs() < 1e-6, "{i}-{j}: {ratio}");
        }
    }

    #[test]
    fn trigger_skew_is_taken_out_with_the_rigs_velocity() {
        // The rig drives along +x at 10 m/s turning at 23 deg/s; cameras
        // fire 0-40 ms after the timestep. Exact per-camera poses stay exact.
        let rig_from_cam = [
            Isometry3::identity(),
            pose(0.5, 1.2, 0.1, 0.0, 0.3, 1.5),
            pose(-0.4, -1.1, 0.0, 0.1, -0.2, -1.6),
        ];
        let rig_at = |t: f64| pose(10.0 * t, 0.0, 0.0, 0.0, 0.0, 0.4 * t);
        let mut frames = Vec::new();
        let mut mounting = BTreeMap::new();
        for timestep in 0..4 {
            for (camera, mount) in rig_from_cam.iter().enumerate() {
                let t = timestep as f64 * 0.5 + camera as f64 * 0.02;
                let mut f = frame(timestep, camera, rig_at(t) * mount);
                f.timestamp_ns = (t * 1e9).round() as u64;
                frames.push(f);
                mounting.insert((timestep, camera), *mount);
            }
        }
        let truth: Vec<Isometry3<f64>> = frames.iter().map(|f| f.ref_from_cam).collect();
        assert_eq!(placed_without_images(&mut frames, &mounting, 1.0), 12);
        assert_poses_near(&frames, &truth, 1e-6, 1e-9);
    }

    /// `place_from_rig` with no images, road or speed: how many frames it placed.
    fn placed_without_images(
        frames: &mut [DecodedFrame],
        mounting: &BTreeMap<(usize, usize), Isometry3<f64>>,
        ego_gain: f64,
    ) -> usize {
        place_from_rig(
            frames, mounting, ego_gain, None, None, false, None, None, None,
        )
        .frames
    }

    /// Four timesteps 0.5 s apart driving along +x at 10 m/s without turning.
    fn straight_at_10_m_s() -> Vec<RigTimestep> {
        (0..4)
            .map(|k| RigTimestep {
                members: Vec::new(),
                estimates: Vec::new(),
                rotation: UnitQuaternion::identity(),
                time: 0.5 * k as f64,
                position: Vector3::new(5.0 * k as f64, 0.0, 0.0),
                velocity: Vector3::new(10.0, 0.0, 0.0),
                omega: Vector3::zeros(),
            })
            .collect()
    }

    #[test]
    fn a_first_window_holds_a_step_far_off_to_its_own_median_speed() {
        // 10 m/s throughout, but the road wrote the first step 3.5 times too long.
        let mut groups = straight_at_10_m_s();
        for group in &mut groups[1..] {
            group.position.x += 12.5;
        }
        let first_ns = 5_000_000_000;
        let own = own_speed(&groups, &[], 1.0, first_ns).expect("three moving steps");
        assert!((own.metres_per_s - 10.0).abs() < 1e-9, "{own:?}");
        // The window's middle, 0.75 s in.
        assert_eq!(own.timestamp_ns, first_ns + 750_000_000);
        let (held, count) = with_speed_continued(&groups, 0, &[], 1.0, first_ns, Some(own));
        assert_eq!(count, 1);
        // Step 1's middle is 0.5 s from the window's: at most 10 + 5 * 0.5 + 1 m/s.
        let first_step = (held[1].position - held[0].position).norm();
        assert!((first_step - 0.5 * 13.5).abs() < 1e-9, "{first_step}");
        for k in 2..held.len() {
            let step = (held[k].position - held[k - 1].position).norm();
            assert!((step - 5.0).abs() < 1e-9, "step {k}: {step}");
        }
        // Of two steps the median is their mean: no reference.
        assert!(own_speed(&groups[..3], &[], 1.0, first_ns).is_none());
        // A standing step does not count as moving.
        assert!(own_speed(&groups, &[false, false, true, false], 1.0, first_ns).is_none());
    }

    #[test]
    fn a_window_after_a_gap_is_held_to_its_own_speed_not_the_stale_one() {
        let groups = straight_at_10_m_s();
        let first_ns = 20_000_000_000;
        let at = |timestamp_ns, metres_per_s| RigSpeed {
            timestamp_ns,
            metres_per_s,
        };
        let own = own_speed(&groups, &[], 1.0, first_ns).expect("three moving steps");
        // The window before 2 s back still holds it, at its own speed.
        let recent = at(first_ns - 2_000_000_000, 4.0);
        assert_eq!(
            speed_reference(Some(recent), &groups, &[], 1.0, first_ns),
            Some(recent)
        );
        // One 5 s back (a gap in the recording) says nothing: the window's own median.
        let stale = at(first_ns - 5_000_000_000, 4.0);
        assert_eq!(
            speed_reference(Some(stale), &groups, &[], 1.0, first_ns),
            Some(own)
        );
        assert_eq!(
            speed_reference(None, &groups, &[], 1.0, first_ns),
            Some(own)
        );
        // Too few moving steps of its own: nothing.
        assert_eq!(
            speed_reference(Some(stale), &groups[..3], &[], 1.0, first_ns),
            None
        );
    }

    #[test]
    fn a_step_far_faster_than_the_window_before_is_held_to_what_a_car_reaches() {
        // 10 m/s throughout, but the road wrote the second step (timesteps 1
        // to 2) three times too long: 30 m/s.
        let mut groups = straight_at_10_m_s();
        for group in &mut groups[2..] {
            group.position.x += 10.0;
        }
        let first_ns = 5_000_000_000;
        let speeds = |groups: &[RigTimestep]| -> Vec<f64> {
            step_speeds(groups, &[], 1.0)
                .iter()
                .flatten()
                .map(|(_, speed)| *speed)
                .collect()
        };
        assert_eq!(speeds(&groups), vec![10.0, 30.0, 10.0]);
        // Nothing to go by without a window before, or one long ago.
        let (unheld, held) = with_speed_continued(&groups, 0, &[], 1.0, first_ns, None);
        assert_eq!((speeds(&unheld), held), (vec![10.0, 30.0, 10.0], 0));
        let long_ago = RigSpeed {
            timestamp_ns: 0,
            metres_per_s: 10.0,
        };
        let (unheld, held) = with_speed_continued(&groups, 0, &[], 1.0, first_ns, Some(long_ago));
        assert_eq!((speeds(&unheld), held), (vec![10.0, 30.0, 10.0], 0));
        // 10 m/s half a second before the window: the second step's middle is
        // 1.25 s after it, so at most 10 + 5 * 1.25 + 1 m/s.
        let before = RigSpeed {
            timestamp_ns: first_ns - 500_000_000,
            metres_per_s: 10.0,
        };
        let (continued, held) = with_speed_continued(&groups, 0, &[], 1.0, first_ns, Some(before));
        assert_eq!(held, 1);
        let continued_speeds = speeds(&continued);
        assert!(
            (continued_speeds[1] - 17.25).abs() < 1e-9,
            "{continued_speeds:?}"
        );
        assert!(
            (continued_speeds[0] - 10.0).abs() < 1e-9 && (continued_speeds[2] - 10.0).abs() < 1e-9
        );
        // The anchor stays; the timesteps beyond the held step move back with it.
        assert!((continued[0].position - groups[0].position).norm() < 1e-12);
        assert!((continued[3].position.x - (15.0 + 3.625)).abs() < 1e-9);
        // A window that keeps to what a car can do is left as it was.
        let steady = straight_at_10_m_s();
        let (same, held) = with_speed_continued(&steady, 0, &[], 1.0, first_ns, Some(before));
        assert_eq!(held, 0);
        assert_eq!(speeds(&same), vec![10.0, 10.0, 10.0]);
        // The next window is told the median speed, standing steps at 0, at the window's middle.
        let speed = median_speed(&steady, &[], 1.0, first_ns).expect("three steps");
        assert_eq!(speed.timestamp_ns, first_ns + 750_000_000);
        assert!((speed.metres_per_s - 10.0).abs() < 1e-9);
        let standing = median_speed(&steady, &[false, true, true, false], 1.0, first_ns);
        assert_eq!(standing.map(|s| s.metres_per_s), Some(0.0));
    }

    #[test]
    fn a_rig_of_level_cameras_has_their_shared_up_as_its_vertical() {
        // Five cameras looking all round, each tilted a few degrees its own
        // way; the reference pitched down by 3.
        let yaws = [0.0f64, 45.0, -45.0, 90.0, -90.0];
        let tilts = [
            (-3.0f64, 0.0f64),
            (2.0, 1.0),
            (-2.0, -1.0),
            (1.0, 2.0),
            (-1.0, -2.0),
        ];
        let mountings: Vec<Option<Isometry3<f64>>> = yaws
            .iter()
            .zip(tilts)
            .map(|(&yaw, (pitch, roll))| {
                // Camera axes: x right, y down, z forward; yaw about -y.
                let rotation =
                    UnitQuaternion::from_axis_angle(&-Vector3::y_axis(), yaw.to_radians())
                        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), pitch.to_radians())
                        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll.to_radians());
                Some(Isometry3::from_parts(
                    Translation3::new(0.3, 0.0, 0.1),
                    rotation,
                ))
            })
            .collect();
        let up = level_cameras_up(&mountings).expect("a vertical");
        assert!(up.angle(&-Vector3::y()) < 2f64.to_radians(), "{up}");
        assert_eq!(level_cameras_up(&[None, None]), None);
        // A camera upside down and one upright cancel: no vertical.
        let flipped = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
        let cancelling = [
            Some(Isometry3::identity()),
            Some(Isometry3::from_parts(Translation3::identity(), flipped)),
        ];
        assert_eq!(level_cameras_up(&cancelling), None);
    }

    #[test]
    fn steps_beside_a_standstill_are_held_to_braking_and_pulling_away() {
        // Seven timesteps 0.5 s apart at 5 m per step (10 m/s), standing
        // still from timestep 3 to 4 (step 4); stretched by 2 when posed.
        let mut groups: Vec<RigTimestep> = (0..7)
            .map(|k| RigTimestep {
                position: Vector3::new(5.0 * k as f64, 0.0, 0.0),
                time: 0.5 * k as f64,
                ..straight_at_10_m_s()[0].clone()
            })
            .collect();
        for group in &mut groups[4..] {
            group.position.x -= 5.0;
        }
        let still = [false, false, false, false, true, false, false];
        let capped = with_ramps_capped(&groups, 0, &still, 2.0);
        let posed = |k: usize| 2.0 * (capped[k].position.x - capped[k - 1].position.x);
        // Braking: the step into the standstill at most 5 * 0.5^2 / 2 =
        // 0.625 m, the one before it 5 * 1^2 / 2 - 0.625 = 1.875 m.
        assert!((posed(3) - 0.625).abs() < 1e-9, "{}", posed(3));
        assert!((posed(2) - 1.875).abs() < 1e-9, "{}", posed(2));
        // 1.5 s before the standstill 5.625 m in all; step 1 (10 m) is cut to
        // what is left, 3.125 m.
        assert!((posed(1) - 3.125).abs() < 1e-9, "{}", posed(1));
        // Pulling away the same; the standstill stays at 0.
        assert_eq!(posed(4), 0.0);
        assert!((posed(5) - 0.625).abs() < 1e-9, "{}", posed(5));
        assert!((posed(6) - 1.875).abs() < 1e-9, "{}", posed(6));
        // The anchor stays, and without a standstill nothing moves.
        assert_eq!(capped[0].position, groups[0].position);
        let unchanged = with_ramps_capped(&groups, 0, &[false; 7], 2.0);
        for (a, b) in unchanged.iter().zip(&groups) {
            assert!((a.position - b.position).norm() < 1e-12);
        }
    }

    #[test]
    fn a_turned_trajectory_keeps_its_anchor_and_the_motion_along_the_rig() {
        // Four timesteps 0.5 s apart driving along +x without turning; the
        // anchor is the second. Turned at 0.3 rad/s about +z.
        let groups = straight_at_10_m_s();
        let up = Vector3::z();
        let turned = turned_groups(&groups, 1, &up, 0.3, &[]);
        assert!((turned[1].position - groups[1].position).norm() < 1e-12);
        assert!(turned[1].rotation.angle() < 1e-12);
        for (k, group) in turned.iter().enumerate() {
            let yaw = 0.3 * (group.time - 0.5);
            let expected = UnitQuaternion::from_scaled_axis(up * yaw);
            assert!(group.rotation.angle_to(&expected) < 1e-12, "timestep {k}");
            // The velocity turns with the rig and the angular velocity gains the rate.
            assert!((group.velocity - expected * Vector3::new(10.0, 0.0, 0.0)).norm() < 1e-9);
            assert!((group.rotation * group.omega - up * 0.3).norm() < 1e-12);
        }
        for k in 1..4 {
            // Each step keeps its length and points along the heading at its middle.
            let step = turned[k].position - turned[k - 1].position;
            let middle = 0.3 * (0.5 * (turned[k].time + turned[k - 1].time) - 0.5);
            let heading = UnitQuaternion::from_scaled_axis(up * middle) * Vector3::x();
            assert!((step - heading * 5.0).norm() < 1e-9, "step {k}: {step:?}");
        }
        // No turn leaves the trajectory as it was.
        for (a, b) in turned_groups(&groups, 1, &up, 0.0, &[]).iter().zip(&groups) {
            assert!((a.position - b.position).norm() < 1e-12);
        }
    }

    #[test]
    fn each_step_is_turned_along_the_heading_and_keeps_its_length() {
        // Headings 0, 0.1, 0.2, 0.3 rad; the model's steps are 5 m at 10 degrees
        // off the heading, the last one backwards. The anchor is timestep 1.
        let heading = |k: usize| 0.1 * k as f64;
        let about_up = |angle: f64| UnitQuaternion::from_scaled_axis(Vector3::z() * angle);
        let mut groups = straight_at_10_m_s();
        let off = 10f64.to_radians();
        for k in 1..groups.len() {
            let sign = if k == 3 { -1.0 } else { 1.0 };
            let step = about_up(heading(k) + off) * Vector3::new(5.0 * sign, 0.0, 0.0);
            groups[k].position = groups[k - 1].position + step;
        }
        for (k, group) in groups.iter_mut().enumerate() {
            group.rotation = about_up(heading(k));
        }
        let along = with_steps_along(&groups, 1, &Vector3::new(2.0, 0.0, 0.0));
        assert!((along[1].position - groups[1].position).norm() < 1e-12);
        for k in 1..along.len() {
            let step = along[k].position - along[k - 1].position;
            let sign = if k == 3 { -1.0 } else { 1.0 };
            let expected =
                about_up(0.5 * (heading(k - 1) + heading(k))) * Vector3::new(5.0 * sign, 0.0, 0.0);
            assert!((step - expected).norm() < 1e-9, "step {k}: {step:?}");
        }
        // The velocities are the new positions'.
        for (k, group) in along.iter().enumerate() {
            assert!((group.velocity - rig_velocity(&along, k).0).norm() < 1e-12);
        }
        assert!(along[0].velocity.y.abs() < along[0].velocity.norm() * 0.1);
    }

    #[test]
    fn a_window_of_short_steps_turns_through_the_road_and_others_through_the_model() {
        let model_views: Vec<Option<PhotoView>> = vec![None; 3];
        let road_views: Vec<Option<PhotoView>> = vec![None; 5];
        let up = Vector3::z();
        let turn = Some((up, model_views.as_slice()));
        let chosen = |road: Option<&[Option<PhotoView>]>, steps: &[f64]| {
            window_turn_views(turn, road, steps).map(|(_, views)| views.len())
        };
        // 10 Hz steps with the road: the road's views (5).
        assert_eq!(chosen(Some(&road_views), &[0.1, 0.1, 0.1]), Some(5));
        // 2 Hz steps, or one step long enough for its own turn: the model's (3).
        assert_eq!(chosen(Some(&road_views), &[0.5, 0.5]), Some(3));
        assert_eq!(chosen(Some(&road_views), &[0.1, MIN_TURN_STEP_S]), Some(3));
        // No road: the model's; no turn asked for: none.
        assert_eq!(chosen(None, &[0.1, 0.1]), Some(3));
        assert!(window_turn_views(None, Some(&road_views), &[0.1]).is_none());
    }

    #[test]
    fn a_standing_rig_is_not_turned_and_keeps_its_heading() {
        // Four timesteps 0.5 s apart; the rig stands between timesteps 1 and
        // 2 (step 2). The anchor is the first.
        let mut groups = straight_at_10_m_s();
        for group in &mut groups[2..] {
            group.position.x -= 5.0;
        }
        // The model's rotations differ a little at every timestep.
        for (k, group) in groups.iter_mut().enumerate() {
            group.rotation = UnitQuaternion::from_scaled_axis(Vector3::z() * (0.01 * k as f64));
        }
        let still = [false, false, true, false];
        let held = with_standstills_held(&groups, 0, &still);
        // The standstill's far timestep takes the near one's rotation; the rest keep theirs.
        assert!(held[2].rotation.angle_to(&groups[1].rotation) < 1e-12);
        assert!(held[3].rotation.angle_to(&groups[3].rotation) < 1e-12);
        assert!(held[1].omega.norm() < 1e-12 && held[2].omega.norm() < 1e-12);
        assert!(held[3].omega.norm() > 1e-3, "{:?}", held[3].omega);
        // The turn's clock stops over the standstill: 0, 0.5, 0.5, 1.0 s.
        assert_eq!(moving_times(&groups, &still), vec![0.0, 0.5, 0.5, 1.0]);
        let up = Vector3::z();
        let turned = turned_groups(&held, 0, &up, 0.2, &still);
        let turn = |k: usize| held[k].rotation.inverse() * turned[k].rotation;
        assert!((turn(1).angle() - 0.1).abs() < 1e-9);
        assert!(
            (turn(2).angle() - 0.1).abs() < 1e-9,
            "standing: no more turn"
        );
        assert!((turn(3).angle() - 0.2).abs() < 1e-9);
        assert!(turned[2].rotation.angle_to(&turned[1].rotation) < 1e-12);
        assert!((turned[2].position - turned[1].position).norm() < 1e-12);
        // Only the moving timesteps gain the rate.
        assert!(turned[1].omega.norm() < 1e-12 && turned[2].omega.norm() < 1e-12);
        let gained = turned[0].rotation * (turned[0].omega - held[0].omega);
        assert!((gained - up * 0.2).norm() < 1e-9, "{gained:?}");
        // Each step's own turn: the timesteps at rest do not take their moving
        // neighbours' rate of heading change either.
        let stepped = with_step_turns(&held, 0, &up, &[0.0, 0.1, 0.0, 0.1], &still);
        assert!(stepped[1].omega.norm() < 1e-12 && stepped[2].omega.norm() < 1e-12);
        assert!(stepped[3].omega.norm() > 1e-3, "{:?}", stepped[3].omega);
        let unheld = with_step_turns(&held, 0, &up, &[0.0, 0.1, 0.0, 0.1], &[]);
        assert!(
            unheld[1].omega.norm() > 1e-3,
            "without the standstill it turns"
        );
    }

    #[test]
    fn a_run_of_standing_steps_whose_ends_moved_keeps_its_longest_standing_stretch() {
        use StepMotion::{Moving, Slow, Still};
        // Timesteps 0-5; steps 2-5 each look standing. The images stand
        // between timesteps 3 and 5 (share 0.9) and 1 and 2 (0.8), not over
        // any other stretch of two or more steps: the car crept, then stood.
        let motion = [Moving, Moving, Still, Still, Still, Still];
        let blocks = |unmoved| UnmovedBlocks {
            textured: 100,
            unmoved,
        };
        let unmoved = |start: usize, end: usize| match (start, end) {
            (3, 5) => blocks(90),
            _ if end - start == 1 => blocks(80),
            _ => blocks(50),
        };
        let split = split_still_runs(&motion, unmoved);
        assert_eq!(split, vec![Moving, Moving, Slow, Slow, Still, Still]);
        // A run whose ends stand is left as it is.
        assert_eq!(
            split_still_runs(&motion, |_, _| blocks(80)),
            motion.to_vec()
        );
        // Of single steps, the most unmoved stands.
        let single = |start: usize, end: usize| match (start, end) {
            (3, 4) => blocks(95),
            _ if end - start == 1 => blocks(80),
            _ => blocks(10),
        };
        assert_eq!(
            split_still_runs(&motion, single),
            vec![Moving, Moving, Slow, Slow, Still, Slow]
        );
        // A lone standing step is not checked again.
        let lone = [Moving, Moving, Still, Moving];
        assert_eq!(split_still_runs(&lone, |_, _| blocks(0)), lone.to_vec());
    }

    #[test]
    fn turns_per_step_at_one_rate_are_the_turned_trajectory_and_follow_a_lane_change() {
        // As above: four timesteps 0.5 s apart along +x, the anchor second.
        let groups = straight_at_10_m_s();
        let up = Vector3::z();
        // Each step turned by the rate times its duration is the turn at that rate.
        let rate = 0.3;
        let per_step = with_step_turns(&groups, 1, &up, &[0.0, 0.15, 0.15, 0.15], &[]);
        let at_rate = turned_groups(&groups, 1, &up, rate, &[]);
        for (k, (a, b)) in per_step.iter().zip(&at_rate).enumerate() {
            assert!((a.position - b.position).norm() < 1e-9, "timestep {k}");
            assert!(a.rotation.angle_to(&b.rotation) < 1e-12, "timestep {k}");
            assert!((a.omega - b.omega).norm() < 1e-9, "timestep {k}");
            // The velocity is taken again from the turned positions.
            assert!((a.velocity - b.velocity).norm() < 0.1, "timestep {k}");
        }
        // One way and back, as in a lane change: the headings add up from the
        // anchor (backwards too) and each step points along its middle heading.
        let turns = [0.0, 0.2, -0.1, -0.1];
        let changed = with_step_turns(&groups, 1, &up, &turns, &[]);
        let headings = [-0.2, 0.0, -0.1, -0.2];
        for (k, group) in changed.iter().enumerate() {
            let expected = UnitQuaternion::from_scaled_axis(up * headings[k]);
            assert!(group.rotation.angle_to(&expected) < 1e-12, "timestep {k}");
        }
        assert!((changed[1].position - groups[1].position).norm() < 1e-12);
        for k in 1..4 {
            let step = changed[k].position - changed[k - 1].position;
            let middle = 0.5 * (headings[k] + headings[k - 1]);
            let heading = UnitQuaternion::from_scaled_axis(up * middle) * Vector3::x();
            assert!((step - heading * 5.0).norm() < 1e-9, "step {k}: {step:?}");
        }
        // No turns leave the trajectory as it was.
        for (a, b) in with_step_turns(&groups, 1, &up, &[], &[])
            .iter()
            .zip(&groups)
        {
            assert!((a.position - b.position).norm() < 1e-12);
            assert!(a.rotation.angle_to(&b.rotation) < 1e-12);
            assert!((a.omega - b.omega).norm() < 1e-12);
        }
    }

    #[test]
    fn derivative_weights_are_exact_on_quadratics() {
        let f = |t: f64| 3.0 * t * t - 2.0 * t + 1.0;
        let df = |t: f64| 6.0 * t - 2.0;
        for (times, at) in [
            (vec![0.0, 0.5, 1.0], 0.0),
            (vec![0.0, 0.5, 1.0], 0.5),
            (vec![0.0, 0.4, 1.1], 1.1),
        ] {
            let w = derivative_weights(&times, at).expect("distinct times");
            let estimate: f64 = times.iter().zip(&w).map(|(t, w)| f(*t) * w).sum();
            assert!(
                (estimate - df(at)).abs() < 1e-9,
                "{times:?} at {at}: {estimate}"
            );
        }
        assert!(derivative_weights(&[1.0, 1.0], 1.0).is_none());
    }

    #[test]
    fn a_timestep_with_one_calibrated_camera_is_left_alone() {
        let own = pose(1.0, 2.0, 3.0, 0.1, 0.2, 0.3);
        let mut frames = vec![frame(0, 0, own), frame(1, 0, own)];
        let mounting = BTreeMap::from([
            ((0, 0), Isometry3::identity()),
            ((1, 0), Isometry3::identity()),
        ]);
        assert_eq!(placed_without_images(&mut frames, &mounting, 1.0), 0);
        assert_eq!(frames[0].ref_from_cam, own);
    }
}
