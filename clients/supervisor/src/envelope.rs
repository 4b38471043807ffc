//! The safety envelope: a pure check of one state sample (and its predecessor).

use std::fmt;

use exo_ipc_types::{StateSample, MAX_JOINTS};

/// Limits for one joint, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    /// Lowest allowed joint angle q, rad.
    pub q_min: f64,
    /// Highest allowed joint angle q, rad.
    pub q_max: f64,
    /// Largest |q̇| from consecutive samples, rad/s.
    pub max_velocity: f64,
    /// Largest |motor torque command|, N·m.
    pub max_motor_torque: f64,
    /// Spring stiffness K, N·m/rad.
    pub stiffness: f64,
    /// Largest |K·(θ−q)|, N·m.
    pub max_interaction_torque: f64,
    /// Largest plausible spring deflection |θ−q|, rad (more means an encoder is wrong).
    pub max_deflection: f64,
}

/// One breach of the envelope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Violation {
    /// `joint_count` is larger than a sample can hold (a corrupt sample).
    BadJointCount {
        /// The count found.
        count: u8,
    },
    /// A checked value is NaN or infinite.
    NonFinite {
        /// Joint index.
        joint: usize,
        /// Which value.
        field: &'static str,
    },
    /// q outside [q_min, q_max].
    RangeOfMotion {
        /// Joint index.
        joint: usize,
        /// The angle, rad.
        q: f64,
        /// Lower limit, rad.
        min: f64,
        /// Upper limit, rad.
        max: f64,
    },
    /// |Δq/Δt| above the limit.
    Velocity {
        /// Joint index.
        joint: usize,
        /// The velocity, rad/s.
        velocity: f64,
        /// The limit, rad/s.
        max: f64,
    },
    /// |torque command| above the limit.
    MotorTorque {
        /// Joint index.
        joint: usize,
        /// The torque, N·m.
        torque: f64,
        /// The limit, N·m.
        max: f64,
    },
    /// |K·(θ−q)| above the limit.
    InteractionTorque {
        /// Joint index.
        joint: usize,
        /// The torque, N·m.
        torque: f64,
        /// The limit, N·m.
        max: f64,
    },
    /// |θ−q| above the plausible maximum.
    Deflection {
        /// Joint index.
        joint: usize,
        /// The deflection, rad.
        deflection: f64,
        /// The limit, rad.
        max: f64,
    },
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = f64::to_degrees;
        match *self {
            Violation::BadJointCount { count } => write!(f, "corrupt sample: joint_count {count} > {MAX_JOINTS}"),
            Violation::NonFinite { joint, field } => write!(f, "joint {joint}: {field} is not finite"),
            Violation::RangeOfMotion { joint, q, min, max } => write!(
                f,
                "joint {joint}: range of motion: q = {q:.4} rad ({:.2}°) outside [{min:.4}, {max:.4}] rad ([{:.2}°, {:.2}°])",
                d(q),
                d(min),
                d(max)
            ),
            Violation::Velocity { joint, velocity, max } => write!(
                f,
                "joint {joint}: velocity |dq/dt| = {:.3} rad/s ({:.1}°/s) > {max:.3} rad/s",
                velocity.abs(),
                d(velocity.abs())
            ),
            Violation::MotorTorque { joint, torque, max } => {
                write!(f, "joint {joint}: motor torque |{torque:.3}| N·m > {max:.3} N·m")
            }
            Violation::InteractionTorque { joint, torque, max } => {
                write!(f, "joint {joint}: interaction torque |K(θ−q)| = {:.3} N·m > {max:.3} N·m", torque.abs())
            }
            Violation::Deflection { joint, deflection, max } => write!(
                f,
                "joint {joint}: encoder plausibility: |θ−q| = {:.4} rad ({:.2}°) > {max:.4} rad",
                deflection.abs(),
                d(deflection.abs())
            ),
        }
    }
}

