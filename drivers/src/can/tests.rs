//! The CAN rig end to end on the host: `CanRig` over an in-memory bus (virtual clock) against
//! the emulated drive and joint encoder with the knee behind them. Bring-up frame by frame,
//! the cycle's frame pattern, closed-loop tracking, and every fault with its safe frame.

use std::time::Duration;

use crate::can::bus::{CanBus, MemBus, Origin};
use crate::can::config::EXAMPLE_TOML;
use crate::can::emu::inject::Injection;
use crate::can::emu::{plant_from_toml, EmuJointSpec, EmuOptions, RigEmulator};
use crate::can::{BringUpError, CanRig, CanRigConfig};
use crate::canopen::cia402::DriveState;
use crate::canopen::error_frame::{ControllerStatus, ErrorClass};
use crate::canopen::nmt::{encode_command, NmtCommand, NmtTarget};
use crate::canopen::pdo::{self, DriveRpdo1};
use crate::canopen::sdo::{encode_download, encode_upload, SdoError, SdoWrite};
use crate::canopen::{CanFrame, NodeId, CAN_ERR_FLAG};
use crate::plant::{LoadParams, PlantParams};
use crate::{JointReading, Rig, RigFault};
use exo_control::pd::{CascadePd, PdGains};
use exo_control::{Controller, Measurement, Reference};

const PERIOD: Duration = Duration::from_millis(1);
const P_NS: u64 = 1_000_000;

type TestRig = CanRig<MemBus<RigEmulator>>;

fn cfg() -> CanRigConfig {
    CanRigConfig::from_toml_document(EXAMPLE_TOML).unwrap().unwrap()
}

/// The knee of config/exod.toml's `[plant]` (a copy, so that these tests do not depend on
/// the state of the config file; `the_repository_config_has_a_usable_plant` checks the file).
const PLANT_TOML: &str = r#"
[plant]
substeps = 5
actuation_delay_periods = 1
[plant.motor]
inertia = 2.2e-3
damping = 0.2
[plant.spring]
stiffness = 114.59
[plant.cable]
preload = 40.0
pulley_radius = 0.03
friction_coefficient = 0.08
curvature = 1.5708
friction_smoothing = 0.02
backlash = 0.000873
[plant.link]
mass = 2.0
com_distance = 0.22
inertia_com = 0.012
[plant.encoders]
joint_counts_per_rev = 131072.0
motor_counts_per_rev = 122880.0
"#;

fn plant() -> PlantParams {
    plant_from_toml(PLANT_TOML).unwrap()
}

#[test]
fn the_repository_config_has_a_usable_plant() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/exod.toml");
    let text = std::fs::read_to_string(path).unwrap();
    plant_from_toml(&text).unwrap();
}

fn emulator(cfg: &CanRigConfig, injections: &[&str], q0: f64) -> RigEmulator {
    let joints = EmuJointSpec::from_config(cfg, plant(), LoadParams::default(), q0, 123_456).unwrap();
    let opts = EmuOptions {
        injections: injections.iter().map(|s| Injection::parse(s).unwrap()).collect(),
        ..EmuOptions::default()
    };
    RigEmulator::new(joints, opts).unwrap()
}

fn up_with(cfg: &CanRigConfig, emu: RigEmulator) -> TestRig {
    CanRig::bring_up_on(MemBus::new(emu), cfg, PERIOD).unwrap()
}

fn up(injections: &[&str]) -> TestRig {
    let c = cfg();
    up_with(&c, emulator(&c, injections, 0.0))
}

#[derive(Debug)]
struct Step {
    begin: Result<(), RigFault>,
    read: Result<(), RigFault>,
    write: Result<(), RigFault>,
    reading: JointReading,
}

/// One cycle on the virtual clock: begin, read, write `torque`, sleep to the next period.
fn step(rig: &mut TestRig, torque: f64) -> Step {
    step_with(rig, |_| torque)
}

/// One cycle whose torque is computed from this cycle's reading, as the loop does.
fn step_with(rig: &mut TestRig, law: impl FnOnce(&JointReading) -> f64) -> Step {
    let start = rig.bus().now_ns();
    let begin = rig.begin_cycle();
    let mut r = [JointReading::default()];
    let read = rig.read(&mut r);
    let write = rig.write(&[law(&r[0])]);
    rig.bus_mut().advance_to(start + P_NS);
    Step { begin, read, write, reading: r[0] }
}

fn rpdos_after(rig: &TestRig, t_ns: u64) -> Vec<DriveRpdo1> {
    let n1 = NodeId::new(1).unwrap();
    rig.bus()
        .log
        .iter()
        .filter(|l| l.origin == Origin::Master && l.t_ns >= t_ns)
        .filter_map(|l| DriveRpdo1::decode(&l.frame, n1).ok())
        .collect()
}

fn is_safe(r: &DriveRpdo1) -> bool {
    r.target_torque == 0 && r.controlword & 0x0F != 0x0F
}

/// Enables and waits until the drive is in Operation enabled.
fn enable(rig: &mut TestRig) {
    rig.set_enabled(true).unwrap();
    for _ in 0..10 {
        step(rig, 0.0);
        if rig.is_enabled() {
            return;
        }
    }
    panic!("not enabled: {:?}", rig.joint_status(0));
}

#[test]
fn bring_up_sends_the_contract_frame_by_frame_and_enables_nothing() {
    let rig = up(&[]);
    let n1 = NodeId::new(1).unwrap();
    let n2 = NodeId::new(2).unwrap();
    let mut want = vec![
        encode_command(NmtCommand::ResetCommunication, NmtTarget::Node(n1)),
        encode_command(NmtCommand::ResetCommunication, NmtTarget::Node(n2)),
        encode_download(n1, &SdoWrite::u16(0x6040, 0, 0)),
        encode_download(n1, &SdoWrite::i16(0x6071, 0, 0)),
        encode_upload(n1, 0x6076, 0),
        // the drive's own limits, each read back: max torque (the rated torque without
        // max_torque_nm), quick stop on a lost master, quick-stop ramp then Switch on disabled,
        // the power stage off at once on a fault
        encode_download(n1, &SdoWrite::u16(0x6072, 0, 1000)),
        encode_upload(n1, 0x6072, 0),
        encode_download(n1, &SdoWrite::i16(0x6007, 0, 3)),
        encode_upload(n1, 0x6007, 0),
        encode_download(n1, &SdoWrite::i16(0x605A, 0, 2)),
        encode_upload(n1, 0x605A, 0),
        encode_download(n1, &SdoWrite::i16(0x605E, 0, 0)),
        encode_upload(n1, 0x605E, 0),
        encode_download(n1, &SdoWrite::i8(0x6060, 0, 10)),
        encode_upload(n1, 0x6061, 0),
    ];
    for c in [pdo::drive_rpdo1_config(n1), pdo::drive_tpdo1_config(n1), pdo::drive_tpdo2_config(n1)] {
        want.extend(pdo::configure(&c).unwrap().iter().map(|w| encode_download(n1, w)));
    }
    want.push(encode_download(n1, &SdoWrite::u16(0x1017, 0, 50)));
    want.push(encode_download(n1, &SdoWrite::u32(0x1016, 1, 0x007F_00FA)));
    want.extend(pdo::configure(&pdo::encoder_tpdo1_config(n2)).unwrap().iter().map(|w| encode_download(n2, w)));
    want.push(encode_download(n2, &SdoWrite::u16(0x1017, 0, 50)));
    want.push(encode_upload(n1, 0x6064, 0));
    want.push(encode_upload(n2, 0x6004, 0));
    want.push(encode_command(NmtCommand::Start, NmtTarget::Node(n1)));
    want.push(encode_command(NmtCommand::Start, NmtTarget::Node(n2)));
    let sent: Vec<CanFrame> = rig.bus().sent_by_master().map(|l| l.frame).filter(|f| f.id != 0x77F).collect();
    assert_eq!(sent.len(), want.len(), "{sent:#x?}");
    for (i, (got, want)) in sent.iter().zip(&want).enumerate() {
        assert_eq!(got, want, "frame {i}");
    }
    // every SDO request was acknowledged, none aborted
    let answers: Vec<&CanFrame> =
        rig.bus().log.iter().filter(|l| (0x581..=0x582).contains(&l.frame.id)).map(|l| &l.frame).collect();
    assert_eq!(answers.len(), want.len() - 4);
    assert!(answers.iter().all(|f| f.data[0] != 0x80), "{answers:#x?}");
    // exod's heartbeat ran during bring-up
    assert!(rig.bus().sent_by_master().any(|l| l.frame == CanFrame::from_array(0x77F, [0x05])));
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::SwitchOnDisabled));
    assert!(!rig.is_enabled());
    assert_eq!(rig.latched_fault(), None);
}

