//! The nominal model the controller is designed on (paper eqs. 2, 3, generalised).

/// What the controller takes as known about the plant; everything else is lumped into the
/// disturbances d1 and d2 that the observers estimate.
///
/// The paper normalises eq. 2 as ẋ2 = x3 + d1 and eq. 3 as ẋ4 = J⁻¹τ + d2, which is
/// `b1 = 1, a3 = 0`. On a physical shank K/M is far from 1 s⁻², so then d1 carries
/// (K/M − 1)·x3 and d2 carries −(K/J + K/M)·x3: large, fast terms that the observers must
/// differentiate out of quantised encoder data. The physical choice `b1 = K/M`,
/// `a3 = K/J + K/M` moves the known linear spring coupling into the model, so that d1 is just
/// gravity, load and the link-side disturbance over M, and d2 is motor damping, cable friction
/// and the matched disturbance over J: slow, bounded signals the observers can follow.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NominalModel {
    /// Motor-side inertia J referred to the joint, kg·m² (eq. 13's J).
    pub inertia_motor: f64,
    /// Nominal input gain b1 in ẋ2 = b1·x3 + d1, s⁻².
    pub b1: f64,
    /// Nominal spring coupling a3 in ẋ4 = J⁻¹τ − a3·x3 + d2, s⁻².
    pub a3: f64,
}

impl NominalModel {
    /// The paper's normalisation: b1 = 1, a3 = 0 (eqs. 2, 3 as printed).
    pub fn paper(inertia_motor: f64) -> Self {
        Self { inertia_motor, b1: 1.0, a3: 0.0 }
    }

    /// The physical model of eq. 1 linearised: b1 = K/M, a3 = K/J + K/M.
    pub fn physical(inertia_motor: f64, stiffness: f64, link_inertia: f64) -> Self {
        Self { inertia_motor, b1: stiffness / link_inertia, a3: stiffness / inertia_motor + stiffness / link_inertia }
    }
}

/// What the controller takes as known about the drive between its torque request and the
/// torque that acts: a CiA 402 drive latches the target at a later SYNC, puts it on its torque
/// grid (‰ of the rated torque) and delivers it through its current loop. The anti-windup of
/// [`crate::sosmcc`] needs this to tell a limit that acted from a torque still on its way.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActuatorModel {
    /// Control periods between the request and the period over which the drive holds it
    /// (the drive latches at the next SYNC: 1).
    pub delay_periods: u32,
    /// The drive's torque resolution, N·m (0: none).
    pub torque_quantum: f64,
    /// Time constant of the drive's current loop, s (0: none).
    pub torque_lag: f64,
}

impl ActuatorModel {
    /// An ideal actuator: the torque requested in one period acts, exactly, in the next.
    pub const IDEAL: ActuatorModel = ActuatorModel { delay_periods: 1, torque_quantum: 0.0, torque_lag: 0.0 };

    /// Most periods of delay the controllers model (the request history is this long).
    pub const MAX_DELAY_PERIODS: u32 = 6;
}

impl Default for ActuatorModel {
    fn default() -> Self {
        Self::IDEAL
    }
}
