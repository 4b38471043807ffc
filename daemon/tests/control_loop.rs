//! The control loop on the simulated rig, cycle by cycle: commands, limits and fault reactions.

use exo_control::ControllerKind;
use exo_daemon::config::Config;
use exo_daemon::control_loop::{fault, origin_bytes, ControlLoop, EventSink, RtCommand, RtRequest, Sender};
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_drivers::{JointReading, Rig, RigFault};
use exo_ipc_types::{DaemonMode, Event, EventKind, ReasonCode, StateSample};

/// Collects events.
#[derive(Default)]
struct Events(Vec<Event>);
impl EventSink for Events {
    fn emit(&mut self, e: Event) -> bool {
        self.0.push(e);
        true
    }
}

/// Rewrites joint 0's reading in a given rig cycle.
type Corruption = Box<dyn FnMut(u64, &mut JointReading)>;

/// A rig whose readings a test can corrupt: the simulated knee with injected faults.
struct Injecting {
    inner: SimRig,
    /// Called on the readings after the real read.
    corrupt: Option<Corruption>,
    fail_read: Option<RigFault>,
    cycle: u64,
    written: Vec<f64>,
}

impl Rig for Injecting {
    fn joints(&self) -> usize {
        self.inner.joints()
    }
    fn begin_cycle(&mut self) -> Result<(), RigFault> {
        self.cycle += 1;
        self.inner.begin_cycle()
    }
    fn read(&mut self, r: &mut [JointReading]) -> Result<(), RigFault> {
        self.inner.read(r)?;
        if let Some(f) = self.corrupt.as_mut() {
            f(self.cycle, &mut r[0]);
        }
        match self.fail_read {
            Some(f) => Err(f),
            None => Ok(()),
        }
    }
    fn write(&mut self, t: &[f64]) -> Result<(), RigFault> {
        self.written.push(t[0]);
        self.inner.write(t)
    }
    fn set_enabled(&mut self, e: bool) -> Result<(), RigFault> {
        self.inner.set_enabled(e)
    }
    fn is_enabled(&self) -> bool {
        self.inner.is_enabled()
    }
    fn reset_fault(&mut self) -> Result<(), RigFault> {
        Ok(())
    }
}

fn rig(cfg: &Config) -> Injecting {
    let plant = Plant::new(cfg.plant, LoadParams::default(), 0.0);
    let inner = SimRig::new(vec![plant], cfg.control_loop.period_s, cfg.plant.actuation_delay_periods as usize);
    Injecting { inner, corrupt: None, fail_read: None, cycle: 0, written: Vec::new() }
}

fn request(command: RtCommand) -> RtRequest {
    RtRequest { id: 1, command, origin: origin_bytes("test"), sender: Sender::EXOD }
}

/// Enabled and tracking, then `cycles` cycles; returns the last sample.
fn run(lp: &mut ControlLoop<Injecting>, ev: &mut Events, cycles: u64) -> StateSample {
    let mut s = StateSample::new();
    for _ in 0..cycles {
        lp.cycle(0, ev, &mut s);
    }
    s
}

fn started(cfg: &Config, r: Injecting) -> (ControlLoop<Injecting>, Events) {
    let mut lp = ControlLoop::new(r, cfg);
    let mut ev = Events::default();
    run(&mut lp, &mut ev, 5);
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok);
    assert_eq!(lp.apply(&request(RtCommand::StartTrajectory), &mut ev).reason, ReasonCode::Ok);
    (lp, ev)
}

/// Live switches while tracking, out of SOSMCC into each baseline: no fault, small error.
/// (Switching into SOSMCC while the knee is driven by a baseline is a known limit: SOSMCC's
/// high-gain surface meets a motor side the baseline left far from its model and excites the
/// motor mode until the safety layer stops it; see docs/safety.md, "known limits".)
#[test]
fn tracks_and_switches_laws_without_faults() {
    let cfg = Config::default_config();
    let dt = cfg.control_loop.period_s;
    for baseline in [ControllerKind::Pd, ControllerKind::Smc] {
        let (mut lp, mut ev) = started(&cfg, rig(&cfg));
        run(&mut lp, &mut ev, 1000);
        let law = cfg.joints[0].build(baseline, dt);
        assert_eq!(lp.apply(&request(RtCommand::SetLaw { joint: 0, law, gain: None }), &mut ev).reason, ReasonCode::Ok);
        let s = run(&mut lp, &mut ev, 3000);
        assert_eq!(s.fault_bits, 0, "switching to {baseline:?} while tracking: faults {:#x}", s.fault_bits);
        assert!(s.joints[0].e1.abs() < 1f64.to_radians(), "{baseline:?}: error {}", s.joints[0].e1.to_degrees());
    }
}