#[test]
fn nothing_enables_until_asked_then_it_does_in_a_few_cycles() {
    let mut rig = up(&[]);
    let t0 = rig.bus().now_ns();
    for _ in 0..300 {
        let s = step(&mut rig, 5.0);
        assert!(s.begin.is_ok() && s.read.is_ok() && s.write.is_ok(), "{s:?}");
        assert!(s.reading.fresh);
    }
    let r = rpdos_after(&rig, t0);
    assert_eq!(r.len(), 300);
    assert!(r.iter().all(|r| *r == DriveRpdo1 { controlword: 0, target_torque: 0 }), "{r:?}");
    let s = rig.bus().peer.summary();
    assert_eq!(s.joints[0].enable_entries, 0);
    assert_eq!(s.joints[0].max_abs_torque_per_mille, 0);
    let t1 = rig.bus().now_ns();
    enable(&mut rig);
    let cws: Vec<u16> = rpdos_after(&rig, t1).iter().map(|r| r.controlword).collect();
    assert_eq!(cws[..3], [0x0006, 0x0007, 0x000F], "{cws:x?}");
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::OperationEnabled));
}

#[test]
fn every_cycle_is_sync_then_tpdos_then_exactly_one_rpdo() {
    let mut rig = up(&[]);
    let t0 = rig.bus().now_ns();
    enable(&mut rig);
    for _ in 0..200 {
        step(&mut rig, 0.5);
    }
    let log: Vec<_> = rig.bus().log.iter().filter(|l| l.t_ns >= t0).collect();
    let syncs: Vec<u64> = log.iter().filter(|l| l.frame.id == 0x080).map(|l| l.t_ns).collect();
    assert!(syncs.len() >= 200);
    for w in syncs.windows(2) {
        assert_eq!(w[1] - w[0], P_NS, "SYNC period");
    }
    // between consecutive SYNCs: the three TPDOs, then one RPDO1
    let mut ids_between: Vec<Vec<u32>> = vec![];
    for l in &log {
        if l.frame.id == 0x080 {
            ids_between.push(vec![]);
        } else if let Some(v) = ids_between.last_mut() {
            if l.frame.id != 0x77F && l.frame.id != 0x701 && l.frame.id != 0x702 {
                v.push(l.frame.id);
            }
        }
    }
    for (k, ids) in ids_between.iter().enumerate().take(ids_between.len() - 1) {
        assert_eq!(ids, &vec![0x181, 0x281, 0x182, 0x201], "cycle {k}");
    }
    let st = rig.stats();
    assert_eq!((st.missing_pdos, st.late_pdos, st.bad_pdos), (0, 0, 0));
    assert!(st.complete_cycles >= 200 && st.max_pdo_latency_ns == 50_000, "{st:?}");
}

#[test]
fn the_knee_follows_a_setpoint_in_closed_loop() {
    let mut rig = up(&[]);
    enable(&mut rig);
    let rms = track(&mut rig, 3000, |_| ());
    assert!(rms < 1.0, "RMS error {rms}°");
    assert_eq!(rig.stats().missing_pdos, 0);
}

/// The cascade PD follows 0° → 20° → 0° (period π s) for `cycles` cycles, every step
/// checked to succeed; `each` sees every reading. The RMS tracking error after 0.5 s, degrees.
fn track(rig: &mut TestRig, cycles: u32, mut each: impl FnMut(&JointReading)) -> f64 {
    let dt = PERIOD.as_secs_f64();
    let gains = PdGains { kp1: 32.0, kd1: 0.05, kp2: 200.0, kd2: 1.0, derivative_cutoff: 200.0 };
    let mut pd = CascadePd::new(gains, dt);
    // 0° to 20° and back, period π s
    let reference = Reference::from_degrees(10.0, &[(10.0, 2.0, -core::f64::consts::FRAC_PI_2)]).unwrap();
    let reference = reference.starting_at(0.0);
    let first = step(rig, 0.0).reading;
    let m = |r: &JointReading| Measurement { q: r.q, theta: r.theta, torque_applied: r.torque_actual };
    pd.reset(&m(&first), &reference.sample(0.0));
    let mut sq = 0.0;
    let mut n = 0;
    for k in 1..=cycles {
        let t = f64::from(k) * dt;
        let r = reference.sample(t);
        let s = step_with(rig, |rd| pd.step(&m(rd), &r).0.clamp(-15.0, 15.0));
        assert!(s.read.is_ok() && s.write.is_ok(), "{s:?}");
        let reading = s.reading;
        each(&reading);
        if t > 0.5 {
            sq += (reading.q - r.d[0]).powi(2);
            n += 1;
        }
        // the rig's q agrees with the plant's (up to the one cycle a lost sample is held)
        let truth = rig.bus().peer.truth(0).unwrap();
        assert!((reading.q - truth.q).abs() < 2e-3, "q {} vs {}", reading.q, truth.q);
        assert!(reading.q.to_degrees().abs() < 25.0, "q {}°", reading.q.to_degrees());
    }
    (sq / f64::from(n)).sqrt().to_degrees()
}

