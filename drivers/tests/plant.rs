//! The simulated knee (eq. 1) and the simulated rig.

use exo_drivers::plant::{
    CableParams, EncoderParams, LinkParams, LoadParams, MotorParams, Plant, PlantParams, SpringParams,
};
use exo_drivers::sim::SimRig;
use exo_drivers::{JointReading, Rig};

fn params() -> PlantParams {
    PlantParams {
        motor: MotorParams { inertia: 2.2e-3, damping: 0.2 },
        spring: SpringParams { stiffness: 114.59 },
        cable: CableParams {
            preload: 40.0,
            pulley_radius: 0.03,
            friction_coefficient: 0.08,
            curvature: std::f64::consts::FRAC_PI_2,
            friction_smoothing: 0.02,
            backlash: 0.000873,
        },
        link: LinkParams { mass: 2.0, com_distance: 0.22, inertia_com: 0.012 },
        encoders: EncoderParams { joint_counts_per_rev: 131072.0, motor_counts_per_rev: 122880.0 },
        substeps: 5,
        actuation_delay_periods: 1,
    }
}

/// A knee started in static equilibrium at 20° and held by the torque that balances gravity
/// through the spring stays there.
#[test]
fn static_equilibrium_holds() {
    let p = params();
    let q0 = 20f64.to_radians();
    let mut plant = Plant::new(p, LoadParams::default(), q0);
    let hold = p.gravity_torque_max(&LoadParams::default()) * q0.sin();
    for _ in 0..1000 {
        plant.advance(hold, 1e-3);
    }
    let t = plant.truth(hold);
    assert!((t.q - q0).abs() < 1e-6 && t.dq.abs() < 1e-5, "q moved to {} (dq {})", t.q, t.dq);
    assert!((t.spring_torque - hold).abs() < 1e-6);
}

/// Without friction or damping, RK4 keeps the energy of a free oscillation: after 10 s the
/// total energy is within 0.1 % of the start.
#[test]
fn free_oscillation_conserves_energy() {
    let mut p = params();
    p.motor.damping = 0.0;
    p.cable.friction_coefficient = 0.0;
    p.cable.backlash = 0.0;
    let load = LoadParams::default();
    let mut plant = Plant::new(p, load, 0.3);
    let energy = |pl: &Plant| {
        let t = pl.truth(0.0);
        let m = pl.link_inertia();
        let g = p.gravity_torque_max(&load);
        0.5 * p.motor.inertia * t.dtheta * t.dtheta
            + 0.5 * m * t.dq * t.dq
            + 0.5 * p.spring.stiffness * (t.theta - t.q).powi(2)
            + g * (1.0 - t.q.cos())
    };
    let e0 = energy(&plant);
    for _ in 0..10_000 {
        plant.advance(0.0, 1e-3);
    }
    let e1 = energy(&plant);
    assert!(((e1 - e0) / e0).abs() < 1e-3, "energy {e0} -> {e1}");
}

/// The encoders report whole counts: the joint angle comes back on its 2π/131072 grid.
#[test]
fn encoders_quantise() {
    let p = params();
    let plant = Plant::new(p, LoadParams::default(), 0.123456789);
    let (q, theta) = plant.encoders();
    let qs = core::f64::consts::TAU / p.encoders.joint_counts_per_rev;
    let ts = core::f64::consts::TAU / p.encoders.motor_counts_per_rev;
    assert!(((q / qs) - (q / qs).round()).abs() < 1e-6);
    assert!(((theta / ts) - (theta / ts).round()).abs() < 1e-6);
    assert!((q - 0.123456789).abs() <= qs);
}

/// A torque written in one cycle acts in the next (the drive latches at SYNC), nothing acts
/// while disabled, and disabling discards what was queued.
#[test]
fn sim_rig_applies_torque_one_cycle_later() {
    let mut rig = SimRig::new(vec![Plant::new(params(), LoadParams::default(), 0.0)], 1e-3, 1);
    let mut r = [JointReading::default()];
    rig.set_enabled(true).unwrap();
    rig.begin_cycle().unwrap();
    rig.write(&[1.0]).unwrap();
    rig.begin_cycle().unwrap();
    rig.read(&mut r).unwrap();
    assert_eq!(r[0].torque_actual, 0.0, "not yet");
    rig.write(&[2.0]).unwrap();
    rig.begin_cycle().unwrap();
    rig.read(&mut r).unwrap();
    assert_eq!(r[0].torque_actual, 1.0);
    rig.set_enabled(false).unwrap();
    rig.begin_cycle().unwrap();
    rig.read(&mut r).unwrap();
    assert_eq!(r[0].torque_actual, 0.0);
    rig.set_enabled(true).unwrap();
    rig.begin_cycle().unwrap();
    rig.read(&mut r).unwrap();
    assert_eq!(r[0].torque_actual, 0.0, "the queued 2.0 was discarded at disable");
    rig.write(&[f64::NAN]).unwrap();
    rig.begin_cycle().unwrap();
    rig.begin_cycle().unwrap();
    rig.read(&mut r).unwrap();
    assert_eq!(r[0].torque_actual, 0.0, "NaN never reaches the plant");
}

/// Invalid parameters are named.
#[test]
fn validation_names_the_parameter() {
    let mut p = params();
    p.spring.stiffness = -1.0;
    assert_eq!(p.validate(), Err("spring.stiffness must be > 0"));
    let mut p = params();
    p.substeps = 0;
    assert!(p.validate().unwrap_err().starts_with("substeps"));
}

/// A disturbance profile started late acts exactly as the same profile started at t = 0,
/// shifted: the CAN emulator starts it at the drive's first enable.
#[test]
fn disturbances_can_start_late() {
    use exo_drivers::plant::Disturbance;
    let w2 = Disturbance::PaperProfile { amplitude: 0.066 };
    let mut early = Plant::new(params(), LoadParams::default(), 0.0);
    early.w2 = w2;
    let mut late = early;
    late.w2 = w2;
    let hold = 2.0;
    for _ in 0..2000 {
        late.advance(0.0, 1e-3);
    }
    // Both at rest at q = 0 with no torque: equal states, only the clocks differ.
    late.start_disturbances_now();
    for _ in 0..8000 {
        early.advance(hold, 1e-3);
        late.advance(hold, 1e-3);
    }
    let (e, l) = (early.truth(hold), late.truth(hold));
    assert!((e.q - l.q).abs() < 1e-12 && (e.theta - l.theta).abs() < 1e-12, "{e:?} vs {l:?}");
    // And the profile did act (the 5 s step is inside the 8 s).
    let mut none = Plant::new(params(), LoadParams::default(), 0.0);
    for _ in 0..8000 {
        none.advance(hold, 1e-3);
    }
    assert!((none.truth(hold).theta - e.theta).abs() > 1e-6);
}
