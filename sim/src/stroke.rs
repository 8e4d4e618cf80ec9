//! The one-finger stroke: `push` and `pull` where the closed hand has no
//! room to come down beside the obstacle. The index finger points straight
//! down ([`HAND_POKE`](crate::robot::HAND_POKE)) and enters the gap behind
//! the obstacle from above, while the palm, the other fingers and the thumb
//! stay above the clutter; it needs a gap of its own width, not the hand's.

use crate::robot::{INDEX_ROOT_M, PALM_HALF_M, PHALANX_M, PHALANX_RADIUS_M};
use crate::skills::ClearingPath;

/// Radius of the finger's tip (m).
pub const FINGER_RADIUS_M: f64 = PHALANX_RADIUS_M as f64;
/// How far the straight index finger's lowest point is below the TCP (m).
pub const FINGER_DROP_M: f64 = (PHALANX_M[0] + PHALANX_M[1] + PHALANX_RADIUS_M) as f64;
/// Half length of the hand's footprint along its x axis, the fingers and
/// the thumb straight out (m).
pub const HAND_HALF_LENGTH_M: f64 =
    (PALM_HALF_M[0] + PHALANX_M[0] + PHALANX_M[1] + PHALANX_RADIUS_M) as f64;
/// Half width of the hand's footprint across its x axis (m).
pub const HAND_HALF_WIDTH_M: f64 = PALM_HALF_M[1] as f64;
/// Free room the finger needs around it where it comes down (m).
pub const FINGER_ROOM_M: f64 = 0.002;
/// The finger comes down this far (surface to surface) behind the obstacle (m).
pub const FINGER_LEAD_M: f64 = 0.004;
/// An object whose top is within this of the hand's underside is in its way (m).
pub const HAND_CLEARANCE_M: f64 = 0.008;
/// Heights of the finger's tip, as fractions of the obstacle's height, in
/// the order they are tried: the middle first, higher where a lower
/// neighbour stands where the finger comes down.
pub const STROKE_HEIGHTS: [f64; 3] = [0.5, 0.6, 0.7];

/// An object as the stroke's checks see it: where it stands on the table,
/// its footprint (a circle for round objects, otherwise its box turned by
/// its yaw) and the height of its top.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    pub xy: [f64; 2],
    pub yaw: f64,
    /// Half extents in the object's frame; a round footprint's radius is the larger.
    pub half: [f64; 2],
    pub round: bool,
    pub top_z: f64,
}

impl Footprint {
    /// Distance from `p` to the footprint's edge (negative inside).
    pub fn gap(&self, p: [f64; 2]) -> f64 {
        let (dx, dy) = (p[0] - self.xy[0], p[1] - self.xy[1]);
        if self.round {
            return libm::hypot(dx, dy) - self.radius();
        }
        let (s, c) = (libm::sin(self.yaw), libm::cos(self.yaw));
        let (u, v) = ((dx * c + dy * s).abs(), (-dx * s + dy * c).abs());
        let (ou, ov) = (u - self.half[0], v - self.half[1]);
        if ou <= 0.0 && ov <= 0.0 {
            ou.max(ov)
        } else {
            libm::hypot(ou.max(0.0), ov.max(0.0))
        }
    }

    /// How far the footprint reaches from its centre along the unit `dir`.
    pub fn reach(&self, dir: [f64; 2]) -> f64 {
        if self.round {
            return self.radius();
        }
        let (s, c) = (libm::sin(self.yaw), libm::cos(self.yaw));
        self.half[0] * (dir[0] * c + dir[1] * s).abs()
            + self.half[1] * (-dir[0] * s + dir[1] * c).abs()
    }

    /// Radius of the circle around the whole footprint.
    pub fn radius(&self) -> f64 {
        if self.round {
            self.half[0].max(self.half[1])
        } else {
            libm::hypot(self.half[0], self.half[1])
        }
    }
}

/// Where the finger goes: down at `start`, along the stroke to `end`, the
/// TCP at `tcp_z` and the hand's yaw that of the clearing path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerStroke {
    pub start: [f64; 2],
    pub end: [f64; 2],
    pub tcp_start: [f64; 2],
    pub tcp_end: [f64; 2],
    pub tcp_z: f64,
    pub yaw: f64,
}

