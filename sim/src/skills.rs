//! The atomic skills: deterministic geometric motion plans executed through
//! the physics, each returning structured feedback and the control-rate
//! trajectory. Every threshold is a named field of [`SkillParams`].

pub use cleartrace_schemas::longest_hold_s;
use cleartrace_schemas::{
    Action, Digest, ErrorCode, Feedback, LinkContact, ObjectPose, Side, TrajectorySample,
};
use rapier3d::prelude::*;

use crate::kinematics::{self, Mat4};
use crate::robot::{HAND_CLOSED, HAND_FIST, HAND_OPEN, HAND_POKE};
use crate::stroke::{plan_finger_stroke, FingerStroke, Footprint, StrokeBlock};
use crate::world::{to_pose3, SimWorld};

/// Skill thresholds and speeds.
#[derive(Debug, Clone, PartialEq)]
pub struct SkillParams {
    /// TCP speed of free motions (m/s).
    pub move_speed_m_s: f64,
    /// TCP speed while pushing, pulling, descending and lifting (m/s).
    pub contact_speed_m_s: f64,
    /// Hover height above an object's top for `move_to` and the grasp approach (m).
    pub pregrasp_height_m: f64,
    /// Height above every object for transit moves (m).
    pub safe_height_m: f64,
    /// A contact force above this between the robot and an object it was not
    /// meant to touch is a collision (N).
    pub collision_force_n: f32,
    /// A pushed or pulled object that moved less than this fraction of `dist_m` is stuck.
    pub stuck_fraction: f64,
    /// IK position error above which a pose is unreachable (m).
    pub ik_tolerance_m: f64,
    /// A TCP that ends farther than this from its goal did not reach it (m).
    pub reach_tolerance_m: f64,
    /// Success: the target at least this far above its starting height (paper: 15 cm)...
    pub success_lift_m: f64,
    /// ...for this long (paper: 2 s).
    pub success_hold_s: f64,
    /// How far the grasp lifts the target (m).
    pub grasp_lift_m: f64,
    /// Ticks to close the hand.
    pub close_ticks: u32,
    /// A finger that presses an obstacle harder than this while the hand
    /// closes stops where it is, its joints held at their angles, so that a
    /// grasp in clutter does not flick its neighbours away (N).
    pub finger_stop_force_n: f32,
    /// A target whose top is lower than this above the table is pinched
    /// with the fingertips: while the hand closes, the palm rises with them
    /// so that no fingertip comes lower than `pinch_tip_clearance_m` (m).
    /// The fingers are longer than such a target is tall: closed from above
    /// it, their tips meet the table, stall there and snap shut only once the
    /// lift frees them, flicking the target up and out of the hand (isolated
    /// lego_duplo: 1 of 36 lifted without the pinch, 36 of 36 with it).
    pub pinch_below_m: f64,
    /// How far above the table the fingertips stay in a pinch (m).
    pub pinch_tip_clearance_m: f64,
    /// Finger-target contacts count when the contact force exceeds this (paper: 0.5 N).
    pub contact_force_n: f32,
    /// Yaw offset of the end effector for `left` (and minus for `right`), paper: pi/6.
    pub side_yaw_rad: f64,
    /// An MLP policy to close the hand with instead of the scripted
    /// controller: from the pre-grasp hover it drives all 19 joints for
    /// `policy_ticks`, then the grasp lifts and checks the hold as usual.
    pub policy: Option<std::sync::Arc<crate::geograsp::Policy>>,
    pub policy_ticks: u32,
}

impl Default for SkillParams {
    fn default() -> Self {
        SkillParams {
            move_speed_m_s: 0.25,
            contact_speed_m_s: 0.1,
            pregrasp_height_m: 0.08,
            safe_height_m: 0.12,
            collision_force_n: 20.0,
            stuck_fraction: 0.3,
            ik_tolerance_m: 0.005,
            reach_tolerance_m: 0.02,
            success_lift_m: 0.15,
            success_hold_s: 2.0,
            grasp_lift_m: 0.20,
            close_ticks: 90,
            finger_stop_force_n: 5.0,
            pinch_below_m: 0.04,
            pinch_tip_clearance_m: 0.002,
            contact_force_n: 0.5,
            side_yaw_rad: core::f64::consts::FRAC_PI_6,
            policy: None,
            policy_ticks: 120,
        }
    }
}

/// The result of one skill.
#[derive(Debug, Clone, PartialEq)]
pub struct SkillOutcome {
    pub feedback: Feedback,
    pub samples: Vec<TrajectorySample>,
    /// The target was lifted and held long enough: the episode succeeded.
    pub episode_success: bool,
    /// Longest time the target stayed at or above the success height (s).
    pub hold_time_s: f64,
    /// Largest lift of the target above its height at the start of the episode (m).
    pub max_target_lift_m: f64,
    /// Objects this skill knocked out of the workspace, with the episode
    /// time each was first seen outside.
    pub knocked_out: Vec<(String, u64)>,
}

struct Run<'a> {
    world: &'a mut SimWorld,
    params: &'a SkillParams,
    samples: Vec<TrajectorySample>,
    log_geograsp: bool,
    target_z0: f64,
    max_lift: f64,
    /// Objects seen outside the workspace at any tick of this skill.
    knocked: Vec<String>,
    /// The episode time each of `knocked` was first seen outside.
    knocked_t_ns: Vec<u64>,
}

/// Rate of the obstacle poses on trajectory samples (Hz).
pub const POSE_RATE_HZ: f64 = 10.0;

type Step<T> = std::result::Result<T, (ErrorCode, String)>;

