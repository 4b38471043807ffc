//! The simulated knee (eq. 1) and the simulated rig.

use exo_drivers::plant::{
    CableParams, Disturbance, DriveParams, EncoderParams, LinkParams, LoadParams, MotorParams, Plant, PlantParams,
    SpringParams,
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
        encoders: EncoderParams {
            joint_counts_per_rev: 131072.0,
            motor_counts_per_rev: 122880.0,
            joint_noise_counts: 0.0,
            motor_noise_counts: 0.0,
        },
        drive: DriveParams::default(),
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

/// The encoders report whole counts, rounded (not floored): the joint angle comes back on its
/// 2π/131072 grid within half a count, on both sides of zero.
#[test]
fn encoders_quantise_by_rounding() {
    let p = params();
    let qs = core::f64::consts::TAU / p.encoders.joint_counts_per_rev;
    let ts = core::f64::consts::TAU / p.encoders.motor_counts_per_rev;
    for q0 in [0.123456789, -0.123456789, 0.4 * qs, -0.4 * qs, 0.6 * qs] {
        let plant = Plant::new(p, LoadParams::default(), q0);
        let (q, theta) = plant.encoders();
        assert!(((q / qs) - (q / qs).round()).abs() < 1e-6);
        assert!(((theta / ts) - (theta / ts).round()).abs() < 1e-6);
        assert!((q - q0).abs() <= 0.5 * qs + 1e-15, "{q0}: {q}");
    }
    // 0.4 of a count rounds to 0, 0.6 to one count (floor would give 0 for both, -1 below zero).
    assert_eq!(Plant::new(p, LoadParams::default(), 0.4 * qs).encoders().0, 0.0);
    assert_eq!(Plant::new(p, LoadParams::default(), -0.4 * qs).encoders().0, 0.0);
    assert!((Plant::new(p, LoadParams::default(), 0.6 * qs).encoders().0 - qs).abs() < 1e-15);
}

/// The encoders' noise has the configured standard deviation (in counts), is drawn once per
/// period (two reads of one period agree) and repeats for a seed.
#[test]
fn encoder_noise_has_its_sigma_and_repeats() {
    let p = params().with_encoder_noise(3.0);
    let count = core::f64::consts::TAU / p.encoders.joint_counts_per_rev;
    let mut plant = Plant::new(p, LoadParams::default(), 0.0);
    let mut again = plant;
    let (mut sum, mut sq, n) = (0.0, 0.0, 20_000);
    for _ in 0..n {
        plant.advance(0.0, 1e-3);
        again.advance(0.0, 1e-3);
        assert_eq!(plant.sensed(), plant.sensed());
        assert_eq!(plant.sensed(), again.sensed());
        let e = (plant.sensed().0 - plant.truth(0.0).q) / count;
        sum += e;
        sq += e * e;
    }
    let sigma = (sq / n as f64 - (sum / n as f64).powi(2)).sqrt();
    assert!((sigma - 3.0).abs() < 0.1, "sigma {sigma} counts");
    let mut other = Plant::new(p, LoadParams::default(), 0.0);
    other.seed_noise(99);
    other.advance(0.0, 1e-3);
    let mut first = Plant::new(p, LoadParams::default(), 0.0);
    first.advance(0.0, 1e-3);
    assert_ne!(other.sensed(), first.sensed());
}

/// The cable's friction is its Coulomb level 2Frμκ while both cables are taut and grows with
/// the transmitted torque past 2rF (the capstan law).
#[test]
fn cable_friction_grows_with_tension() {
    let c = params().cable;
    let rest = c.coulomb();
    assert!((c.friction(0.0) - rest).abs() < 1e-12);
    assert!((c.friction(2.0) - rest).abs() < 1e-12, "both taut below 2rF = 2.4 N·m");
    let at8 = c.friction(8.0);
    assert!((at8 - c.friction_coefficient * c.curvature * 8.0).abs() < 1e-12);
    assert!(at8 > 3.0 * rest, "{at8} vs {rest}");
    assert_eq!(c.friction(-8.0), at8);
}

/// The drive's current loop is a first-order lag: after one time constant of a step the motor
/// torque is at 1 − 1/e of it, and the simulated rig reports it on the drive's torque grid.
#[test]
fn drive_lag_and_torque_grid() {
    let mut p = params();
    p.drive = DriveParams { torque_lag_s: 5e-4, torque_quantum_nm: 0.0075 };
    let mut plant = Plant::new(p, LoadParams::default(), 0.0);
    plant.advance(1.0, 5e-4);
    let tau = plant.motor_torque();
    assert!((tau - (1.0 - (-1.0f64).exp())).abs() < 1e-3, "{tau}");
    let mut rig = SimRig::new(vec![Plant::new(p, LoadParams::default(), 0.0)], 1e-3, 1);
    let mut r = [JointReading::default()];
    rig.set_enabled(true).unwrap();
    rig.write(&[1.004]).unwrap();
    // Latched one period later, then through the 0.5 ms lag: settled to the grid after 6 ms.
    for _ in 0..6 {
        rig.begin_cycle().unwrap();
        rig.write(&[1.004]).unwrap();
    }
    rig.read(&mut r).unwrap();
    assert!((rig.applied(0) - 1.005).abs() < 1e-12, "the target on the 7.5 mN·m grid: {}", rig.applied(0));
    let steps = r[0].torque_actual / 0.0075;
    assert!((steps - steps.round()).abs() < 1e-9, "reported on the grid: {}", r[0].torque_actual);
    assert!((r[0].torque_actual - 1.005).abs() <= 0.0075, "{}", r[0].torque_actual);
}

/// The spasticity model resists motion, grows with speed, is bounded and starts at 5 s.
#[test]
fn spasticity_resists_motion() {
    let d = Disturbance::Spasticity { peak: 2.0, velocity_scale: 0.1 };
    assert_eq!(d.at(4.9, 1.0), 0.0);
    assert!(d.at(6.0, 0.05) < 0.0 && d.at(6.0, -0.05) > 0.0);
    assert!(d.at(6.0, 0.2).abs() > d.at(6.0, 0.05).abs());
    assert!(d.at(6.0, 100.0).abs() <= 2.0);
}

/// A torque written in one cycle acts in the next (the drive latches at SYNC), nothing acts
/// while disabled, and disabling discards what was queued (ideal drive: no lag, no grid).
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
