//! xArm7 kinematics from its joint table (REFERENCE.md): forward kinematics
//! and a damped-least-squares inverse kinematics that respects the joint
//! limits. Plain f64 4x4 transforms with libm trigonometry, so results are
//! the same bits on every machine.

use nalgebra::{Matrix6, SMatrix, Vector6};

/// A rigid transform as a row-major 4x4 matrix.
pub type Mat4 = [[f64; 4]; 4];

pub const IDENTITY: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Joint origins in the parent frame (xyz, rpy) and limits; every axis is the local z.
pub const JOINTS: [([f64; 3], [f64; 3], [f64; 2]); 7] = {
    use core::f64::consts::{FRAC_PI_2, PI};
    const TWO_PI: f64 = 2.0 * PI;
    [
        ([0.0, 0.0, 0.267], [0.0, 0.0, 0.0], [-TWO_PI, TWO_PI]),
        ([0.0, 0.0, 0.0], [-FRAC_PI_2, 0.0, 0.0], [-2.059, 2.0944]),
        ([0.0, -0.293, 0.0], [FRAC_PI_2, 0.0, 0.0], [-TWO_PI, TWO_PI]),
        ([0.0525, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0], [-0.19198, 3.927]),
        (
            [0.0775, -0.3425, 0.0],
            [FRAC_PI_2, 0.0, 0.0],
            [-TWO_PI, TWO_PI],
        ),
        ([0.0, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0], [-1.69297, PI]),
        (
            [0.076, 0.097, 0.0],
            [-FRAC_PI_2, 0.0, 0.0],
            [-TWO_PI, TWO_PI],
        ),
    ]
};

/// Largest arm joint speed used by the skills (MoveIt's xArm7 default).
pub const MAX_JOINT_SPEED_RAD_S: f64 = 2.14;

pub fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] + a[i][3] * b[3][j];
        }
    }
    out
}

pub fn translation(x: f64, y: f64, z: f64) -> Mat4 {
    [
        [1.0, 0.0, 0.0, x],
        [0.0, 1.0, 0.0, y],
        [0.0, 0.0, 1.0, z],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// Rotation from roll, pitch, yaw (URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)).
pub fn rpy(r: f64, p: f64, y: f64) -> Mat4 {
    let (sr, cr) = (libm::sin(r), libm::cos(r));
    let (sp, cp) = (libm::sin(p), libm::cos(p));
    let (sy, cy) = (libm::sin(y), libm::cos(y));
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, 0.0],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, 0.0],
        [-sp, cp * sr, cp * cr, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

pub fn rot_z(q: f64) -> Mat4 {
    let (s, c) = (libm::sin(q), libm::cos(q));
    [
        [c, -s, 0.0, 0.0],
        [s, c, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

pub fn position(m: &Mat4) -> [f64; 3] {
    [m[0][3], m[1][3], m[2][3]]
}

/// The rotation part as a unit quaternion (x, y, z, w).
pub fn quaternion(m: &Mat4) -> [f64; 4] {
    let t = m[0][0] + m[1][1] + m[2][2];
    let q = if t > 0.0 {
        let s = libm::sqrt(t + 1.0) * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
            0.25 * s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = libm::sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2.0;
        [
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[2][1] - m[1][2]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = libm::sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2.0;
        [
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
            (m[0][2] - m[2][0]) / s,
        ]
    } else {
        let s = libm::sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2.0;
        [
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
            (m[1][0] - m[0][1]) / s,
        ]
    };
    let n = libm::sqrt(q.iter().map(|v| v * v).sum::<f64>());
    let q = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
    if q[3] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

/// The arm: where its base stands and how its hand is mounted.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    pub world_from_base: Mat4,
    /// The TCP (palm centre, z along the approach direction) in the flange frame.
    pub flange_from_tcp: Mat4,
}

impl Arm {
    /// The frames of every joint (after its rotation), base first, flange last.
    pub fn link_frames(&self, q: &[f64; 7]) -> [Mat4; 7] {
        let mut t = self.world_from_base;
        let mut out = [IDENTITY; 7];
        for (i, (xyz, r, _)) in JOINTS.iter().enumerate() {
            t = mul(
                &t,
                &mul(&translation(xyz[0], xyz[1], xyz[2]), &rpy(r[0], r[1], r[2])),
            );
            t = mul(&t, &rot_z(q[i]));
            out[i] = t;
        }
        out
    }

    pub fn tcp(&self, q: &[f64; 7]) -> Mat4 {
        mul(&self.link_frames(q)[6], &self.flange_from_tcp)
    }

    /// Damped least squares on position and orientation error, clamped to
    /// the joint limits after every step. Returns the joints and the
    /// remaining position and orientation errors (m, rad).
    pub fn ik(&self, target: &Mat4, seed: &[f64; 7], iterations: usize) -> ([f64; 7], f64, f64) {
        let mut q = *seed;
        let lambda2 = 0.05_f64 * 0.05;
        let (mut pos_err, mut rot_err) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..iterations {
            let cur = self.tcp(&q);
            let e = pose_error(&cur, target);
            pos_err = libm::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
            rot_err = libm::sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]);
            if pos_err < 1e-4 && rot_err < 1e-3 {
                break;
            }
            // Numerical Jacobian: 6 x 7.
            let mut j = SMatrix::<f64, 6, 7>::zeros();
            let h = 1e-6;
            for k in 0..7 {
                let mut qk = q;
                qk[k] += h;
                let d = pose_error(&cur, &self.tcp(&qk));
                for r in 0..6 {
                    j[(r, k)] = d[r] / h;
                }
            }
            let ev = Vector6::from_column_slice(&e);
            let jjt: Matrix6<f64> = j * j.transpose() + Matrix6::identity() * lambda2;
            let Some(chol) = jjt.cholesky() else { break };
            let dq = j.transpose() * chol.solve(&ev);
            // Limit the step so that the linearisation holds.
            let max = dq.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            let scale = if max > 0.3 { 0.3 / max } else { 1.0 };
            for k in 0..7 {
                let [lo, hi] = JOINTS[k].2;
                q[k] = (q[k] + dq[k] * scale).clamp(lo, hi);
            }
        }
        (q, pos_err, rot_err)
    }
}

/// The error that takes `from` to `to`: translation, then rotation as an axis-angle vector.
pub fn pose_error(from: &Mat4, to: &Mat4) -> [f64; 6] {
    let (a, b) = (position(from), position(to));
    // R_err = R_to * R_from^T
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| to[i][k] * from[j][k]).sum();
        }
    }
    let cos = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    let angle = libm::acos(cos);
    let v = [r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]];
    let s = libm::sin(angle);
    let w = if angle < 1e-9 {
        [v[0] / 2.0, v[1] / 2.0, v[2] / 2.0]
    } else if s.abs() < 1e-6 {
        // Near pi: take the axis from the diagonal.
        let axis = [
            libm::sqrt(((r[0][0] + 1.0) / 2.0).max(0.0)),
            libm::sqrt(((r[1][1] + 1.0) / 2.0).max(0.0)),
            libm::sqrt(((r[2][2] + 1.0) / 2.0).max(0.0)),
        ];
        [axis[0] * angle, axis[1] * angle, axis[2] * angle]
    } else {
        let k = angle / (2.0 * s);
        [v[0] * k, v[1] * k, v[2] * k]
    };
    [b[0] - a[0], b[1] - a[1], b[2] - a[2], w[0], w[1], w[2]]
}

