//! The physics world: a static table, the scene's objects, fixed time step.

use cleartrace_schemas::{ObjectRole, Pose3, SceneConfig};
use rapier3d::prelude::*;

use crate::catalog::{self, ObjectSpec};
use crate::error::{Result, SimError};
use crate::robot::{Robot, RobotConfig};

/// Physics and detector parameters. The defaults follow the paper's
/// appendix ("Simulation Parameters") where it gives a value.
#[derive(Debug, Clone, PartialEq)]
pub struct SimParams {
    /// Physics step. 240 Hz: at 120 Hz, box grasps lose their hold (measured:
    /// isolated cube success fell from 1.00 to 0.58, can from 1.00 to 0.19).
    pub physics_dt_s: f32,
    /// Physics steps per control tick: the control rate is `1 / (dt * substeps)` = 60 Hz.
    pub substeps: u32,
    /// Solver substeps per physics step (rapier's `num_solver_iterations`;
    /// its default of 4 is too soft for grasping with one pass each).
    pub solver_iterations: usize,
    /// Projected Gauss-Seidel passes inside each substep (rapier's
    /// `num_internal_pgs_iterations`). Four substeps of two passes with
    /// warm-started joints run the physics 1.33x faster and hold the
    /// isolated grasps as well, but lost 3 level-3 episodes of the bench
    /// against eight of one (docs/PERFORMANCE.md, "Solver settings").
    pub pgs_iterations: usize,
    /// Joint impulses of the previous step start the solver (rapier's
    /// `warmstart_joints`).
    pub warmstart_joints: bool,
    /// Friction of the target (paper: 2.0).
    pub target_friction: f32,
    /// Friction of the clutter (paper: 1.0).
    pub clutter_friction: f32,
    /// Friction of the table top.
    pub table_friction: f32,
    /// Linear and angular damping of every object (paper: 0.1).
    pub damping: f32,
    /// Objects are released this far above their resting height (paper: about 3 mm).
    pub drop_height_m: f32,
    /// An object whose centre leaves |x|, |y| <= this is knocked out of the workspace.
    pub table_region_half_m: f32,
    /// An object whose centre falls below this height has left the table.
    pub below_table_m: f32,
}

impl Default for SimParams {
    fn default() -> Self {
        SimParams {
            physics_dt_s: 1.0 / 240.0,
            substeps: 4,
            solver_iterations: 8,
            pgs_iterations: 1,
            warmstart_joints: false,
            target_friction: 2.0,
            clutter_friction: 1.0,
            table_friction: 0.5,
            damping: 0.1,
            drop_height_m: 0.003,
            table_region_half_m: 0.25,
            below_table_m: -0.01,
        }
    }
}

impl SimParams {
    pub fn control_rate_hz(&self) -> f64 {
        1.0 / (f64::from(self.physics_dt_s) * f64::from(self.substeps))
    }

    /// The parameters as sorted key-value pairs, for episode headers.
    pub fn settings(&self) -> Vec<(String, String)> {
        let mut out = vec![
            (
                "sim.clutter_friction".into(),
                self.clutter_friction.to_string(),
            ),
            ("sim.damping".into(), self.damping.to_string()),
            ("sim.drop_height_m".into(), self.drop_height_m.to_string()),
            ("sim.physics_dt_s".into(), self.physics_dt_s.to_string()),
            (
                "sim.solver_iterations".into(),
                self.solver_iterations.to_string(),
            ),
            ("sim.substeps".into(), self.substeps.to_string()),
            ("sim.table_friction".into(), self.table_friction.to_string()),
            (
                "sim.table_region_half_m".into(),
                self.table_region_half_m.to_string(),
            ),
            (
                "sim.target_friction".into(),
                self.target_friction.to_string(),
            ),
        ];
        // Named only when not rapier's defaults, which every episode before
        // format 1.6 ran: their headers replay as they were written.
        if self.pgs_iterations != 1 {
            out.push(("sim.pgs_iterations".into(), self.pgs_iterations.to_string()));
        }
        if self.warmstart_joints {
            out.push(("sim.warmstart_joints".into(), "true".into()));
        }
        out.sort();
        out
    }
}