/// Runs enabled with a holding torque until the fault latches; checks that the first RPDO1 at
/// or after the detection is safe, that every later one is, and that the fault stays latched
/// over 50 more cycles. Returns the fault and the cycles from the first affected SYNC to the
/// detection (0: detected in the cycle of that SYNC).
fn fault_case(injections: &[&str], inject_at_s: f64) -> (TestRig, RigFault, i64) {
    let mut rig = up(injections);
    enable(&mut rig);
    let sync0 = rig.bus().peer.syncs() as i64;
    let mut detected = None;
    for k in 0..3000 {
        let s = step(&mut rig, 0.3);
        if s.read.is_err() || s.begin.is_err() {
            detected = Some(k);
            break;
        }
    }
    let k = detected.expect("no fault detected");
    let fault = rig.latched_fault().unwrap();
    let t_detect = rig.fault_detected_at_ns().unwrap();
    for _ in 0..50 {
        let s = step(&mut rig, 0.3);
        assert_eq!(s.read.err().or(s.begin.err()), Some(fault), "latched");
        assert_eq!(s.write, Err(fault));
        assert!(!rig.is_enabled());
    }
    let after = rpdos_after(&rig, t_detect);
    assert!(after.len() >= 50);
    assert!(after.iter().all(is_safe), "{after:?}");
    // while latched, still exactly one RPDO1 per SYNC period
    let mut per_period: Vec<usize> = vec![];
    for l in rig.bus().log.iter().filter(|l| l.t_ns > t_detect && l.origin == Origin::Master) {
        if l.frame.id == 0x080 {
            per_period.push(0);
        } else if l.frame.id == 0x201 {
            if let Some(n) = per_period.last_mut() {
                *n += 1;
            }
        }
    }
    per_period.pop();
    assert!(per_period.iter().all(|&n| n == 1), "{per_period:?}");
    // The loop's cycle k is the emulator's SYNC number sync0 + k + 1; the injection acts
    // from SYNC number at/period on.
    let inject_sync = (inject_at_s / PERIOD.as_secs_f64()).round() as i64;
    (rig, fault, sync0 + k as i64 + 1 - inject_sync)
}

#[test]
fn pdo_drop_beyond_the_limit_is_a_sensor_fault() {
    let (_, fault, lag) = fault_case(&["drop-pdo:node=2:at=0.1:for=0.05"], 0.1);
    assert_eq!(fault, RigFault::SensorTimeout { joint: 0 });
    assert_eq!(lag, 2); // missing_pdo_limit = 3: the third missing cycle
}

#[test]
fn a_short_pdo_drop_is_only_counted() {
    let mut rig = up(&["drop-pdo:node=1:pdo=2:at=0.05:for=0.0015"]);
    enable(&mut rig);
    for _ in 0..200 {
        let s = step(&mut rig, 0.3);
        assert!(s.read.is_ok(), "{s:?}");
    }
    let st = rig.joint_status(0).unwrap();
    assert_eq!(st.missing_total, [0, 2, 0]);
    assert!(rig.is_enabled());
}

#[test]
fn emcy_is_a_drive_fault_with_its_code_and_the_safe_frame_goes_out_the_same_cycle() {
    let (rig, fault, lag) = fault_case(&["emcy:node=1:at=0.1:code=0x4310"], 0.1);
    assert_eq!(fault, RigFault::DriveFault { joint: 0, code: 0x4310 });
    assert_eq!(lag, 0);
    assert_eq!(rig.joint_status(0).unwrap().emcy_code, 0x4310);
}

#[test]
fn statusword_fault_bit_is_a_drive_fault_and_reset_needs_reset_fault_and_enable() {
    let (mut rig, fault, lag) = fault_case(&["drive-fault:node=1:at=0.1"], 0.1);
    assert_eq!(fault, RigFault::DriveFault { joint: 0, code: 0 });
    assert_eq!(lag, 0);
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::Fault));
    // no automatic fault reset, ever
    let n1 = NodeId::new(1).unwrap();
    assert!(!rig.bus().log.iter().any(|l| DriveRpdo1::decode(&l.frame, n1).is_ok_and(|r| r.controlword & 0x80 != 0)));
    // reset: one rising edge of bit 7, the drive leaves Fault, but stays disabled
    let t = rig.bus().now_ns();
    rig.reset_fault().unwrap();
    for _ in 0..20 {
        let s = step(&mut rig, 0.3);
        assert!(s.read.is_ok(), "{s:?}");
    }
    let after = rpdos_after(&rig, t);
    assert_eq!(after.iter().filter(|r| r.controlword & 0x80 != 0).count(), 1);
    assert!(after.iter().all(is_safe));
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::SwitchOnDisabled));
    assert!(!rig.is_enabled());
    enable(&mut rig);
}

#[test]
fn a_lost_node_heartbeat_is_a_heartbeat_timeout() {
    let (mut rig, fault, _) = fault_case(&["stop-heartbeat:node=2:at=0.1:for=1.0"], 0.1);
    assert_eq!(fault, RigFault::HeartbeatTimeout { node: 2 });
    // the cause persists: reset_fault says so
    assert_eq!(rig.reset_fault(), Err(RigFault::HeartbeatTimeout { node: 2 }));
    for _ in 0..1000 {
        step(&mut rig, 0.0);
    }
    rig.reset_fault().unwrap();
    assert!(step(&mut rig, 0.0).read.is_ok());
}

#[test]
fn silence_is_detected_as_missing_pdos_first() {
    let (_, fault, lag) = fault_case(&["silent:at=0.1"], 0.1);
    assert_eq!(fault, RigFault::SensorTimeout { joint: 0 });
    assert_eq!(lag, 2);
}

#[test]
fn bus_off_is_a_bus_error_and_recovery_does_not_re_enable() {
    let (mut rig, fault, lag) = fault_case(&["bus-off:at=0.1:for=0.2"], 0.1);
    assert_eq!(fault, RigFault::BusError { class: ErrorClass::BUS_OFF });
    assert_eq!(lag, 0);
    assert!(rig.bus_off());
    assert_eq!(rig.reset_fault(), Err(fault), "still bus-off");
    let t = rig.bus().now_ns();
    for _ in 0..400 {
        step(&mut rig, 0.3);
    }
    assert!(!rig.bus_off(), "restarted");
    // after the restart: still latched, still disabled, nothing but safe frames
    assert_eq!(rig.latched_fault(), Some(fault));
    assert!(rpdos_after(&rig, t).iter().all(is_safe));
    assert_eq!(rig.bus().peer.summary().joints[0].enable_entries, 1);
    rig.reset_fault().unwrap();
    for _ in 0..20 {
        assert!(step(&mut rig, 0.3).read.is_ok());
    }
    assert!(!rig.is_enabled() && rpdos_after(&rig, t).iter().all(is_safe));
    enable(&mut rig);
    assert_eq!(rig.bus().peer.summary().joints[0].enable_entries, 2);
}

#[test]
fn error_passive_and_controller_problems_are_bus_errors_restarts_are_not() {
    let mut rig = up(&[]);
    enable(&mut rig);
    rig.bus_mut().inject(CanFrame::from_array(CAN_ERR_FLAG | ErrorClass::RESTARTED, [0; 8]));
    rig.bus_mut().inject(CanFrame::from_array(CAN_ERR_FLAG | ErrorClass::LOST_ARBITRATION, [0; 8]));
    assert!(step(&mut rig, 0.1).read.is_ok());
    rig.bus_mut().inject(CanFrame::from_array(CAN_ERR_FLAG | ErrorClass::CONTROLLER, [0, 0x20, 0, 0, 0, 0, 0, 0]));
    let t = rig.bus().now_ns();
    let s = step(&mut rig, 0.1);
    assert_eq!(s.begin, Err(RigFault::BusError { class: ErrorClass::CONTROLLER }));
    assert!(rpdos_after(&rig, t).iter().all(is_safe));
}

