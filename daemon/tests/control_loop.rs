//! The control loop on the simulated rig, cycle by cycle: commands, limits and fault reactions.

use exo_control::ControllerKind;
use exo_daemon::config::Config;
use exo_daemon::control_loop::{
    fault, origin_bytes, ControlLoop, GainChange, GainChanges, RtCommand, RtRequest, Sender,
};
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_drivers::{JointReading, Rig, RigFault};
use exo_ipc_types::{CommandKind, Controller, DaemonMode, EventKind, Fault, GainId, Reaction, ReasonCode, StateSample};

#[path = "common/events.rs"]
mod events;
use events::Events;

/// Rewrites joint 0's reading in a given rig cycle.
type Corruption = Box<dyn FnMut(u64, &mut JointReading)>;

/// A rig whose readings a test can corrupt: the simulated knee with injected faults.
struct Injecting {
    inner: SimRig,
    /// Called on the readings after the real read.
    corrupt: Option<Corruption>,
    /// Added to joint 0's (q, θ) readings: the encoders show the knee somewhere else.
    offset: [f64; 2],
    /// The cable broke: the drive says enabled and takes its targets, nothing reaches the knee.
    torque_lost: bool,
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
        r[0].q += self.offset[0];
        r[0].theta += self.offset[1];
        match self.fail_read {
            Some(f) => Err(f),
            None => Ok(()),
        }
    }
    fn write(&mut self, t: &[f64]) -> Result<(), RigFault> {
        self.written.push(t[0]);
        if self.torque_lost {
            return self.inner.write(&vec![0.0; t.len()]);
        }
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
    rig_at(cfg, 0.0, LoadParams::default())
}

/// The simulated knee at rest at `q0_deg` (the spring holding the shank and `load` there).
fn rig_at(cfg: &Config, q0_deg: f64, load: LoadParams) -> Injecting {
    let plant = Plant::new(cfg.plant, load, q0_deg.to_radians());
    let inner = SimRig::new(vec![plant], cfg.control_loop.period_s, cfg.plant.actuation_delay_periods as usize);
    Injecting {
        inner,
        corrupt: None,
        offset: [0.0; 2],
        torque_lost: false,
        fail_read: None,
        cycle: 0,
        written: Vec::new(),
    }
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
/// (Every ordered pair of laws: daemon/tests/switching.rs.)
#[test]
fn tracks_and_switches_laws_without_faults() {
    let cfg = Config::default_config();
    let dt = cfg.control_loop.period_s;
    for baseline in [ControllerKind::Pd, ControllerKind::Smc] {
        let (mut lp, mut ev) = started(&cfg, rig(&cfg));
        run(&mut lp, &mut ev, 1000);
        let law = cfg.joints[0].build(baseline, dt);
        assert_eq!(
            lp.apply(&request(RtCommand::SetLaw { joint: 0, law, gains: GainChanges::default() }), &mut ev).reason,
            ReasonCode::Ok
        );
        let s = run(&mut lp, &mut ev, 3000);
        assert_eq!(s.fault_bits, 0, "switching to {baseline:?} while tracking: faults {:#x}", s.fault_bits);
        assert!(s.joints[0].e1.abs() < 1f64.to_radians(), "{baseline:?}: error {}", s.joints[0].e1.to_degrees());
    }
}

/// The audit trail: a law change with three gains gives three `parameter_changed` events, each
/// with its gain, old and new value and the sender's origin, in command order; a controller
/// switch gives one `controller_changed`.
#[test]
fn every_gain_of_a_law_change_is_its_own_event() {
    let cfg = Config::default_config();
    let (mut lp, mut ev) = started(&cfg, rig(&cfg));
    let mut j = cfg.joints[0].clone();
    (j.pd.kp1, j.pd.kd1, j.pd.kp2) = (33.0, 0.06, 101.0);
    let law = j.build(ControllerKind::Sosmcc, cfg.control_loop.period_s);
    let mut gains = GainChanges::default();
    for (id, old, new) in [(GainId::Kp1, 32.0, 33.0), (GainId::Kd1, 0.05, 0.06), (GainId::Kp2, 100.0, 101.0)] {
        gains.push(GainChange { id: id.to_raw(), old, new }).unwrap();
    }
    let before = ev.0.len();
    let mut req = request(RtCommand::SetLaw { joint: 0, law, gains });
    req.origin = origin_bytes("exoctl/root");
    assert_eq!(lp.apply(&req, &mut ev).reason, ReasonCode::Ok);
    let got: Vec<_> = ev.0[before..]
        .iter()
        .map(|e| (e.kind(), e.joint(), e.code, e.old_value, e.new_value, e.origin().to_owned()))
        .collect();
    let k = |id: GainId| u32::from(id.to_raw());
    let who = || "exoctl/root".to_owned();
    // Then the record that the command was applied after this cycle, with its reply (replay's).
    let (set_gains, cycle) = (u32::from(CommandKind::SetGains.to_raw()), lp.cycles() as f64);
    let ok = f64::from(ReasonCode::Ok.to_raw());
    assert_eq!(
        got,
        [
            (Ok(EventKind::ParameterChanged), Some(0), k(GainId::Kp1), 32.0, 33.0, who()),
            (Ok(EventKind::ParameterChanged), Some(0), k(GainId::Kd1), 0.05, 0.06, who()),
            (Ok(EventKind::ParameterChanged), Some(0), k(GainId::Kp2), 100.0, 101.0, who()),
            (Ok(EventKind::CommandApplied), Some(0), set_gains, cycle, ok, who()),
        ]
    );
    let seqs: Vec<u64> = ev.0[before..].iter().map(|e| e.sequence).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "one sequence number each: {seqs:?}");

    let law = cfg.joints[0].build(ControllerKind::Pd, cfg.control_loop.period_s);
    let before = ev.0.len();
    let sw = request(RtCommand::SetLaw { joint: 0, law, gains: GainChanges::default() });
    assert_eq!(lp.apply(&sw, &mut ev).reason, ReasonCode::Ok);
    let kinds: Vec<_> = ev.0[before..].iter().map(|e| e.kind()).collect();
    assert_eq!(kinds, [Ok(EventKind::ControllerChanged), Ok(EventKind::CommandApplied)]);
}