fn feedback(action: &str, result: Step<String>) -> Feedback {
    match result {
        Ok(message) => Feedback {
            action: action.into(),
            success: true,
            error: None,
            message,
            code: None,
        },
        Err((code, message)) => Feedback {
            action: action.into(),
            success: false,
            error: Some(code),
            message,
            code: None,
        },
    }
}

impl<'a> Run<'a> {
    fn tick(&mut self) {
        self.world.step();
        let w = &*self.world;
        let Some(robot) = w.robot() else { return };
        let mut q: Vec<f64> = robot.arm_q().to_vec();
        q.extend(robot.hand_q(w.physics()).iter().map(|v| f64::from(*v)));
        let palm = w
            .physics()
            .bodies
            .get(robot.palm)
            .map(|b| *b.position())
            .unwrap_or(Pose::IDENTITY);
        let target_pose = w.pose(w.target().body);
        self.max_lift = self
            .max_lift
            .max(f64::from(target_pose.translation.z) - self.target_z0);
        for name in w.knocked_out() {
            if !self.knocked.contains(&name) {
                self.knocked.push(name);
                self.knocked_t_ns.push(w.time_ns());
            }
        }
        let geograsp = if self.log_geograsp {
            w.geograsp_observation().map(|o| o.values.to_vec())
        } else {
            None
        };
        let contacts = w.tick_contacts();
        let min_force = self.params.contact_force_n;
        let obstacle_contacts = contacts
            .iter()
            .filter(|c| c.object != 0 && c.force_n > min_force)
            .map(|c| LinkContact {
                object: w.objects()[c.object].name.clone(),
                link: w.robot_link_name(c.robot_collider).to_string(),
                force_n: (f64::from(c.force_n) * 100.0).round() / 100.0,
            })
            .collect();
        let every = (w.params().control_rate_hz() / POSE_RATE_HZ)
            .round()
            .max(1.0) as u64;
        let obstacle_poses = if w.tick() % every == 0 {
            w.objects()[1..]
                .iter()
                .map(|o| ObjectPose {
                    name: o.name.clone(),
                    world_from_object: w.object_pose(o),
                })
                .collect()
        } else {
            Vec::new()
        };
        self.samples.push(TrajectorySample {
            t_ns: w.time_ns(),
            q_rad: q,
            world_from_tcp: to_pose3(&palm),
            world_from_target: to_pose3(&target_pose),
            finger_contacts: w.hand_links_on_target(&contacts, min_force),
            digest: Digest(w.digest()),
            geograsp,
            obstacle_contacts,
            obstacle_poses,
        });
    }

    fn tcp(&self) -> Mat4 {
        self.world
            .robot()
            .map(|r| r.tcp())
            .unwrap_or(kinematics::IDENTITY)
    }

    /// Moves the TCP along a straight line (position and orientation
    /// interpolated) at `speed`; `stop` is checked every tick and may end the
    /// motion early with an error.
    fn move_line(
        &mut self,
        goal: &Mat4,
        speed: f64,
        stop: &mut dyn FnMut(&SimWorld) -> Option<(ErrorCode, String)>,
    ) -> Step<()> {
        let start = self.tcp();
        let err = kinematics::pose_error(&start, goal);
        let dist = libm::sqrt(err[0] * err[0] + err[1] * err[1] + err[2] * err[2]);
        let angle = libm::sqrt(err[3] * err[3] + err[4] * err[4] + err[5] * err[5]);
        let dt = 1.0 / self.world.params().control_rate_hz();
        let ticks = ((dist / (speed * dt)).max(angle / (1.5 * dt)))
            .ceil()
            .max(1.0) as u32;
        let (p0, p1) = (kinematics::position(&start), kinematics::position(goal));
        let q0 = kinematics::quaternion(&start);
        let q1 = kinematics::quaternion(goal);
        for i in 1..=ticks {
            let s = f64::from(i) / f64::from(ticks);
            let p = [
                p0[0] + (p1[0] - p0[0]) * s,
                p0[1] + (p1[1] - p0[1]) * s,
                p0[2] + (p1[2] - p0[2]) * s,
            ];
            let target = pose_matrix(p, slerp(q0, q1, s));
            let robot = self
                .world
                .robot()
                .ok_or((ErrorCode::PreconditionFailed, "no robot".into()))?;
            let (q, pe, _) = robot.arm.ik(&target, &robot.arm_q(), 60);
            if pe > self.params.ik_tolerance_m {
                return Err((
                    ErrorCode::IkFailed,
                    format!(
                        "ik failed: no arm configuration reaches {:.3}, {:.3}, {:.3}",
                        p[0], p[1], p[2]
                    ),
                ));
            }
            let next = speed_limited(robot.arm_q(), q, dt);
            if let Some((r, _)) = self.world.robot_mut() {
                r.set_arm_target(next);
            }
            self.tick();
            if let Some(e) = stop(self.world) {
                return Err(e);
            }
        }
        Ok(())
    }

    fn set_hand(&mut self, targets: [f32; 12], ticks: u32) {
        let start = self
            .world
            .robot()
            .map(|r| r.hand_targets())
            .unwrap_or(HAND_OPEN);
        for i in 1..=ticks.max(1) {
            let s = i as f32 / ticks.max(1) as f32;
            let mut t = [0.0; 12];
            for k in 0..12 {
                t[k] = start[k] + (targets[k] - start[k]) * s;
            }
            if let Some((r, phys)) = self.world.robot_mut() {
                r.set_hand_targets(phys, t);
            }
            self.tick();
        }
    }