#[test]
fn a_failed_send_latches_and_nothing_queued_goes_out_later() {
    let mut rig = up(&[]);
    enable(&mut rig);
    step(&mut rig, 0.4);
    rig.bus_mut().fail_sends = Some(105); // ENOBUFS
    let s = step(&mut rig, 0.4);
    assert_eq!(s.begin, Err(RigFault::SendFailed { errno: 105 }));
    rig.bus_mut().fail_sends = None;
    let t = rig.bus().now_ns();
    let s = step(&mut rig, 0.4);
    assert_eq!(s.write, Err(RigFault::SendFailed { errno: 105 }));
    let after = rpdos_after(&rig, t);
    assert_eq!(after.len(), 1);
    assert!(is_safe(&after[0]), "{after:?}");
}

/// The loop hangs for 0.5 s (> the 0.25 s consumer time) while driving: the drive reacts on
/// its own, as bring-up's 0x6007 told it; exod's next cycle latches the EMCY.
fn hang_while_driving(cfg: &CanRigConfig) -> TestRig {
    let mut rig = up_with(cfg, emulator(cfg, &[], 0.0));
    enable(&mut rig);
    for _ in 0..10 {
        step(&mut rig, 0.3);
    }
    let now = rig.bus().now_ns();
    rig.bus_mut().advance_to(now + 500 * P_NS);
    assert_eq!(rig.bus().peer.applied_per_mille(0), Some(0));
    let s = step(&mut rig, 0.3);
    assert!(matches!(s.begin.or(s.read), Err(RigFault::DriveFault { joint: 0, code: 0x8130 })), "{s:?}");
    rig
}

#[test]
fn the_drive_quick_stops_itself_when_exods_heartbeat_stops() {
    let rig = hang_while_driving(&cfg());
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::SwitchOnDisabled), "quick stop, then disabled");
    let j = &rig.bus().peer.summary().joints[0];
    assert_eq!((j.quick_stops, j.faults), (1, 0), "0x6007 = 3: a quick stop, not a fault");
    let events = rig.bus().peer.events().join("\n");
    assert!(events.contains("Operation enabled -> Quick stop active"), "{events}");
}

#[test]
fn the_abort_connection_option_is_configurable() {
    use crate::can::config::AbortConnectionOption;
    for (option, faults, quick_stops, state) in [
        (AbortConnectionOption::Fault, 1, 0, DriveState::Fault),
        (AbortConnectionOption::DisableVoltage, 0, 0, DriveState::SwitchOnDisabled),
    ] {
        let mut c = cfg();
        c.joints[0].abort_connection_option = option;
        let rig = hang_while_driving(&c);
        assert_eq!(rig.bus().peer.drive_state(0), Some(state), "{option:?}");
        let j = &rig.bus().peer.summary().joints[0];
        assert_eq!((j.faults, j.quick_stops), (faults, quick_stops), "{option:?}");
    }
}

#[test]
fn leaving_operation_enabled_unasked_is_a_fault_not_a_re_enable() {
    let mut rig = up(&[]);
    enable(&mut rig);
    // somebody else (a service tool) sends a quick stop by SDO
    let n1 = NodeId::new(1).unwrap();
    let mut out = vec![];
    let now = rig.bus().now_ns();
    rig.bus_mut().peer.on_frame(now, &encode_download(n1, &SdoWrite::u16(0x6040, 0, 0x0002)), &mut out);
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::QuickStopActive));
    let t = rig.bus().now_ns();
    let s = step(&mut rig, 0.3);
    assert_eq!(s.read, Err(RigFault::DriveFault { joint: 0, code: 0 }));
    for _ in 0..20 {
        step(&mut rig, 0.3);
    }
    assert!(rpdos_after(&rig, t).iter().all(is_safe));
    assert_eq!(rig.bus().peer.summary().joints[0].enable_entries, 1);
}

#[test]
fn readings_convert_with_inverted_motor_and_encoder_and_an_offset() {
    let mut c = cfg();
    c.joints[0].motor_inverted = true;
    c.joints[0].encoder_inverted = true;
    c.joints[0].encoder_zero_offset = 1000;
    c.joints[0].gear_ratio = 50.0;
    c.joints[0].pulley_ratio = 1.5;
    let emu = emulator(&c, &[], 0.3);
    let mut rig = up_with(&c, emu);
    let r = step(&mut rig, 0.0).reading;
    let truth = rig.bus().peer.truth(0).unwrap();
    assert!((r.q - truth.q).abs() < 1e-4, "{} vs {}", r.q, truth.q);
    assert!((r.q - 0.3).abs() < 1e-3);
    // θ is zeroed at bring-up to q (the spring's deflection then is the unknown); from there
    // on it moves as the motor does (here: the free motor, pushed back by the spring)
    assert!((r.theta - r.q).abs() < 1e-3, "{} vs {}", r.theta, r.q);
    for _ in 0..20 {
        step(&mut rig, 0.0);
    }
    let r2 = step(&mut rig, 0.0).reading;
    let truth2 = rig.bus().peer.truth(0).unwrap();
    let (moved, true_moved) = (r2.theta - r.theta, truth2.theta - truth.theta);
    assert!(true_moved < -1e-3 && (moved - true_moved).abs() < 1e-4, "{moved} vs {true_moved}");
    enable(&mut rig);
    for _ in 0..50 {
        step(&mut rig, 1.0);
    }
    let st = rig.joint_status(0).unwrap();
    assert!((st.torque_actual - 1.0).abs() < 0.02, "{}", st.torque_actual);
    let truth = rig.bus().peer.truth(0).unwrap();
    assert!(truth.dtheta * st.velocity >= 0.0 && (st.velocity - truth.dtheta).abs() < 0.05, "{st:?} {truth:?}");
}

#[test]
fn an_absolute_motor_offset_is_used_as_configured() {
    let mut c = cfg();
    c.joints[0].motor_offset_increments = Some(123_456);
    let emu = emulator(&c, &[], 0.0);
    let mut rig = up_with(&c, emu);
    let r = step(&mut rig, 0.0).reading;
    let truth = rig.bus().peer.truth(0).unwrap();
    assert!((r.theta - truth.theta).abs() < 1e-4, "{} vs {}", r.theta, truth.theta);
    // no 0x6064 / 0x6004 reads at bring-up
    assert!(!rig.bus().sent_by_master().any(|l| l.frame == encode_upload(NodeId::new(1).unwrap(), 0x6064, 0)));
}

#[test]
fn bring_up_errors_say_what_and_where() {
    let c = cfg();
    // nobody there
    let e = CanRig::bring_up_on(MemBus::new(crate::can::bus::SilentPeer), &c, PERIOD).unwrap_err();
    assert!(matches!(e, BringUpError::NoBootUp { node: 1, .. }), "{e}");
    // a drive with another rated torque
    let mut other = c.clone();
    other.joints[0].rated_torque_mnm = 300;
    let e = CanRig::bring_up_on(MemBus::new(emulator(&other, &[], 0.0)), &c, PERIOD).unwrap_err();
    assert!(matches!(e, BringUpError::RatedTorqueMismatch { node: 1, configured: 250, drive: 300 }), "{e}");
    assert!(e.to_string().contains("0x6076"), "{e}");
    // a node that goes silent mid-configuration: SDO timeout after the retries
    let e = CanRig::bring_up_on(MemBus::new(emulator(&c, &["silent:node=2:at=0"], 0.0)), &c, PERIOD).unwrap_err();
    assert!(matches!(e, BringUpError::NoBootUp { node: 2, .. }), "{e}");
    // an invalid config
    let mut bad = c.clone();
    bad.sync_deadline_fraction = 2.0;
    let e = CanRig::bring_up_on(MemBus::new(emulator(&c, &[], 0.0)), &bad, PERIOD).unwrap_err();
    assert!(e.to_string().contains("sync_deadline_fraction"), "{e}");
}