/// Checks `sample` against `envelopes` (entry *i* for joint *i*; joints beyond the list use
/// the last entry; an empty list checks nothing). `prev` is the previously received sample:
/// the velocity is checked only if it belongs to the same exod session (smaller sequence,
/// earlier timestamp). Returns every violation found, in joint order.
pub fn check(envelopes: &[Envelope], prev: Option<&StateSample>, sample: &StateSample) -> Vec<Violation> {
    let mut out = Vec::new();
    if usize::from(sample.joint_count) > MAX_JOINTS {
        out.push(Violation::BadJointCount { count: sample.joint_count });
    }
    let Some(last) = envelopes.last() else {
        return out;
    };
    let dt = prev
        .filter(|p| p.sequence < sample.sequence && p.monotonic_ns < sample.monotonic_ns)
        .map(|p| (p, (sample.monotonic_ns - p.monotonic_ns) as f64 * 1e-9));
    for (i, j) in sample.joints().iter().enumerate() {
        let env = envelopes.get(i).unwrap_or(last);
        let mut finite = true;
        for (field, v) in [("q", j.q), ("theta", j.theta), ("torque_command", j.torque_command)] {
            if !v.is_finite() {
                out.push(Violation::NonFinite { joint: i, field });
                finite = false;
            }
        }
        if !finite {
            continue;
        }
        if j.q < env.q_min || j.q > env.q_max {
            out.push(Violation::RangeOfMotion { joint: i, q: j.q, min: env.q_min, max: env.q_max });
        }
        if let Some((p, dt)) = dt {
            if let Some(pj) = p.joints().get(i) {
                if pj.q.is_finite() {
                    let velocity = (j.q - pj.q) / dt;
                    if velocity.abs() > env.max_velocity {
                        out.push(Violation::Velocity { joint: i, velocity, max: env.max_velocity });
                    }
                }
            }
        }
        if j.torque_command.abs() > env.max_motor_torque {
            out.push(Violation::MotorTorque { joint: i, torque: j.torque_command, max: env.max_motor_torque });
        }
        let deflection = j.theta - j.q;
        let interaction = env.stiffness * deflection;
        if interaction.abs() > env.max_interaction_torque {
            out.push(Violation::InteractionTorque { joint: i, torque: interaction, max: env.max_interaction_torque });
        }
        if deflection.abs() > env.max_deflection {
            out.push(Violation::Deflection { joint: i, deflection, max: env.max_deflection });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const ENV: Envelope = Envelope {
        q_min: -0.1,
        q_max: 1.5,
        max_velocity: 3.0,
        max_motor_torque: 15.0,
        stiffness: 100.0,
        max_interaction_torque: 10.0,
        max_deflection: 0.2,
    };

    fn sample(seq: u64, q: f64) -> StateSample {
        let mut s = StateSample::new();
        s.sequence = seq;
        s.monotonic_ns = seq * 1_000_000;
        s.joint_count = 1;
        s.joints[0].q = q;
        s.joints[0].theta = q + 0.01;
        s.joints[0].torque_command = 1.0;
        s
    }

    #[test]
    fn a_sample_inside_the_envelope_passes() {
        let a = sample(1, 0.3);
        let b = sample(2, 0.3 + 0.002); // 2 rad/s
        assert_eq!(check(&[ENV], None, &a), vec![]);
        assert_eq!(check(&[ENV], Some(&a), &b), vec![]);
    }

    #[test]
    fn range_of_motion_is_checked_on_both_sides() {
        assert!(matches!(check(&[ENV], None, &sample(1, 1.6))[..], [Violation::RangeOfMotion { joint: 0, .. }]));
        assert!(matches!(check(&[ENV], None, &sample(1, -0.2))[..], [Violation::RangeOfMotion { .. }]));
        assert_eq!(check(&[ENV], None, &sample(1, 1.5)), vec![], "the limit itself is allowed");
    }

    #[test]
    fn velocity_comes_from_consecutive_samples_of_one_session() {
        let a = sample(10, 0.3);
        let fast = sample(11, 0.305); // 5 rad/s
        let v = check(&[ENV], Some(&a), &fast);
        match v[..] {
            [Violation::Velocity { joint: 0, velocity, max }] => {
                assert!((velocity - 5.0).abs() < 1e-9);
                assert_eq!(max, 3.0);
            }
            _ => panic!("{v:?}"),
        }
        // Over a gap of 4 samples the same step is 1 rad/s: fine.
        let later = sample(15, 0.305);
        assert_eq!(check(&[ENV], Some(&a), &later), vec![]);
        // A restarted exod (sequence back to 1): no velocity across sessions.
        let restarted = sample(1, 1.0);
        assert_eq!(check(&[ENV], Some(&a), &restarted), vec![]);
    }

    #[test]
    fn motor_torque_interaction_torque_and_deflection() {
        let mut s = sample(1, 0.3);
        s.joints[0].torque_command = -15.5;
        assert!(matches!(check(&[ENV], None, &s)[..], [Violation::MotorTorque { .. }]));

        let mut s = sample(1, 0.3);
        s.joints[0].theta = 0.3 + 0.15; // K·δ = 15 N·m > 10, δ = 0.15 < 0.2
        assert!(matches!(check(&[ENV], None, &s)[..], [Violation::InteractionTorque { .. }]));

        let mut s = sample(1, 0.3);
        s.joints[0].theta = 0.3 - 0.25; // both: |K·δ| = 25 N·m and |δ| = 0.25 rad
        let v = check(&[ENV], None, &s);
        assert!(matches!(v[..], [Violation::InteractionTorque { .. }, Violation::Deflection { .. }]), "{v:?}");
        assert!(v[1].to_string().contains("encoder plausibility"), "{}", v[1]);
    }

    #[test]
    fn non_finite_values_are_violations_and_never_pass() {
        let mut s = sample(1, f64::NAN);
        s.joints[0].torque_command = f64::INFINITY;
        let v = check(&[ENV], None, &s);
        assert_eq!(
            v,
            vec![
                Violation::NonFinite { joint: 0, field: "q" },
                Violation::NonFinite { joint: 0, field: "theta" },
                Violation::NonFinite { joint: 0, field: "torque_command" },
            ]
        );
    }

    #[test]
    fn each_joint_uses_its_own_envelope_and_extra_joints_the_last() {
        let mut s = sample(1, 0.3);
        s.joint_count = 3;
        s.joints[1] = s.joints[0];
        s.joints[2] = s.joints[0];
        s.joints[2].q = 1.2;
        s.joints[2].theta = 1.21;
        let tight = Envelope { q_max: 1.0, ..ENV };
        // joint 0: ENV, joint 1 and 2: tight → only joint 2 (q = 1.2) breaches.
        let v = check(&[ENV, tight], None, &s);
        assert!(matches!(v[..], [Violation::RangeOfMotion { joint: 2, .. }]), "{v:?}");
    }

    #[test]
    fn a_corrupt_joint_count_is_reported_and_does_not_panic() {
        let mut s = sample(1, 0.3);
        s.joint_count = 200;
        let v = check(&[ENV], None, &s);
        assert_eq!(v[0], Violation::BadJointCount { count: 200 });
    }
}