impl SimParams {
    /// The parameters an episode header's `sim.*` settings name (as
    /// [`SimParams::settings`] writes them); the others keep their values.
    /// Headers before format 1.6 do not name `sim.pgs_iterations` and
    /// `sim.warmstart_joints`: they ran the defaults, one pass and cold joints.
    pub fn apply_settings(
        &mut self,
        settings: &std::collections::BTreeMap<String, String>,
    ) -> std::result::Result<(), String> {
        fn parse<T: std::str::FromStr>(key: &str, v: &str) -> std::result::Result<T, String> {
            v.parse()
                .map_err(|_| format!("setting {key} = {v:?} is not a valid number"))
        }
        for (key, v) in settings {
            match key.as_str() {
                "sim.clutter_friction" => self.clutter_friction = parse(key, v)?,
                "sim.damping" => self.damping = parse(key, v)?,
                "sim.drop_height_m" => self.drop_height_m = parse(key, v)?,
                "sim.physics_dt_s" => self.physics_dt_s = parse(key, v)?,
                "sim.pgs_iterations" => self.pgs_iterations = parse(key, v)?,
                "sim.warmstart_joints" => {
                    self.warmstart_joints = v
                        .parse()
                        .map_err(|_| format!("setting {key} = {v:?} is not true or false"))?
                }
                "sim.solver_iterations" => self.solver_iterations = parse(key, v)?,
                "sim.substeps" => self.substeps = parse(key, v)?,
                "sim.table_friction" => self.table_friction = parse(key, v)?,
                "sim.table_region_half_m" => self.table_region_half_m = parse(key, v)?,
                "sim.target_friction" => self.target_friction = parse(key, v)?,
                _ => {}
            }
        }
        Ok(())
    }
}

/// Table top half extents (x, y); its top surface is at z = 0.
pub const TABLE_HALF_M: [f32; 2] = [0.6, 0.5];
const TABLE_THICKNESS_M: f32 = 0.04;
/// The floor, a table's height below the table top. An object that falls
/// off the table is caught there: once its centre reaches this height it
/// stops and stays, instead of falling forever. The floor is a catch, not a
/// collider, so that the world of the objects on the table (its colliders,
/// their broad-phase tree and every contact among them) is that of a world
/// without it, bit for bit.
pub const FLOOR_Z_M: f32 = -0.75;

/// One object of the scene in the world.
#[derive(Debug, Clone)]
pub struct SimObject {
    pub name: String,
    pub spec: std::sync::Arc<ObjectSpec>,
    pub role: ObjectRole,
    pub body: RigidBodyHandle,
    pub collider: ColliderHandle,
}

/// A deterministic physics world. Bodies are inserted in a fixed order
/// (table, then target, then obstacles in scene order) and iterated in
/// handle order, so the same scene gives the same bits everywhere.
pub struct SimWorld {
    pub(crate) phys: PhysicsWorld,
    pub(crate) params: SimParams,
    objects: Vec<SimObject>,
    pub(crate) robot: Option<Robot>,
    /// Each object's 1024-point surface sample in its own frame (fixed, so computed once).
    pub(crate) surfaces: Vec<Vec<Vector>>,
    /// Control ticks stepped so far.
    tick: u64,
    /// Robot-object contacts of the last tick, the largest force of its physics steps.
    contacts: Vec<TickContact>,
    /// With [`SimWorld::count_contacts`]: physics steps and active contact points seen.
    contact_count: Option<(u64, u64)>,
}

/// A robot collider touching an object during a control tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickContact {
    /// Index of the object in [`SimWorld::objects`].
    pub object: usize,
    /// Index of the robot collider (see [`SimWorld::robot_link_name`]).
    pub robot_collider: usize,
    /// The largest normal force over the tick's physics steps (N).
    pub force_n: f32,
}

/// A copy of the whole simulation state, to restore later.
#[derive(Clone)]
pub struct Snapshot {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    robot: Option<Robot>,
    tick: u64,
}

pub(crate) fn to_pose3(p: &Pose) -> Pose3 {
    let t = p.translation;
    let r = p.rotation;
    Pose3 {
        translation_m: [f64::from(t.x), f64::from(t.y), f64::from(t.z)],
        rotation_xyzw: [
            f64::from(r.x),
            f64::from(r.y),
            f64::from(r.z),
            f64::from(r.w),
        ],
    }
}