#[test]
fn real_time_mode_follows_the_clock_not_the_syncs() {
    let c = cfg();
    let joints = EmuJointSpec::from_config(&c, plant(), LoadParams::default(), 0.2, 0).unwrap();
    let emu = RigEmulator::new(joints, EmuOptions { lockstep: false, ..EmuOptions::default() }).unwrap();
    let mut rig = up_with(&c, emu);
    let t0 = rig.bus().now_ns();
    let plant_t0 = rig.bus().peer.truth(0).unwrap().t;
    for _ in 0..200 {
        step(&mut rig, 0.0);
    }
    // a gap without SYNC: the knee keeps falling (the drive is disabled)
    rig.bus_mut().advance_to(t0 + 300 * P_NS);
    let q_before = rig.bus().peer.truth(0).unwrap().q;
    for _ in 0..100 {
        step(&mut rig, 0.0);
    }
    let truth = rig.bus().peer.truth(0).unwrap();
    let elapsed = (rig.bus().now_ns() - t0) as f64 * 1e-9;
    assert!((truth.t - plant_t0 - elapsed).abs() < 2e-3, "plant {} s, clock {elapsed} s", truth.t - plant_t0);
    assert!(truth.q < q_before, "the knee falls under gravity");
    assert_eq!(rig.bus().peer.syncs(), 300);
}

#[test]
fn a_frozen_encoder_is_not_a_can_fault() {
    let mut rig = up(&["freeze-encoder:at=0.001"]);
    enable(&mut rig);
    let q0 = step(&mut rig, 2.0).reading.q;
    assert_eq!(q0, 0.0);
    for _ in 0..300 {
        let s = step(&mut rig, 2.0);
        assert!(s.read.is_ok() && s.reading.fresh, "{s:?}");
        assert_eq!(s.reading.q, q0);
    }
    assert!((rig.bus().peer.truth(0).unwrap().q - q0).abs() > 0.01, "the knee moved");
}

#[test]
fn two_joints_are_brought_up_and_driven_independently() {
    let mut c = cfg();
    let mut j = c.joints[0].clone();
    j.drive_node = 3;
    j.encoder_node = 4;
    j.motor_inverted = true;
    c.joints.push(j);
    // two joints at 1 kHz load a 1 Mbit/s bus to 90 %: above the default ceiling
    c.max_bus_load = 0.95;
    let mut rig = up_with(&c, emulator(&c, &["drop-pdo:node=4:at=0.2"], 0.0));
    assert_eq!(rig.joints(), 2);
    rig.set_enabled(true).unwrap();
    let mut r = [JointReading::default(); 2];
    let mut first_err = None;
    for _ in 0..400 {
        let start = rig.bus().now_ns();
        let _ = rig.begin_cycle();
        let read = rig.read(&mut r);
        let _ = rig.write(&[1.0, 1.0]);
        rig.bus_mut().advance_to(start + P_NS);
        if let (Err(e), None) = (read, first_err) {
            first_err = Some(e);
            // both joints moved the same way (the second one's motor is inverted)
            let (a, b) = (rig.bus().peer.truth(0).unwrap(), rig.bus().peer.truth(1).unwrap());
            assert!(a.q > 0.0 && (a.q - b.q).abs() < 1e-6, "{a:?} {b:?}");
            // joint 1's reading holds its last sample (not fresh)
            assert!((r[0].q - a.q).abs() < 1e-3 && r[0].fresh && !r[1].fresh);
            assert!((r[1].q - b.q).abs() < 0.01);
        }
    }
    assert_eq!(first_err, Some(RigFault::SensorTimeout { joint: 1 }));
    // both drives got Disable voltage
    for node in [1u8, 3] {
        let n = NodeId::new(node).unwrap();
        let last = rig.bus().log.iter().rev().find_map(|l| DriveRpdo1::decode(&l.frame, n).ok()).unwrap();
        assert!(is_safe(&last), "node {node}: {last:?}");
    }
}

#[test]
fn without_an_nmt_reset_a_boot_up_or_heartbeat_is_enough() {
    let mut c = cfg();
    c.nmt_reset = crate::can::NmtReset::None;
    let rig = up_with(&c, emulator(&c, &[], 0.0));
    assert!(!rig.bus().sent_by_master().any(|l| l.frame.id == 0 && l.frame.data[0] & 0x80 != 0));
    assert!(rig
        .bus()
        .sent_by_master()
        .any(|l| l.frame == encode_command(NmtCommand::Start, NmtTarget::Node(NodeId::new(2).unwrap()))));
}

/// Passes everything through except the answers of one SDO server once `after` of them went.
#[derive(Debug)]
struct MuteSdo {
    inner: RigEmulator,
    server: u32,
    after: usize,
    seen: usize,
    requests: std::rc::Rc<std::cell::RefCell<Vec<CanFrame>>>,
}

impl crate::can::bus::MemPeer for MuteSdo {
    fn on_frame(&mut self, now: u64, frame: &CanFrame, out: &mut Vec<CanFrame>) {
        if frame.id == self.server + 0x80 {
            self.requests.borrow_mut().push(*frame);
        }
        let mut mine = vec![];
        self.inner.on_frame(now, frame, &mut mine);
        for f in mine {
            if f.id == self.server {
                self.seen += 1;
                if self.seen > self.after {
                    continue;
                }
            }
            out.push(f);
        }
    }
    fn tick(&mut self, now: u64, out: &mut Vec<CanFrame>) {
        self.inner.tick(now, out);
    }
}

#[test]
fn sdo_timeouts_are_retried_then_reported() {
    let c = cfg();
    let requests = std::rc::Rc::default();
    let peer = MuteSdo {
        inner: emulator(&c, &[], 0.0),
        server: 0x581,
        after: 3,
        seen: 0,
        requests: std::rc::Rc::clone(&requests),
    };
    let e = CanRig::bring_up_on(MemBus::new(peer), &c, PERIOD).unwrap_err();
    let BringUpError::Sdo { node: 1, step, error: SdoError::Timeout { .. } } = &e else { panic!("{e}") };
    assert!(step.contains("0x6072"), "{e}");
    assert!(e.to_string().contains("timeout"), "{e}");
    // sdo_retries = 2: three requests, each followed by an abort (0x05040000) on timeout
    let n1 = NodeId::new(1).unwrap();
    let req = encode_download(n1, &SdoWrite::u16(0x6072, 0, 1000));
    let abort = crate::canopen::sdo::encode_abort(n1, 0x6072, 0, crate::canopen::sdo::ABORT_TIMEOUT);
    let r = requests.borrow();
    assert_eq!(r[3..], [req, abort, req, abort, req, abort], "{r:#x?}");
}

mod no_alloc {
    //! The per-cycle methods allocate nothing (the bus's own work, here the in-memory bus and
    //! the emulator, is not counted: the SocketCAN bus does not allocate either).
    use super::*;
    use crate::can::bus::RxFrame;
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    struct Counting;

