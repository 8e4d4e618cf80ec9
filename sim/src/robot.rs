//! The robot in the physics world: an xArm7 whose links are kinematic
//! capsules following the joint trajectory, and a 12-DoF XHand-like hand
//! whose palm is kinematic and whose finger links are dynamic bodies on
//! revolute joints driven by force-limited position motors. Objects are held
//! by contact and friction only; nothing is ever attached.
//!
//! Hand frame (the TCP): origin at the centre of the palm's front face, +z
//! the approach direction (out of the palm), +x from the thumb toward the
//! four fingers. The fingers sit on the +x edge of the palm and extend along
//! +x; the thumb sits on the -x edge and extends along -x; flexing curls
//! both toward +z, closing on whatever is in front of the palm.

use rapier3d::prelude::*;

use crate::kinematics::{self, Arm, Mat4};

/// Collision group of every robot collider; robot colliders ignore each other.
pub const ROBOT_GROUP: Group = Group::GROUP_1;

fn robot_groups() -> InteractionGroups {
    InteractionGroups::new(
        ROBOT_GROUP,
        Group::ALL.difference(ROBOT_GROUP),
        InteractionTestMode::And,
    )
}

/// Tunable robot parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotConfig {
    /// Robot base position in the world (on the table, behind the workspace).
    pub base_m: [f64; 3],
    /// TCP distance from the flange along the flange's z axis.
    pub flange_to_tcp_m: f64,
    /// Arm home configuration (`initarm`).
    pub home_q: [f64; 7],
    /// Finger joint motor stiffness (N m / rad) and damping (N m s / rad), force based.
    pub finger_stiffness: f32,
    pub finger_damping: f32,
    /// Torque limit of every finger joint motor (N m): the squeeze is bounded.
    pub finger_max_torque: f32,
    pub finger_friction: f32,
    pub palm_friction: f32,
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            base_m: [-0.45, 0.0, 0.0],
            flange_to_tcp_m: 0.03,
            home_q: [0.0, -0.35, 0.0, 0.75, 0.0, 1.1, 0.0],
            finger_stiffness: 2.0,
            finger_damping: 0.05,
            finger_max_torque: 0.6,
            finger_friction: 1.0,
            palm_friction: 0.8,
        }
    }
}

/// Palm box half extents (x along the closing direction, y across, z thickness).
pub const PALM_HALF_M: [f32; 3] = [0.04, 0.045, 0.012];
/// Proximal and distal phalanx lengths (REFERENCE.md: about 0.056 and 0.042).
pub const PHALANX_M: [f32; 2] = [0.056, 0.042];
pub const PHALANX_RADIUS_M: f32 = 0.009;
const PHALANX_MASS_KG: f32 = 0.025;
const KNUCKLE_MASS_KG: f32 = 0.04;

/// The 12 hand joints in the order of `schemas::HAND_JOINTS`, with limits.
pub const HAND_LIMITS: [[f32; 2]; 12] = [
    [0.0, 1.832],    // thumb_bend
    [-0.698, 1.745], // thumb_rota1
    [0.0, 1.745],    // thumb_rota2
    [-0.174, 0.174], // index_abduction
    [0.0, 1.919],    // index_joint1
    [0.0, 1.919],    // index_joint2
    [0.0, 1.919],    // middle_joint1
    [0.0, 1.919],    // middle_joint2
    [0.0, 1.919],    // ring_joint1
    [0.0, 1.919],    // ring_joint2
    [0.0, 1.919],    // pinky_joint1
    [0.0, 1.919],    // pinky_joint2
];