/// The audit trail: starting and stopping the reference trajectory (it moves the knee) is one
/// `trajectory_changed` event per joint that changed, with the sender; a start while it runs
/// and a stop while it holds change nothing and say nothing.
#[test]
fn starting_and_stopping_the_trajectory_are_events() {
    let cfg = Config::default_config();
    let (mut lp, mut ev) = started(&cfg, rig(&cfg));
    let trajectory = |ev: &Events| -> Vec<(Option<u8>, f64, f64, String)> {
        ev.0.iter()
            .filter(|e| e.kind() == Ok(EventKind::TrajectoryChanged))
            .map(|e| (e.joint(), e.old_value, e.new_value, e.origin().to_owned()))
            .collect()
    };
    let started_by_test = (Some(0), 0.0, 1.0, "test".to_owned());
    assert_eq!(trajectory(&ev), std::slice::from_ref(&started_by_test));
    run(&mut lp, &mut ev, 100);
    assert_eq!(lp.apply(&request(RtCommand::StartTrajectory), &mut ev).reason, ReasonCode::Ok);
    assert_eq!(trajectory(&ev).len(), 1, "already running: no event");
    let mut stop = request(RtCommand::StopTrajectory);
    stop.origin = origin_bytes("exo-monitor/operator");
    for _ in 0..2 {
        assert_eq!(lp.apply(&stop, &mut ev).reason, ReasonCode::Ok);
    }
    assert_eq!(trajectory(&ev), [started_by_test, (Some(0), 1.0, 0.0, "exo-monitor/operator".to_owned())]);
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

/// One cycle as the drive saw it.
#[derive(Clone, Copy, Debug)]
struct Row {
    /// The torque the cycle wrote last (the one the drive acts on).
    torque: f64,
    bits: u64,
    mode: DaemonMode,
    enabled: bool,
    /// The joint angle the encoders showed, rad.
    q: f64,
    reaction: Option<Reaction>,
}

fn step(lp: &mut ControlLoop<Injecting>, ev: &mut Events) -> Row {
    let mut s = StateSample::new();
    lp.cycle(0, ev, &mut s);
    Row {
        torque: *lp.rig().written.last().unwrap(),
        bits: lp.fault_bits(),
        mode: lp.mode(),
        enabled: lp.rig().is_enabled(),
        q: s.joints[0].q,
        reaction: lp.reaction_in_progress(),
    }
}

/// Steps until `done(row)` (at most `max` cycles); returns every row, the last one the first
/// where `done` held.
fn until(lp: &mut ControlLoop<Injecting>, ev: &mut Events, max: usize, done: impl Fn(&Row) -> bool) -> Vec<Row> {
    let mut rows = Vec::new();
    for _ in 0..max {
        let r = step(lp, ev);
        rows.push(r);
        if done(&r) {
            return rows;
        }
    }
    panic!("not within {max} cycles; last {:?}", rows.last());
}

const POSTURE_DEG: f64 = 30.0;

/// Enabled and holding the knee at rest at `POSTURE_DEG` with `load`, settled, fault-free.
fn posed(cfg: &Config, load: LoadParams) -> (ControlLoop<Injecting>, Events) {
    let mut lp = ControlLoop::new(rig_at(cfg, POSTURE_DEG, load), cfg);
    let mut ev = Events::default();
    run(&mut lp, &mut ev, 5);
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok);
    let s = run(&mut lp, &mut ev, 300);
    assert_eq!(s.fault_bits, 0, "holding the posture");
    assert!((s.joints[0].q.to_degrees() - POSTURE_DEG).abs() < 0.5, "q {}", s.joints[0].q.to_degrees());
    assert!(lp.torques()[0] > 1.0, "the drive holds the shank up: {}", lp.torques()[0]);
    (lp, ev)
}