    thread_local! {
        static ON: Cell<bool> = const { Cell::new(false) };
        static ALLOCS: Cell<u64> = const { Cell::new(0) };
    }

    // SAFETY: delegates to the system allocator; only counts.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            if ON.try_with(|on| on.get()).unwrap_or(false) {
                let _ = ALLOCS.try_with(|n| n.set(n.get() + 1));
            }
            // SAFETY: same contract as the caller's.
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: same contract as the caller's.
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            if ON.try_with(|on| on.get()).unwrap_or(false) {
                let _ = ALLOCS.try_with(|n| n.set(n.get() + 1));
            }
            // SAFETY: same contract as the caller's.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }

    #[global_allocator]
    static GLOBAL: Counting = Counting;

    /// Counting is paused inside the bus.
    #[derive(Debug)]
    struct Paused<B>(B);

    fn paused<T>(f: impl FnOnce() -> T) -> T {
        let was = ON.with(|on| on.replace(false));
        let r = f();
        ON.with(|on| on.set(was));
        r
    }

    impl<B: CanBus> CanBus for Paused<B> {
        fn send(&mut self, frame: &CanFrame) -> Result<(), crate::can::bus::BusIoError> {
            paused(|| self.0.send(frame))
        }
        fn try_recv(&mut self) -> Result<Option<RxFrame>, crate::can::bus::BusIoError> {
            paused(|| self.0.try_recv())
        }
        fn wait(&mut self, deadline_ns: u64) -> Result<(), crate::can::bus::BusIoError> {
            paused(|| self.0.wait(deadline_ns))
        }
        fn now_ns(&self) -> u64 {
            paused(|| self.0.now_ns())
        }
    }

    #[test]
    fn cycles_faults_and_resets_do_not_allocate() {
        let c = cfg();
        let emu = emulator(
            &c,
            &[
                "emcy:at=0.3",
                "drop-pdo:node=2:at=0.5:for=0.01",
                "bus-off:at=0.7:for=0.05",
                "error-warning:at=0.2",
                "error-passive:at=0.25:for=0.01",
                "lossy:at=0.4:for=0.05:drop=0.3",
                "delay-pdo:at=0.6:for=0.02:by=0.0008",
            ],
            0.0,
        );
        let mut rig = CanRig::bring_up_on(Paused(MemBus::new(emu)), &c, PERIOD).unwrap();
        let mut readings = [JointReading::default()];
        ON.with(|on| on.set(true));
        for k in 0..1000u32 {
            let start = rig.bus().now_ns();
            let _ = rig.begin_cycle();
            let _ = rig.read(&mut readings);
            let _ = rig.write(&[0.2]);
            if k == 5 || k % 100 == 50 {
                let _ = rig.reset_fault();
                let _ = rig.set_enabled(true);
            }
            if k == 990 {
                let _ = rig.set_enabled(false);
            }
            if k == 850 {
                paused(|| rig.bus_mut().0.inject(CanFrame::from_array(0x201, [0x0F, 0, 0, 1])));
            }
            let _ = rig.is_enabled();
            let _ = rig.joint_status(0);
            paused(|| rig.bus_mut().0.advance_to(start + P_NS));
        }
        ON.with(|on| on.set(false));
        let st = rig.stats();
        assert!(st.fault_events >= 3 && st.error_warnings == 1 && st.foreign_frames == 1, "{st:?}");
        assert!(st.late_pdos > 0 && st.missing_pdos > 0, "{st:?}");
        assert_eq!(ALLOCS.with(|n| n.get()), 0);
    }
}

#[test]
fn the_socketcan_rig_can_move_to_the_real_time_thread() {
    fn assert_send<T: Send>() {}
    assert_send::<CanRig<crate::can::SocketCanBus>>();
    assert_send::<BringUpError>();
}

#[test]
fn error_warning_is_counted_not_a_fault() {
    let mut rig = up(&["error-warning:at=0.05:for=0.1:tx=100"]);
    enable(&mut rig);
    for _ in 0..300 {
        let s = step(&mut rig, 0.3);
        assert!(s.begin.is_ok() && s.read.is_ok() && s.write.is_ok(), "{s:?}");
    }
    assert!(rig.is_enabled());
    let st = rig.stats();
    // the warning and the return to error-active
    assert_eq!((st.error_frames, st.error_warnings, st.error_passives), (2, 1, 0), "{st:?}");
    assert_eq!((st.max_tx_error_counter, st.max_rx_error_counter), (100, 0));
    // an RX warning injected directly, with the counters: the same
    rig.bus_mut().inject(CanFrame::from_array(
        CAN_ERR_FLAG | ErrorClass::CONTROLLER | ErrorClass::COUNTERS,
        [0, ControllerStatus::RX_WARNING, 0, 0, 0, 0, 3, 120],
    ));
    assert!(step(&mut rig, 0.3).begin.is_ok());
    assert_eq!((rig.stats().error_warnings, rig.stats().max_rx_error_counter), (2, 120));
}

#[test]
fn error_passive_after_a_warning_is_a_bus_error_in_the_same_cycle() {
    let (rig, fault, lag) = fault_case(&["error-warning:at=0.05:tx=100", "error-passive:at=0.1:tx=130:rx=7"], 0.1);
    assert_eq!(fault, RigFault::BusError { class: ErrorClass::CONTROLLER | ErrorClass::COUNTERS });
    assert_eq!(lag, 0);
    let st = rig.stats();
    assert_eq!((st.error_warnings, st.error_passives), (1, 1), "{st:?}");
    assert_eq!((st.max_tx_error_counter, st.max_rx_error_counter), (130, 7));
}

#[test]
fn an_error_counter_at_128_is_error_passive_even_without_the_status_bit() {
    let mut rig = up(&[]);
    enable(&mut rig);
    rig.bus_mut().inject(CanFrame::from_array(CAN_ERR_FLAG | ErrorClass::COUNTERS, [0, 0, 0, 0, 0, 0, 0, 128]));
    let t = rig.bus().now_ns();
    let s = step(&mut rig, 0.3);
    assert_eq!(s.begin, Err(RigFault::BusError { class: ErrorClass::COUNTERS }));
    assert!(rpdos_after(&rig, t).iter().all(is_safe));
    assert_eq!(rig.stats().error_passives, 1);
    // an overflow (frames lost) is a bus error too
    let mut rig = up(&[]);
    enable(&mut rig);
    let ovf = [0, ControllerStatus::RX_OVERFLOW | ControllerStatus::RX_WARNING, 0, 0, 0, 0, 0, 0];
    rig.bus_mut().inject(CanFrame::from_array(CAN_ERR_FLAG | ErrorClass::CONTROLLER, ovf));
    assert_eq!(step(&mut rig, 0.3).begin, Err(RigFault::BusError { class: ErrorClass::CONTROLLER }));
}

