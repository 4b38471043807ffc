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
    /// Largest |q̇| between successive fresh readings, rad/s.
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

/// One joint's last fresh reading: the angle and its cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Reading {
    sequence: u64,
    monotonic_ns: u64,
    q: f64,
}

/// Each joint's last fresh reading of one exod session, for the velocity check. A held reading
/// (`JOINT_FLAG_HELD`: exod's measurement missed its cycle and it repeats the last one) is not a
/// measurement of where the knee is: the velocity is taken from the last fresh reading over the
/// time since, as exod's own monitor does. Consecutive samples would read 0 while the reading is
/// held and then the whole motion of the hold in one period when it comes back (40 held cycles:
/// 40 times the real speed), a breach that latches the supervisor on a knee that moved slowly.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LastReadings {
    session: u64,
    joints: [Option<Reading>; MAX_JOINTS],
}

impl LastReadings {
    /// Takes in `sample`'s fresh, finite readings (a new session starts afresh).
    pub fn record(&mut self, sample: &StateSample) {
        if sample.session != self.session {
            *self = LastReadings { session: sample.session, ..LastReadings::default() };
        }
        for (slot, j) in self.joints.iter_mut().zip(sample.joints()) {
            if !j.is_held() && j.q.is_finite() {
                *slot = Some(Reading { sequence: sample.sequence, monotonic_ns: sample.monotonic_ns, q: j.q });
            }
        }
    }

    /// Joint `i`'s last fresh reading before `sample` in its session (smaller sequence, earlier
    /// time).
    fn before(&self, sample: &StateSample, i: usize) -> Option<Reading> {
        self.joints.get(i).copied().flatten().filter(|r| {
            sample.session == self.session && r.sequence < sample.sequence && r.monotonic_ns < sample.monotonic_ns
        })
    }
}