/// What drives the knee when a limit is breached.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Driving {
    /// The law (enabled, holding).
    Law,
    /// The operator's controlled stop (mode stopping).
    Stopping,
    /// A category-1 fault's ramp (supervisor lost).
    FaultRamp,
    /// A category-2 hold (protective stop).
    Hold,
    /// Transparent mode (soft range of motion).
    Transparent,
}

/// A limit, and how the encoders are made to show its breach.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Limit {
    /// The knee driven slowly (70°/s, q and θ together: no jump, no deflection) past the
    /// hard range of motion: below the over-speed limit by more than the two counts of the
    /// 14-bit joint encoder (22°/s each) a one-period difference can add.
    HardRom,
    /// The knee at 150°/s (0.15° per cycle, far below an encoder jump).
    OverSpeed,
    /// The motor 1.5° per cycle ahead of the joint: the spring torque passes 12 N·m.
    Interaction,
}

impl Limit {
    /// Moves the encoders' view one cycle further toward the breach.
    fn creep(self, offset: &mut [f64; 2]) {
        let (dq, dtheta) = match self {
            Limit::HardRom => (0.07, 0.07),
            Limit::OverSpeed => (0.15, 0.15),
            Limit::Interaction => (0.0, 1.5),
        };
        offset[0] += f64::to_radians(dq);
        offset[1] += f64::to_radians(dtheta);
    }

    fn bit(self) -> u32 {
        match self {
            Limit::HardRom => fault::ROM_HARD,
            Limit::OverSpeed => fault::VELOCITY,
            Limit::Interaction => fault::INTERACTION,
        }
    }
}

/// Enter `driving` from the posture; returns the fault bits it latched.
fn enter(lp: &mut ControlLoop<Injecting>, ev: &mut Events, driving: Driving) -> u64 {
    let want = match driving {
        Driving::Law => None,
        Driving::Stopping => {
            lp.apply(&request(RtCommand::Stop), ev);
            assert_eq!(lp.mode(), DaemonMode::Stopping);
            Some(Reaction::Ramp)
        }
        Driving::FaultRamp => {
            lp.apply(&request(RtCommand::SupervisorLost), ev);
            Some(Reaction::Ramp)
        }
        Driving::Hold => {
            lp.apply(&request(RtCommand::ProtectiveStop), ev);
            Some(Reaction::Hold)
        }
        Driving::Transparent => {
            // The encoders show the knee creeping at 100°/s into the soft limit above the
            // posture; then it stays where they say.
            while lp.fault_bits() == 0 {
                Limit::HardRom.creep(&mut lp.rig_mut().offset);
                step(lp, ev);
                assert!(lp.rig().offset[0] < 1f64.to_radians(), "the soft limit never tripped");
            }
            Some(Reaction::Transparent)
        }
    };
    if driving == Driving::Transparent {
        assert_eq!(lp.fault_bits(), 1 << fault::ROM_SOFT);
    } else {
        run(lp, ev, 3);
    }
    assert_eq!(lp.reaction_in_progress(), want, "{driving:?}");
    assert!(lp.rig().is_enabled(), "{driving:?}: the drive can produce torque");
    lp.fault_bits()
}

