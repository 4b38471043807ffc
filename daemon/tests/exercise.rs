//! Passive range-of-motion exercises (docs/exercise.md): the real exod on the simulated knee,
//! commanded over its socket like exoctl and the HMI do, and the control loop in process for
//! the envelope breaches the simulated knee cannot be pushed into from outside.

mod common;

use common::{open_state, sample_where, send, setup, Running};
use exo_daemon::config::Config;
use exo_daemon::control_loop::{fault, origin_bytes, ControlLoop, RtCommand, RtRequest, Sender};
use exo_daemon::desk::{CommandDesk, Decision};
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_ipc_types::control::Socket;
use exo_ipc_types::{
    bus, Command, CommandKind, CommandReply, DaemonMode, Event, EventKind, ExercisePhase, ExerciseProfile,
    ExerciseSpec, ExerciseState, PatientEnvelope, ReasonCode, StateSample,
};
use nix::sys::signal::Signal;
use std::cell::Cell;
use std::time::Duration;

#[path = "common/events.rs"]
mod events;
use events::Events;

const WAIT: Duration = Duration::from_secs(20);

fn rad(deg: f64) -> f64 {
    deg.to_radians()
}

/// An exercise between `from` and `to` degrees in the envelope the tests use unless they say
/// otherwise: range -3..60°, 90°/s, the rig's 12 N·m.
fn spec(from: f64, to: f64, repetitions: u32, period_s: f64, hold_s: f64) -> ExerciseSpec {
    ExerciseSpec {
        repetitions,
        profile: ExerciseProfile::MinimumJerk.to_raw(),
        from_rad: rad(from),
        to_rad: rad(to),
        period_s,
        hold_s,
        envelope: PatientEnvelope {
            rom_min_rad: rad(-3.0),
            rom_max_rad: rad(60.0),
            max_speed_rad_s: rad(90.0),
            max_interaction_torque_nm: 12.0,
        },
        ..ExerciseSpec::NONE
    }
}

/// exod on the shipped simulated config, started disabled, its state and event streams and
/// its command socket. Fields drop in order: the subscribers before their node, exod last.
struct Rig {
    client: Socket,
    states: bus::StateSubscriber,
    events: bus::EventSubscriber,
    _node: bus::BusNode,
    exod: Option<Running>,
    id: Cell<u64>,
    /// The domain (its runtime directory goes with the last handle) and the config.
    _setup: common::Setup,
}

impl Rig {
    fn start(label: &str) -> Rig {
        // The freshness gate has its own tests: on a loaded machine the bus thread may read a
        // command later than the shipped 0.25 s (377 ms seen): the most the config allows.
        let s = setup(label, |t| {
            assert!(t.contains("command_max_age_s = 0.25"));
            t.replace("auto_start = true", "auto_start = false")
                .replace("command_max_age_s = 0.25", "command_max_age_s = 2.0")
        });
        let exod = Running::spawn(common::exod_run(&[], &s.config));
        let node = bus::create_node(&format!("exod-test-{label}"), &s.domain).unwrap();
        let states = open_state(&node, &s.ns);
        let events = bus::open_events_subscriber(&node, &s.ns, 256).unwrap();
        let client = common::connect(&s.domain);
        Rig { client, states, events, _node: node, exod: Some(exod), id: Cell::new(0), _setup: s }
    }

    fn send(&self, cmd: Command) -> CommandReply {
        self.id.set(self.id.get() + 1);
        send(&self.client, cmd.with_origin("exod-test").with_request_id(self.id.get()))
    }

    fn ok(&self, cmd: Command) {
        let r = self.send(cmd);
        assert!(r.is_accepted(), "{:?}: {} ({:?})", cmd.kind(), r.reason_text(), r.reason_code());
    }

    fn refused(&self, cmd: Command, reason: ReasonCode) -> String {
        let r = self.send(cmd);
        assert!(!r.is_accepted(), "{:?} accepted, expected {reason}", cmd.kind());
        assert_eq!(r.reason_code(), Ok(reason), "{:?}: {}", cmd.kind(), r.reason_text());
        r.reason_text().to_string()
    }

    fn start_exercise(&self, x: ExerciseSpec) {
        self.ok(Command::new(CommandKind::StartExercise).with_joint(0).with_exercise(x));
    }