#[test]
fn five_percent_tpdo_loss_is_counted_held_and_tracked_without_a_fault() {
    let mut c = cfg();
    // With i.i.d. losses of p per TPDO, a run of L in a row starts with probability about
    // p^L per TPDO: at p = 0.05 and the default L = 3 that is 3.75e-4 per cycle for three
    // TPDOs, one sensor timeout every ~2.7 s at 1 kHz. L = 6 makes it ~5e-8.
    c.missing_pdo_limit = 6;
    let mut rig = up_with(&c, emulator(&c, &["lossy:at=0.02:drop=0.05:seed=1"], 0.0));
    enable(&mut rig);
    let mut prev: Option<JointReading> = None;
    let (mut stale, mut held) = (0u32, 0u32);
    let rms = track(&mut rig, 3000, |r| {
        if let Some(p) = prev {
            if !r.fresh {
                stale += 1;
                // what did not arrive is the last good value
                if r.q == p.q || r.theta == p.theta {
                    held += 1;
                }
            }
        }
        prev = Some(*r);
    });
    assert!(rms < 1.0, "RMS error {rms}° under 5 % loss");
    let st = *rig.stats();
    let emu = rig.bus().peer.summary();
    assert_eq!(rig.latched_fault(), None);
    assert!(rig.is_enabled());
    // every lost TPDO is one missing TPDO of its cycle, nothing else is missing
    assert_eq!(st.missing_pdos, emu.tpdos_lost, "{st:?}");
    let fraction = st.missing_pdos as f64 / (3.0 * emu.syncs as f64);
    assert!((0.04..0.06).contains(&fraction), "{fraction}");
    let status = rig.joint_status(0).unwrap();
    assert_eq!(status.missing_total.iter().sum::<u64>(), st.missing_pdos);
    assert!(stale > 100 && held == stale, "{stale} stale, {held} held");
    // the same seed, the same losses
    let mut again = up_with(&c, emulator(&c, &["lossy:at=0.02:drop=0.05:seed=1"], 0.0));
    enable(&mut again);
    track(&mut again, 3000, |_| ());
    assert_eq!(again.joint_status(0).unwrap().missing_total, status.missing_total);
}

#[test]
fn heavy_tpdo_loss_trips_the_sensor_timeout_at_the_limit() {
    let (rig, fault, lag) = fault_case(&["lossy:at=0.1:drop=0.9:seed=2"], 0.1);
    assert_eq!(fault, RigFault::SensorTimeout { joint: 0 });
    // missing_pdo_limit = 3: not before the third cycle of the loss
    assert!(lag >= 2, "{lag}");
    assert!(rig.bus().peer.summary().tpdos_lost > 0);
}

#[test]
fn a_delay_below_the_deadline_only_adds_latency() {
    let mut rig = up(&["delay-pdo:node=1:at=0.05:for=0.2:by=0.0003"]);
    enable(&mut rig);
    for _ in 0..400 {
        let s = step(&mut rig, 0.3);
        assert!(s.read.is_ok() && s.reading.fresh, "{s:?}");
    }
    let st = rig.stats();
    assert_eq!((st.missing_pdos, st.late_pdos), (0, 0), "{st:?}");
    assert!(st.max_pdo_latency_ns >= 350_000 && st.max_pdo_latency_ns < 600_000, "{st:?}");
    assert!(rig.bus().peer.summary().tpdos_delayed >= 300);
}

#[test]
fn a_short_delay_past_the_deadline_is_missing_then_late_not_a_fault() {
    let mut rig = up(&["delay-pdo:node=2:at=0.05:for=0.0015:by=0.0008"]);
    enable(&mut rig);
    for _ in 0..200 {
        let s = step(&mut rig, 0.3);
        assert!(s.read.is_ok(), "{s:?}");
    }
    assert_eq!(rig.joint_status(0).unwrap().missing_total, [0, 0, 2]);
    assert_eq!(rig.stats().late_pdos, 2);
    assert!(rig.is_enabled());
}

#[test]
fn tpdos_late_every_cycle_are_a_sensor_timeout() {
    let (rig, fault, lag) = fault_case(&["delay-pdo:node=2:at=0.1:by=0.0008"], 0.1);
    assert_eq!(fault, RigFault::SensorTimeout { joint: 0 });
    assert_eq!(lag, 2);
    assert!(rig.stats().late_pdos >= 2);
}

#[test]
fn a_frame_with_one_of_exods_cob_ids_is_a_bus_conflict_and_only_safe_frames_follow() {
    let spoofs: [(u32, &[u8]); 4] = [
        (0x201, &[0x0F, 0x00, 0x00, 0x01]), // RPDO1 of drive 1: enable, 256 per mille
        (0x080, &[]),                       // SYNC
        (0x000, &[0x01, 0x01]),             // NMT start node 1
        (0x77F, &[0x05]),                   // exod's heartbeat
    ];
    for (id, data) in spoofs {
        let mut rig = up(&[]);
        enable(&mut rig);
        for _ in 0..20 {
            assert!(step(&mut rig, 0.5).read.is_ok());
        }
        let mut f = CanFrame::from_array(id, [0; 8]);
        f.len = data.len() as u8;
        f.data[..data.len()].copy_from_slice(data);
        rig.bus_mut().inject(f);
        let t = rig.bus().now_ns();
        let s = step(&mut rig, 0.5);
        let fault = RigFault::BusConflict { cob_id: id };
        assert_eq!(s.begin, Err(fault), "{id:#x}");
        assert!(fault.to_string().contains(&format!("{id:#05x}")), "{fault}");
        for _ in 0..20 {
            let s = step(&mut rig, 0.5);
            assert_eq!(s.write, Err(fault));
        }
        let after = rpdos_after(&rig, t);
        assert_eq!(after.len(), 21);
        assert!(after.iter().all(is_safe), "{id:#x}: {after:?}");
        assert_eq!(rig.stats().foreign_frames, 1);
        assert!(!rig.is_enabled());
        // reset, and the drive stays disabled until asked
        rig.reset_fault().unwrap();
        assert!(step(&mut rig, 0.5).read.is_ok());
        assert!(!rig.is_enabled());
    }
    // frames exod does not produce are no conflict: an RPDO1 to a node exod does not drive,
    // another node's heartbeat, TIME
    let mut rig = up(&[]);
    enable(&mut rig);
    for id in [0x202, 0x203, 0x705, 0x100, 0x301] {
        rig.bus_mut().inject(CanFrame::from_array(id, [0; 4]));
    }
    for _ in 0..5 {
        assert!(step(&mut rig, 0.5).begin.is_ok());
    }
    assert_eq!(rig.stats().foreign_frames, 0);
}

/// The drive's max torque 0x6072 from `max_torque_nm` (joint side, ‰ of the rated torque, rounded
/// down): the emulated drive applies no more than that, whatever the RPDO1 asks for.
#[test]
fn the_drive_holds_its_max_torque_when_commanded_more() {
    let mut c = cfg();
    // 1 N·m at the joint = 1/30 N·m at the motor = 133.3 ‰ of 0.25 N·m
    c.joints[0].max_torque_nm = Some(1.0);
    assert_eq!(c.joints[0].max_torque_per_mille(), Some(133));
    let mut rig = up_with(&c, emulator(&c, &[], 0.0));
    let n1 = NodeId::new(1).unwrap();
    let sent: Vec<CanFrame> = rig.bus().sent_by_master().map(|l| l.frame).collect();
    assert!(sent.contains(&encode_download(n1, &SdoWrite::u16(0x6072, 0, 133))));
    enable(&mut rig);
    let t = rig.bus().now_ns();
    for _ in 0..20 {
        step(&mut rig, 5.0);
    }
    let asked = rpdos_after(&rig, t).iter().map(|r| r.target_torque).max().unwrap();
    assert_eq!(asked, 667, "5 N·m asked");
    assert_eq!(rig.bus().peer.applied_per_mille(0), Some(133));
    assert_eq!(rig.bus().peer.summary().joints[0].max_abs_torque_per_mille, 133);
    let reported = rig.joint_status(0).unwrap().torque_actual;
    assert!((reported - 133.0 * 0.25e-3 * 30.0).abs() < 1e-9, "torque actual {reported} N·m");
}