/// Checks `sample` against `envelopes` (entry *i* for joint *i*; joints beyond the list use
/// the last entry; an empty list checks nothing). The velocity of a fresh reading is checked
/// against the joint's last fresh reading of the same exod session in `last` (none: not
/// checked); a held reading's is not. Returns every violation found, in joint order.
pub fn check(envelopes: &[Envelope], last: &LastReadings, sample: &StateSample) -> Vec<Violation> {
    let mut out = Vec::new();
    if usize::from(sample.joint_count) > MAX_JOINTS {
        out.push(Violation::BadJointCount { count: sample.joint_count });
    }
    let Some(last_env) = envelopes.last() else {
        return out;
    };
    for (i, j) in sample.joints().iter().enumerate() {
        let env = envelopes.get(i).unwrap_or(last_env);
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
        if let Some(r) = last.before(sample, i).filter(|_| !j.is_held()) {
            let velocity = (j.q - r.q) / ((sample.monotonic_ns - r.monotonic_ns) as f64 * 1e-9);
            if velocity.abs() > env.max_velocity {
                out.push(Violation::Velocity { joint: i, velocity, max: env.max_velocity });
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

    const NONE: LastReadings = LastReadings { session: 0, joints: [None; MAX_JOINTS] };

    fn after(s: &StateSample) -> LastReadings {
        let mut last = LastReadings::default();
        last.record(s);
        last
    }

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
        assert_eq!(check(&[ENV], &NONE, &a), vec![]);
        assert_eq!(check(&[ENV], &after(&a), &b), vec![]);
    }

    #[test]
    fn range_of_motion_is_checked_on_both_sides() {
        assert!(matches!(check(&[ENV], &NONE, &sample(1, 1.6))[..], [Violation::RangeOfMotion { joint: 0, .. }]));
        assert!(matches!(check(&[ENV], &NONE, &sample(1, -0.2))[..], [Violation::RangeOfMotion { .. }]));
        assert_eq!(check(&[ENV], &NONE, &sample(1, 1.5)), vec![], "the limit itself is allowed");
    }

    #[test]
    fn velocity_comes_from_consecutive_samples_of_one_session() {
        let a = sample(10, 0.3);
        let fast = sample(11, 0.305); // 5 rad/s
        let v = check(&[ENV], &after(&a), &fast);
        match v[..] {
            [Violation::Velocity { joint: 0, velocity, max }] => {
                assert!((velocity - 5.0).abs() < 1e-9);
                assert_eq!(max, 3.0);
            }
            _ => panic!("{v:?}"),
        }
        // Over a gap of 4 samples the same step is 1 rad/s: fine.
        let later = sample(15, 0.305);
        assert_eq!(check(&[ENV], &after(&a), &later), vec![]);
        // A restarted exod (sequence back to 1): no velocity across sessions.
        let restarted = sample(1, 1.0);
        assert_eq!(check(&[ENV], &after(&a), &restarted), vec![]);
    }

    /// 40 held readings while the knee moves at 2 rad/s (under the 3 rad/s limit), then a fresh
    /// one: checked against consecutive samples it read 80 rad/s.
    #[test]
    fn velocity_is_measured_from_the_last_fresh_reading_across_held_ones() {
        let mut last = LastReadings::default();
        let fresh = sample(100, 0.3);
        last.record(&fresh);
        let mut prev = fresh;
        for k in 1..=40 {
            let mut held = sample(100 + k, 0.3);
            held.joints[0].flags |= exo_ipc_types::JOINT_FLAG_HELD;
            assert_eq!(check(&[ENV], &last, &held), vec![], "a held reading has no velocity of its own");
            last.record(&held);
            prev = held;
        }
        let back = sample(141, 0.3 + 2.0 * 0.041);
        assert_eq!(check(&[ENV], &last, &back), vec![], "2 rad/s over the 41 ms since the last fresh reading");
        // Read as if the last held sample had measured the knee (the consecutive-sample view):
        prev.joints[0].flags = 0;
        let v = check(&[ENV], &after(&prev), &back);
        assert!(matches!(v[..], [Violation::Velocity { velocity, .. }] if velocity > 80.0), "{v:?}");
        // A fast knee is still caught across the hold.
        let fast = sample(141, 0.3 + 4.0 * 0.041);
        assert!(matches!(check(&[ENV], &last, &fast)[..], [Violation::Velocity { .. }]));
        // Another session (exod restarted): no velocity from the old one's readings.
        let mut other = sample(141, 1.0);
        other.session = 7;
        assert_eq!(check(&[ENV], &last, &other), vec![]);
    }

    #[test]
    fn motor_torque_interaction_torque_and_deflection() {
        let mut s = sample(1, 0.3);
        s.joints[0].torque_command = -15.5;
        assert!(matches!(check(&[ENV], &NONE, &s)[..], [Violation::MotorTorque { .. }]));

        let mut s = sample(1, 0.3);
        s.joints[0].theta = 0.3 + 0.15; // K·δ = 15 N·m > 10, δ = 0.15 < 0.2
        assert!(matches!(check(&[ENV], &NONE, &s)[..], [Violation::InteractionTorque { .. }]));

        let mut s = sample(1, 0.3);
        s.joints[0].theta = 0.3 - 0.25; // both: |K·δ| = 25 N·m and |δ| = 0.25 rad
        let v = check(&[ENV], &NONE, &s);
        assert!(matches!(v[..], [Violation::InteractionTorque { .. }, Violation::Deflection { .. }]), "{v:?}");
        assert!(v[1].to_string().contains("encoder plausibility"), "{}", v[1]);
    }

    #[test]
    fn non_finite_values_are_violations_and_never_pass() {
        let mut s = sample(1, f64::NAN);
        s.joints[0].torque_command = f64::INFINITY;
        let v = check(&[ENV], &NONE, &s);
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
        let v = check(&[ENV, tight], &NONE, &s);
        assert!(matches!(v[..], [Violation::RangeOfMotion { joint: 2, .. }]), "{v:?}");
    }

    #[test]
    fn a_corrupt_joint_count_is_reported_and_does_not_panic() {
        let mut s = sample(1, 0.3);
        s.joint_count = 200;
        let v = check(&[ENV], &NONE, &s);
        assert_eq!(v[0], Violation::BadJointCount { count: 200 });
    }
}
