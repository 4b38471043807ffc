//! Inputs for the control-step benches: what one joint's controller sees over a few seconds
//! of the paper's trajectory, recorded in closed loop on the simulated knee, so that the
//! benchmarked step runs on realistic values (observer errors, surface, saturation) and not
//! on a constant.

use exo_control::controller::{JointController, Measurement};
use exo_control::{ControllerKind, RefSample, Reference};
use exo_daemon::config::Config;
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_drivers::{JointReading, Rig};

/// One joint's controller for `kind`, built from joint 0 of `config` exactly as exod builds it.
pub fn joint_controller(config: &Config, kind: ControllerKind) -> JointController {
    let dt = config.control_loop.period_s;
    let j = &config.joints[0];
    JointController::new(j.build(kind, dt), j.torque_limit_nm, dt, j.transfer_s)
}

/// `cycles` consecutive (measurement, reference) pairs of joint 0 under `kind` in closed loop
/// on the simulated knee (no load), starting at rest.
pub fn record(config: &Config, kind: ControllerKind, cycles: usize) -> Vec<(Measurement, RefSample)> {
    let dt = config.control_loop.period_s;
    let reference = Reference::paper_knee();
    let plant = Plant::new(config.plant, LoadParams::default(), reference.sample(0.0).d[0]);
    let mut rig = SimRig::new(vec![plant], dt, config.plant.actuation_delay_periods as usize);
    let _ = rig.set_enabled(true);
    let mut controller = joint_controller(config, kind);
    let mut reading = [JointReading::default()];
    let mut out = Vec::with_capacity(cycles);
    for k in 0..cycles {
        let _ = rig.begin_cycle();
        let _ = rig.read(&mut reading);
        let r = reference.sample((k + 1) as f64 * dt);
        let m = Measurement { q: reading[0].q, theta: reading[0].theta, torque_applied: reading[0].torque_actual };
        if k == 0 {
            controller.reset(&m, &r);
        }
        let o = controller.step(&m, &r);
        let _ = rig.write(&[o.torque]);
        out.push((m, r));
    }
    out
}

/// Replays a recorded trace into a fresh controller, one step per call, restarting the
/// controller from the trace's first sample when the trace wraps around (so it never sees the
/// jump from the end back to the start).
pub struct Replay {
    trace: Vec<(Measurement, RefSample)>,
    fresh: JointController,
    controller: JointController,
    i: usize,
}

impl Replay {
    /// A replay of `trace` (at least one sample) through copies of `controller`.
    pub fn new(controller: JointController, trace: Vec<(Measurement, RefSample)>) -> Self {
        assert!(!trace.is_empty(), "an empty trace");
        let mut c = controller;
        c.reset(&trace[0].0, &trace[0].1);
        Replay { trace, fresh: controller, controller: c, i: 0 }
    }

    /// One controller step on the next sample; returns the torque.
    #[inline]
    pub fn step(&mut self) -> f64 {
        if self.i == self.trace.len() {
            self.i = 0;
            self.controller = self.fresh;
            self.controller.reset(&self.trace[0].0, &self.trace[0].1);
        }
        let (m, r) = &self.trace[self.i];
        self.i += 1;
        self.controller.step(m, r).torque
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recorded_sosmcc_trace_tracks_and_replays() {
        let c = Config::default_config();
        let trace = record(&c, ControllerKind::Sosmcc, 3000);
        let (m, r) = trace[2999];
        assert!((m.q - r.d[0]).abs().to_degrees() < 5.0, "q {} vs q_r {}", m.q, r.d[0]);
        let mut replay = Replay::new(joint_controller(&c, ControllerKind::Sosmcc), trace);
        for _ in 0..6500 {
            assert!(replay.step().is_finite());
        }
    }
}