/// Architecture invariant (limits): the hard range of motion, the speed and the interaction
/// torque are checked every cycle in every mode in which the drive can produce torque — the
/// law, the operator's stop ramp, a category-1 fault's ramp, a category-2 hold, transparent
/// mode — and react in the cycle whose reading first shows the breach: a cut writes zero
/// torque and disables the drive in that cycle; an interaction breach under the law or the
/// hold starts the category-1 ramp in that cycle; during a ramp or in transparent mode every
/// one of them escalates to a cut.
#[test]
fn every_motion_limit_is_checked_in_every_mode_that_drives_the_knee() {
    use Driving::*;
    use Limit::*;
    for driving in [Law, Stopping, FaultRamp, Hold, Transparent] {
        for limit in [HardRom, OverSpeed, Interaction] {
            let case = format!("{limit:?} while {driving:?}");
            let mut cfg = Config::default_config();
            let l = &mut cfg.joints[0].limits;
            // The hard limit 0.3° above the posture (about 5 cycles of the creep); outside transparency the soft band is closed there, so the hard
            // limit is the first one the creep meets.
            let (soft, hard) = match (driving, limit) {
                (Transparent, HardRom) => (0.2, 0.5),
                (Transparent, _) => (0.2, 20.0),
                (_, HardRom) => (0.3, 0.3),
                _ => (l.rom_soft_deg[1] - POSTURE_DEG, l.rom_hard_deg[1] - POSTURE_DEG),
            };
            (l.rom_soft_deg[1], l.rom_hard_deg[1]) = (POSTURE_DEG + soft, POSTURE_DEG + hard);
            let (mut lp, mut ev) = posed(&cfg, LoadParams::default());
            let before = enter(&mut lp, &mut ev, driving);
            let mut rows = vec![step(&mut lp, &mut ev)];
            while rows.last().unwrap().bits == before {
                assert!(rows.len() < 20, "{case}: no fault after {} cycles of the breach", rows.len());
                limit.creep(&mut lp.rig_mut().offset);
                rows.push(step(&mut lp, &mut ev));
            }
            let (prev, hit) = (rows[rows.len() - 2], rows[rows.len() - 1]);
            let new = hit.bits & !before;
            assert_eq!(new & !(1 << fault::ROM_SOFT), 1 << limit.bit(), "{case}: latched {new:#x}");
            assert!(prev.enabled && prev.bits == before, "{case}: driving until the breach");
            if limit == HardRom {
                let hard = POSTURE_DEG.to_radians() + hard.to_radians();
                assert!(prev.q <= hard && hit.q > hard, "{case}: reacts in the cycle whose reading crosses the limit");
            }
            if limit == OverSpeed {
                assert_eq!(rows.len(), 2, "{case}: the first cycle at 150°/s");
            }
            let escalates = matches!(driving, Stopping | FaultRamp | Transparent);
            let wanted = if limit == Interaction && !escalates { Reaction::Ramp } else { Reaction::Cut };
            assert_eq!(hit.mode, DaemonMode::Fault, "{case}");
            match wanted {
                Reaction::Cut => {
                    assert_eq!(hit.torque, 0.0, "{case}: zero torque in the detecting cycle");
                    assert!(!hit.enabled, "{case}: disabled in the detecting cycle");
                    assert_eq!(hit.reaction, None, "{case}");
                }
                _ => {
                    assert_eq!(hit.reaction, Some(Reaction::Ramp), "{case}");
                    // The ramp's shape and its start: interaction_and_supervisor_lost_ramp_down_then_disable.
                    assert!(hit.enabled && hit.torque != 0.0, "{case}: a ramp, not a cut");
                }
            }
            eprintln!("{case}: {wanted:?} in the cycle the reading shows it ({} cycles of the creep)", rows.len() - 1);
        }
    }
}