    fn sample_where(&self, done: impl Fn(&StateSample) -> bool) -> StateSample {
        let last = Cell::new(None);
        let got = sample_where(&self.states, WAIT, |s| {
            last.set(Some((s.mode(), s.cycle, s.exercise.state())));
            done(s)
        });
        got.unwrap_or_else(|| panic!("the state the test waits for; last seen {:?}", last.get()))
    }

    /// Enabled, the law in charge and holding where the knee hangs.
    fn enable(&self) {
        self.ok(Command::new(CommandKind::Enable));
        let first = self.sample_where(|s| s.mode() == Ok(DaemonMode::Enabled));
        // The law takes over at the first cycle after enable: let it settle a little.
        self.sample_where(|s| s.cycle > first.cycle + 200);
    }

    /// Every sample until `done` holds for one (included).
    fn collect_until(&self, done: impl Fn(&StateSample) -> bool) -> Vec<StateSample> {
        let mut seen = Vec::new();
        let t0 = std::time::Instant::now();
        while t0.elapsed() < WAIT * 2 {
            while let Some(s) = self.states.receive().unwrap() {
                seen.push(*s);
                if done(&s) {
                    return seen;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        panic!("not reached within {:?}; last {:?}", WAIT * 2, seen.last().map(|s| s.exercise));
    }

    /// Every exercise event so far: (from, to, repetitions done, reason).
    fn exercise_events(&self) -> Vec<(ExerciseState, ExerciseState, u32, String)> {
        let mut out = Vec::new();
        while let Some(e) = self.events.receive().unwrap() {
            let e: &Event = &e;
            if e.kind() == Ok(EventKind::ExerciseChanged) {
                let state = |v: f64| ExerciseState::from_raw(v as u8).unwrap();
                out.push((state(e.old_value), state(e.new_value), e.code, e.reason().to_string()));
            }
        }
        out
    }

    /// SIGTERM, exit 0; exod's log.
    fn finish(&mut self) -> String {
        let exod = self.exod.take().unwrap();
        exod.signal(Signal::SIGTERM);
        let (code, log) = exod.finish();
        assert_eq!(code, Some(0), "{log}");
        log
    }
}

/// Consecutive samples (by cycle) as (cycles apart, a, b).
fn pairs(seen: &[StateSample]) -> impl Iterator<Item = (f64, &StateSample, &StateSample)> {
    seen.windows(2).map(|w| ((w[1].cycle - w[0].cycle) as f64, &w[0], &w[1]))
}

/// How closely the knee follows an exercise on the simulated rig under the shipped SOSMCC, deg.
/// The error has two parts (measured, printed as `knee_following_error_deg`): a lag that grows
/// with the reference's acceleration (0.25° at the 77°/s² of 10..40° in 3 s, 0.85° at the
/// 270°/s² of 1.6 s) and an offset of about 0.3° the cable's Coulomb friction leaves at the holds;
/// 0.4–0.55° in all over runs of this test. The bound is the margin exod asks between an
/// exercise's targets and the patient's range (`EXERCISE_TARGET_MARGIN_DEG`): a knee within it
/// of the reference cannot leave the range it was given, which the test checks directly too
/// (`past_targets_deg`).
const FOLLOW_BOUND_DEG: f64 = 1.0;

/// Three repetitions complete: the count in the samples goes 0, 1, 2, 3, the phases in their
/// order, the knee within FOLLOW_BOUND_DEG of the reference, at rest at the first target at
/// the end; started and completed are events in the journal; the envelope is enforced until
/// disable; nothing allocated on the control thread.
#[test]
fn a_three_repetition_exercise_completes_counting_one_two_three_and_the_knee_follows() {
    let mut rig = Rig::start("exercise-complete");
    rig.enable();
    let x = spec(10.0, 40.0, 3, 3.0, 0.2);
    rig.start_exercise(x);
    let seen = rig.collect_until(|s| s.exercise.state() == Ok(ExerciseState::Completed));
    let running: Vec<&StateSample> = seen.iter().filter(|s| s.exercise.state() == Ok(ExerciseState::Running)).collect();
    assert!(running.len() > 1000, "{} running samples", running.len());
    // The last repetition's end is the completion: its count is in the completed sample.
    let mut counts: Vec<u32> = running.iter().chain(seen.last().iter()).map(|s| s.exercise.repetitions_done).collect();
    counts.dedup();
    assert_eq!(counts, [0, 1, 2, 3], "repetitions done as the samples showed them");
    let mut phases: Vec<ExercisePhase> = running.iter().map(|s| s.exercise.phase().unwrap()).collect();
    phases.dedup();
    use ExercisePhase::*;
    let rep = [Outbound, HoldTo, Return, HoldFrom];
    let expected: Vec<ExercisePhase> =
        [Approach].into_iter().chain(rep).chain(rep).chain([Outbound, HoldTo, Return]).collect();
    // The last return's end and the completion may fall into one sample: its phase is then none.
    assert!(phases == expected || phases[..] == expected[..expected.len() - 1], "{phases:?}");
    assert!(running.iter().all(|s| s.exercise.repetitions_total == 3 && s.exercise.is_envelope_active()));
    assert_eq!(running[0].exercise.envelope, x.envelope);

    let (mut worst, mut top, mut over) = (0.0f64, 0.0f64, -90.0f64);
    for s in &running {
        let j = &s.joints()[0];
        if s.exercise.phase() != Ok(ExercisePhase::Approach) {
            over = over.max((j.q - x.to_rad).max(x.from_rad - j.q).to_degrees());
        }
        worst = worst.max((j.q_r[0] - j.q).abs().to_degrees());
        top = top.max(j.q_r[0].to_degrees());
    }
    let k = Config::default_config().joints[0].model.stiffness;
    let torque = running.iter().map(|s| (k * (s.joints()[0].theta - s.joints()[0].q)).abs()).fold(0.0, f64::max);
    println!("knee_following_error_deg {worst:.3} past_targets_deg {over:.3} peak_interaction_torque_nm {torque:.2}");
    assert!(worst < FOLLOW_BOUND_DEG, "the knee lagged the reference by {worst:.2}°");
    let margin = exo_daemon::desk::EXERCISE_TARGET_MARGIN_DEG;
    assert!(over < margin, "the knee went {over:.2}° past a target: it could leave the patient's range");
    assert!((top - 40.0).abs() < 0.01, "the reference reached {top}°");
    let end = seen.last().unwrap();
    assert!((end.joints()[0].q_r[0] - x.from_rad).abs() < 1e-9, "at rest at the first target");
    assert_eq!(end.joints()[0].q_r[1..], [0.0; 4]);
    assert_eq!(end.exercise.repetitions_done, 3);
    assert!(end.exercise.is_envelope_active(), "enforced while the law holds");
    if common::is_root() {
        assert_eq!(end.timing.allocations_in_loop, 0);
    }

    rig.ok(Command::new(CommandKind::Disable));
    let off = rig.sample_where(|s| s.mode() == Ok(DaemonMode::Disabled));
    assert!(!off.exercise.is_envelope_active(), "the session ends with the drive");
    assert_eq!(off.exercise.state(), Ok(ExerciseState::Completed), "the outcome stays until the next enable");
    let ev = rig.exercise_events();
    let (none, run, done) = (ExerciseState::None, ExerciseState::Running, ExerciseState::Completed);
    assert_eq!(ev, [(none, run, 0, "started".into()), (run, done, 3, "completed".into())]);
    let log = rig.finish();
    for line in [
        "exercise changed joint=0 from=\"none\" to=\"running\" repetitions_done=0 reason=started",
        "from=\"running\" to=\"completed\" repetitions_done=3 reason=completed",
    ] {
        assert!(log.contains(line), "no {line:?} in exod's log:\n{log}");
    }
}

/// What the envelope or the rig's limits do not allow is refused with the reason, and nothing
/// moves: targets outside the patient's range, too fast for the patient, an envelope beyond
/// the rig's limits, the knee outside the envelope now; pause, resume and stop with no
/// exercise; an exercise before enable.
#[test]
fn an_exercise_outside_the_envelope_is_refused_with_the_reason() {
    let mut rig = Rig::start("exercise-refused");
    let start = |x: ExerciseSpec| Command::new(CommandKind::StartExercise).with_joint(0).with_exercise(x);
    // 70°/s at its peak; the cases that move a target slow it down to stay below 81°/s.
    let good = spec(10.0, 40.0, 3, 1.6, 0.0);
    let text = rig.refused(start(good), ReasonCode::WrongMode);
    assert!(text.contains("enable"), "{text}");
    rig.enable();
    let with = |f: &dyn Fn(&mut ExerciseSpec)| {
        let mut x = good;
        f(&mut x);
        start(x)
    };
    let cases: [(&str, Command, ReasonCode, &str); 9] = [
        (
            "target past the range",
            with(&|x| (x.to_rad, x.period_s) = (rad(59.5), 3.0)),
            ReasonCode::OutsideEnvelope,
            "to 59.5°",
        ),
        (
            "target below the range",
            with(&|x| (x.from_rad, x.period_s) = (rad(-2.5), 3.0)),
            ReasonCode::OutsideEnvelope,
            "from -2.5°",
        ),
        // 1.875·30°/0.4 s = 141°/s > 90 % of 90°/s.
        ("too fast", with(&|x| x.period_s = 0.8), ReasonCode::OutsideEnvelope, "peak speed"),
        (
            "range past the rig's",
            with(&|x| x.envelope.rom_max_rad = rad(96.0)),
            ReasonCode::EnvelopeOutsideLimits,
            "rom_soft_deg",
        ),
        (
            "speed above the rig's",
            with(&|x| x.envelope.max_speed_rad_s = rad(130.0)),
            ReasonCode::EnvelopeOutsideLimits,
            "max_velocity_deg_s",
        ),
        (
            "torque above the rig's",
            with(&|x| x.envelope.max_interaction_torque_nm = 12.5),
            ReasonCode::EnvelopeOutsideLimits,
            "max_interaction_torque_nm",
        ),
        ("no envelope", with(&|x| x.envelope = PatientEnvelope::NONE), ReasonCode::EnvelopeOutsideLimits, "empty"),
        (
            "the knee outside the range now",
            with(&|x| {
                x.envelope.rom_min_rad = rad(20.0);
                x.from_rad = rad(25.0);
            }),
            ReasonCode::OutsideEnvelope,
            "knee is outside",
        ),
        ("no repetitions", with(&|x| x.repetitions = 0), ReasonCode::OutOfBounds, "repetitions"),
    ];
    for (what, cmd, reason, words) in cases {
        let text = rig.refused(cmd, reason);
        assert!(text.contains(words), "{what}: {text:?} does not say {words:?}");
    }
    for (kind, words) in [
        (CommandKind::PauseExercise, "to pause"),
        (CommandKind::ResumeExercise, "to resume"),
        (CommandKind::StopExercise, "to stop"),
    ] {
        let text = rig.refused(Command::new(kind), ReasonCode::NoExercise);
        assert!(text.contains(words), "{kind}: {text}");
    }
    let s = rig.sample_where(|_| true);
    assert_eq!(s.exercise.state(), Ok(ExerciseState::None));
    assert!(!s.exercise.is_envelope_active());
    assert!(s.joints()[0].q_r[1..].iter().all(|&d| d == 0.0), "nothing moves the reference");
    assert!(rig.exercise_events().is_empty());
    rig.finish();
}

/// Per cycle, q_r moves by at most the peak speed (70°/s · 1 ms) and q̇_r by at most the
/// reference's acceleration (270°/s² for the movement plus 7.5·70°/s² for the speed ramp, in
/// 1 ms): a reference that froze or started at once would step q̇_r by up to 70°/s.
fn continuous(seen: &[StateSample]) {
    let (mut dq, mut ddq) = (0.0f64, 0.0f64);
    for (n, a, b) in pairs(seen) {
        let (a, b) = (&a.joints()[0], &b.joints()[0]);
        dq = dq.max((b.q_r[0] - a.q_r[0]).abs().to_degrees() / n);
        ddq = ddq.max((b.q_r[1] - a.q_r[1]).abs().to_degrees() / n);
    }
    println!("reference_step_deg_per_cycle {dq:.4} speed_step_deg_s_per_cycle {ddq:.4}");
    assert!(dq < 0.071, "q_r stepped {dq:.3}° in one cycle");
    assert!(ddq < 0.8, "q̇_r stepped {ddq:.3}°/s in one cycle: the reference jumped");
}

/// Pause decelerates the reference along its path and holds it; resume accelerates from the
/// same point: q_r and q̇_r continuous throughout (an instant freeze would step q̇_r by the
/// exercise's speed, up to 70°/s here). While paused nothing else may start; stop ends the
/// exercise and holds; the envelope stays enforced; pause, resume and a second stop are refused;
/// a disable aborts a running exercise and drops the envelope; enable starts afresh.
#[test]
fn pause_and_resume_keep_the_reference_continuous_and_stop_holds() {
    let mut rig = Rig::start("exercise-pause");
    rig.enable();
    rig.start_exercise(spec(10.0, 40.0, 3, 1.6, 0.0));
    let fast =
        |s: &StateSample| s.exercise.phase() == Ok(ExercisePhase::Outbound) && s.joints()[0].q_r[1].to_degrees() > 50.0;
    let mut seen = rig.collect_until(fast);
    rig.ok(Command::new(CommandKind::PauseExercise));
    let paused = rig.sample_where(|s| s.exercise.state() == Ok(ExerciseState::Paused));
    seen.push(paused);
    seen.extend(rig.collect_until(|s| s.cycle > paused.cycle + 600));
    let rest = seen.last().unwrap().joints()[0];
    assert_eq!(rest.q_r[1..], [0.0; 4], "paused: the reference at rest");
    let held: Vec<&StateSample> = seen.iter().filter(|s| s.cycle > paused.cycle + 300).collect();
    assert!(held.iter().all(|s| s.joints()[0].q_r[0] == rest.q_r[0]), "held at one angle");
    assert!(held.iter().all(|s| (s.joints()[0].q - rest.q_r[0]).abs() < rad(FOLLOW_BOUND_DEG)));
    continuous(&seen);
    // Paused is in progress: nothing else may take the reference.
    rig.refused(Command::new(CommandKind::StartTrajectory), ReasonCode::ExerciseActive);
    let again = Command::new(CommandKind::StartExercise).with_joint(0).with_exercise(spec(10.0, 40.0, 1, 3.0, 0.0));
    rig.refused(again, ReasonCode::ExerciseActive);
    let reps = seen.last().unwrap().exercise.repetitions_done;
    rig.ok(Command::new(CommandKind::ResumeExercise));
    let resumed = rig.collect_until(|s| s.exercise.state() == Ok(ExerciseState::Running));
    seen.extend(resumed);
    let back = seen.last().unwrap().cycle;
    seen.extend(rig.collect_until(|s| s.cycle > back + 1500));
    assert!(seen.last().unwrap().exercise.repetitions_done >= reps, "it counts on from where it paused");

    continuous(&seen);

    rig.ok(Command::new(CommandKind::StopExercise));
    let stopped = rig.sample_where(|s| s.exercise.state() == Ok(ExerciseState::Stopped));
    let after = rig.collect_until(|s| s.cycle > stopped.cycle + 600);
    let end = after.last().unwrap();
    assert_eq!(end.joints()[0].q_r[1..], [0.0; 4], "stopped: holding");
    assert!(end.exercise.is_envelope_active(), "the envelope stays until the drive is off");
    assert_eq!(end.mode(), Ok(DaemonMode::Enabled));
    for kind in [CommandKind::PauseExercise, CommandKind::ResumeExercise, CommandKind::StopExercise] {
        rig.refused(Command::new(kind), ReasonCode::NoExercise);
    }
    // A new one from where the last one rests, then a disable: aborted, the envelope dropped.
    rig.start_exercise(spec(10.0, 40.0, 1, 3.0, 0.0));
    rig.sample_where(|s| s.exercise.state() == Ok(ExerciseState::Running));
    rig.ok(Command::new(CommandKind::Disable));
    let off = rig.sample_where(|s| s.exercise.state() == Ok(ExerciseState::Aborted));
    assert!(!off.exercise.is_envelope_active());
    rig.ok(Command::new(CommandKind::Enable));
    let on = rig.sample_where(|s| s.mode() == Ok(DaemonMode::Enabled));
    assert_eq!(on.exercise.state(), Ok(ExerciseState::None), "a new session at enable");
    let ev: Vec<(ExerciseState, String)> = rig.exercise_events().into_iter().map(|(_, to, _, why)| (to, why)).collect();
    use ExerciseState::*;
    assert_eq!(
        ev,
        [
            (Running, "started"),
            (Paused, "paused"),
            (Running, "resumed"),
            (Stopped, "stopped"),
            (Running, "started"),
            (Aborted, "aborted")
        ]
        .map(|(s, w)| (s, w.to_string()))
    );
    rig.finish();
}

/// A breach of the patient's envelope during the session is a fault with the rig's limit's
/// reaction, though the rig's own limit would not have tripped: 3 N·m of interaction torque
/// for the patient, the rig's 12 N·m never reached, and lifting the shank to 40° needs more.
/// The exercise is aborted.
#[test]
fn a_breach_of_the_patient_envelope_during_a_session_faults() {
    let mut rig = Rig::start("exercise-breach");
    rig.enable();
    let mut x = spec(10.0, 40.0, 3, 1.6, 0.0);
    x.envelope.max_interaction_torque_nm = 2.0;
    rig.start_exercise(x);
    let seen = rig.collect_until(|s| s.mode() == Ok(DaemonMode::Fault));
    let at = seen.last().unwrap();
    assert_eq!(at.fault_bits, 1 << fault::INTERACTION, "the patient's torque limit, nothing else");
    let k = Config::default_config().joints[0].model.stiffness;
    let peak = seen.iter().map(|s| (k * (s.joints()[0].theta - s.joints()[0].q)).abs()).fold(0.0, f64::max);
    assert!(peak > 2.0 && peak < 12.0, "peak interaction torque {peak:.2} N·m: above the patient's only");
    let after = rig.sample_where(|s| s.exercise.state() == Ok(ExerciseState::Aborted));
    assert_eq!(after.mode(), Ok(DaemonMode::Fault));
    let ev = rig.exercise_events();
    assert_eq!(ev.last().map(|e| (e.1, e.3.as_str())), Some((ExerciseState::Aborted, "aborted")));
    rig.finish();
}

/// The control loop in process on the simulated knee of `cfg`, enabled and settled for 200
/// cycles.
fn enabled_loop(cfg: &Config) -> (ControlLoop<SimRig>, Events, StateSample) {
    let rig = SimRig::new(
        vec![Plant::new(cfg.plant, LoadParams::default(), 0.0)],
        cfg.control_loop.period_s,
        cfg.plant.actuation_delay_periods as usize,
    );
    let mut lp = ControlLoop::new(rig, cfg);
    let (mut ev, mut s) = (Events::default(), StateSample::new());
    for _ in 0..5 {
        lp.cycle(0, &mut ev, &mut s);
    }
    let enable = RtRequest { id: 0, command: RtCommand::Enable, origin: origin_bytes("test"), sender: Sender::EXOD };
    assert_eq!(lp.apply(&enable, &mut ev).reason, ReasonCode::Ok);
    for _ in 0..200 {
        lp.cycle(0, &mut ev, &mut s);
    }
    (lp, ev, s)
}

/// The control loop in process on the simulated knee, an exercise the desk accepted, then its
/// envelope tightened under it (the desk refuses what would cross it, so the loop is handed one
/// that does), and the same exercise without the tightening as the control: past the patient's
/// range the knee is made transparent (rom_soft, as past the rig's soft range), faster than the
/// patient's speed it is cut (over_speed, as the rig's), though neither rig limit is reached.
/// Returns the faults latched (0: the exercise completed), the knee's angle then (deg) and the
/// exercise's state.
fn in_loop(id: u64, to: f64, period: f64, tighten: Option<(f64, f64)>) -> (u64, f64, ExerciseState) {
    let cfg = Config::default_config();
    let mut desk = CommandDesk::new(&cfg);
    let (mut lp, mut ev, mut s) = enabled_loop(&cfg);
    let req = |command| RtRequest { id, command, origin: origin_bytes("test"), sender: Sender::EXOD };
    const NOW: u64 = 1_000_000_000;
    let cmd = Command::new(CommandKind::StartExercise)
        .with_joint(0)
        .with_exercise(spec(10.0, to, 2, period, 0.0))
        .with_request_id(id)
        .with_issued_ns(NOW);
    let Decision::Forward(RtCommand::StartExercise(mut r), _) = desk.decide(&cmd, NOW) else {
        panic!("the desk refused a valid exercise");
    };
    if let Some((rom_max, speed)) = tighten {
        r.envelope.rom.1 = rad(rom_max);
        r.envelope.max_speed = rad(speed);
        let rig = exo_daemon::safety::Limits::from_config(&cfg.joints[0].limits, cfg.joints[0].model.stiffness);
        r.limits = rig.with_envelope(&r.envelope);
    }
    assert_eq!(lp.apply(&req(RtCommand::StartExercise(r)), &mut ev).reason, ReasonCode::Ok);
    lp.cycle(0, &mut ev, &mut s);
    while lp.fault_bits() == 0 && s.exercise.state() == Ok(ExerciseState::Running) {
        lp.cycle(0, &mut ev, &mut s);
    }
    let q = s.joints()[0].q.to_degrees();
    lp.cycle(0, &mut ev, &mut s);
    (lp.fault_bits(), q, s.exercise.state().unwrap())
}

#[test]
fn the_loop_enforces_the_patient_range_and_speed() {
    // 10..50° at 2.4 s: 62.5°/s peak. The patient's range ends at 45°.
    assert_eq!(in_loop(1, 50.0, 2.4, None), (0, in_loop(1, 50.0, 2.4, None).1, ExerciseState::Completed));
    let (bits, q, state) = in_loop(2, 50.0, 2.4, Some((45.0, 90.0)));
    assert_eq!((bits, state), (1 << fault::ROM_SOFT, ExerciseState::Aborted), "range");
    assert!((45.0..45.5).contains(&q), "the range caught at {q:.2}°, not at the patient's 45°");
    // 10..40° at 1.6 s: 70°/s peak. The patient's speed is 40°/s.
    assert_eq!(in_loop(3, 40.0, 1.6, None).0, 0);
    let (bits, _, state) = in_loop(4, 40.0, 1.6, Some((60.0, 40.0)));
    assert_eq!((bits, state), (1 << fault::VELOCITY, ExerciseState::Aborted), "speed");
}

/// An exercise moves the joint's reference and the identification experiment adds its torque
/// to a hold of the joint: while one of them runs the other is refused, with the reason.
#[test]
fn an_exercise_and_the_identification_experiment_refuse_each_other() {
    let cfg = Config::default_config();
    let mut desk = CommandDesk::new(&cfg);
    let (mut lp, mut ev, mut s) = enabled_loop(&cfg);
    let req = |command| RtRequest { id: 1, command, origin: origin_bytes("test"), sender: Sender::EXOD };
    let identification = || {
        let p = exo_daemon::desk::identification_params(&cfg.joints[0], 0.5, 2.0).expect("valid parameters");
        RtCommand::StartIdentification {
            joint: 0,
            excitation: exo_control::excitation::Excitation::new(p, cfg.control_loop.control_dt()),
        }
    };
    let mut exercise = |id: u64| {
        let now = id * 1_000_000_000;
        let cmd = Command::new(CommandKind::StartExercise)
            .with_joint(0)
            .with_exercise(spec(10.0, 40.0, 1, 3.0, 0.0))
            .with_request_id(id)
            .with_issued_ns(now);
        let Decision::Forward(command @ RtCommand::StartExercise(_), _) = desk.decide(&cmd, now) else {
            panic!("the desk refused a valid exercise");
        };
        command
    };

    assert_eq!(lp.apply(&req(exercise(1)), &mut ev).reason, ReasonCode::Ok);
    lp.cycle(0, &mut ev, &mut s);
    let r = lp.apply(&req(identification()), &mut ev);
    assert_eq!(r.reason, ReasonCode::ExerciseActive, "identification during an exercise: {}", r.text);
    assert_eq!(lp.apply(&req(RtCommand::StopExercise), &mut ev).reason, ReasonCode::Ok);
    for _ in 0..1000 {
        lp.cycle(0, &mut ev, &mut s);
    }

    let r = lp.apply(&req(identification()), &mut ev);
    assert_eq!(r.reason, ReasonCode::Ok, "identification once the exercise has stopped: {}", r.text);
    lp.cycle(0, &mut ev, &mut s);
    assert!(s.joints[0].is_excited(), "the experiment runs");
    let r = lp.apply(&req(exercise(2)), &mut ev);
    assert_eq!(r.reason, ReasonCode::WrongMode, "an exercise during the experiment: {}", r.text);
    lp.cycle(0, &mut ev, &mut s);
    assert!(s.joints[0].is_excited(), "the experiment goes on");
}
