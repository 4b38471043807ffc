//! SI joint-side quantities to and from the drive's and the encoder's wire units.
//!
//! # Conventions
//!
//! - The transmission from motor to joint is a gearbox (`gear_ratio`: motor revolutions per
//!   gearbox output revolution) followed by a cable/pulley stage (`pulley_ratio`: gearbox
//!   output revolutions per joint revolution). The total reduction is
//!   `N = gear_ratio × pulley_ratio` motor revolutions per joint revolution.
//! - The motor angle referred to the joint is `θ = s · 2π · increments / (increments_per_rev · N)`
//!   rad, with `s = -1` if the motor is mounted inverted (positive increments turn the joint
//!   negative), else `+1`; velocities likewise.
//! - Torque is converted through an ideal (lossless) transmission, so that power is the same on
//!   both sides: **joint torque = s · motor torque × gear_ratio × pulley_ratio**.
//! - The drive's torques (target 0x6071, actual 0x6077) are i16 in per mille (‰) of the rated
//!   torque 0x6076 (u32, mN·m, motor side): `motor torque [N·m] = ‰ / 1000 · rated_mNm / 1000`.
//!   Converting to ‰ rounds to nearest, saturates at the i16 range and maps NaN to 0.
//! - The joint encoder is single-turn: a u32 count in `0..counts_per_rev`, `offset` is the count
//!   at q = 0, and q is wrapped into (-π, π]. Counts at or above `counts_per_rev` are an error.
//!
//! Conversions to integers round to nearest and saturate (NaN gives 0); none panics.

use core::f64::consts::{PI, TAU};

/// The unit of the drive's velocity actual value 0x606C.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VelocityUnit {
    /// Position increments per second (CiA 402 with the default factor group).
    IncrementsPerSecond,
    /// Motor revolutions per minute (what many drives use by default).
    RevolutionsPerMinute,
}

/// The rig's mechanical and wire parameters (configuration; see [`Scaling::new`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScalingParams {
    /// Drive position increments per motor revolution (encoder counts × interpolation).
    pub motor_increments_per_rev: u32,
    /// Motor revolutions per gearbox output revolution (> 0).
    pub gear_ratio: f64,
    /// Gearbox output revolutions per joint revolution: the cable/pulley stage (> 0).
    pub pulley_ratio: f64,
    /// The motor turns the joint negative for positive increments.
    pub motor_inverted: bool,
    /// Unit of the velocity actual value 0x606C.
    pub velocity_unit: VelocityUnit,
    /// Rated torque 0x6076 of the motor, mN·m (> 0).
    pub rated_torque_mnm: u32,
    /// Joint encoder counts per joint revolution, 1..=2^32.
    pub encoder_counts_per_rev: u64,
    /// Joint encoder count at q = 0, below `encoder_counts_per_rev`.
    pub encoder_offset: u32,
    /// The joint encoder counts down for positive q.
    pub encoder_inverted: bool,
}

/// Why [`ScalingParams`] are unusable, or a wire value is out of range.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum UnitsError {
    /// `motor_increments_per_rev` is 0.
    #[error("motor increments per revolution must be > 0")]
    ZeroIncrements,
    /// A ratio is not finite and positive, or so extreme that a conversion factor would
    /// overflow or vanish.
    #[error("transmission ratio {0} must be finite and > 0, and give finite, non-zero conversions")]
    BadRatio(f64),
    /// `rated_torque_mnm` is 0.
    #[error("rated torque must be > 0")]
    ZeroRatedTorque,
    /// `encoder_counts_per_rev` is 0 or above 2^32.
    #[error("encoder counts per revolution {0} outside 1..=2^32")]
    BadEncoderResolution(u64),
    /// The encoder offset is not below the resolution.
    #[error("encoder offset {offset} not below counts per revolution {counts_per_rev}")]
    OffsetOutOfRange {
        /// The offset.
        offset: u32,
        /// The resolution.
        counts_per_rev: u64,
    },
    /// An encoder value at or above the resolution.
    #[error("encoder value {counts} not below counts per revolution {counts_per_rev}")]
    EncoderOutOfRange {
        /// The value received.
        counts: u32,
        /// The resolution.
        counts_per_rev: u64,
    },
}