impl FingerStroke {
    /// The stroke along `path` of `dist` on `obstacle`, the finger's tip at
    /// `height` times the obstacle's top: it comes down [`FINGER_LEAD_M`]
    /// behind the obstacle and strokes the distance and twice the lead.
    pub fn along(
        path: &ClearingPath,
        obstacle: &Footprint,
        dist: f64,
        height: f64,
    ) -> FingerStroke {
        let (o, dir) = (obstacle.xy, path.dir);
        let gap = obstacle.reach(dir) + FINGER_RADIUS_M + FINGER_LEAD_M;
        let start = [o[0] - dir[0] * gap, o[1] - dir[1] * gap];
        let stroke = dist + 2.0 * FINGER_LEAD_M;
        let end = [start[0] + dir[0] * stroke, start[1] + dir[1] * stroke];
        // The index root from the TCP, for a top-down hand (x toward the
        // fingers, z down, so y is x turned 90 degrees clockwise).
        let (sy, cy) = (libm::sin(path.yaw), libm::cos(path.yaw));
        let (ax, ay) = (f64::from(INDEX_ROOT_M[0]), f64::from(INDEX_ROOT_M[1]));
        let off = [ax * cy + ay * sy, ax * sy - ay * cy];
        let tip_z = (height * obstacle.top_z).max(FINGER_RADIUS_M + 0.005);
        FingerStroke {
            start,
            end,
            tcp_start: [start[0] - off[0], start[1] - off[1]],
            tcp_end: [end[0] - off[0], end[1] - off[1]],
            tcp_z: tip_z - FINGER_RADIUS_M + FINGER_DROP_M,
            yaw: path.yaw,
        }
    }

    /// The first object that keeps this stroke from being made, `pushed`
    /// being the one it acts on: one standing where the finger comes down
    /// (taller than the finger's tip there), or one taller than the hand's
    /// underside anywhere under the hand along the stroke.
    pub fn blocker(&self, objects: &[Footprint], pushed: usize) -> Option<(usize, StrokeBlock)> {
        let tip_bottom = self.tcp_z - FINGER_DROP_M;
        for (k, o) in objects.iter().enumerate() {
            if k != pushed
                && o.top_z > tip_bottom - FINGER_ROOM_M
                && o.gap(self.start) < FINGER_RADIUS_M + FINGER_ROOM_M
            {
                return Some((k, StrokeBlock::FingerLanding));
            }
        }
        let underside = self.tcp_z - f64::from(PALM_HALF_M[2]) - HAND_CLEARANCE_M;
        let (sy, cy) = (libm::sin(self.yaw), libm::cos(self.yaw));
        for (k, o) in objects.iter().enumerate() {
            if o.top_z < underside {
                continue;
            }
            for i in 0..=8 {
                let s = f64::from(i) / 8.0;
                let c = [
                    self.tcp_start[0] + (self.tcp_end[0] - self.tcp_start[0]) * s,
                    self.tcp_start[1] + (self.tcp_end[1] - self.tcp_start[1]) * s,
                ];
                let (dx, dy) = (o.xy[0] - c[0], o.xy[1] - c[1]);
                let along = (dx * cy + dy * sy).abs();
                let across = (-dx * sy + dy * cy).abs();
                let out = libm::hypot(
                    (along - HAND_HALF_LENGTH_M).max(0.0),
                    (across - HAND_HALF_WIDTH_M).max(0.0),
                );
                if out < o.radius() {
                    return Some((k, StrokeBlock::UnderHand));
                }
            }
        }
        None
    }
}

/// Why a one-finger stroke cannot be made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StrokeBlock {
    /// Another object stands where the finger comes down.
    FingerLanding,
    /// An object stands taller than the hand's underside under its path.
    UnderHand,
}