    /// Closes the hand like [`Run::set_hand`] to [`HAND_CLOSED`], but a
    /// finger that presses an obstacle (any object but the target) harder
    /// than [`SkillParams::finger_stop_force_n`] at a tick stops there: its
    /// joints keep the angles they had, while the other fingers close on.
    /// With `pinch`, the palm rises as the fingertips come down, keeping the
    /// lowest of them [`SkillParams::pinch_tip_clearance_m`] above the table
    /// (at most the contact speed, within the arm's joint speed limit).
    fn close_sparing_obstacles(&mut self, ticks: u32, pinch: bool) {
        let stop_n = self.params.finger_stop_force_n;
        const FINGERS: [(&str, &[usize]); 5] = [
            ("thumb", &[0, 1, 2]),
            ("index", &[3, 4, 5]),
            ("middle", &[6, 7]),
            ("ring", &[8, 9]),
            ("pinky", &[10, 11]),
        ];
        let start = self
            .world
            .robot()
            .map(|r| r.hand_targets())
            .unwrap_or(HAND_OPEN);
        let mut held: [Option<f32>; 12] = [None; 12];
        for i in 1..=ticks.max(1) {
            let s = i as f32 / ticks.max(1) as f32;
            let mut t = [0.0; 12];
            for k in 0..12 {
                t[k] = held[k].unwrap_or(start[k] + (HAND_CLOSED[k] - start[k]) * s);
            }
            if let Some((r, phys)) = self.world.robot_mut() {
                r.set_hand_targets(phys, t);
            }
            if pinch {
                let below = self.params.pinch_tip_clearance_m - self.lowest_fingertip_z();
                if below > 0.0 {
                    let dt = 1.0 / self.world.params().control_rate_hz();
                    self.raise_tcp(below.min(self.params.contact_speed_m_s * dt));
                }
            }
            self.tick();
            let w = &*self.world;
            let Some(robot) = w.robot() else { return };
            let q = robot.hand_q(w.physics());
            for c in w.tick_contacts() {
                if c.object == 0 || c.force_n <= stop_n || !w.is_hand_collider(c.robot_collider) {
                    continue;
                }
                let link = w.robot_link_name(c.robot_collider);
                for (finger, joints) in FINGERS {
                    if link.starts_with(finger) {
                        for &k in joints {
                            held[k].get_or_insert(q[k]);
                        }
                    }
                }
            }
        }
    }

    /// The height of the lowest fingertip's surface above the table (m).
    fn lowest_fingertip_z(&self) -> f64 {
        let w = &*self.world;
        let Some(robot) = w.robot() else {
            return f64::INFINITY;
        };
        let low = robot
            .fingers
            .iter()
            .filter_map(|f| w.physics().bodies.get(f.distal).map(|b| (f, b)))
            .map(|(f, b)| {
                b.position()
                    .transform_point(f.dir * crate::robot::PHALANX_M[1])
                    .z
                    - crate::robot::PHALANX_RADIUS_M
            })
            .fold(f32::INFINITY, f32::min);
        f64::from(low)
    }

    /// Sets the arm's target for this tick to the TCP raised by `dz`, the
    /// joints moving no faster than their speed limit; an unreachable pose
    /// leaves the arm where it is.
    fn raise_tcp(&mut self, dz: f64) {
        let Some(robot) = self.world.robot() else {
            return;
        };
        let cur = robot.arm_q();
        let tcp = robot.arm.tcp(&cur);
        let p = kinematics::position(&tcp);
        let target = pose_matrix([p[0], p[1], p[2] + dz], kinematics::quaternion(&tcp));
        let (q, pe, _) = robot.arm.ik(&target, &cur, 60);
        if pe > self.params.ik_tolerance_m {
            return;
        }
        let next = speed_limited(cur, q, 1.0 / self.world.params().control_rate_hz());
        if let Some((r, _)) = self.world.robot_mut() {
            r.set_arm_target(next);
        }
    }

    fn wait(&mut self, ticks: u32) {
        for _ in 0..ticks {
            self.tick();
        }
    }

    fn target_lift(&self) -> f64 {
        f64::from(self.world.pose(self.world.target().body).translation.z) - self.target_z0
    }
}

/// The arm joints one control tick of `dt` takes from `cur` toward `q`:
/// all of the way, or scaled down so that no joint exceeds its speed limit.
fn speed_limited(cur: [f64; 7], q: [f64; 7], dt: f64) -> [f64; 7] {
    let max_step = kinematics::MAX_JOINT_SPEED_RAD_S * dt;
    let worst = (0..7).map(|k| (q[k] - cur[k]).abs()).fold(0.0, f64::max);
    let mut next = q;
    if worst > max_step {
        for k in 0..7 {
            next[k] = cur[k] + (q[k] - cur[k]) * max_step / worst;
        }
    }
    next
}