/// Validated conversions for one joint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scaling {
    p: ScalingParams,
    /// Joint rad per motor increment (signed by `motor_inverted`).
    rad_per_increment: f64,
    /// Joint rad/s per unit of 0x606C (signed).
    rad_s_per_velocity_unit: f64,
    /// Motor N·m per ‰.
    nm_per_per_mille: f64,
    /// Joint torque per motor torque: s · N.
    torque_ratio: f64,
    /// Joint rad per encoder count (signed by `encoder_inverted`).
    rad_per_count: f64,
}

fn to_i32(x: f64) -> i32 {
    // `as` saturates and maps NaN to 0.
    x.round() as i32
}

fn to_i16(x: f64) -> i16 {
    x.round() as i16
}

impl Scaling {
    /// Checks `p` and precomputes the factors.
    pub fn new(p: ScalingParams) -> Result<Self, UnitsError> {
        if p.motor_increments_per_rev == 0 {
            return Err(UnitsError::ZeroIncrements);
        }
        for r in [p.gear_ratio, p.pulley_ratio] {
            if !(r.is_finite() && r > 0.0) {
                return Err(UnitsError::BadRatio(r));
            }
        }
        if p.rated_torque_mnm == 0 {
            return Err(UnitsError::ZeroRatedTorque);
        }
        if p.encoder_counts_per_rev == 0 || p.encoder_counts_per_rev > 1 << 32 {
            return Err(UnitsError::BadEncoderResolution(p.encoder_counts_per_rev));
        }
        if u64::from(p.encoder_offset) >= p.encoder_counts_per_rev {
            return Err(UnitsError::OffsetOutOfRange {
                offset: p.encoder_offset,
                counts_per_rev: p.encoder_counts_per_rev,
            });
        }
        let n = p.gear_ratio * p.pulley_ratio;
        if !(n.is_finite() && n > 0.0) {
            return Err(UnitsError::BadRatio(n));
        }
        let s_motor = if p.motor_inverted { -1.0 } else { 1.0 };
        let s_enc = if p.encoder_inverted { -1.0 } else { 1.0 };
        let ipr = f64::from(p.motor_increments_per_rev);
        let rad_per_increment = s_motor * TAU / (ipr * n);
        let rad_s_per_velocity_unit = match p.velocity_unit {
            VelocityUnit::IncrementsPerSecond => rad_per_increment,
            VelocityUnit::RevolutionsPerMinute => s_motor * TAU / (60.0 * n),
        };
        let nm_per_per_mille = f64::from(p.rated_torque_mnm) * 1e-6;
        // A finite, positive N can still be extreme enough (subnormal, or near f64::MAX) that a
        // factor is infinite or zero: every wire value would then read as ±inf or 0.
        let finite_over_wire_range = rad_per_increment.is_normal()
            && rad_s_per_velocity_unit.is_normal()
            && (f64::from(i32::MAX) * rad_per_increment).is_finite()
            && (f64::from(i32::MAX) * rad_s_per_velocity_unit).is_finite()
            && (f64::from(i16::MAX) * nm_per_per_mille * n).is_finite();
        if !finite_over_wire_range {
            return Err(UnitsError::BadRatio(n));
        }
        Ok(Self {
            p,
            rad_per_increment,
            rad_s_per_velocity_unit,
            nm_per_per_mille,
            torque_ratio: s_motor * n,
            rad_per_count: s_enc * TAU / p.encoder_counts_per_rev as f64,
        })
    }

    /// The parameters.
    pub const fn params(&self) -> &ScalingParams {
        &self.p
    }

    /// Total reduction `N = gear_ratio × pulley_ratio`, motor revolutions per joint revolution.
    pub fn reduction(&self) -> f64 {
        self.p.gear_ratio * self.p.pulley_ratio
    }

    /// Motor angle referred to the joint θ, rad, from the position actual value 0x6064.
    pub fn theta_from_increments(&self, increments: i32) -> f64 {
        f64::from(increments) * self.rad_per_increment
    }

