//! The identification experiment in the control loop on the simulated rig (no processes):
//! the excitation runs under the laws' limits, ends by itself or at any stop, and the cycles it
//! drove, fitted by `exod identify`'s regression, give back the plant's parameters.

use exo_control::excitation::Excitation;
use exo_daemon::config::Config;
use exo_daemon::control_loop::{origin_bytes, ControlLoop, RtCommand, RtRequest, Sender};
use exo_daemon::desk::identification_params;
use exo_daemon::identify::{fit, Identified, Series};
use exo_drivers::plant::{LoadParams, Plant, PlantParams};
use exo_drivers::sim::SimRig;
use exo_ipc_types::{DaemonMode, ReasonCode, StateSample};

#[path = "common/events.rs"]
mod events;
use events::Events;

fn request(command: RtCommand) -> RtRequest {
    RtRequest { id: 1, command, origin: origin_bytes("test"), sender: Sender::EXOD }
}

/// The knee of `plant` with `load`, enabled, tracked to `hold_deg` and held there; then the
/// standard experiment of `amplitude` N·m over `seconds`: the cycles it drove.
fn experiment(
    cfg: &Config,
    plant: PlantParams,
    load: LoadParams,
    hold_deg: f64,
    amplitude: f64,
    seconds: f64,
) -> Series {
    let rig = SimRig::new(vec![Plant::new(plant, load, 0.0)], cfg.control_loop.period_s, 1);
    let mut lp = ControlLoop::new(rig, cfg);
    let mut ev = Events::default();
    let mut s = StateSample::new();
    lp.cycle(0, &mut ev, &mut s);
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok);
    lp.cycle(0, &mut ev, &mut s);
    assert_eq!(lp.apply(&request(RtCommand::StartTrajectory), &mut ev).reason, ReasonCode::Ok);
    while s.joints[0].q_r[0] < hold_deg.to_radians() {
        lp.cycle(0, &mut ev, &mut s);
    }
    lp.apply(&request(RtCommand::StopTrajectory), &mut ev);
    for _ in 0..1000 {
        lp.cycle(0, &mut ev, &mut s);
    }
    let p = identification_params(&cfg.joints[0], amplitude, seconds).unwrap();
    let excitation = Excitation::new(p, cfg.control_loop.control_dt());
    let r = lp.apply(&request(RtCommand::StartIdentification { joint: 0, excitation }), &mut ev);
    assert_eq!(r.reason, ReasonCode::Ok, "{}", r.text);
    let mut series = Series { dt: cfg.control_loop.control_dt(), ..Series::default() };
    loop {
        lp.cycle(0, &mut ev, &mut s);
        assert_eq!(lp.mode(), DaemonMode::Enabled, "the experiment tripped a limit: {:?}", ev.0);
        let j = &s.joints[0];
        if !j.is_excited() {
            break;
        }
        series.q.push(j.q);
        series.theta.push(j.theta);
        series.torque_command.push(j.torque_command);
    }
    series
}

fn within(name: &str, got: f64, truth: f64, tol: f64) -> Option<String> {
    let e = (got - truth) / truth;
    println!("{name}: {got:.6} vs {truth:.6} ({:+.2} %)", 100.0 * e);
    (e.abs() > tol).then(|| format!("{name} {got} vs {truth}: {:+.2} %", 100.0 * e))
}

/// Each parameter within 5 % of the plant's, and the motor side's residual below 0.01 N·m
/// (0.020 with τ_m and the friction at the readings, 0.006 averaged: docs/identify.md).
fn compare(id: &Identified, plant: &PlantParams, load: &LoadParams) -> Vec<String> {
    println!("rms residual: motor side {:.4} N·m", id.rms_motor);
    let residual = (id.rms_motor >= 0.01).then(|| format!("motor-side residual {} N·m", id.rms_motor));
    [
        within("J", id.j.value, plant.motor.inertia, 0.05),
        within("B", id.b.value, plant.motor.damping, 0.05),
        within("K", id.k.value, plant.spring.stiffness, 0.05),
        within("M", id.m.value, plant.link_inertia(load), 0.05),
        within("m_g_lc", id.mgl.value, plant.gravity_torque_max(load), 0.05),
        within("coulomb", id.coulomb.value, plant.cable.coulomb(), 0.05),
        residual,
    ]
    .into_iter()
    .flatten()
    .collect()
}

#[test]
fn the_default_plant_is_recovered() {
    let cfg = Config::default_config();
    let s = experiment(&cfg, cfg.plant, LoadParams::default(), 20.0, 0.7, 6.0);
    let id = fit(&s, &cfg.joints[0].actuator_model(), cfg.plant.cable.friction_smoothing).unwrap();
    println!("{id:?}");
    let bad = compare(&id, &cfg.plant, &LoadParams::default());
    assert!(bad.is_empty(), "{bad:?}");
}

/// The knee perturbed both ways (J and B 30 % up, K 30 % down, carrying the load case's ankle
/// weight, held at 10° below the cable's pre-load; J and B 30 % down, K 30 % up, unloaded at
/// 20°): the same fit, the same 5 %.
#[test]
fn perturbed_plants_are_recovered() {
    let cfg = Config::default_config();
    let ankle = LoadParams { mass: 1.0, distance: 0.40 };
    let mut bad = Vec::new();
    for (f, load, hold_deg) in [(1.3, ankle, 10.0), (0.7, LoadParams::default(), 20.0)] {
        let mut plant = cfg.plant;
        plant.motor.inertia *= f;
        plant.motor.damping *= f;
        plant.spring.stiffness *= 2.0 - f;
        let s = experiment(&cfg, plant, load, hold_deg, 0.7, 6.0);
        let id = fit(&s, &cfg.joints[0].actuator_model(), cfg.plant.cable.friction_smoothing).unwrap();
        bad.extend(compare(&id, &plant, &load).into_iter().map(|b| format!("J×{f}: {b}")));
    }
    assert!(bad.is_empty(), "{bad:?}");
}