/// Drive the loop until a fault latches; returns (fault bits, cycles from the injection to the
/// first zero-torque write (None if the torque never reached zero), the reaction's events).
fn until_fault(lp: &mut ControlLoop<Injecting>, ev: &mut Events, max: u64) -> (u64, u64) {
    let mut s = StateSample::new();
    for k in 0..max {
        lp.cycle(0, ev, &mut s);
        if s.fault_bits != 0 {
            return (s.fault_bits, k);
        }
    }
    (0, max)
}

fn injected(
    cfg: &Config,
    at: u64,
    f: impl FnMut(u64, &mut JointReading) + 'static,
) -> (ControlLoop<Injecting>, Events) {
    let mut r = rig(cfg);
    let mut f = f;
    r.corrupt = Some(Box::new(move |cycle, reading| {
        if cycle >= at {
            f(cycle, reading)
        }
    }));
    started(cfg, r)
}

/// Case 2: motor and joint encoders disagree beyond what the spring can deflect: sensor fault,
/// torque cut in the same cycle (stop category 0), latched, and reset refused while the
/// disagreement lasts. A sudden disagreement is an encoder jump (also a cut); a creeping one
/// first crosses the interaction-torque limit (a ramp), then the plausibility limit escalates
/// the ramp to a cut.
#[test]
fn encoder_disagreement_cuts_torque_and_latches() {
    let cfg = Config::default_config();
    let (mut lp, mut ev) = injected(&cfg, 1500, |_, r| r.theta = r.q + 20f64.to_radians());
    run(&mut lp, &mut ev, 1400);
    let (bits, _) = until_fault(&mut lp, &mut ev, 500);
    assert_eq!(bits, 1 << fault::ENCODER_JUMP, "a 20° step in one period");
    assert_eq!(*lp.rig().written.last().unwrap(), 0.0);
    // Creeping: the motor encoder drifts away from the joint by 0.05° per cycle.
    let (mut lp, mut ev) = injected(&cfg, 1500, |cycle, r| r.theta += ((cycle - 1500) as f64 * 0.05).to_radians());
    run(&mut lp, &mut ev, 1400);
    let (bits, _) = until_fault(&mut lp, &mut ev, 1000);
    assert_eq!(bits, 1 << fault::INTERACTION, "K·(θ − q) passes 12 N·m at ~6°, before 10°");
    let s = run(&mut lp, &mut ev, 100);
    assert_ne!(s.fault_bits & (1 << fault::PLAUSIBILITY), 0, "10° of deflection: the spring cannot, an encoder lies");
    assert_eq!(*lp.rig().written.last().unwrap(), 0.0, "the torque written in the detecting cycle is zero");
    assert!(!lp.rig().is_enabled(), "drive disabled");
    let r = lp.apply(&request(RtCommand::ResetFault), &mut ev);
    assert_eq!(r.reason, ReasonCode::FaultActive, "reset refused while the cause is present");
    let s = run(&mut lp, &mut ev, 100);
    assert_eq!(s.mode(), Ok(DaemonMode::Fault), "still latched");
    assert!(s.joints[0].torque_command == 0.0);
    assert!(ev.0.iter().any(|e| e.kind() == Ok(EventKind::FaultRaised) && e.code == fault::PLAUSIBILITY));
}

/// Case 3: an encoder jump (implied speed beyond anything physical) and a joint encoder that
/// freezes while the motor moves are sensor faults with a cut.
#[test]
fn encoder_jump_and_freeze_are_faults() {
    let cfg = Config::default_config();
    let (mut lp, mut ev) = injected(&cfg, 1200, |_, r| r.q += 3f64.to_radians());
    run(&mut lp, &mut ev, 1100);
    let (bits, k) = until_fault(&mut lp, &mut ev, 500);
    assert_eq!(bits, 1 << fault::ENCODER_JUMP);
    assert!(k <= 100, "detected {k} cycles after the injection window opened");
    // Freeze: the joint encoder holds its value while the trajectory moves the motor.
    let frozen = std::rc::Rc::new(std::cell::Cell::new(None::<f64>));
    let f2 = frozen.clone();
    let (mut lp, mut ev) = injected(&cfg, 3000, move |_, r| {
        let q = f2.get().unwrap_or(r.q);
        f2.set(Some(q));
        r.q = q;
    });
    run(&mut lp, &mut ev, 2900);
    let (bits, _) = until_fault(&mut lp, &mut ev, 4000);
    // The law keeps winding the spring against a joint it believes stuck: the interaction limit
    // or the freeze detector, whichever comes first, stops it.
    assert!(bits & (1 << fault::ENCODER_FROZEN | 1 << fault::INTERACTION) != 0, "bits {bits:#x}");
    run(&mut lp, &mut ev, 1000);
    assert_eq!(*lp.rig().written.last().unwrap(), 0.0);
}