    /// Position increments for a motor angle referred to the joint θ, rad.
    pub fn increments_from_theta(&self, theta: f64) -> i32 {
        to_i32(theta / self.rad_per_increment)
    }

    /// Motor velocity referred to the joint, rad/s, from the velocity actual value 0x606C.
    pub fn joint_velocity_from_wire(&self, velocity: i32) -> f64 {
        f64::from(velocity) * self.rad_s_per_velocity_unit
    }

    /// Wire velocity (0x606C units) for a motor velocity referred to the joint, rad/s.
    pub fn wire_velocity_from_joint(&self, omega: f64) -> i32 {
        to_i32(omega / self.rad_s_per_velocity_unit)
    }

    /// Motor torque, N·m, for a torque in ‰ of rated torque (0x6071 / 0x6077).
    pub fn motor_torque_from_per_mille(&self, per_mille: i16) -> f64 {
        f64::from(per_mille) * self.nm_per_per_mille
    }

    /// Target torque in ‰ of rated torque for a motor torque, N·m (rounded, saturating, NaN
    /// to 0).
    pub fn per_mille_from_motor_torque(&self, torque_nm: f64) -> i16 {
        if torque_nm.is_nan() {
            return 0;
        }
        to_i16(torque_nm / self.nm_per_per_mille)
    }

    /// Joint-side torque for a motor torque (ideal transmission): `s · τ_m · N`.
    pub fn joint_torque_from_motor(&self, motor_nm: f64) -> f64 {
        motor_nm * self.torque_ratio
    }

    /// Motor torque for a joint-side torque (ideal transmission): `s · τ_j / N`.
    pub fn motor_torque_from_joint(&self, joint_nm: f64) -> f64 {
        joint_nm / self.torque_ratio
    }

    /// Joint-side torque, N·m, for a drive torque in ‰.
    pub fn joint_torque_from_per_mille(&self, per_mille: i16) -> f64 {
        self.joint_torque_from_motor(self.motor_torque_from_per_mille(per_mille))
    }

    /// Drive target torque in ‰ for a joint-side torque, N·m (rounded, saturating, NaN to 0).
    pub fn per_mille_from_joint_torque(&self, joint_nm: f64) -> i16 {
        self.per_mille_from_motor_torque(self.motor_torque_from_joint(joint_nm))
    }

    /// The drive's max torque 0x6072 (UNSIGNED16, ‰ of rated torque) for a joint-side limit,
    /// N·m: its magnitude referred to the motor, rounded down so that the drive limits at or
    /// below it. `None` if that is below 1 ‰ or above 65535 ‰.
    pub fn max_torque_per_mille(&self, joint_nm: f64) -> Option<u16> {
        let pm = (self.motor_torque_from_joint(joint_nm).abs() / self.nm_per_per_mille).floor();
        (pm.is_finite() && (1.0..=f64::from(u16::MAX)).contains(&pm)).then_some(pm as u16)
    }

    /// Joint angle q, rad in (-π, π], from the joint encoder's single-turn value.
    pub fn q_from_encoder(&self, counts: u32) -> Result<f64, UnitsError> {
        let cpr = self.p.encoder_counts_per_rev;
        let c = u64::from(counts);
        if c >= cpr {
            return Err(UnitsError::EncoderOutOfRange { counts, counts_per_rev: cpr });
        }
        // distance from the offset, wrapped into (-cpr/2, cpr/2]
        let d = (c + cpr - u64::from(self.p.encoder_offset)) % cpr;
        let d = if d > cpr / 2 { d as i64 - cpr as i64 } else { d as i64 };
        let q = d as f64 * self.rad_per_count;
        // an inverted encoder maps +π to -π: keep the interval half-open at -π; the half turn
        // itself may round one ulp past π (cpr/2 · 2π/cpr), found by the fuzz target
        Ok(if q <= -PI { q + TAU } else { q }.min(PI))
    }