fn slerp(a: [f64; 4], b: [f64; 4], t: f64) -> [f64; 4] {
    let mut dot: f64 = (0..4).map(|i| a[i] * b[i]).sum();
    let b = if dot < 0.0 {
        dot = -dot;
        [-b[0], -b[1], -b[2], -b[3]]
    } else {
        b
    };
    let (wa, wb) = if dot > 0.9995 {
        (1.0 - t, t)
    } else {
        let th = libm::acos(dot.clamp(-1.0, 1.0));
        let s = libm::sin(th);
        (libm::sin((1.0 - t) * th) / s, libm::sin(t * th) / s)
    };
    let q = [
        wa * a[0] + wb * b[0],
        wa * a[1] + wb * b[1],
        wa * a[2] + wb * b[2],
        wa * a[3] + wb * b[3],
    ];
    let n = libm::sqrt(q.iter().map(|v| v * v).sum::<f64>());
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

fn pose_matrix(p: [f64; 3], q: [f64; 4]) -> Mat4 {
    let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
            p[0],
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
            p[1],
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
            p[2],
        ],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn yaw_of(r: Rotation) -> f64 {
    let (x, y, z, w) = (
        f64::from(r.x),
        f64::from(r.y),
        f64::from(r.z),
        f64::from(r.w),
    );
    libm::atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
}

impl SimWorld {
    /// Hand links (palm, knuckles, phalanges) touching the target with more
    /// than `min_force_n` at any physics step of the last control tick.
    pub fn finger_contacts(&self, min_force_n: f32) -> u32 {
        self.hand_links_on_target(&self.tick_contacts(), min_force_n)
    }

    /// [`SimWorld::finger_contacts`] of a tick's contacts already read.
    fn hand_links_on_target(
        &self,
        contacts: &[crate::world::TickContact],
        min_force_n: f32,
    ) -> u32 {
        contacts
            .iter()
            .filter(|c| c.object == 0 && c.force_n > min_force_n)
            .filter(|c| self.is_hand_collider(c.robot_collider))
            .count() as u32
    }

    /// The largest contact force between any robot collider and object
    /// `index` at any physics step of the last control tick (N).
    pub fn robot_contact_force(&self, index: usize) -> f32 {
        self.tick_contacts()
            .iter()
            .filter(|c| c.object == index)
            .map(|c| c.force_n)
            .fold(0.0, f32::max)
    }

    /// Object `index`'s footprint for the finger stroke's checks (round
    /// when the catalog gives it rolling damping).
    pub fn footprint(&self, index: usize) -> Footprint {
        let o = &self.objects()[index];
        let [hx, hy, _] = o.spec.half_extents;
        Footprint {
            xy: self.xy(index),
            yaw: yaw_of(self.pose(o.body).rotation),
            half: [f64::from(hx), f64::from(hy)],
            round: o.spec.rolling_damping > 0.0,
            top_z: self.top_z(index),
        }
    }

    fn xy(&self, index: usize) -> [f64; 2] {
        let t = self.pose(self.objects()[index].body).translation;
        [f64::from(t.x), f64::from(t.y)]
    }

    /// Height of an object's top above the table (its bounding sphere, conservatively).
    fn top_z(&self, index: usize) -> f64 {
        let o = &self.objects()[index];
        let c = self
            .physics()
            .colliders
            .get(o.collider)
            .map(|c| c.compute_aabb());
        c.map(|a| f64::from(a.maxs.z)).unwrap_or(0.1)
    }

    fn highest_top(&self) -> f64 {
        (0..self.objects().len())
            .map(|i| self.top_z(i))
            .fold(0.0, f64::max)
    }

    /// The obstacle whose centre is nearest the target's.
    pub fn nearest_obstacle(&self) -> Option<usize> {
        let t = self.xy(0);
        (1..self.objects().len()).min_by(|&a, &b| {
            let (pa, pb) = (self.xy(a), self.xy(b));
            let da = (pa[0] - t[0]).powi(2) + (pa[1] - t[1]).powi(2);
            let db = (pb[0] - t[0]).powi(2) + (pb[1] - t[1]).powi(2);
            da.total_cmp(&db)
        })
    }

    /// Runs one action. Invalid arguments and unknown objects are rejected
    /// before the world is stepped.
    pub fn execute(
        &mut self,
        action: &Action,
        params: &SkillParams,
        target_z0: f64,
    ) -> SkillOutcome {
        let name = action.kind().as_str();
        if let Err(e) = action.check_bounds() {
            return SkillOutcome::rejected(
                name,
                ErrorCode::InvalidArgs,
                format!("invalid args: {e}"),
            );
        }
        if self.robot().is_none() {
            return SkillOutcome::rejected(
                name,
                ErrorCode::PreconditionFailed,
                "no robot in this world".into(),
            );
        }
        if let Action::MoveTo { name: obj } = action {
            if self.object(obj).is_none() {
                return SkillOutcome::rejected(
                    name,
                    ErrorCode::NoSuchObject,
                    format!("no such object: {obj}"),
                );
            }
        }
        let knocked_before = self.knocked_out();
        let mut run = Run {
            world: self,
            params,
            samples: Vec::new(),
            log_geograsp: matches!(action, Action::Grasp {}),
            target_z0,
            max_lift: 0.0,
            knocked: Vec::new(),
            knocked_t_ns: Vec::new(),
        };
        let mut success_hold = 0.0;
        let result = match action {
            Action::MoveTo { name: obj } => run.move_to(obj),
            Action::Lift { height_m } => run.vertical(*height_m),
            Action::Lower { height_m } => run.vertical(-*height_m),
            Action::InitArm {} => run.init_arm(),
            Action::InitHand {} => {
                run.set_hand(HAND_OPEN, 20);
                Ok("hand opened".into())
            }
            Action::Push { side, dist_m } => run.push_pull(*side, *dist_m, false),
            Action::Pull { side, dist_m } => run.push_pull(*side, *dist_m, true),
            Action::Grasp {} => run.grasp(&mut success_hold),
        };
        let hold_time_s = longest_hold_s(
            &run.samples,
            target_z0,
            params.success_lift_m,
            run.world.params().control_rate_hz(),
        );
        let (samples, max_lift) = (run.samples, run.max_lift);
        let (knocked, knocked_t_ns): (Vec<String>, Vec<u64>) = run
            .knocked
            .into_iter()
            .zip(run.knocked_t_ns)
            .filter(|(n, _)| !knocked_before.contains(n))
            .unzip();
        let result = match result {
            Ok(_) if !knocked.is_empty() => Err((
                ErrorCode::KnockedOut,
                format!("knocked out of the workspace: {}", knocked.join(", ")),
            )),
            r => r,
        };
        let episode_success = result.is_ok() && success_hold >= params.success_hold_s;
        SkillOutcome {
            feedback: feedback(name, result),
            samples,
            episode_success,
            hold_time_s,
            max_target_lift_m: max_lift,
            knocked_out: knocked.into_iter().zip(knocked_t_ns).collect(),
        }
    }
}

impl SkillOutcome {
    fn rejected(action: &str, code: ErrorCode, message: String) -> SkillOutcome {
        SkillOutcome {
            feedback: Feedback {
                action: action.into(),
                success: false,
                error: Some(code),
                message,
                code: None,
            },
            samples: Vec::new(),
            episode_success: false,
            hold_time_s: 0.0,
            max_target_lift_m: 0.0,
            knocked_out: Vec::new(),
        }
    }
}

impl Run<'_> {
    /// A collision is contact above the threshold with any object but `allowed`.
    fn collision_check(
        params: &SkillParams,
        allowed: Option<usize>,
    ) -> impl FnMut(&SimWorld) -> Option<(ErrorCode, String)> + '_ {
        move |w: &SimWorld| {
            for i in 0..w.objects().len() {
                if Some(i) == allowed {
                    continue;
                }
                let f = w.robot_contact_force(i);
                if f > params.collision_force_n {
                    return Some((
                        ErrorCode::CollisionDetected,
                        format!("collision detected with {} ({f:.0} N)", w.objects()[i].name),
                    ));
                }
            }
            None
        }
    }

    fn move_to(&mut self, obj: &str) -> Step<String> {
        let index = self
            .world
            .objects()
            .iter()
            .position(|o| o.name == obj)
            .ok_or((ErrorCode::NoSuchObject, format!("no such object: {obj}")))?;
        let [x, y] = self.world.xy(index);
        let z = self.world.top_z(index) + self.params.pregrasp_height_m;
        let yaw = self.grasp_yaw(index);
        self.transit([x, y, z], yaw)?;
        Ok(format!("hovering above {obj}"))
    }

    /// Up to the safe height, across, down to `p`: the free-space motion every skill starts with.
    fn transit(&mut self, p: [f64; 3], yaw: f64) -> Step<()> {
        let params = self.params;
        let safe = (self.world.highest_top() + params.safe_height_m).max(p[2]);
        let cur = kinematics::position(&self.tcp());
        let mut free = |_: &SimWorld| None;
        if cur[2] < safe - 1e-3 {
            let up = kinematics::top_down([cur[0], cur[1], safe], yaw_of_mat(&self.tcp()));
            self.move_line(&up, params.move_speed_m_s, &mut free)?;
        }
        let over = kinematics::top_down([p[0], p[1], safe], yaw);
        self.move_line(&over, params.move_speed_m_s, &mut free)?;
        let goal = kinematics::top_down(p, yaw);
        self.move_line(
            &goal,
            params.move_speed_m_s,
            &mut Run::collision_check(params, None),
        )?;
        self.check_reached(&goal)
    }

    fn check_reached(&self, goal: &Mat4) -> Step<()> {
        let palm = self
            .world
            .robot()
            .and_then(|r| self.world.physics().bodies.get(r.palm))
            .map(|b| b.translation())
            .unwrap_or(Vector::ZERO);
        let g = kinematics::position(goal);
        let d = libm::sqrt(
            (f64::from(palm.x) - g[0]).powi(2)
                + (f64::from(palm.y) - g[1]).powi(2)
                + (f64::from(palm.z) - g[2]).powi(2),
        );
        if d > self.params.reach_tolerance_m {
            return Err((
                ErrorCode::TargetNotReached,
                format!("target not reached ({:.0} mm away)", d * 1e3),
            ));
        }
        Ok(())
    }

    fn vertical(&mut self, dz: f64) -> Step<String> {
        let tcp = self.tcp();
        let p = kinematics::position(&tcp);
        let goal = kinematics::top_down([p[0], p[1], (p[2] + dz).max(0.01)], yaw_of_mat(&tcp));
        let params = self.params;
        self.move_line(
            &goal,
            params.contact_speed_m_s,
            &mut Run::collision_check(params, None),
        )?;
        self.check_reached(&goal)?;
        Ok(format!("tcp at {:.3} m", p[2] + dz))
    }

    fn init_arm(&mut self) -> Step<String> {
        let tcp = self.tcp();
        let p = kinematics::position(&tcp);
        let safe = self.world.highest_top() + self.params.safe_height_m;
        let mut free = |_: &SimWorld| None;
        if p[2] < safe {
            let up = kinematics::top_down([p[0], p[1], safe], yaw_of_mat(&tcp));
            self.move_line(&up, self.params.move_speed_m_s, &mut free)?;
        }
        let robot = self
            .world
            .robot()
            .ok_or((ErrorCode::PreconditionFailed, "no robot".into()))?;
        let home = robot.config.home_q;
        let start = robot.arm_q();
        let dt = 1.0 / self.world.params().control_rate_hz();
        let worst = (0..7)
            .map(|k| (home[k] - start[k]).abs())
            .fold(0.0, f64::max);
        let ticks = (worst / (kinematics::MAX_JOINT_SPEED_RAD_S * 0.5 * dt))
            .ceil()
            .max(1.0) as u32;
        for i in 1..=ticks {
            let s = f64::from(i) / f64::from(ticks);
            let mut q = start;
            for k in 0..7 {
                q[k] = start[k] + (home[k] - start[k]) * s;
            }
            if let Some((r, _)) = self.world.robot_mut() {
                r.set_arm_target(q);
            }
            self.tick();
        }
        Ok("arm at home".into())
    }

    /// Yaw of the hand's closing axis for grasping object `index`: across the
    /// object's narrow side, turned to the candidate with the most room
    /// between the fingers' sweep and the other objects.
    fn grasp_yaw(&self, index: usize) -> f64 {
        let w = &*self.world;
        let o = &w.objects()[index];
        let pose = w.pose(o.body);
        let base = yaw_of(pose.rotation);
        let [hx, hy, _] = o.spec.half_extents;
        // Close along the object's narrower horizontal axis.
        let narrow = if hx <= hy {
            base
        } else {
            base + core::f64::consts::FRAC_PI_2
        };
        let c = w.xy(index);
        let candidates: Vec<f64> = (0..6)
            .map(|k| narrow + f64::from(k) * core::f64::consts::PI / 6.0)
            .collect();
        let reach = 0.13; // fingers and thumb extend this far along the closing axis
        let clearance = |yaw: f64| -> f64 {
            let (s, cy) = (libm::sin(yaw), libm::cos(yaw));
            (0..w.objects().len())
                .filter(|&j| j != index)
                .map(|j| {
                    let p = w.xy(j);
                    let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
                    let along = (dx * cy + dy * s).abs().min(reach);
                    let across = (-dx * s + dy * cy).abs();
                    let r = f64::from(w.objects()[j].spec.footprint_radius_m());
                    // Distance from the obstacle to the fingers' sweep segment.
                    let dist = libm::hypot((dx * cy + dy * s).abs() - along, across);
                    dist - r
                })
                .fold(f64::INFINITY, f64::min)
        };
        let mut best = narrow;
        let mut best_c = clearance(narrow) + 0.02; // prefer the narrow axis unless another is clearly better
        for y in candidates {
            let cl = clearance(y);
            if cl > best_c {
                best = y;
                best_c = cl;
            }
        }
        wrap(best)
    }

    fn push_pull(&mut self, side: Side, dist: f64, pull: bool) -> Step<String> {
        let action = if pull { "pull" } else { "push" };
        let obs = self.world.nearest_obstacle().ok_or((
            ErrorCode::PreconditionFailed,
            format!("nothing to {action}: the scene has no obstacle"),
        ))?;
        let name = self.world.objects()[obs].name.clone();
        let t = self.world.xy(0);
        let o = self.world.xy(obs);
        let r = f64::from(self.world.objects()[obs].spec.footprint_radius_m());
        let b = self
            .world
            .robot()
            .map(|rb| rb.config.base_m)
            .unwrap_or([-0.45, 0.0, 0.0]);
        let path = clearing_path(pull, side, dist, t, o, r, [b[0], b[1]], self.params);
        let (dir, start, yaw) = (path.dir, path.start, path.yaw);
        // The hand needs room to come down beside the obstacle; lowering it
        // onto the target would shove the target instead.
        let rt = f64::from(self.world.objects()[0].spec.footprint_radius_m());
        let room = libm::hypot(start[0] - t[0], start[1] - t[1]) - rt - HAND_RADIUS_M;
        if room < 0.0 {
            // No room for the closed hand: the one-finger stroke, if the
            // finger has room.
            let footprints: Vec<Footprint> = (0..self.world.objects().len())
                .map(|i| self.world.footprint(i))
                .collect();
            return match plan_finger_stroke(&path, dist, &footprints, obs) {
                Ok(stroke) => self.finger_stroke(&stroke, obs, dir, dist, action),
                Err((k, block)) => {
                    let other = &self.world.objects()[k].name;
                    let target = &self.world.objects()[0].name;
                    let why = match block {
                        StrokeBlock::FingerLanding => {
                            format!("the {other} stands where it would come down")
                        }
                        StrokeBlock::UnderHand => format!(
                            "the {other} stands taller than the hand's underside on the stroke"
                        ),
                    };
                    Err((
                        ErrorCode::PreconditionFailed,
                        format!("no room to lower the hand beside {name}: the {target} is in the way ({:.0} mm short), and none for one finger ({why}); try another side or skill", -room * 1e3),
                    ))
                }
            };
        }
        let height = (self.world.top_z(obs) * 0.5).max(0.02) + 0.075;
        let end = [
            start[0] + dir[0] * (dist + 0.05),
            start[1] + dir[1] * (dist + 0.05),
        ];
        let stroke = Stroke {
            hand: HAND_FIST,
            shape_above: false,
            start: [start[0], start[1], height],
            end,
            yaw,
            dir,
            how: "",
        };
        self.stroke(&stroke, obs, dist, action)
    }

    /// The one-finger stroke of `push` or `pull` on object `obs`.
    fn finger_stroke(
        &mut self,
        stroke: &FingerStroke,
        obs: usize,
        dir: [f64; 2],
        dist: f64,
        action: &str,
    ) -> Step<String> {
        let stroke = Stroke {
            hand: HAND_POKE,
            shape_above: true,
            start: [stroke.tcp_start[0], stroke.tcp_start[1], stroke.tcp_z],
            end: stroke.tcp_end,
            yaw: stroke.yaw,
            dir,
            how: " with one finger",
        };
        self.stroke(&stroke, obs, dist, action)
    }

    /// A clearing stroke on object `obs`: the hand shaped (above the
    /// clutter first, for the finger), down at the start, along to the end
    /// at the same height, straight up again, opened; stuck when the object
    /// moved less than the stuck fraction of `dist` along the stroke.
    fn stroke(&mut self, s: &Stroke, obs: usize, dist: f64, action: &str) -> Step<String> {
        let params = self.params;
        let name = self.world.objects()[obs].name.clone();
        let mut free = |_: &SimWorld| None;
        if s.shape_above {
            let safe = self.world.highest_top() + params.safe_height_m;
            let cur = kinematics::position(&self.tcp());
            if cur[2] < safe - 1e-3 {
                let up = kinematics::top_down([cur[0], cur[1], safe], yaw_of_mat(&self.tcp()));
                self.move_line(&up, params.move_speed_m_s, &mut free)?;
            }
        }
        self.set_hand(s.hand, 20);
        self.transit(s.start, s.yaw)?;
        let before = self.world.xy(obs);
        let goal = kinematics::top_down([s.end[0], s.end[1], s.start[2]], s.yaw);
        let moved_line = self.move_line(
            &goal,
            params.contact_speed_m_s,
            &mut Run::collision_check(params, Some(obs)),
        );
        let after = self.world.xy(obs);
        let dir = s.dir;
        let moved = ((after[0] - before[0]) * dir[0] + (after[1] - before[1]) * dir[1]).max(0.0);
        // Back up and out of the clutter, hand open again.
        let p = kinematics::position(&self.tcp());
        let up = kinematics::top_down(
            [p[0], p[1], self.world.highest_top() + params.safe_height_m],
            s.yaw,
        );
        let _ = self.move_line(&up, params.move_speed_m_s, &mut free);
        self.set_hand(HAND_OPEN, 15);
        moved_line?;
        if moved < params.stuck_fraction * dist {
            return Err((
                ErrorCode::StuckDetected,
                format!(
                    "stuck detected: {name} moved {:.0} mm of {:.0} mm",
                    moved * 1e3,
                    dist * 1e3
                ),
            ));
        }
        Ok(format!("{action}ed {name} {:.0} mm{}", moved * 1e3, s.how))
    }

    /// The scripted GeoGrasp controller: hover, descend guided by the
    /// observation's keypoint distances, close with force-limited fingers
    /// (each stopping on an obstacle it presses), lift, hold.
    fn grasp(&mut self, success_hold: &mut f64) -> Step<String> {
        let params = self.params;
        let [x, y] = self.world.xy(0);
        let top = self.world.top_z(0);
        let yaw = self.grasp_yaw(0);
        self.set_hand(HAND_OPEN, 10);
        self.transit([x, y, top + params.pregrasp_height_m], yaw)?;
        if let Some(policy) = params.policy.clone() {
            self.run_policy(&policy);
            return self.lift_and_hold(yaw, None, success_hold);
        }
        // Descend until the palm keypoints are within 8 mm of the surface.
        let dt = 1.0 / self.world.params().control_rate_hz();
        let step = params.contact_speed_m_s * dt;
        let mut touched_obstacle = None;
        for _ in 0..200 {
            let obs = self
                .world
                .geograsp_observation()
                .ok_or((ErrorCode::PreconditionFailed, "no robot".into()))?;
            let palm_min = obs.distances_m[..6]
                .iter()
                .copied()
                .fold(f32::INFINITY, f32::min);
            let p = kinematics::position(&self.tcp());
            if palm_min < 0.008 || p[2] < 0.015 {
                break;
            }
            let goal = kinematics::top_down([x, y, p[2] - step], yaw);
            let mut none = |_: &SimWorld| None;
            self.move_line(&goal, params.contact_speed_m_s, &mut none)?;
            for i in 1..self.world.objects().len() {
                if self.world.robot_contact_force(i) > params.collision_force_n {
                    touched_obstacle = Some(self.world.objects()[i].name.clone());
                }
            }
            if touched_obstacle.is_some() {
                break;
            }
        }
        self.close_sparing_obstacles(params.close_ticks, top < params.pinch_below_m);
        self.wait(10);
        self.lift_and_hold(yaw, touched_obstacle, success_hold)
    }

    /// Runs the MLP: relative joint targets from the GeoGrasp observation,
    /// every tick (the arm within its speed limit, the hand through its motors).
    fn run_policy(&mut self, policy: &crate::geograsp::Policy) {
        for _ in 0..self.params.policy_ticks {
            let Some(obs) = self.world.geograsp_observation() else {
                return;
            };
            let Some(robot) = self.world.robot() else {
                return;
            };
            let arm = robot.arm_q();
            let hand = robot.hand_q(self.world.physics());
            let mut q = [0.0f32; 19];
            for k in 0..7 {
                q[k] = arm[k] as f32;
            }
            q[7..].copy_from_slice(&hand);
            let t = policy.joint_targets(&obs.values, &q);
            let mut arm_next = arm;
            for k in 0..7 {
                let [lo, hi] = crate::kinematics::JOINTS[k].2;
                arm_next[k] = f64::from(t[k]).clamp(lo, hi);
            }
            let mut hand_next = [0.0f32; 12];
            hand_next.copy_from_slice(&t[7..]);
            if let Some((r, phys)) = self.world.robot_mut() {
                r.set_arm_target(arm_next);
                r.set_hand_targets(phys, hand_next);
            }
            self.tick();
        }
    }

    fn lift_and_hold(
        &mut self,
        yaw: f64,
        touched_obstacle: Option<String>,
        success_hold: &mut f64,
    ) -> Step<String> {
        let params = self.params;
        let dt = 1.0 / self.world.params().control_rate_hz();
        // Lift.
        let lift_start = self.samples.len();
        let p = kinematics::position(&self.tcp());
        let goal = kinematics::top_down([p[0], p[1], p[2] + params.grasp_lift_m], yaw);
        let mut none = |_: &SimWorld| None;
        self.move_line(&goal, params.contact_speed_m_s, &mut none)?;
        let lifted = self.target_lift();
        if lifted < 0.5 * params.success_lift_m {
            // What the samples say: the hand links on the target at any
            // tick of the grasp, and how high the target rose in the lift.
            let contacts = self
                .samples
                .iter()
                .map(|s| s.finger_contacts)
                .max()
                .unwrap_or(0);
            let peak = self.samples[lift_start..]
                .iter()
                .map(|s| s.world_from_target.translation_m[2] - self.target_z0)
                .fold(lifted, f64::max);
            self.set_hand(HAND_OPEN, 15);
            if peak >= 0.5 * params.success_lift_m {
                return Err((
                    ErrorCode::GripperSlip,
                    format!(
                        "gripper slip during the lift: the target rose {:.0} mm, then dropped to {:.0} mm",
                        peak * 1e3,
                        lifted * 1e3
                    ),
                ));
            }
            let why = match (&touched_obstacle, contacts) {
                (Some(o), _) => format!(
                    "grasp failed: the hand hit {o} and the target was not lifted ({:.0} mm)",
                    lifted * 1e3
                ),
                (None, 0) => format!(
                    "grasp failed: the hand never touched the target, which was not lifted ({:.0} mm)",
                    lifted * 1e3
                ),
                (None, n) => format!(
                    "grasp failed: {n} hand links touched the target but it was not lifted ({:.0} mm)",
                    lifted * 1e3
                ),
            };
            return Err((ErrorCode::GraspFailed, why));
        }
        // Hold and watch, until the target has been at the success height
        // for the hold time (counted from its first sample there, the lift
        // included: the paper's rule is met at that moment).
        let hold_ticks = (params.success_hold_s / dt).ceil() as u32;
        let held = |run: &Run| {
            longest_hold_s(&run.samples, run.target_z0, params.success_lift_m, 1.0 / dt)
        };
        for _ in 0..hold_ticks + 5 {
            if held(self) >= params.success_hold_s {
                break;
            }
            self.tick();
        }
        *success_hold = held(self);
        let lift = self.target_lift();
        if *success_hold < params.success_hold_s && lift < 0.5 * params.success_lift_m {
            return Err((
                ErrorCode::GripperSlip,
                format!("gripper slip: the target dropped to {:.0} mm", lift * 1e3),
            ));
        }
        if *success_hold < params.success_hold_s {
            return Err((
                ErrorCode::HoldFailed,
                format!(
                    "hold failed: {:.0} mm lifted, held {:.1} s",
                    lift * 1e3,
                    *success_hold
                ),
            ));
        }
        Ok(format!(
            "grasped and lifted the target {:.0} mm, held {:.1} s",
            lift * 1e3,
            *success_hold
        ))
    }
}