/// `inithand`: fingers slightly curled, thumb across from them.
pub const HAND_OPEN: [f32; 12] = [
    0.15, 0.0, 0.25, 0.0, 0.25, 0.15, 0.25, 0.15, 0.25, 0.15, 0.25, 0.15,
];
/// Push and pull: fingers curled into a paddle, thumb rolled under the palm
/// so that nothing trails behind the hand.
pub const HAND_FIST: [f32; 12] = [1.5, 1.6, 1.6, 0.0, 1.7, 1.6, 1.7, 1.6, 1.7, 1.6, 1.7, 1.6];
/// The one-finger stroke (`sim::stroke`): the index finger straight down
/// from the palm's edge, the other fingers and the thumb straight out at the
/// palm's height, so that only the index enters the clutter.
pub const HAND_POKE: [f32; 12] = [0.0, 0.0, 0.0, 0.0, 1.571, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
/// The index finger's root on the palm (palm frame: x toward the fingers, y across).
pub const INDEX_ROOT_M: [f32; 2] = [PALM_HALF_M[0], 0.03];
/// Grasp: every flexion joint toward its limit; the torque limit decides the squeeze.
pub const HAND_CLOSED: [f32; 12] = [1.5, 0.0, 1.6, 0.0, 1.7, 1.6, 1.7, 1.6, 1.7, 1.6, 1.7, 1.6];

#[derive(Debug, Clone)]
struct HandJoint {
    joint: ImpulseJointHandle,
    parent: RigidBodyHandle,
    child: RigidBodyHandle,
    axis: Vector,
}

/// A finger's links, for contacts and keypoints.
#[derive(Debug, Clone)]
pub struct FingerLinks {
    pub name: &'static str,
    pub proximal: RigidBodyHandle,
    pub distal: RigidBodyHandle,
    /// Unit vector along the finger in the link frames.
    pub dir: Vector,
}

/// The robot's state in the world.
#[derive(Debug, Clone)]
pub struct Robot {
    pub config: RobotConfig,
    pub arm: Arm,
    /// Arm joints at the end of the last control tick.
    q: [f64; 7],
    /// Arm joints to reach at the end of the current tick.
    q_next: [f64; 7],
    links: Vec<RigidBodyHandle>,
    pub(crate) palm: RigidBodyHandle,
    joints: Vec<HandJoint>,
    hand_targets: [f32; 12],
    pub fingers: Vec<FingerLinks>,
    pub(crate) colliders: Vec<ColliderHandle>,
    /// The link name of each of `colliders`: `base`, `link1`..`link7`,
    /// `palm`, `index_proximal`, `thumb_distal`, ...
    pub(crate) collider_links: Vec<String>,
    /// Index in `colliders` of the palm: it and every collider after it are the hand's.
    pub(crate) hand_first: usize,
}

pub(crate) fn mat_to_pose(m: &Mat4) -> Pose {
    let p = kinematics::position(m);
    let q = kinematics::quaternion(m);
    Pose::from_parts(
        Vector::new(p[0] as f32, p[1] as f32, p[2] as f32),
        Rotation::from_xyzw(q[0] as f32, q[1] as f32, q[2] as f32, q[3] as f32).normalize(),
    )
}

/// `q` and `-q` are the same rotation, but a kinematic body's velocity is
/// computed from the quaternion difference: keep the next pose in the
/// current pose's hemisphere, or the body spins a full turn in one step.
fn continuous(current: &Rotation, mut next: Pose) -> Pose {
    if current.dot(next.rotation) < 0.0 {
        next.rotation = -next.rotation;
    }
    next
}

/// Rotation of `angle` about `axis`, via libm.
fn axis_angle(axis: Vector, angle: f32) -> Rotation {
    let h = angle / 2.0;
    let s = libm::sinf(h);
    Rotation::from_xyzw(axis.x * s, axis.y * s, axis.z * s, libm::cosf(h)).normalize()
}

impl Robot {
    /// Adds the robot to `phys` at its home configuration with the hand open.
    pub(crate) fn build(phys: &mut PhysicsWorld, config: &RobotConfig) -> Robot {
        let [bx, by, bz] = config.base_m;
        let arm = Arm {
            world_from_base: kinematics::translation(bx, by, bz),
            flange_from_tcp: kinematics::translation(0.0, 0.0, config.flange_to_tcp_m),
        };
        let q = config.home_q;
        let mut colliders = Vec::new();
        let mut collider_links = vec!["base".to_string()];
        // The base column.
        let base =
            RigidBodyBuilder::fixed().translation(Vector::new(bx as f32, by as f32, bz as f32));
        let (_, c) = phys.insert(
            base,
            ColliderBuilder::capsule_from_endpoints(
                Vector::new(0.0, 0.0, 0.06),
                Vector::new(0.0, 0.0, 0.2),
                0.06,
            )
            .collision_groups(robot_groups()),
        );
        colliders.push(c);
        // Arm links: a capsule from each joint to the next, in the joint's frame.
        let frames = arm.link_frames(&q);
        let mut links = Vec::new();
        for i in 0..7 {
            let next = if i + 1 < 7 {
                kinematics::JOINTS[i + 1].0
            } else {
                [0.0, 0.0, config.flange_to_tcp_m * 0.5]
            };
            let b = Vector::new(next[0] as f32, next[1] as f32, next[2] as f32);
            let radius = [0.05, 0.05, 0.045, 0.045, 0.04, 0.04, 0.035][i];
            let body = RigidBodyBuilder::kinematic_position_based().pose(mat_to_pose(&frames[i]));
            let h = phys.insert_body(body);
            if b.length() > 1e-3 {
                let c = phys.insert_collider(
                    ColliderBuilder::capsule_from_endpoints(Vector::ZERO, b, radius)
                        .collision_groups(robot_groups())
                        .friction(0.5),
                    Some(h),
                );
                colliders.push(c);
                collider_links.push(format!("link{}", i + 1));
            }
            links.push(h);
        }
        let tcp = mat_to_pose(&arm.tcp(&q));
        let palm = phys.insert_body(RigidBodyBuilder::kinematic_position_based().pose(tcp));
        let palm_collider = ColliderBuilder::cuboid(PALM_HALF_M[0], PALM_HALF_M[1], PALM_HALF_M[2])
            .translation(Vector::new(0.0, 0.0, -PALM_HALF_M[2]))
            .collision_groups(robot_groups())
            .friction(config.palm_friction)
            .restitution(0.0);
        let hand_first = colliders.len();
        colliders.push(phys.insert_collider(palm_collider, Some(palm)));
        collider_links.push("palm".into());

        let mut robot = Robot {
            config: config.clone(),
            arm,
            q,
            q_next: q,
            links,
            palm,
            joints: Vec::new(),
            hand_targets: HAND_OPEN,
            fingers: Vec::new(),
            colliders,
            collider_links,
            hand_first,
        };
        robot.build_hand(phys, &tcp);
        robot
    }

    #[allow(clippy::too_many_arguments)]
    fn add_link(
        &mut self,
        phys: &mut PhysicsWorld,
        name: String,
        pose: Pose,
        dir: Vector,
        length: f32,
        mass: f32,
    ) -> RigidBodyHandle {
        let body = RigidBodyBuilder::dynamic()
            .pose(pose)
            .linear_damping(0.5)
            .angular_damping(0.5)
            .can_sleep(false);
        let h = phys.insert_body(body);
        let collider = if length > 0.0 {
            ColliderBuilder::capsule_from_endpoints(
                dir * PHALANX_RADIUS_M,
                dir * length,
                PHALANX_RADIUS_M,
            )
        } else {
            ColliderBuilder::ball(0.006)
        };
        let c = phys.insert_collider(
            collider
                .mass(mass)
                .friction(self.config.finger_friction)
                .restitution(0.0)
                .collision_groups(robot_groups()),
            Some(h),
        );
        self.colliders.push(c);
        self.collider_links.push(name);
        h
    }

    fn add_joint(
        &mut self,
        phys: &mut PhysicsWorld,
        parent: RigidBodyHandle,
        child: RigidBodyHandle,
        anchor1: Vector,
        axis: Vector,
        index: usize,
    ) -> (usize, HandJoint) {
        let cfg = &self.config;
        let joint = RevoluteJointBuilder::new(axis)
            .local_anchor1(anchor1)
            .local_anchor2(Vector::ZERO)
            .contacts_enabled(false)
            .motor_model(MotorModel::ForceBased)
            .limits(HAND_LIMITS[index])
            .motor_position(
                self.hand_targets[index],
                cfg.finger_stiffness,
                cfg.finger_damping,
            )
            .motor_max_force(cfg.finger_max_torque);
        let h = phys.impulse_joints.insert(parent, child, joint, true);
        (
            index,
            HandJoint {
                joint: h,
                parent,
                child,
                axis,
            },
        )
    }

    /// Builds the fingers at their open posture around the palm at `tcp`.
    fn build_hand(&mut self, phys: &mut PhysicsWorld, tcp: &Pose) {
        // Joint order must follow HAND_JOINTS; collect (index, joint) and sort at the end.
        let mut pending: Vec<(usize, HandJoint)> = Vec::new();
        let open = HAND_OPEN;
        // Four fingers on the +x edge, flexing about -y.
        let fingers: [(&'static str, f32, Option<usize>, usize, usize); 4] = [
            ("index", INDEX_ROOT_M[1], Some(3), 4, 5),
            ("middle", 0.01, None, 6, 7),
            ("ring", -0.01, None, 8, 9),
            ("pinky", -0.03, None, 10, 11),
        ];
        let thumb: (&'static str, f32, usize, usize, usize) = ("thumb", 0.0, 1, 2, 0);
        // (name, base on the palm, direction, flex sign, the optional
        // sideways joint and its axis, the two flexion joints)
        type FingerSpec = (
            &'static str,
            Vector,
            Vector,
            f32,
            Option<(usize, Vector)>,
            usize,
            usize,
        );
        let mut specs: Vec<FingerSpec> = Vec::new();
        for (name, y, abd, j1, j2) in fingers {
            specs.push((
                name,
                Vector::new(PALM_HALF_M[0], y, 0.0),
                Vector::X,
                -1.0,
                abd.map(|a| (a, Vector::Z)),
                j1,
                j2,
            ));
        }
        specs.push((
            thumb.0,
            Vector::new(-PALM_HALF_M[0], thumb.1, 0.0),
            -Vector::X,
            1.0,
            Some((thumb.2, Vector::X)),
            thumb.3,
            thumb.4,
        ));
        for (name, base, dir, flex_sign, pre, j1, j2) in specs {
            let flex_axis = Vector::Y * flex_sign;
            let mut parent = self.palm;
            let mut parent_pose = *tcp;
            let mut anchor = base;
            // An optional sideways joint (index abduction, thumb rotation) on a small knuckle.
            if let Some((ji, axis)) = pre {
                let rot = axis_angle(axis, open[ji]);
                let pose = Pose::from_parts(tcp.transform_point(base), tcp.rotation * rot);
                let knuckle = self.add_link(
                    phys,
                    format!("{name}_knuckle"),
                    pose,
                    dir,
                    0.0,
                    KNUCKLE_MASS_KG,
                );
                pending.push(self.add_joint(phys, parent, knuckle, anchor, axis, ji));
                parent = knuckle;
                parent_pose = pose;
                anchor = Vector::ZERO;
            }
            let rot1 = axis_angle(flex_axis, open[j1]);
            let prox_pose = Pose::from_parts(
                parent_pose.transform_point(anchor),
                parent_pose.rotation * rot1,
            );
            let proximal = self.add_link(
                phys,
                format!("{name}_proximal"),
                prox_pose,
                dir,
                PHALANX_M[0],
                PHALANX_MASS_KG,
            );
            pending.push(self.add_joint(phys, parent, proximal, anchor, flex_axis, j1));
            let rot2 = axis_angle(flex_axis, open[j2]);
            let dist_pose = Pose::from_parts(
                prox_pose.transform_point(dir * PHALANX_M[0]),
                prox_pose.rotation * rot2,
            );
            let distal = self.add_link(
                phys,
                format!("{name}_distal"),
                dist_pose,
                dir,
                PHALANX_M[1],
                PHALANX_MASS_KG * 0.8,
            );
            pending.push(self.add_joint(phys, proximal, distal, dir * PHALANX_M[0], flex_axis, j2));
            self.fingers.push(FingerLinks {
                name,
                proximal,
                distal,
                dir,
            });
        }
        pending.sort_by_key(|(i, _)| *i);
        self.joints = pending.into_iter().map(|(_, j)| j).collect();
    }

    /// Arm joints at the end of the last tick.
    pub fn arm_q(&self) -> [f64; 7] {
        self.q
    }

    /// Sets the arm joints to reach by the end of the next tick.
    pub fn set_arm_target(&mut self, q: [f64; 7]) {
        self.q_next = q;
    }

    pub fn hand_targets(&self) -> [f32; 12] {
        self.hand_targets
    }

    /// Sets the finger motor targets (clamped to the joint limits).
    pub fn set_hand_targets(&mut self, phys: &mut PhysicsWorld, targets: [f32; 12]) {
        for (i, t) in targets.iter().enumerate() {
            let t = t.clamp(HAND_LIMITS[i][0], HAND_LIMITS[i][1]);
            self.hand_targets[i] = t;
            let (h, child) = (self.joints[i].joint, self.joints[i].child);
            let (stiffness, damping) = (self.config.finger_stiffness, self.config.finger_damping);
            if let Some(j) = phys.impulse_joints.get_mut(h, true) {
                j.data
                    .set_motor_position(JointAxis::AngX, t, stiffness, damping);
            }
            if let Some(b) = phys.bodies.get_mut(child) {
                b.wake_up(true);
            }
        }
    }

    /// Measured hand joint angles, in `HAND_JOINTS` order.
    pub fn hand_q(&self, phys: &PhysicsWorld) -> [f32; 12] {
        let mut out = [0.0; 12];
        for (i, j) in self.joints.iter().enumerate() {
            let (Some(p), Some(c)) = (phys.bodies.get(j.parent), phys.bodies.get(j.child)) else {
                continue;
            };
            let rel = p.rotation().inverse() * *c.rotation();
            let s = rel.x * j.axis.x + rel.y * j.axis.y + rel.z * j.axis.z;
            out[i] = 2.0 * libm::atan2f(s, rel.w);
        }
        out
    }

    /// Moves the kinematic bodies to the arm configuration `alpha` of the way
    /// from this tick's start to its target (called before every physics step).
    pub(crate) fn drive(&mut self, phys: &mut PhysicsWorld, alpha: f64) {
        let mut q = [0.0; 7];
        for k in 0..7 {
            q[k] = self.q[k] + (self.q_next[k] - self.q[k]) * alpha;
        }
        let frames = self.arm.link_frames(&q);
        for (i, h) in self.links.iter().enumerate() {
            if let Some(b) = phys.bodies.get_mut(*h) {
                b.set_next_kinematic_position(continuous(b.rotation(), mat_to_pose(&frames[i])));
            }
        }
        let tcp = mat_to_pose(&kinematics::mul(&frames[6], &self.arm.flange_from_tcp));
        if let Some(b) = phys.bodies.get_mut(self.palm) {
            b.set_next_kinematic_position(continuous(b.rotation(), tcp));
        }
    }

    /// Called after the last physics step of a tick.
    pub(crate) fn end_tick(&mut self) {
        self.q = self.q_next;
    }

    /// The commanded TCP at the end of the last tick (forward kinematics).
    pub fn tcp(&self) -> Mat4 {
        self.arm.tcp(&self.q)
    }

    /// 18 GeoGrasp keypoints in the world: 6 on the palm face, then 3 on
    /// each of thumb, index, middle and ring (proximal centre, the middle
    /// joint, distal centre).
    pub fn keypoints(&self, phys: &PhysicsWorld) -> [Vector; 18] {
        let mut out = [Vector::ZERO; 18];
        let palm = phys
            .bodies
            .get(self.palm)
            .map(|b| *b.position())
            .unwrap_or(Pose::IDENTITY);
        let mut k = 0;
        for x in [-0.025f32, 0.0, 0.025] {
            for y in [-0.025f32, 0.025] {
                out[k] = palm.transform_point(Vector::new(x, y, 0.0));
                k += 1;
            }
        }
        for name in ["thumb", "index", "middle", "ring"] {
            let Some(f) = self.fingers.iter().find(|f| f.name == name) else {
                continue;
            };
            let pose = |h: RigidBodyHandle| {
                phys.bodies
                    .get(h)
                    .map(|b| *b.position())
                    .unwrap_or(Pose::IDENTITY)
            };
            let (p, d) = (pose(f.proximal), pose(f.distal));
            out[k] = p.transform_point(f.dir * (PHALANX_M[0] / 2.0));
            out[k + 1] = d.transform_point(Vector::ZERO);
            out[k + 2] = d.transform_point(f.dir * (PHALANX_M[1] / 2.0));
            k += 3;
        }
        out
    }
}

impl Robot {
    /// Joint angles as rapier measures them (for diagnostics).
    pub fn hand_q_rapier(&self, phys: &PhysicsWorld) -> Vec<f32> {
        self.joints
            .iter()
            .map(|j| {
                let (Some(p), Some(c), Some(jt)) = (
                    phys.bodies.get(j.parent),
                    phys.bodies.get(j.child),
                    phys.impulse_joints.get(j.joint),
                ) else {
                    return f32::NAN;
                };
                jt.data
                    .as_revolute()
                    .map(|r| r.angle(p.rotation(), c.rotation()))
                    .unwrap_or(f32::NAN)
            })
            .collect()
    }
}