/// Case 4: the soft range-of-motion limit makes the joint transparent (drive stays enabled,
/// friction compensation only); the hard limit cuts the torque.
#[test]
fn rom_limits_soft_transparent_hard_cut() {
    let mut cfg = Config::default_config();
    // A narrow range so the paper's 0..40° trajectory reaches it.
    cfg.joints[0].limits.rom_soft_deg = [-5.0, 10.0];
    cfg.joints[0].limits.rom_hard_deg = [-10.0, 12.0];
    let (mut lp, mut ev) = started(&cfg, rig(&cfg));
    let (bits, _) = until_fault(&mut lp, &mut ev, 10_000);
    assert_eq!(bits, 1 << fault::ROM_SOFT);
    assert!(lp.rig().is_enabled(), "transparent: the drive stays enabled");
    let s = run(&mut lp, &mut ev, 50);
    assert!(s.joints[0].torque_command.abs() <= cfg.joints[0].limits.friction_compensation_nm + 1e-9);
    // Hard limit: force the reading past it.
    let (mut lp, mut ev) = injected(&cfg, 600, |_, r| {
        r.q = 15f64.to_radians();
        r.theta = r.q;
    });
    run(&mut lp, &mut ev, 550);
    let (bits, _) = until_fault(&mut lp, &mut ev, 200);
    assert!(bits & (1 << fault::ROM_HARD | 1 << fault::ENCODER_JUMP) != 0, "bits {bits:#x}");
    assert!(!lp.rig().is_enabled());
    assert_eq!(*lp.rig().written.last().unwrap(), 0.0);
}

/// Case 7: a following error above its speed-scaled limit is a controlled stop (ramp, then
/// disable), latched; reset-fault clears it once the cause is gone, and the drive stays off
/// until an explicit enable.
#[test]
fn following_error_ramps_down_then_reset_needs_enable() {
    let mut cfg = Config::default_config();
    cfg.joints[0].limits.following_error_floor_deg = 0.5;
    cfg.joints[0].limits.following_error_per_speed_s = 0.0;
    // A drive too weak for the shank above ~28° (gravity 4.3 N·m·sin q): the knee sags behind.
    cfg.joints[0].torque_limit_nm = 2.0;
    let (mut lp, mut ev) = started(&cfg, rig(&cfg));
    let (bits, _) = until_fault(&mut lp, &mut ev, 10_000);
    assert_ne!(bits & (1 << fault::FOLLOWING), 0, "bits {bits:#x}");
    let torque_at_fault = lp.torques()[0];
    let s = run(&mut lp, &mut ev, 1);
    assert!(s.joints[0].torque_command.abs() <= torque_at_fault.abs() + 1e-9, "ramping down, not cut");
    run(&mut lp, &mut ev, (cfg.control_loop.stop_ramp_s / cfg.control_loop.period_s) as u64 + 5);
    assert!(!lp.rig().is_enabled(), "disabled after the ramp");
    assert_eq!(lp.torques()[0], 0.0);
    run(&mut lp, &mut ev, 5);
    assert_eq!(lp.apply(&request(RtCommand::ResetFault), &mut ev).reason, ReasonCode::Ok);
    let s = run(&mut lp, &mut ev, 10);
    assert_eq!(s.mode(), Ok(DaemonMode::Disabled), "reset does not enable");
    assert!(!lp.rig().is_enabled());
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok);
}

/// Case 8 (the daemon's side): a rig fault (here a heartbeat timeout) cuts the torque in the
/// cycle it is reported and latches; enabling is refused until reset.
#[test]
fn rig_fault_cuts_and_blocks_enable() {
    let cfg = Config::default_config();
    let (mut lp, mut ev) = started(&cfg, rig(&cfg));
    run(&mut lp, &mut ev, 300);
    lp.rig_mut().fail_read = Some(RigFault::HeartbeatTimeout { node: 1 });
    let (bits, k) = until_fault(&mut lp, &mut ev, 10);
    assert_eq!((bits, k), (1 << fault::HEARTBEAT, 0), "same cycle");
    assert_eq!(*lp.rig().written.last().unwrap(), 0.0);
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::FaultActive);
}