/// A clearing stroke's motion: the hand's shape, where the TCP comes down
/// and where it goes, its yaw, the stroke's direction in the table plane,
/// and how the feedback says it was made.
struct Stroke {
    hand: [f32; 12],
    /// Shape the hand above the clutter (the finger hangs below the palm).
    shape_above: bool,
    start: [f64; 3],
    end: [f64; 2],
    yaw: f64,
    dir: [f64; 2],
    how: &'static str,
}

/// Radius of the closed hand's footprint around the TCP, for placing it.
pub const HAND_RADIUS_M: f64 = 0.05;

/// Where a push or pull puts the hand and which way it moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClearingPath {
    /// Unit direction of the stroke in the table plane.
    pub dir: [f64; 2],
    /// Where the hand comes down, beside the obstacle.
    pub start: [f64; 2],
    /// Where the obstacle should end up.
    pub obstacle_end: [f64; 2],
    /// End-effector yaw during the stroke.
    pub yaw: f64,
}

/// The geometry of `push` (`pull = false`) or `pull` of the obstacle at
/// `obstacle` (footprint radius `radius`) next to the target at `target`.
///
/// A push moves the obstacle away from the target: `center` straight out
/// (the hand comes down between the two), `left` and `right` turned 60
/// degrees so that the hand comes down beside the obstacle instead. A pull
/// drags it toward the robot base, turned likewise. The end-effector yaw is
/// the stroke direction plus the paper's pi/6 offset for `left` (minus for
/// `right`).
#[allow(clippy::too_many_arguments)]
pub fn clearing_path(
    pull: bool,
    side: Side,
    dist: f64,
    target: [f64; 2],
    obstacle: [f64; 2],
    radius: f64,
    base: [f64; 2],
    params: &SkillParams,
) -> ClearingPath {
    let base_dir = if pull {
        unit([base[0] - obstacle[0], base[1] - obstacle[1]])
    } else {
        unit([obstacle[0] - target[0], obstacle[1] - target[1]])
    };
    let turn = match side {
        Side::Left => -core::f64::consts::FRAC_PI_3,
        Side::Center => 0.0,
        Side::Right => core::f64::consts::FRAC_PI_3,
    };
    let (s, c) = (libm::sin(turn), libm::cos(turn));
    let dir = [
        base_dir[0] * c - base_dir[1] * s,
        base_dir[0] * s + base_dir[1] * c,
    ];
    let yaw_offset = match side {
        Side::Left => params.side_yaw_rad,
        Side::Center => 0.0,
        Side::Right => -params.side_yaw_rad,
    };
    let gap = radius + 0.05;
    ClearingPath {
        dir,
        start: [obstacle[0] - dir[0] * gap, obstacle[1] - dir[1] * gap],
        obstacle_end: [obstacle[0] + dir[0] * dist, obstacle[1] + dir[1] * dist],
        yaw: wrap(libm::atan2(dir[1], dir[0]) + yaw_offset),
    }
}

fn yaw_of_mat(m: &Mat4) -> f64 {
    // top_down: x axis = (cos, sin, 0).
    libm::atan2(m[1][0], m[0][0])
}

fn unit(v: [f64; 2]) -> [f64; 2] {
    let n = libm::hypot(v[0], v[1]);
    if n < 1e-9 {
        [1.0, 0.0]
    } else {
        [v[0] / n, v[1] / n]
    }
}

fn wrap(a: f64) -> f64 {
    let pi = core::f64::consts::PI;
    let mut a = a % (2.0 * pi);
    if a > pi {
        a -= 2.0 * pi;
    }
    if a < -pi {
        a += 2.0 * pi;
    }
    a
}