    /// The joint encoder value for a joint angle q, rad (any q; it is wrapped, NaN gives
    /// the offset).
    pub fn encoder_from_q(&self, q: f64) -> u32 {
        let cpr = self.p.encoder_counts_per_rev;
        let turns = (q / self.rad_per_count) / cpr as f64; // signed, in counts / cpr
        let frac = turns.rem_euclid(1.0); // [0, 1]; NaN stays NaN
        let c = ((frac * cpr as f64).round() as u64) % cpr; // NaN -> 0
        ((c + u64::from(self.p.encoder_offset)) % cpr) as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn params() -> ScalingParams {
        ScalingParams {
            motor_increments_per_rev: 4096,
            gear_ratio: 50.0,
            pulley_ratio: 2.0,
            motor_inverted: false,
            velocity_unit: VelocityUnit::IncrementsPerSecond,
            rated_torque_mnm: 200,
            encoder_counts_per_rev: 1 << 17,
            encoder_offset: 1000,
            encoder_inverted: false,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()))
    }

    /// The half turn reads +π, not one ulp past it (the fuzz target's finding: 50 of 100 counts
    /// with a pulley ratio that made the product round up).
    #[test]
    fn half_turn_stays_inside_the_interval() {
        for cpr in [100u64, 131072, 4096, 3] {
            for inverted in [false, true] {
                let p = ScalingParams {
                    encoder_counts_per_rev: cpr,
                    encoder_offset: 0,
                    encoder_inverted: inverted,
                    ..params()
                };
                let s = Scaling::new(p).unwrap();
                for c in 0..cpr.min(4096) as u32 {
                    let q = s.q_from_encoder(c).unwrap();
                    assert!(q > -PI && q <= PI, "{c}/{cpr} (inverted {inverted}): {q}");
                }
            }
        }
    }

    #[test]
    fn rejects_bad_params() {
        let bad = |f: fn(&mut ScalingParams)| {
            let mut p = params();
            f(&mut p);
            Scaling::new(p).unwrap_err()
        };
        assert_eq!(bad(|p| p.motor_increments_per_rev = 0), UnitsError::ZeroIncrements);
        assert_eq!(bad(|p| p.gear_ratio = 0.0), UnitsError::BadRatio(0.0));
        assert!(matches!(bad(|p| p.pulley_ratio = f64::NAN), UnitsError::BadRatio(_)));
        assert_eq!(bad(|p| p.gear_ratio = f64::INFINITY), UnitsError::BadRatio(f64::INFINITY));
        // each ratio is fine, their product overflows
        let huge = |p: &mut ScalingParams| {
            p.gear_ratio = 1e200;
            p.pulley_ratio = 1e200;
        };
        assert!(matches!(bad(huge), UnitsError::BadRatio(_)));
        // Found by tests/fuzz (can_frames): a product that is finite and positive but subnormal
        // made every position read as -inf; one near f64::MAX made it read as 0.
        let tiny = |p: &mut ScalingParams| {
            p.gear_ratio = 8.854494587438971e-159;
            p.pulley_ratio = 8.854494587438971e-159;
        };
        assert!(matches!(bad(tiny), UnitsError::BadRatio(_)));
        assert!(matches!(bad(|p| p.gear_ratio = 1e305), UnitsError::BadRatio(_)));
        assert!(matches!(bad(|p| p.gear_ratio = 1e-310), UnitsError::BadRatio(_)));
        assert_eq!(bad(|p| p.rated_torque_mnm = 0), UnitsError::ZeroRatedTorque);
        assert_eq!(bad(|p| p.encoder_counts_per_rev = 0), UnitsError::BadEncoderResolution(0));
        assert!(matches!(bad(|p| p.encoder_counts_per_rev = (1 << 32) + 1), UnitsError::BadEncoderResolution(_)));
        assert!(matches!(bad(|p| p.encoder_offset = 1 << 17), UnitsError::OffsetOutOfRange { .. }));
    }