/// The cycles of a ramp: `loop.stop_ramp_s` / period.
fn ramp_cycles(cfg: &Config) -> usize {
    (cfg.control_loop.stop_ramp_s / cfg.control_loop.period_s).round() as usize
}

/// `rows[0]` is the cycle that started a stop-category-1 ramp, `before` the torque written in
/// the cycle before: a real ramp, not a cut: from the torque the drive was applying (its 100 ms
/// average, within 1 N·m of `before` here), non-zero and falling linearly and strictly over
/// `stop_ramp_s` with the drive enabled all along, then zero and the drive disabled in the ramp's
/// last cycle, and nothing after.
fn assert_ramp(cfg: &Config, before: f64, rows: &[Row], case: &str) {
    let n = ramp_cycles(cfg);
    assert!(before.abs() > 0.5, "{case}: the knee was driven before ({before} N·m)");
    assert!(rows.len() > n + 10, "{case}: {} rows for a ramp of {n}", rows.len());
    let first = rows[0].torque;
    assert!((first - before).abs() < 1.0 && first != 0.0, "{case}: the ramp starts at {first} N·m after {before}");
    let mut previous = f64::INFINITY;
    for (k, r) in rows[..n - 1].iter().enumerate() {
        let expected = first * (n - 1 - k) as f64 / (n - 1) as f64;
        assert!((r.torque - expected).abs() < 1e-9, "{case}: cycle {k} of the ramp: {} N·m, not {expected}", r.torque);
        assert!(r.torque != 0.0 && r.torque.abs() < previous, "{case}: cycle {k}: not falling");
        assert!(r.enabled && r.reaction == Some(Reaction::Ramp), "{case}: cycle {k}: {r:?}");
        previous = r.torque.abs();
    }
    let end = rows[n - 1];
    assert_eq!(end.torque, 0.0, "{case}: zero at the end of the ramp");
    assert!(!end.enabled && end.reaction.is_none(), "{case}: disabled at the end of the ramp: {end:?}");
    assert!(rows[n..].iter().all(|r| r.torque == 0.0 && !r.enabled), "{case}: off after the ramp");
}

/// A category-1 fault (interaction torque, supervisor lost) ramps the torque down over
/// `stop_ramp_s` from the cycle that detects it, then disables; it latches, enable is refused
/// until reset-fault, and after reset the drive stays disabled until an explicit enable.
#[test]
fn interaction_and_supervisor_lost_ramp_down_then_disable() {
    let cfg = Config::default_config();
    let n = ramp_cycles(&cfg);
    for case in ["interaction", "supervisor lost"] {
        let (mut lp, mut ev) = posed(&cfg, LoadParams::default());
        let mut before = lp.torques()[0];
        let first = if case == "interaction" {
            // The motor encoder creeps ahead of the joint by 0.05° per cycle until K·(θ − q)
            // passes 12 N·m; then it stays (no disagreement cut afterwards).
            let mut row = step(&mut lp, &mut ev);
            while row.bits == 0 {
                before = row.torque;
                lp.rig_mut().offset[1] += 0.05f64.to_radians();
                row = step(&mut lp, &mut ev);
            }
            assert_eq!(row.bits, 1 << fault::INTERACTION, "{case}");
            row
        } else {
            lp.apply(&request(RtCommand::SupervisorLost), &mut ev);
            let row = step(&mut lp, &mut ev);
            assert_eq!(row.bits, 1 << fault::SUPERVISOR_LOST, "{case}");
            row
        };
        let mut rows = vec![first];
        rows.extend((0..n + 50).map(|_| step(&mut lp, &mut ev)));
        assert_ramp(&cfg, before, &rows, case);
        assert!(
            rows.iter().all(|r| r.bits == first.bits && r.mode == DaemonMode::Fault),
            "{case}: latched, nothing else"
        );
        assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::FaultActive, "{case}");
        lp.rig_mut().offset = [0.0; 2];
        run(&mut lp, &mut ev, 5);
        assert_eq!(lp.apply(&request(RtCommand::ResetFault), &mut ev).reason, ReasonCode::Ok, "{case}");
        let s = run(&mut lp, &mut ev, 10);
        assert_eq!((s.mode(), s.fault_bits), (Ok(DaemonMode::Disabled), 0), "{case}: reset does not enable");
        assert!(!lp.rig().is_enabled());
        assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok, "{case}");
        let raised = ev.0.iter().find(|e| e.kind() == Ok(EventKind::FaultRaised)).unwrap();
        let f = Fault::from_bit(raised.code).unwrap();
        assert_eq!(raised.reason(), f.meaning(), "{case}: the event says what the fault table says");
    }
}

