//! The front camera: RGB, depth and segmentation by ray casting against the
//! colliders, with Lambert shading. Read-only: rendering never changes the
//! physics state, so a recording and its replay may render whenever they like.

use cleartrace_schemas::{CameraInfo, Pose3};
use rapier3d::prelude::*;

use crate::world::{to_pose3, SimWorld};

/// Pinhole camera. The optical frame has +z forward, +x right, +y down.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub world_from_camera: Pose,
    pub max_depth_m: f32,
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// Depth along the optical axis in metres; 0 where nothing was hit.
    pub depth_m: Vec<f32>,
    /// 0 nothing, 1 table, 2 + i the scene's object i (0 is the target), 255 robot.
    pub segmentation: Vec<u8>,
}

/// Segmentation label of the table.
pub const SEG_TABLE: u8 = 1;
/// Segmentation label of the first object (the target); object i is `SEG_OBJECT0 + i`.
pub const SEG_OBJECT0: u8 = 2;
/// Segmentation label of robot links.
pub const SEG_ROBOT: u8 = 255;

const BACKGROUND: [u8; 3] = [205, 212, 222];
const TABLE_COLOR: [u8; 3] = [150, 118, 84];
const ROBOT_COLOR: [u8; 3] = [90, 90, 100];

impl Camera {
    /// The front camera: 128 x 128, 60 degree field of view, 45 cm in front
    /// of the workspace centre and 40 cm above the table, looking at the
    /// workspace centre (3 cm above the table).
    pub fn front() -> Camera {
        Camera::look_at(128, 128, 60.0, [0.45, 0.0, 0.40], [0.0, 0.0, 0.03])
    }

    /// A camera at `eye` looking at `target` (world frame, metres), with
    /// `fov_deg` horizontal field of view.
    pub fn look_at(
        width: u32,
        height: u32,
        fov_deg: f32,
        eye: [f32; 3],
        target: [f32; 3],
    ) -> Camera {
        let (eye, target) = (Vector::from_array(eye), Vector::from_array(target));
        let f = (width as f32 / 2.0) / libm::tanf(fov_deg.to_radians() / 2.0);
        let forward = (target - eye).normalize();
        let right = forward.cross(Vector::Z).normalize();
        let down = forward.cross(right);
        let basis = rapier3d::glamx::Mat3::from_cols(right, down, forward);
        let rotation = Rotation::from_mat3(&basis).normalize();
        Camera {
            width,
            height,
            fx: f,
            fy: f,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
            world_from_camera: Pose::from_parts(eye, rotation),
            max_depth_m: 3.0,
        }
    }

    pub fn info(&self, frame_id: &str) -> CameraInfo {
        CameraInfo {
            frame_id: frame_id.into(),
            width: self.width,
            height: self.height,
            fx: f64::from(self.fx),
            fy: f64::from(self.fy),
            cx: f64::from(self.cx),
            cy: f64::from(self.cy),
            world_from_camera: self.pose3(),
        }
    }

    pub fn pose3(&self) -> Pose3 {
        to_pose3(&self.world_from_camera)
    }

    /// Pixel coordinates (u right, v down) of a world point, if in front of the camera.
    pub fn project(&self, p: Vector) -> Option<(f32, f32)> {
        let c = self.world_from_camera.inverse_transform_point(p);
        (c.z > 1e-4).then(|| (self.fx * c.x / c.z + self.cx, self.fy * c.y / c.z + self.cy))
    }

