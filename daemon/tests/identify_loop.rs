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

/// The knee of `plant` with `load`, enabled, tracked to 20° and held there; then the standard
/// experiment of `amplitude` N·m over `seconds`: the cycles it drove.
fn experiment(cfg: &Config, plant: PlantParams, load: LoadParams, amplitude: f64, seconds: f64) -> Series {
    let rig = SimRig::new(vec![Plant::new(plant, load, 0.0)], cfg.control_loop.period_s, 1);
    let mut lp = ControlLoop::new(rig, cfg);
    let mut ev = Events::default();
    let mut s = StateSample::new();
    lp.cycle(0, &mut ev, &mut s);
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok);
    lp.cycle(0, &mut ev, &mut s);
    assert_eq!(lp.apply(&request(RtCommand::StartTrajectory), &mut ev).reason, ReasonCode::Ok);
    while s.joints[0].q_r[0] < 20f64.to_radians() {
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

fn compare(id: &Identified, plant: &PlantParams, load: &LoadParams) -> Vec<String> {
    [
        within("J", id.j.value, plant.motor.inertia, 0.05),
        within("B", id.b.value, plant.motor.damping, 0.05),
        within("K", id.k.value, plant.spring.stiffness, 0.05),
        within("M", id.m.value, plant.link_inertia(load), 0.05),
        within("m_g_lc", id.mgl.value, plant.gravity_torque_max(load), 0.05),
        within("coulomb", id.coulomb.value, plant.cable.coulomb(), 0.05),
    ]
    .into_iter()
    .flatten()
    .collect()
}

#[test]
fn the_default_plant_is_recovered() {
    let cfg = Config::default_config();
    let s = experiment(&cfg, cfg.plant, LoadParams::default(), 0.7, 6.0);
    let id = fit(&s, &cfg.joints[0].actuator_model(), cfg.plant.cable.friction_smoothing).unwrap();
    println!("{id:?}");
    let bad = compare(&id, &cfg.plant, &LoadParams::default());
    assert!(bad.is_empty(), "{bad:?}");
}