/// Case 7: a following error above its speed-scaled limit is a category-2 stop: the knee is
/// held where it is with the hold law (the configuration's PD), the drive stays enabled and the
/// shank is not dropped, for as long as it takes; the fault latches. reset-fault (once the cause
/// is gone) ramps the hold down, then the drive stays disabled until an explicit enable.
#[test]
fn following_error_holds_then_reset_ramps_down_and_needs_enable() {
    let mut cfg = Config::default_config();
    cfg.joints[0].limits.following_error_floor_deg = 0.5;
    cfg.joints[0].limits.following_error_per_speed_s = 0.0;
    // A drive too weak for the shank above ~28° (gravity 4.3 N·m·sin q): the knee sags behind.
    cfg.joints[0].torque_limit_nm = 2.0;
    let (mut lp, mut ev) = started(&cfg, rig(&cfg));
    let rows = until(&mut lp, &mut ev, 20_000, |r| r.bits != 0);
    let hit = *rows.last().unwrap();
    assert_eq!(hit.bits, 1 << fault::FOLLOWING);
    assert_eq!((hit.mode, hit.reaction), (DaemonMode::Fault, Some(Reaction::Hold)));
    assert!(hit.enabled && hit.torque != 0.0, "held, not cut: {hit:?}");
    let hold = (0..3 * ramp_cycles(&cfg)).map(|_| step(&mut lp, &mut ev)).collect::<Vec<_>>();
    let worst = hold.iter().map(|r| (r.q - hit.q).abs()).fold(0.0, f64::max);
    for r in &hold {
        assert!(r.enabled && r.reaction == Some(Reaction::Hold) && r.bits == hit.bits, "{r:?}");
    }
    // The weak drive saturates and the cable's friction takes part of the load: the torque
    // dithers, the knee does not move.
    let mean = hold.iter().map(|r| r.torque).sum::<f64>() / hold.len() as f64;
    assert!(mean > 1.0, "holding the shank up: mean {mean:.2} N·m");
    assert!(
        worst < 1f64.to_radians(),
        "the hold keeps the knee within 1° of {:.2}°: moved {:.2}°",
        hit.q.to_degrees(),
        worst.to_degrees()
    );
    let s = run(&mut lp, &mut ev, 1);
    assert_eq!(s.joints[0].controller(), Ok(Controller::Pd), "the hold law runs");
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::FaultActive);

    let held = lp.torques()[0];
    assert_eq!(lp.apply(&request(RtCommand::ResetFault), &mut ev).reason, ReasonCode::Ok);
    assert_eq!(lp.mode(), DaemonMode::Stopping, "the reset ramps the hold down instead of dropping the leg");
    let rows: Vec<Row> = (0..ramp_cycles(&cfg) + 20).map(|_| step(&mut lp, &mut ev)).collect();
    assert_ramp(&cfg, held, &rows, "reset out of the hold");
    assert!(rows.iter().all(|r| r.bits == 0));
    assert_eq!(lp.mode(), DaemonMode::Disabled, "reset does not enable");
    let s = run(&mut lp, &mut ev, 1);
    assert_eq!(s.joints[0].controller(), Ok(Controller::Sosmcc), "the configured law is back");
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok);
}

/// Track the paper's trajectory to its top (40°) with the 1 kg ankle load.
fn loaded_at_40(cfg: &Config) -> (ControlLoop<Injecting>, Events) {
    let load = LoadParams { mass: 1.0, distance: 0.4 };
    let (mut lp, mut ev) = started(cfg, rig_at(cfg, 0.0, load));
    let s = run(&mut lp, &mut ev, (std::f64::consts::PI / 0.5 / cfg.control_loop.period_s) as u64);
    assert_eq!(s.fault_bits, 0);
    assert!((s.joints[0].q.to_degrees() - 40.0).abs() < 1.0, "q {}", s.joints[0].q.to_degrees());
    (lp, ev)
}