    fn ray(&self, u: f32, v: f32) -> Ray {
        let dir_cam =
            Vector::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0).normalize();
        Ray::new(
            self.world_from_camera.translation,
            self.world_from_camera.rotation * dir_cam,
        )
    }

    /// Renders the world.
    pub fn render(&self, world: &SimWorld) -> Frame {
        self.render_view(&View::of(world))
    }

    /// Renders what a [`View`] holds: the same frame, bit for bit, as
    /// [`Camera::render`] of the world the view was taken of.
    pub fn render_view(&self, view: &View) -> Frame {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut frame = Frame {
            width: self.width,
            height: self.height,
            rgb: vec![0; w * h * 3],
            depth_m: vec![0.0; w * h],
            segmentation: vec![0; w * h],
        };
        // Everything but the table, with its label, colour and screen rectangle.
        struct Target<'a> {
            part: &'a ViewPart,
            rect: [f32; 4],
        }
        let mut targets = Vec::new();
        for part in &view.parts {
            let aabb = part.shape.compute_aabb(&part.pose);
            let mut rect = [
                f32::INFINITY,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::NEG_INFINITY,
            ];
            let mut behind = false;
            for i in 0..8 {
                let corner = Vector::new(
                    if i & 1 == 0 { aabb.mins.x } else { aabb.maxs.x },
                    if i & 2 == 0 { aabb.mins.y } else { aabb.maxs.y },
                    if i & 4 == 0 { aabb.mins.z } else { aabb.maxs.z },
                );
                match self.project(corner) {
                    Some((u, v)) => {
                        rect = [
                            rect[0].min(u),
                            rect[1].min(v),
                            rect[2].max(u),
                            rect[3].max(v),
                        ];
                    }
                    None => behind = true,
                }
            }
            if behind {
                rect = [
                    f32::NEG_INFINITY,
                    f32::NEG_INFINITY,
                    f32::INFINITY,
                    f32::INFINITY,
                ];
            }
            targets.push(Target { part, rect });
        }
        let light = Vector::new(0.35, -0.25, 1.0).normalize();
        let forward = self.world_from_camera.rotation * Vector::Z;
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f32 + 0.5, y as f32 + 0.5);
                let ray = self.ray(u, v);
                let mut best: Option<(f32, Vector, u8, [u8; 3])> = None;
                // The table top is the plane z = 0 within its extent.
                if ray.dir.z < 0.0 {
                    let t = -ray.origin.z / ray.dir.z;
                    let p = ray.point_at(t);
                    if p.x.abs() <= crate::TABLE_HALF_M[0] && p.y.abs() <= crate::TABLE_HALF_M[1] {
                        best = Some((t, Vector::Z, SEG_TABLE, TABLE_COLOR));
                    }
                }
                for tg in &targets {
                    if u < tg.rect[0] - 1.0
                        || u > tg.rect[2] + 1.0
                        || v < tg.rect[1] - 1.0
                        || v > tg.rect[3] + 1.0
                    {
                        continue;
                    }
                    let max = best.map(|b| b.0).unwrap_or(self.max_depth_m);
                    if let Some(hit) =
                        tg.part
                            .shape
                            .cast_ray_and_get_normal(&tg.part.pose, &ray, max, true)
                    {
                        if best.is_none_or(|b| hit.time_of_impact < b.0) {
                            best = Some((
                                hit.time_of_impact,
                                hit.normal,
                                tg.part.label,
                                tg.part.color,
                            ));
                        }
                    }
                }
                let i = y * w + x;
                match best {
                    Some((t, n, label, color)) => {
                        let shade = 0.35 + 0.65 * n.dot(light).max(0.0);
                        for k in 0..3 {
                            frame.rgb[i * 3 + k] = (f32::from(color[k]) * shade).min(255.0) as u8;
                        }
                        frame.depth_m[i] = t * ray.dir.dot(forward);
                        frame.segmentation[i] = label;
                    }
                    None => frame.rgb[i * 3..i * 3 + 3].copy_from_slice(&BACKGROUND),
                }
            }
        }
        frame
    }
}

/// What the camera sees of a world at one instant: the shape, pose,
/// segmentation label and colour of everything it draws besides the table.
/// A view owns what it holds (the shapes are shared, not copied), so a frame
/// can be rendered from it on another thread while the world moves on.
#[derive(Clone)]
pub struct View {
    parts: Vec<ViewPart>,
}

#[derive(Clone)]
struct ViewPart {
    shape: SharedShape,
    pose: Pose,
    label: u8,
    color: [u8; 3],
}

impl std::fmt::Debug for View {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("View")
            .field("parts", &self.parts.len())
            .finish()
    }
}

impl View {
    /// The view of `world` as it is now.
    pub fn of(world: &SimWorld) -> View {
        let parts = world
            .collider_labels()
            .into_iter()
            .filter_map(|(handle, label, color)| {
                let c = world.phys.colliders.get(handle)?;
                Some(ViewPart {
                    shape: c.shared_shape().clone(),
                    pose: *c.position(),
                    label,
                    color,
                })
            })
            .collect();
        View { parts }
    }
}

impl SimWorld {
    /// Every collider the camera draws besides the table: (collider, segmentation label, colour).
    pub(crate) fn collider_labels(&self) -> Vec<(ColliderHandle, u8, [u8; 3])> {
        let mut out: Vec<(ColliderHandle, u8, [u8; 3])> = self
            .objects()
            .iter()
            .enumerate()
            .map(|(i, o)| {
                (
                    o.collider,
                    SEG_OBJECT0.saturating_add(i as u8),
                    o.spec.color,
                )
            })
            .collect();
        out.extend(
            self.robot_colliders()
                .into_iter()
                .map(|c| (c, SEG_ROBOT, ROBOT_COLOR)),
        );
        out
    }

    /// Colliders of the robot, when one is in the world.
    pub(crate) fn robot_colliders(&self) -> Vec<ColliderHandle> {
        self.robot
            .as_ref()
            .map(|r| r.colliders.clone())
            .unwrap_or_default()
    }
}