    #[test]
    fn motor_side_conversions() {
        let s = Scaling::new(params()).unwrap();
        assert_eq!(s.reduction(), 100.0);
        // one motor revolution = 1/100 joint revolution
        assert!(close(s.theta_from_increments(4096), TAU / 100.0));
        assert_eq!(s.increments_from_theta(TAU), 409_600);
        assert!(close(s.joint_velocity_from_wire(-4096), -TAU / 100.0));
        let rpm =
            Scaling::new(ScalingParams { velocity_unit: VelocityUnit::RevolutionsPerMinute, ..params() }).unwrap();
        assert!(close(rpm.joint_velocity_from_wire(6000), TAU)); // 100 motor rev/s = 1 joint rev/s
        assert_eq!(rpm.wire_velocity_from_joint(TAU), 6000);
        let inv = Scaling::new(ScalingParams { motor_inverted: true, ..params() }).unwrap();
        assert!(close(inv.theta_from_increments(4096), -TAU / 100.0));
        assert_eq!(inv.increments_from_theta(TAU), -409_600);
        // saturation, NaN
        assert_eq!(s.increments_from_theta(1e30), i32::MAX);
        assert_eq!(s.increments_from_theta(-1e30), i32::MIN);
        assert_eq!(s.increments_from_theta(f64::NAN), 0);
    }

    #[test]
    fn torque_conversions() {
        let s = Scaling::new(params()).unwrap(); // rated 0.2 N·m, N = 100
        assert!(close(s.motor_torque_from_per_mille(1000), 0.2));
        assert!(close(s.motor_torque_from_per_mille(-500), -0.1));
        assert_eq!(s.per_mille_from_motor_torque(0.2), 1000);
        assert_eq!(s.per_mille_from_motor_torque(0.00011), 1); // 0.55 ‰ rounds to 1
        assert_eq!(s.per_mille_from_motor_torque(f64::NAN), 0);
        assert_eq!(s.per_mille_from_motor_torque(f64::INFINITY), i16::MAX);
        assert_eq!(s.per_mille_from_motor_torque(-1e9), i16::MIN);
        // joint = motor × gear × pulley
        assert!(close(s.joint_torque_from_motor(0.2), 20.0));
        assert!(close(s.joint_torque_from_per_mille(1000), 20.0));
        assert_eq!(s.per_mille_from_joint_torque(20.0), 1000);
        assert_eq!(s.per_mille_from_joint_torque(-10.0), -500);
        assert_eq!(s.per_mille_from_joint_torque(f64::NAN), 0);
        let inv = Scaling::new(ScalingParams { motor_inverted: true, ..params() }).unwrap();
        assert_eq!(inv.per_mille_from_joint_torque(20.0), -1000);
        assert!(close(inv.joint_torque_from_per_mille(-1000), 20.0));
    }

    #[test]
    fn encoder_conversions() {
        let s = Scaling::new(params()).unwrap();
        let cpr = 1u32 << 17;
        assert_eq!(s.q_from_encoder(1000), Ok(0.0));
        assert!(close(s.q_from_encoder(1000 + cpr / 4).unwrap(), PI / 2.0));
        assert!(close(s.q_from_encoder(1000 + cpr / 2).unwrap(), PI)); // +π, not -π
        assert!(close(s.q_from_encoder(999).unwrap(), -TAU / f64::from(cpr))); // wraps below offset
        assert_eq!(
            s.q_from_encoder(cpr),
            Err(UnitsError::EncoderOutOfRange { counts: cpr, counts_per_rev: u64::from(cpr) })
        );
        assert_eq!(s.encoder_from_q(0.0), 1000);
        assert_eq!(s.encoder_from_q(-TAU / f64::from(cpr)), 999);
        assert_eq!(s.encoder_from_q(TAU), 1000);
        assert_eq!(s.encoder_from_q(f64::NAN), 1000);
        assert_eq!(s.encoder_from_q(f64::INFINITY), 1000);
        let inv = Scaling::new(ScalingParams { encoder_inverted: true, ..params() }).unwrap();
        assert!(close(inv.q_from_encoder(1000 + cpr / 4).unwrap(), -PI / 2.0));
        assert!(close(inv.q_from_encoder(1000 + cpr / 2).unwrap(), PI));
        // full 32-bit single turn
        let full =
            Scaling::new(ScalingParams { encoder_counts_per_rev: 1 << 32, encoder_offset: 0, ..params() }).unwrap();
        assert!(close(full.q_from_encoder(u32::MAX).unwrap(), -TAU / 2f64.powi(32)));
        assert_eq!(full.encoder_from_q(-TAU / 2f64.powi(32)), u32::MAX);
    }