/// Why the protective stop is category 2: a loaded shank at 40° stays where it is under the
/// hold (3 ramp times later within 1°, the drive enabled, no other fault), where the same
/// shank under a category-1 ramp (supervisor lost, at the same moment) has come down to the
/// gravity-neutral hang (below 5°) in the same time.
#[test]
fn a_protective_stop_holds_a_loaded_shank_where_a_ramp_lowers_it() {
    let cfg = Config::default_config();
    let n = ramp_cycles(&cfg);
    let (mut lp, mut ev) = loaded_at_40(&cfg);
    let q0 = run(&mut lp, &mut ev, 1).joints[0].q;
    lp.apply(&request(RtCommand::ProtectiveStop), &mut ev);
    let rows: Vec<Row> = (0..3 * n).map(|_| step(&mut lp, &mut ev)).collect();
    let worst = rows.iter().map(|r| (r.q - q0).abs()).fold(0.0, f64::max);
    assert!(rows
        .iter()
        .all(|r| r.enabled && r.bits == 1 << fault::PROTECTIVE_STOP && r.reaction == Some(Reaction::Hold)));
    assert!(worst < 1f64.to_radians(), "held within {:.2}° of {:.1}°", worst.to_degrees(), q0.to_degrees());
    eprintln!(
        "protective stop at {:.1}°: held within {:.3}° for {} cycles",
        q0.to_degrees(),
        worst.to_degrees(),
        3 * n
    );

    let (mut lp, mut ev) = loaded_at_40(&cfg);
    lp.apply(&request(RtCommand::SupervisorLost), &mut ev);
    let rows: Vec<Row> = (0..3 * n).map(|_| step(&mut lp, &mut ev)).collect();
    let end = rows[3 * n - 1].q.to_degrees();
    assert!(end < 5.0, "the ramp lowered the shank to {end:.1}°");
    eprintln!("supervisor lost at 40°: the ramp lowered the shank to {end:.1}° in {} cycles", 3 * n);
}

/// The controlled stop (`stop_ramp_s`, exod.toml) lowers the knee, it does not drop it: under
/// each law, with and without the 1 kg load, stopped at every second of the trajectory, the knee
/// comes down with every limit live (a ramp is checked like any mode that drives the knee) and
/// trips none: speed below half of `max_velocity_deg_s`, never past the soft range of motion;
/// then the drive is disabled, mode disabled.
#[test]
fn a_controlled_stop_lowers_the_knee_under_every_law() {
    let cfg = Config::default_config();
    let l = &cfg.joints[0].limits;
    for kind in [ControllerKind::Sosmcc, ControllerKind::Pd, ControllerKind::Smc] {
        for load in [LoadParams::default(), LoadParams { mass: 1.0, distance: 0.4 }] {
            let (mut peak, mut lowest) = (0.0f64, f64::INFINITY);
            for stop_s in 1..=13 {
                let case = format!("{kind:?}, load {} kg, stop at {stop_s} s", load.mass);
                let (mut lp, mut ev) = started(&cfg, rig_at(&cfg, 0.0, load));
                let law = cfg.joints[0].build(kind, cfg.control_loop.period_s);
                lp.apply(&request(RtCommand::SetLaw { joint: 0, law, gains: GainChanges::default() }), &mut ev);
                run(&mut lp, &mut ev, stop_s * 1000);
                assert_eq!(lp.fault_bits(), 0, "{case}: before the stop");
                lp.apply(&request(RtCommand::Stop), &mut ev);
                for _ in 0..ramp_cycles(&cfg) + 500 {
                    let r = step(&mut lp, &mut ev);
                    assert_eq!(r.bits, 0, "{case}: a fault while lowering: {r:?}");
                    // The knee's own speed: a one-period difference of the 14-bit reading moves
                    // in steps of 22°/s.
                    let truth = lp.rig().inner.truth(0).unwrap();
                    peak = peak.max(truth.dq.abs());
                    lowest = lowest.min(r.q);
                }
                assert_eq!(lp.mode(), DaemonMode::Disabled, "{case}");
                assert!(!lp.rig().is_enabled(), "{case}");
            }
            let (peak, lowest) = (peak.to_degrees(), lowest.to_degrees());
            eprintln!("controlled stop, {kind:?}, load {} kg: peak {peak:.1}°/s, lowest {lowest:.2}°", load.mass);
            assert!(peak < 0.5 * l.max_velocity_deg_s, "{kind:?}: peak speed {peak:.1}°/s");
            assert!(lowest > l.rom_soft_deg[0], "{kind:?}: swung to {lowest:.2}°");
        }
    }
}