pub(crate) fn from_pose3(p: &Pose3) -> Pose {
    let [x, y, z] = p.translation_m;
    let [qx, qy, qz, qw] = p.rotation_xyzw;
    let q = Rotation::from_xyzw(qx as f32, qy as f32, qz as f32, qw as f32).normalize();
    Pose::from_parts(Vector::new(x as f32, y as f32, z as f32), q)
}

/// Rotation about +z, with libm so the bits do not depend on the platform.
pub(crate) fn yaw_rotation(yaw_rad: f64) -> Rotation {
    let h = yaw_rad / 2.0;
    Rotation::from_xyzw(0.0, 0.0, libm::sin(h) as f32, libm::cos(h) as f32)
}

impl SimWorld {
    /// Builds the world of a scene: each object at its settled pose if the
    /// scene has one, else at its planar pose released `drop_height_m` above
    /// its resting height.
    pub fn new(scene: &SceneConfig, params: &SimParams) -> Result<SimWorld> {
        let mut phys = PhysicsWorld::new();
        phys.gravity = Vector::new(0.0, 0.0, -9.81);
        phys.integration_parameters.dt = params.physics_dt_s;
        phys.integration_parameters.num_solver_iterations = params.solver_iterations;
        phys.integration_parameters.num_internal_pgs_iterations = params.pgs_iterations;
        phys.integration_parameters.warmstart_joints = params.warmstart_joints;
        let table =
            RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, -TABLE_THICKNESS_M / 2.0));
        let table_collider =
            ColliderBuilder::cuboid(TABLE_HALF_M[0], TABLE_HALF_M[1], TABLE_THICKNESS_M / 2.0)
                .friction(params.table_friction)
                .restitution(0.0);
        phys.insert(table, table_collider);

        let mut world = SimWorld {
            phys,
            params: params.clone(),
            objects: Vec::new(),
            robot: None,
            surfaces: Vec::new(),
            tick: 0,
            contacts: Vec::new(),
            contact_count: None,
        };
        let mut names = std::collections::BTreeSet::new();
        for (i, o) in scene.objects().enumerate() {
            let spec = catalog::resolve(o).map_err(|message| {
                if o.geometry.is_some() {
                    SimError::BadScene {
                        scene: scene.scene_id.clone(),
                        message: message.to_string(),
                    }
                } else {
                    SimError::UnknownObject(o.object_id.clone())
                }
            })?;
            if !names.insert(o.name.clone()) {
                return Err(SimError::BadScene {
                    scene: scene.scene_id.clone(),
                    message: format!("two objects are named {:?}", o.name),
                });
            }
            let pose = match &o.settled {
                Some(p) => from_pose3(p),
                None => Pose::from_parts(
                    Vector::new(
                        o.pose.x_m as f32,
                        o.pose.y_m as f32,
                        spec.half_extents[2] + params.drop_height_m,
                    ),
                    yaw_rotation(o.pose.yaw_rad),
                ),
            };
            if !pose.is_finite() {
                return Err(SimError::BadScene {
                    scene: scene.scene_id.clone(),
                    message: format!("{} has a non-finite pose", o.name),
                });
            }
            let role = if i == 0 {
                ObjectRole::Target
            } else {
                ObjectRole::Obstacle
            };
            world.add_object(&o.name, spec, role, pose);
        }
        Ok(world)
    }

    /// The scene with the robot at its home configuration, hand open.
    pub fn with_robot(
        scene: &SceneConfig,
        params: &SimParams,
        robot: &RobotConfig,
    ) -> Result<SimWorld> {
        let mut world = SimWorld::new(scene, params)?;
        world.robot = Some(Robot::build(&mut world.phys, robot));
        Ok(world)
    }

    pub fn robot(&self) -> Option<&Robot> {
        self.robot.as_ref()
    }

    /// The robot and the physics state it acts on.
    pub fn robot_mut(&mut self) -> Option<(&mut Robot, &mut PhysicsWorld)> {
        let phys = &mut self.phys;
        self.robot.as_mut().map(|r| (r, phys))
    }

    pub fn physics(&self) -> &PhysicsWorld {
        &self.phys
    }

    fn add_object(&mut self, name: &str, spec: ObjectSpec, role: ObjectRole, pose: Pose) {
        let p = &self.params;
        let friction = spec.friction.unwrap_or(if role == ObjectRole::Target {
            p.target_friction
        } else {
            p.clutter_friction
        });
        let body = RigidBodyBuilder::dynamic()
            .pose(pose)
            .linear_damping(p.damping)
            .angular_damping(p.damping + spec.rolling_damping);
        let collider = ColliderBuilder::new(spec.shape())
            .mass(spec.mass_kg)
            .friction(friction)
            .restitution(0.0);
        let (body, collider) = self.phys.insert(body, collider);
        self.surfaces.push(
            spec.surface_sample(1024)
                .into_iter()
                .map(Vector::from)
                .collect(),
        );
        self.objects.push(SimObject {
            name: name.to_string(),
            spec: std::sync::Arc::new(spec),
            role,
            body,
            collider,
        });
    }

    pub fn params(&self) -> &SimParams {
        &self.params
    }

    /// Target first, then obstacles, in scene order.
    pub fn objects(&self) -> &[SimObject] {
        &self.objects
    }

    pub fn object(&self, name: &str) -> Option<&SimObject> {
        self.objects.iter().find(|o| o.name == name)
    }

    pub fn target(&self) -> &SimObject {
        &self.objects[0]
    }

    /// Control ticks stepped since the world was built.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Episode time in nanoseconds (exact: ticks times the control period).
    pub fn time_ns(&self) -> u64 {
        let period_ns = (f64::from(self.params.physics_dt_s) * 1e9).round() as u64
            * u64::from(self.params.substeps);
        self.tick * period_ns
    }

    /// Advances one control tick (`substeps` physics steps).
    pub fn step(&mut self) {
        let n = self.params.substeps;
        self.contacts.clear();
        for k in 0..n {
            if let Some(r) = self.robot.as_mut() {
                r.drive(&mut self.phys, f64::from(k + 1) / f64::from(n));
            }
            self.phys.step();
            self.gather_contacts();
            if let Some((steps, points)) = self.contact_count.as_mut() {
                *steps += 1;
                *points += self
                    .phys
                    .narrow_phase
                    .contact_pairs()
                    .filter(|p| p.has_any_active_contact())
                    .flat_map(|p| p.solver_manifolds().iter())
                    .map(|m| m.data.solver_contacts.len() as u64)
                    .sum::<u64>();
            }
        }
        if let Some(r) = self.robot.as_mut() {
            r.end_tick();
        }
        self.catch_fallen();
        self.tick += 1;
    }

    /// Catches the objects that have reached the floor (see `FLOOR_Z_M`):
    /// no velocity and no gravity from then on.
    fn catch_fallen(&mut self) {
        // `get_mut` marks a body as modified, so only a body that has just
        // reached the floor is taken mutably: the others stay untouched.
        for o in &self.objects {
            let falling = self
                .phys
                .bodies
                .get(o.body)
                .is_some_and(|b| b.translation().z <= FLOOR_Z_M && b.gravity_scale() != 0.0);
            if falling {
                if let Some(b) = self.phys.bodies.get_mut(o.body) {
                    b.set_gravity_scale(0.0, false);
                    b.set_linvel(Vector::ZERO, false);
                    b.set_angvel(Vector::ZERO, false);
                }
            }
        }
    }

    /// Adds this physics step's robot-object contacts to the tick's, keeping
    /// the largest force of each pair. Reads only the contact graph: the
    /// simulation is unchanged.
    fn gather_contacts(&mut self) {
        let Some(robot) = self.robot.as_ref() else {
            return;
        };
        let dt = self.params.physics_dt_s;
        for (object, o) in self.objects.iter().enumerate() {
            for pair in self.phys.narrow_phase.contact_pairs_with(o.collider) {
                if !pair.has_any_active_contact() {
                    continue;
                }
                let other = if pair.collider1 == o.collider {
                    pair.collider2
                } else {
                    pair.collider1
                };
                let Some(robot_collider) = robot.colliders.iter().position(|&c| c == other) else {
                    continue;
                };
                // With contact clustering (rapier's default) the solver's
                // impulses are on the clusters, not on `manifolds()`.
                let impulse: f32 = pair
                    .solver_manifolds()
                    .iter()
                    .flat_map(|m| m.points.iter())
                    .map(|p| p.data.impulse)
                    .sum();
                let force_n = impulse / dt;
                match self
                    .contacts
                    .iter_mut()
                    .find(|c| c.object == object && c.robot_collider == robot_collider)
                {
                    Some(c) => c.force_n = c.force_n.max(force_n),
                    None => self.contacts.push(TickContact {
                        object,
                        robot_collider,
                        force_n,
                    }),
                }
            }
        }
    }

    /// Starts counting physics steps and active contact points (for
    /// `sim perf`; it reads the contact graph only, the simulation is unchanged).
    pub fn count_contacts(&mut self) {
        self.contact_count = Some((0, 0));
    }

    /// Physics steps and active contact points since [`SimWorld::count_contacts`].
    pub fn contacts_counted(&self) -> (u64, u64) {
        self.contact_count.unwrap_or((0, 0))
    }

    /// The robot-object contacts of the last control tick, in object order
    /// and then robot collider order (deterministic).
    pub fn tick_contacts(&self) -> Vec<TickContact> {
        let mut out = self.contacts.clone();
        out.sort_by_key(|c| (c.object, c.robot_collider));
        out
    }

    /// The link name of robot collider `index`.
    pub fn robot_link_name(&self, index: usize) -> &str {
        self.robot
            .as_ref()
            .and_then(|r| r.collider_links.get(index))
            .map_or("robot", String::as_str)
    }

    /// Whether robot collider `index` belongs to the hand (palm, knuckles, phalanges).
    pub fn is_hand_collider(&self, index: usize) -> bool {
        self.robot.as_ref().is_some_and(|r| index >= r.hand_first)
    }

    pub fn pose(&self, body: RigidBodyHandle) -> Pose {
        self.phys
            .bodies
            .get(body)
            .map(|b| *b.position())
            .unwrap_or(Pose::IDENTITY)
    }

    pub fn object_pose(&self, o: &SimObject) -> Pose3 {
        to_pose3(&self.pose(o.body))
    }

    /// A 64-bit FNV-1a digest of the bit patterns of every body's pose and
    /// velocities, in handle order.
    pub fn digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |v: f32| {
            for b in v.to_bits().to_le_bytes() {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x100_0000_01b3);
            }
        };
        for (_, b) in self.phys.bodies.iter() {
            let p = b.position();
            let (t, r, lv, av) = (p.translation, p.rotation, b.linvel(), b.angvel());
            for v in [
                t.x, t.y, t.z, r.x, r.y, r.z, r.w, lv.x, lv.y, lv.z, av.x, av.y, av.z,
            ] {
                eat(v);
            }
        }
        h
    }

    /// Names of the objects whose centre has left the table region or fallen below the table top.
    pub fn knocked_out(&self) -> Vec<String> {
        let p = &self.params;
        self.objects
            .iter()
            .filter(|o| {
                let t = self.pose(o.body).translation;
                t.x.abs() > p.table_region_half_m
                    || t.y.abs() > p.table_region_half_m
                    || t.z < p.below_table_m
            })
            .map(|o| o.name.clone())
            .collect()
    }

    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            bodies: self.phys.bodies.clone(),
            colliders: self.phys.colliders.clone(),
            islands: self.phys.islands.clone(),
            broad_phase: self.phys.broad_phase.clone(),
            narrow_phase: self.phys.narrow_phase.clone(),
            impulse_joints: self.phys.impulse_joints.clone(),
            multibody_joints: self.phys.multibody_joints.clone(),
            robot: self.robot.clone(),
            tick: self.tick,
        }
    }

    pub fn restore(&mut self, s: &Snapshot) {
        self.phys.bodies = s.bodies.clone();
        self.phys.colliders = s.colliders.clone();
        self.phys.islands = s.islands.clone();
        self.phys.broad_phase = s.broad_phase.clone();
        self.phys.narrow_phase = s.narrow_phase.clone();
        self.phys.impulse_joints = s.impulse_joints.clone();
        self.phys.multibody_joints = s.multibody_joints.clone();
        self.robot = s.robot.clone();
        self.tick = s.tick;
        self.contacts.clear();
    }
}