/// A TCP frame at `p` whose approach axis (z) points straight down and whose
/// x axis points along `yaw` in the table plane.
pub fn top_down(p: [f64; 3], yaw: f64) -> Mat4 {
    let (s, c) = (libm::sin(yaw), libm::cos(yaw));
    // Columns: x = (c, s, 0), y = z cross x, z = (0, 0, -1).
    [
        [c, s, 0.0, p[0]],
        [s, -c, 0.0, p[1]],
        [0.0, 0.0, -1.0, p[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arm() -> Arm {
        Arm {
            world_from_base: translation(-0.45, 0.0, 0.0),
            flange_from_tcp: translation(0.0, 0.0, 0.1),
        }
    }

    #[test]
    fn zero_pose_matches_the_joint_table() {
        // At zero, the joint offsets add up along the table's axes.
        let f = arm().link_frames(&[0.0; 7])[6];
        let p = position(&f);
        assert!(
            (p[0] - (-0.45 + 0.0525 + 0.0775 + 0.076)).abs() < 1e-9,
            "{p:?}"
        );
        assert!(
            (p[2] - (0.267 + 0.293 - 0.3425 - 0.097)).abs() < 1e-9,
            "{p:?}"
        );
    }

    #[test]
    fn ik_reaches_top_down_poses_over_the_workspace() {
        let a = arm();
        let home = [0.0, -0.6, 0.0, 0.9, 0.0, 1.5, 0.0];
        for (x, y, z, yaw) in [
            (0.0, 0.0, 0.15, 0.0),
            (0.1, 0.1, 0.1, 0.5),
            (-0.1, -0.1, 0.08, -1.0),
            (0.1, -0.1, 0.25, 2.0),
        ] {
            let target = top_down([x, y, z], yaw);
            let (q, pe, re) = a.ik(&target, &home, 200);
            assert!(
                pe < 1e-3 && re < 1e-2,
                "({x}, {y}, {z}, {yaw}): errors {pe} m, {re} rad"
            );
            for (k, v) in q.iter().enumerate() {
                assert!(*v >= JOINTS[k].2[0] && *v <= JOINTS[k].2[1]);
            }
        }
    }

    #[test]
    fn quaternion_matches_the_matrix() {
        let m = rpy(0.3, -0.7, 2.5);
        let q = quaternion(&m);
        let n: f64 = q.iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-12);
        // Rotating x by q equals the first column.
        let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
        let col0 = [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ];
        for i in 0..3 {
            assert!((col0[i] - m[i][0]).abs() < 1e-12);
        }
    }
}