/// Why `stop_ramp_s` is 2 s: a 0.5 s ramp from the trajectory's top drops the loaded shank
/// faster than `max_velocity_deg_s` before the ramp is over (the over-speed cut follows).
#[test]
fn a_half_second_ramp_drops_the_loaded_shank() {
    let mut cfg = Config::default_config();
    cfg.control_loop.stop_ramp_s = 0.5;
    let (mut lp, mut ev) = loaded_at_40(&cfg);
    lp.apply(&request(RtCommand::Stop), &mut ev);
    let rows = until(&mut lp, &mut ev, ramp_cycles(&cfg), |r| r.bits != 0);
    assert_eq!(rows.last().unwrap().bits, 1 << fault::VELOCITY, "over-speed during the 0.5 s ramp");
    eprintln!("0.5 s ramp from 40° with the load: over-speed in ramp cycle {} of {}", rows.len(), ramp_cycles(&cfg));
}

/// Case 4: the soft range-of-motion limit makes the joint transparent (drive stays enabled,
/// friction compensation only). The hard limit, met by the law driving the knee slowly along
/// the trajectory (≤ 10°/s, no encoder jump, no over-speed), cuts the torque in the cycle whose
/// reading first lies past it. (Past it during a ramp, a hold or in transparent mode:
/// `every_motion_limit_is_checked_in_every_mode_that_drives_the_knee`.)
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
    assert_eq!(lp.reaction_in_progress(), Some(Reaction::Transparent));
    let s = run(&mut lp, &mut ev, 50);
    assert!(s.joints[0].torque_command.abs() <= cfg.joints[0].limits.friction_compensation_nm + 1e-9);

    // The soft band closed at the hard limit, so that the law meets the hard one first.
    cfg.joints[0].limits.rom_soft_deg = [-5.0, 12.0];
    let hard = 12f64.to_radians();
    let (mut lp, mut ev) = started(&cfg, rig(&cfg));
    let rows = until(&mut lp, &mut ev, 10_000, |r| r.bits != 0);
    let (prev, hit) = (rows[rows.len() - 2], rows[rows.len() - 1]);
    assert_eq!(hit.bits & !(1 << fault::ROM_SOFT), 1 << fault::ROM_HARD, "the hard ROM, no jump, no over-speed");
    assert!(prev.q <= hard && hit.q > hard, "the cycle whose reading crosses {}°", hard.to_degrees());
    assert!(prev.enabled && prev.torque != 0.0, "the law drove the knee there");
    assert_eq!(hit.torque, 0.0, "zero torque in the detecting cycle");
    assert!(!hit.enabled && hit.mode == DaemonMode::Fault);
}

/// A reading the rig held from an earlier cycle (on CAN: a TPDO that missed the receive
/// deadline) is marked held in that cycle's sample and only there: the stream says which
/// cycles the law stepped on a measurement that was not new (what the vcan closed-loop
/// comparison leaves out).
#[test]
fn a_held_reading_is_flagged_in_its_cycle_only() {
    let cfg = Config::default_config();
    let mut r = rig(&cfg);
    r.corrupt = Some(Box::new(|cycle, reading: &mut JointReading| reading.fresh = cycle != 20));
    let (mut lp, mut ev) = started(&cfg, r);
    let mut s = StateSample::new();
    let mut held = Vec::new();
    for _ in 0..40 {
        lp.cycle(0, &mut ev, &mut s);
        if s.joints[0].is_held() {
            held.push(lp.rig_mut().cycle);
        }
    }
    assert_eq!(held, [20]);
}