    fn any_params() -> impl Strategy<Value = ScalingParams> {
        (
            1u32..=1 << 24,
            0.1f64..500.0,
            0.1f64..10.0,
            any::<bool>(),
            any::<bool>(),
            1u32..=100_000,
            1u64..=1 << 32,
            any::<u32>(),
            any::<bool>(),
        )
            .prop_map(|(ipr, g, pl, mi, rpm, rated, cpr, off, ei)| ScalingParams {
                motor_increments_per_rev: ipr,
                gear_ratio: g,
                pulley_ratio: pl,
                motor_inverted: mi,
                velocity_unit: if rpm { VelocityUnit::RevolutionsPerMinute } else { VelocityUnit::IncrementsPerSecond },
                rated_torque_mnm: rated,
                encoder_counts_per_rev: cpr,
                encoder_offset: (u64::from(off) % cpr) as u32,
                encoder_inverted: ei,
            })
    }

    proptest! {
        #[test]
        fn wire_to_si_to_wire_roundtrips(p in any_params(), inc in any::<i32>(), vel in any::<i32>(),
                                         pm in any::<i16>(), enc in any::<u32>()) {
            let s = Scaling::new(p).unwrap();
            prop_assert_eq!(s.increments_from_theta(s.theta_from_increments(inc)), inc);
            prop_assert_eq!(s.wire_velocity_from_joint(s.joint_velocity_from_wire(vel)), vel);
            prop_assert_eq!(s.per_mille_from_motor_torque(s.motor_torque_from_per_mille(pm)), pm);
            prop_assert_eq!(s.per_mille_from_joint_torque(s.joint_torque_from_per_mille(pm)), pm);
            let enc = (u64::from(enc) % p.encoder_counts_per_rev) as u32;
            let q = s.q_from_encoder(enc).unwrap();
            prop_assert!(q > -PI && q <= PI + 1e-12, "q {}", q);
            prop_assert_eq!(s.encoder_from_q(q), enc);
        }

        #[test]
        fn si_to_wire_to_si_is_within_one_step(p in any_params(), theta in -100.0f64..100.0,
                                              tau in -50.0f64..50.0, q in -10.0f64..10.0) {
            let s = Scaling::new(p).unwrap();
            let step = s.theta_from_increments(1).abs();
            prop_assert!((s.theta_from_increments(s.increments_from_theta(theta)) - theta).abs() <= 0.5 * step + 1e-12
                || s.increments_from_theta(theta).checked_abs().is_none_or(|a| a == i32::MAX));
            let tstep = s.joint_torque_from_per_mille(1).abs();
            let pm = s.per_mille_from_joint_torque(tau);
            if pm > i16::MIN && pm < i16::MAX {
                prop_assert!((s.joint_torque_from_per_mille(pm) - tau).abs() <= 0.5 * tstep + 1e-9);
            }
            let qstep = TAU / p.encoder_counts_per_rev as f64;
            let back = s.q_from_encoder(s.encoder_from_q(q)).unwrap();
            let err = (back - q).rem_euclid(TAU);
            prop_assert!(err.min(TAU - err) <= 0.5 * qstep + 1e-9, "q {} back {}", q, back);
        }

        #[test]
        fn never_panics(p in any_params(), x in any::<f64>(), c in any::<u32>()) {
            let s = Scaling::new(p).unwrap();
            let _ = (s.increments_from_theta(x), s.wire_velocity_from_joint(x),
                     s.per_mille_from_motor_torque(x), s.per_mille_from_joint_torque(x),
                     s.encoder_from_q(x), s.q_from_encoder(c));
            prop_assert!(u64::from(s.encoder_from_q(x)) < p.encoder_counts_per_rev);
        }
    }
}