/// The finger stroke along `path` on `objects[pushed]`: at the lowest of
/// [`STROKE_HEIGHTS`] that nothing blocks, or what blocks the lowest.
pub fn plan_finger_stroke(
    path: &ClearingPath,
    dist: f64,
    objects: &[Footprint],
    pushed: usize,
) -> Result<FingerStroke, (usize, StrokeBlock)> {
    let mut first = None;
    for h in STROKE_HEIGHTS {
        let stroke = FingerStroke::along(path, &objects[pushed], dist, h);
        match stroke.blocker(objects, pushed) {
            None => return Ok(stroke),
            Some(b) => {
                first.get_or_insert(b);
            }
        }
    }
    Err(first.unwrap_or((pushed, StrokeBlock::UnderHand)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skills::{clearing_path, SkillParams};
    use cleartrace_schemas::Side;

    fn boxed(x: f64, y: f64, yaw: f64, half: [f64; 2], top_z: f64) -> Footprint {
        Footprint {
            xy: [x, y],
            yaw,
            half,
            round: false,
            top_z,
        }
    }

    #[test]
    fn a_box_footprint_measures_gaps_and_reach_in_its_own_frame() {
        let b = boxed(0.0, 0.0, core::f64::consts::FRAC_PI_2, [0.05, 0.02], 0.05);
        // Turned 90 degrees: 2 cm along x, 5 cm along y.
        assert!((b.gap([0.03, 0.0]) - 0.01).abs() < 1e-12);
        assert!((b.gap([0.0, 0.07]) - 0.02).abs() < 1e-12);
        assert!(b.gap([0.0, 0.0]) < 0.0);
        assert!((b.reach([1.0, 0.0]) - 0.02).abs() < 1e-12);
        assert!((b.reach([0.0, 1.0]) - 0.05).abs() < 1e-12);
        let ball = Footprint {
            round: true,
            ..boxed(0.0, 0.0, 0.3, [0.035, 0.035], 0.07)
        };
        assert!((ball.gap([0.0, 0.05]) - 0.015).abs() < 1e-12);
        assert_eq!(ball.reach([0.6, 0.8]), 0.035);
    }

    /// A target, the obstacle pushed straight away from it along +x, and
    /// one more object placed by the test.
    fn scene(other: Footprint) -> (ClearingPath, Vec<Footprint>) {
        let target = boxed(0.0, 0.0, 0.0, [0.03, 0.03], 0.06);
        let pushed = boxed(0.085, 0.0, 0.0, [0.025, 0.025], 0.06);
        let path = clearing_path(
            false,
            Side::Center,
            0.06,
            target.xy,
            pushed.xy,
            pushed.radius(),
            [-0.45, 0.0],
            &SkillParams::default(),
        );
        (path, vec![target, pushed, other])
    }

    #[test]
    fn the_finger_comes_down_in_the_gap_behind_the_obstacle_at_its_mid_height() {
        let far = boxed(0.0, 0.15, 0.0, [0.02, 0.02], 0.04);
        let (path, objects) = scene(far);
        let stroke = plan_finger_stroke(&path, 0.06, &objects, 1).unwrap();
        // 4 mm behind the obstacle's face, surface to surface.
        let behind = 0.085 - 0.025 - FINGER_RADIUS_M - FINGER_LEAD_M;
        assert!((stroke.start[0] - behind).abs() < 1e-9, "{stroke:?}");
        assert!(stroke.start[1].abs() < 1e-9);
        assert!((stroke.end[0] - stroke.start[0] - (0.06 + 2.0 * FINGER_LEAD_M)).abs() < 1e-9);
        // The tip at half the obstacle's 6 cm.
        assert!((stroke.tcp_z - FINGER_DROP_M + FINGER_RADIUS_M - 0.03).abs() < 1e-9);
        // The target's face is 1.7 cm from where the finger comes down: room.
        assert!(objects[0].gap(stroke.start) > FINGER_RADIUS_M + FINGER_ROOM_M);
    }

    #[test]
    fn an_object_where_the_finger_comes_down_blocks_it_unless_it_is_low_enough() {
        let behind = 0.085 - 0.025 - FINGER_RADIUS_M - FINGER_LEAD_M;
        let tall = boxed(behind, 0.025, 0.0, [0.02, 0.02], 0.06);
        let (path, objects) = scene(tall);
        assert_eq!(
            plan_finger_stroke(&path, 0.06, &objects, 1),
            Err((2, StrokeBlock::FingerLanding))
        );
        // A 2 cm duplo is below the tip at 60% of the obstacle's 6 cm, not at 50%.
        let low = boxed(behind, 0.025, 0.0, [0.02, 0.02], 0.02);
        let (path, objects) = scene(low);
        let stroke = plan_finger_stroke(&path, 0.06, &objects, 1).unwrap();
        assert!(stroke.tcp_z - FINGER_DROP_M > 0.02, "{stroke:?}");
    }

    #[test]
    fn an_object_taller_than_the_hand_under_its_path_blocks_the_stroke() {
        let ball = Footprint {
            round: true,
            ..boxed(0.12, 0.06, 0.0, [0.07, 0.07], 0.14)
        };
        let (path, objects) = scene(ball);
        assert_eq!(
            plan_finger_stroke(&path, 0.06, &objects, 1),
            Err((2, StrokeBlock::UnderHand))
        );
    }
}