/// A drive that does not keep a value bring-up wrote (it clamps it, or ignores the object) is
/// refused at bring-up, with what was written and what came back.
#[test]
fn a_limit_the_drive_does_not_keep_is_a_bring_up_error() {
    #[derive(Debug)]
    struct Clamps(RigEmulator);
    impl crate::can::bus::MemPeer for Clamps {
        fn on_frame(&mut self, now: u64, frame: &CanFrame, out: &mut Vec<CanFrame>) {
            let mut mine = vec![];
            self.0.on_frame(now, frame, &mut mine);
            for mut f in mine {
                // the upload response of 0x605A says 6 (stay in Quick stop active)
                if f.id == 0x581 && f.data[0] & 0xE0 == 0x40 && f.data[1..4] == [0x5A, 0x60, 0] {
                    f.data[4] = 6;
                }
                out.push(f);
            }
        }
        fn tick(&mut self, now: u64, out: &mut Vec<CanFrame>) {
            self.0.tick(now, out);
        }
    }
    let c = cfg();
    let e = CanRig::bring_up_on(MemBus::new(Clamps(emulator(&c, &[], 0.0))), &c, PERIOD).unwrap_err();
    assert!(matches!(e, BringUpError::ReadBack { node: 1, wrote: 2, read: 6, .. }), "{e}");
    assert!(e.to_string().contains("0x605A") && e.to_string().contains("read back 0x6"), "{e}");
}

fn master_frames_after(rig: &TestRig, t_ns: u64) -> Vec<CanFrame> {
    rig.bus().sent_by_master().filter(|l| l.t_ns >= t_ns).map(|l| l.frame).collect()
}

/// The end: cycles of SYNC and Disable voltage until the statusword shows Switch on disabled,
/// then NMT Enter pre-operational to both nodes, and nothing after it.
#[test]
fn shutdown_disables_every_drive_confirms_it_then_stops_the_nodes() {
    let mut rig = up(&[]);
    enable(&mut rig);
    for _ in 0..10 {
        step(&mut rig, 0.5);
    }
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::OperationEnabled));
    let t = rig.bus().now_ns();
    let report = rig.shutdown();
    // the first cycle's statusword predates its Disable voltage, the second confirms it
    assert_eq!((report.drives, report.confirmed, report.cycles), (1, 1, 2), "{report:?}");
    assert!(report.wait_ns <= 2 * P_NS, "{report:?}");
    let frames = master_frames_after(&rig, t);
    let disable = DriveRpdo1 { controlword: 0, target_torque: 0 }.encode(NodeId::new(1).unwrap());
    let ids: Vec<u32> = frames.iter().map(|f| f.id).filter(|&id| id != 0x77F).collect();
    assert_eq!(ids, [0x080, 0x201, 0x080, 0x201, 0x000, 0x000], "one RPDO1 per SYNC: {frames:#x?}");
    assert!(frames.iter().filter(|f| f.id == 0x201).all(|f| *f == disable));
    let n = frames.len();
    let (n1, n2) = (NodeId::new(1).unwrap(), NodeId::new(2).unwrap());
    assert_eq!(
        frames[n - 2..],
        [
            encode_command(NmtCommand::EnterPreOperational, NmtTarget::Node(n1)),
            encode_command(NmtCommand::EnterPreOperational, NmtTarget::Node(n2)),
        ],
        "{frames:#x?}"
    );
    assert!(rpdos_after(&rig, t).iter().all(|r| *r == DriveRpdo1 { controlword: 0, target_torque: 0 }));
    assert_eq!(rig.bus().peer.drive_state(0), Some(DriveState::SwitchOnDisabled));
    // once shut down, the rig sends nothing more
    let sent = rig.bus().sent_by_master().count();
    let now = rig.bus().now_ns();
    rig.bus_mut().advance_to(now + 100 * P_NS);
    assert_eq!(rig.bus().sent_by_master().count(), sent);
    let events = rig.bus().peer.events().join("\n");
    assert!(events.contains("NMT EnterPreOperational"), "{events}");
}

/// A drive that never confirms (silent): shutdown gives up after shutdown_timeout_s and still
/// stops the nodes.
#[test]
fn shutdown_gives_up_after_its_timeout_and_still_stops_the_nodes() {
    let mut rig = up(&["silent:node=1:at=0.02"]);
    enable(&mut rig);
    for _ in 0..30 {
        step(&mut rig, 0.0);
    }
    let t = rig.bus().now_ns();
    let report = rig.shutdown();
    assert_eq!((report.drives, report.confirmed), (1, 0), "{report:?}");
    assert!(report.wait_ns >= 500 * P_NS && report.wait_ns < 520 * P_NS, "{report:?}");
    let frames = master_frames_after(&rig, t);
    let nmt = encode_command(NmtCommand::EnterPreOperational, NmtTarget::Node(NodeId::new(1).unwrap()));
    assert!(frames.contains(&nmt), "{frames:#x?}");
}

/// Dropped while running (the owner panicked, or never shut it down): Disable voltage and NMT
/// Enter pre-operational still go out.
#[test]
fn a_running_rig_dropped_sends_disable_voltage_and_pre_operational() {
    let c = cfg();
    let peer = std::rc::Rc::new(std::cell::RefCell::new(Vec::new()));
    #[derive(Debug)]
    struct Tap(RigEmulator, std::rc::Rc<std::cell::RefCell<Vec<CanFrame>>>);
    impl crate::can::bus::MemPeer for Tap {
        fn on_frame(&mut self, now: u64, frame: &CanFrame, out: &mut Vec<CanFrame>) {
            self.1.borrow_mut().push(*frame);
            self.0.on_frame(now, frame, out);
        }
        fn tick(&mut self, now: u64, out: &mut Vec<CanFrame>) {
            self.0.tick(now, out);
        }
    }
    let mut rig = CanRig::bring_up_on(MemBus::new(Tap(emulator(&c, &[], 0.0), peer.clone())), &c, PERIOD).unwrap();
    rig.set_enabled(true).unwrap();
    for _ in 0..10 {
        let start = rig.bus().now_ns();
        let _ = rig.begin_cycle();
        let _ = rig.read(&mut [JointReading::default()]);
        let _ = rig.write(&[0.5]);
        rig.bus_mut().advance_to(start + P_NS);
    }
    let before = peer.borrow().len();
    drop(rig);
    let seen = peer.borrow();
    let (n1, n2) = (NodeId::new(1).unwrap(), NodeId::new(2).unwrap());
    assert_eq!(
        seen[before..],
        [
            DriveRpdo1 { controlword: 0, target_torque: 0 }.encode(n1),
            encode_command(NmtCommand::EnterPreOperational, NmtTarget::Node(n1)),
            encode_command(NmtCommand::EnterPreOperational, NmtTarget::Node(n2)),
        ],
        "{:#x?}",
        &seen[before..]
    );
}
