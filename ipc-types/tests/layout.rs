//! The wire layout is a contract between separately built processes: pin every size, alignment,
//! field offset, type name and code value. If a test here fails you changed the protocol —
//! bump `PROTOCOL_VERSION` and the `::vN` type names, then update this file and docs/ipc.md.

use core::mem::{align_of, offset_of, size_of};

use exo_ipc_types::*;
use iceoryx2::prelude::ZeroCopySend;

/// Checks that `$ty` has exactly the listed fields at the listed offsets with the listed sizes,
/// back to back (no implicit padding), and the given total size and alignment.
macro_rules! assert_layout {
    ($ty:ty, size = $size:expr, align = $align:expr, [$(($field:ident, $offset:expr, $fsize:expr)),+ $(,)?]) => {{
        assert_eq!(size_of::<$ty>(), $size, "size of {}", stringify!($ty));
        assert_eq!(align_of::<$ty>(), $align, "align of {}", stringify!($ty));
        let mut expected_next = 0usize;
        $(
            assert_eq!(
                offset_of!($ty, $field), $offset,
                "offset of {}::{}", stringify!($ty), stringify!($field)
            );
            assert_eq!(
                offset_of!($ty, $field), expected_next,
                "implicit padding before {}::{}", stringify!($ty), stringify!($field)
            );
            expected_next = $offset + $fsize;
        )+
        assert_eq!(expected_next, $size, "implicit tail padding in {}", stringify!($ty));
    }};
}

#[test]
fn protocol_constants() {
    assert_eq!(PROTOCOL_VERSION, 7);
    assert_eq!(control::WATCH_PERIOD_MS, 10);
    assert_eq!(control::MAX_PACKET, size_of::<StateSample>());
    assert_eq!(control::LOGGER_STATUS_FRESH_MS, 3000);
    // A packet on the command socket is typed by its length: all distinct.
    let mut lengths = [
        size_of::<Command>(),
        size_of::<CommandReply>(),
        size_of::<StateSample>(),
        size_of::<Event>(),
        size_of::<LoggerStatus>(),
        size_of::<JointGains>(),
    ];
    lengths.sort();
    assert!(lengths.windows(2).all(|w| w[0] < w[1]), "{lengths:?}");
    assert_eq!(*lengths.last().unwrap(), control::MAX_PACKET);
    assert_eq!(MAX_JOINTS, 6);
    assert_eq!(ORIGIN_LEN, 32);
    assert_eq!(PATIENT_ID_LEN, 32);
    assert_eq!(EVENT_REASON_LEN, 64);
    assert_eq!(REPLY_REASON_LEN, 96);
    assert_eq!(LOGGER_REASON_LEN, 64);
    assert_eq!(MAX_GAINS_PER_COMMAND, 8);
    assert_eq!(NO_JOINT, 0xFF);
    assert_eq!(ALL_JOINTS, 0xFF);
}

#[test]
fn service_names() {
    assert_eq!(STATE_SERVICE, "exo/state");
    assert_eq!(EVENTS_SERVICE, "exo/events");
    assert_eq!(HEARTBEAT_SERVICE, "exo/supervisor-heartbeat");
    assert_eq!(LOGGER_STATUS_SERVICE, "exo/logger-status");
    let ns = bus::Namespace::default();
    assert_eq!(ns.prefix(), DEFAULT_PREFIX);
    assert_eq!(ns.full_name(STATE_SUFFIX), STATE_SERVICE);
    assert_eq!(ns.full_name(EVENTS_SUFFIX), EVENTS_SERVICE);
    assert_eq!(ns.full_name(HEARTBEAT_SUFFIX), HEARTBEAT_SERVICE);
    assert_eq!(ns.full_name(LOGGER_STATUS_SUFFIX), LOGGER_STATUS_SERVICE);
    for suffix in [STATE_SUFFIX, EVENTS_SUFFIX, HEARTBEAT_SUFFIX, LOGGER_STATUS_SUFFIX] {
        assert_eq!(ns.service_name(suffix).unwrap().as_str(), ns.full_name(suffix));
    }
}

#[test]
fn namespace_validation() {
    assert!(bus::Namespace::new("exo").is_ok());
    assert!(bus::Namespace::new("exo/lab-2/rig_1.a").is_ok());
    for bad in ["", "/exo", "exo/", "exo//x", "exo state", "exö", &"x".repeat(300)] {
        assert!(
            matches!(bus::Namespace::new(bad), Err(bus::BusError::InvalidPrefix { .. })),
            "{bad:?} should be rejected"
        );
    }
    let a = bus::Namespace::isolated("some test/with spaces");
    let b = bus::Namespace::isolated("some test/with spaces");
    assert_ne!(a, b);
    assert!(bus::Namespace::new(a.prefix()).is_ok(), "{}", a.prefix());
}

#[test]
fn percentiles_and_timing_layout() {
    assert_layout!(Percentiles, size = 32, align = 8, [(p50, 0, 8), (p99, 8, 8), (p999, 16, 8), (max, 24, 8),]);
    assert_layout!(
        LoopTiming,
        size = 104,
        align = 8,
        [
            (cycles, 0, 8),
            (overruns, 8, 8),
            (consecutive_overruns, 16, 8),
            (wake_latency_ns, 24, 32),
            (compute_ns, 56, 32),
            (allocations_in_loop, 88, 8),
            (minor_faults_in_loop, 96, 8),
        ]
    );
}

#[test]
fn joint_state_layout() {
    assert_layout!(
        JointState,
        size = 144,
        align = 8,
        [
            (q, 0, 8),
            (theta, 8, 8),
            (x2_hat, 16, 8),
            (x4_hat, 24, 8),
            (z0_hat, 32, 8),
            (z1_hat, 40, 8),
            (eta0_hat, 48, 8),
            (q_r, 56, 40),
            (e1, 96, 8),
            (s, 104, 8),
            (u_m, 112, 8),
            (z_m, 120, 8),
            (torque_command, 128, 8),
            (controller, 136, 1),
            (mode, 137, 1),
            (trajectory_active, 138, 1),
            (flags, 139, 1),
            (torque_steps, 140, 4),
        ]
    );
}

#[test]
fn state_sample_layout() {
    assert_layout!(
        StateSample,
        size = 1072,
        align = 8,
        [
            (protocol_version, 0, 4),
            (joint_count, 4, 1),
            (mode, 5, 1),
            (no_rt, 6, 1),
            (supervisor, 7, 1),
            (sequence, 8, 8),
            (session, 16, 8),
            (monotonic_ns, 24, 8),
            (cycle, 32, 8),
            (fault_bits, 40, 8),
            (timing, 48, 104),
            (joints, 152, 144 * MAX_JOINTS),
            (supervisor_age_ns, 1016, 8),
            (exercise, 1024, 48),
        ]
    );
}

#[test]
fn exercise_layout() {
    assert_layout!(
        PatientEnvelope,
        size = 32,
        align = 8,
        [(rom_min_rad, 0, 8), (rom_max_rad, 8, 8), (max_speed_rad_s, 16, 8), (max_interaction_torque_nm, 24, 8),]
    );
    assert_layout!(
        ExerciseSpec,
        size = 104,
        align = 8,
        [
            (repetitions, 0, 4),
            (profile, 4, 1),
            (reserved, 5, 3),
            (from_rad, 8, 8),
            (to_rad, 16, 8),
            (period_s, 24, 8),
            (hold_s, 32, 8),
            (envelope, 40, 32),
            (patient, 72, PATIENT_ID_LEN),
        ]
    );
    assert_layout!(
        ExerciseProgress,
        size = 48,
        align = 8,
        [
            (state, 0, 1),
            (phase, 1, 1),
            (joint, 2, 1),
            (envelope_active, 3, 1),
            (repetitions_done, 4, 4),
            (repetitions_total, 8, 4),
            (profile, 12, 1),
            (reserved, 13, 3),
            (envelope, 16, 32),
        ]
    );
    let c = Command::new(CommandKind::Stop);
    assert_eq!(c.exercise, ExerciseSpec::NONE, "a command without an exercise carries zeros");
    assert!(c.exercise.profile().is_err(), "a zeroed profile is no profile");
    assert_eq!(StateSample::new().exercise, ExerciseProgress::NONE);
    assert_eq!(StateSample::new().exercise.state(), Ok(ExerciseState::None));
}

#[test]
fn event_layout() {
    assert_layout!(
        Event,
        size = 152,
        align = 8,
        [
            (protocol_version, 0, 4),
            (kind, 4, 2),
            (joint, 6, 1),
            (role, 7, 1),
            (sequence, 8, 8),
            (session, 16, 8),
            (monotonic_ns, 24, 8),
            (code, 32, 4),
            (sender_uid, 36, 4),
            (old_value, 40, 8),
            (new_value, 48, 8),
            (origin, 56, ORIGIN_LEN),
            (reason, 88, EVENT_REASON_LEN),
        ]
    );
}

#[test]
fn command_layout() {
    assert_layout!(GainSetting, size = 16, align = 8, [(id, 0, 2), (reserved, 2, 6), (value, 8, 8),]);
    assert_layout!(
        Command,
        size = 312,
        align = 8,
        [
            (protocol_version, 0, 4),
            (kind, 4, 2),
            (joint, 6, 1),
            (controller, 7, 1),
            (request_id, 8, 8),
            (issued_ns, 16, 8),
            (origin, 24, ORIGIN_LEN),
            (gain_count, 56, 1),
            (reserved, 57, 7),
            (gains, 64, 16 * MAX_GAINS_PER_COMMAND),
            (excitation_amplitude_nm, 192, 8),
            (excitation_duration_s, 200, 8),
            (exercise, 208, 104),
        ]
    );
    assert_layout!(
        CommandReply,
        size = 112,
        align = 8,
        [
            (protocol_version, 0, 4),
            (reason_code, 4, 2),
            (accepted, 6, 1),
            (reserved, 7, 1),
            (request_id, 8, 8),
            (reason_text, 16, REPLY_REASON_LEN),
        ]
    );
}

#[test]
fn joint_gains_layout() {
    assert_layout!(
        LawGain,
        size = 16,
        align = 8,
        [(controller, 0, 1), (reserved, 1, 1), (id, 2, 2), (reserved2, 4, 4), (value, 8, 8),]
    );
    assert_layout!(
        JointGains,
        size = 336,
        align = 8,
        [
            (protocol_version, 0, 4),
            (joint, 4, 1),
            (joint_count, 5, 1),
            (active, 6, 1),
            (gain_count, 7, 1),
            (request_id, 8, 8),
            (gains, 16, 16 * MAX_JOINT_GAINS),
        ]
    );
    assert_eq!(MAX_JOINT_GAINS, 20);
    assert_eq!(JointGains::TYPE_NAME, "exo::JointGains::v7");
    let mut g = JointGains::new(7, 0, 1, Controller::Sosmcc);
    assert!(g.has_current_protocol());
    g.push(Controller::Pd, GainId::Kp1, 33.0).unwrap();
    assert_eq!((g.value(Controller::Pd, GainId::Kp1), g.value(Controller::Smc, GainId::Kp1)), (Some(33.0), None));
    for _ in 1..MAX_JOINT_GAINS {
        g.push(Controller::Pd, GainId::Kd1, 0.1).unwrap();
    }
    assert_eq!(g.push(Controller::Pd, GainId::Kd2, 1.0), Err(JointGainsFull));
    g.gain_count = 255;
    assert_eq!(g.gains().len(), MAX_JOINT_GAINS, "a corrupt count is clamped");
    assert_eq!(LawGain { controller: 9, ..LawGain::EMPTY }.controller().unwrap_err().value, 9);
}

#[test]
fn heartbeat_layout() {
    assert_layout!(
        SupervisorHeartbeat,
        size = 32,
        align = 8,
        [
            (protocol_version, 0, 4),
            (healthy, 4, 1),
            (reserved, 5, 3),
            (sequence, 8, 8),
            (monotonic_ns, 16, 8),
            (last_seen_exod_sequence, 24, 8),
        ]
    );
}

#[test]
fn logger_status_layout() {
    assert_layout!(
        LoggerStatus,
        size = 136,
        align = 8,
        [
            (protocol_version, 0, 4),
            (health, 4, 1),
            (reserved0, 5, 3),
            (sequence, 8, 8),
            (monotonic_ns, 16, 8),
            (samples_written, 24, 8),
            (samples_dropped, 32, 8),
            (events_dropped, 40, 8),
            (bytes_free, 48, 8),
            (files_deleted, 56, 8),
            (durable_sequence, 64, 8),
            (reason, 72, LOGGER_REASON_LEN),
        ]
    );
}

/// The iceoryx2 type name is what makes incompatible peers fail at `open` time.
#[test]
fn type_names_are_explicit_and_versioned() {
    // SAFETY: `type_name` is an unsafe trait fn only because implementing it wrongly is unsound;
    // calling it is harmless.
    let names = unsafe {
        [
            (<StateSample as ZeroCopySend>::type_name(), StateSample::TYPE_NAME),
            (<Event as ZeroCopySend>::type_name(), Event::TYPE_NAME),
            (<Command as ZeroCopySend>::type_name(), Command::TYPE_NAME),
            (<CommandReply as ZeroCopySend>::type_name(), CommandReply::TYPE_NAME),
            (<SupervisorHeartbeat as ZeroCopySend>::type_name(), SupervisorHeartbeat::TYPE_NAME),
            (<LoggerStatus as ZeroCopySend>::type_name(), LoggerStatus::TYPE_NAME),
            (<JointState as ZeroCopySend>::type_name(), "exo::JointState::v7"),
            (<LoopTiming as ZeroCopySend>::type_name(), "exo::LoopTiming::v7"),
            (<Percentiles as ZeroCopySend>::type_name(), "exo::Percentiles::v7"),
            (<GainSetting as ZeroCopySend>::type_name(), "exo::GainSetting::v7"),
            (<PatientEnvelope as ZeroCopySend>::type_name(), "exo::PatientEnvelope::v7"),
            (<ExerciseSpec as ZeroCopySend>::type_name(), "exo::ExerciseSpec::v7"),
            (<ExerciseProgress as ZeroCopySend>::type_name(), "exo::ExerciseProgress::v7"),
        ]
    };
    let suffix = format!("::v{PROTOCOL_VERSION}");
    for (derived, declared) in names {
        assert_eq!(derived, declared);
        assert!(derived.starts_with("exo::"), "{derived}");
        assert!(derived.ends_with(&suffix), "{derived} must end with {suffix}");
    }
    assert_eq!(StateSample::TYPE_NAME, "exo::StateSample::v7");
    assert_eq!(LoggerStatus::TYPE_NAME, "exo::LoggerStatus::v7");
}

#[test]
fn constructors_carry_protocol_version_and_zero_reserved_bytes() {
    let s = StateSample::new();
    assert!(s.has_current_protocol());
    assert_eq!(s.supervisor(), Ok(SupervisorStatus::Absent));
    assert!(s.joints.iter().all(|j| j.torque_steps == 0));
    assert_eq!(s, StateSample::default());
    assert!(Event::new(EventKind::FaultRaised).has_current_protocol());
    assert!(Command::new(CommandKind::Stop).has_current_protocol());
    assert!(CommandReply::accept(7).has_current_protocol());
    assert!(CommandReply::reject(7, ReasonCode::Busy, "x").has_current_protocol());
    assert!(SupervisorHeartbeat::new().has_current_protocol());
    let l = LoggerStatus::new();
    assert!(l.has_current_protocol() && l.is_healthy());
    assert_eq!(l.reserved0, [0; 3]);
    assert_eq!(l, LoggerStatus::default());
}

/// Wire values are part of the protocol: pin every one.
#[test]
fn code_values_are_pinned() {
    let daemon: Vec<(u8, &str)> = DaemonMode::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(daemon, [(0, "disabled"), (1, "enabled"), (2, "stopping"), (3, "fault")]);

    let ctl: Vec<(u8, &str)> = Controller::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(ctl, [(0, "pd"), (1, "smc"), (2, "sosmcc"), (3, "smc_bl")]);

    let joint: Vec<(u8, &str)> = JointMode::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(joint, [(0, "disabled"), (1, "tracking"), (2, "holding"), (3, "fault")]);

    let ev: Vec<(u16, &str)> = EventKind::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(
        ev,
        [
            (1, "mode_changed"),
            (2, "fault_raised"),
            (3, "fault_cleared"),
            (4, "parameter_changed"),
            (5, "controller_changed"),
            (6, "command_rejected"),
            (7, "daemon_started"),
            (8, "logger_degraded"),
            (9, "logger_recovered"),
            (10, "trajectory_changed"),
            (11, "exercise_changed"),
            (12, "command_applied"),
            (14, "stop_taken"),
            (15, "exercise_session"),
        ]
    );

    let applied = [APPLIED_PROTECTIVE_STOP, APPLIED_SUPERVISOR_LOST, APPLIED_UNCLEAN_RESTART];
    assert_eq!(applied, [0x100, 0x101, 0x102]);
    assert!(applied.iter().all(|&c| c > u32::from(u16::MAX) || CommandKind::try_from(c as u16).is_err()));

    let logger: Vec<(u8, &str)> = LoggerHealth::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(logger, [(1, "healthy"), (2, "degraded")]);

    let cmd: Vec<(u16, &str)> = CommandKind::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(
        cmd,
        [
            (1, "enable"),
            (2, "disable"),
            (3, "set_controller"),
            (4, "set_gains"),
            (5, "start_trajectory"),
            (6, "stop_trajectory"),
            (7, "reset_fault"),
            (8, "stop"),
            (9, "watch"),
            (10, "save_gains"),
            (11, "get_gains"),
            (12, "start_identification"),
            (13, "start_exercise"),
            (14, "pause_exercise"),
            (15, "resume_exercise"),
            (16, "stop_exercise"),
        ]
    );

    let roles: Vec<(u8, &str)> = Role::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(roles, [(0, "exod"), (1, "anyone"), (2, "read"), (3, "operator"), (4, "engineer"), (5, "supervisor")]);
    // Who may do what (docs/ipc.md, "Roles"): pinned, a change here is a change of policy.
    let needs: Vec<(&str, &str)> = CommandKind::ALL.iter().map(|k| (k.name(), k.required_role().name())).collect();
    assert_eq!(
        needs,
        [
            ("enable", "operator"),
            ("disable", "operator"),
            ("set_controller", "engineer"),
            ("set_gains", "engineer"),
            ("start_trajectory", "operator"),
            ("stop_trajectory", "operator"),
            ("reset_fault", "operator"),
            ("stop", "anyone"),
            ("watch", "read"),
            ("save_gains", "engineer"),
            ("get_gains", "read"),
            ("start_identification", "operator"),
            ("start_exercise", "operator"),
            ("pause_exercise", "operator"),
            ("resume_exercise", "operator"),
            ("stop_exercise", "operator"),
        ]
    );

    let gains: Vec<(u16, &str)> = GainId::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(
        gains,
        [
            (1, "k1"),
            (2, "k2"),
            (3, "k3"),
            (4, "surface_z"),
            (5, "surface_omega_p"),
            (6, "observer_bandwidth1"),
            (7, "observer_bandwidth2"),
            (8, "kp1"),
            (9, "kd1"),
            (10, "kp2"),
            (11, "kd2"),
            (12, "ks"),
            (13, "boundary_layer"),
        ]
    );

    let reasons: Vec<(u16, &str)> = ReasonCode::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(
        reasons,
        [
            (0, "ok"),
            (1, "unknown_command"),
            (2, "bad_joint"),
            (3, "not_finite"),
            (4, "out_of_bounds"),
            (5, "gain_check_failed"),
            (6, "wrong_mode"),
            (7, "busy"),
            (8, "fault_active"),
            (9, "protocol_mismatch"),
            (10, "stale"),
            (11, "replayed"),
            (12, "supervisor_missing"),
            (13, "not_authorized"),
            (14, "malformed"),
            (15, "storage_failed"),
            (20, "outside_envelope"),
            (21, "envelope_outside_limits"),
            (22, "no_exercise"),
            (23, "exercise_active"),
        ]
    );

    let profiles: Vec<(u8, &str)> = ExerciseProfile::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(profiles, [(1, "minimum_jerk"), (2, "cosine")]);
    let states: Vec<(u8, &str)> = ExerciseState::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(states, [(0, "none"), (1, "running"), (2, "paused"), (3, "completed"), (4, "stopped"), (5, "aborted")]);
    let phases: Vec<(u8, &str)> = ExercisePhase::ALL.iter().map(|v| (v.to_raw(), v.name())).collect();
    assert_eq!(
        phases,
        [(0, "none"), (1, "approach"), (2, "outbound"), (3, "hold_to"), (4, "return"), (5, "hold_from")]
    );

    let sup: Vec<(u8, &str, &str)> =
        SupervisorStatus::ALL.iter().map(|v| (v.to_raw(), v.name(), v.state_name())).collect();
    assert_eq!(
        sup,
        [
            (0, "absent", "absent"),
            (1, "fresh", "fresh"),
            (2, "old", "stale"),
            (3, "unhealthy", "stale"),
            (4, "lagging", "stale"),
            (5, "invalid", "stale"),
        ]
    );

    let faults: Vec<(u8, &str, Option<u8>)> =
        Fault::ALL.iter().map(|f| (f.to_raw(), f.name(), f.reaction().stop_category())).collect();
    assert_eq!(
        faults,
        [
            (0, "overrun", Some(0)),
            (1, "non_finite", Some(0)),
            (2, "sensor_timeout", Some(0)),
            (3, "drive_fault", Some(0)),
            (4, "heartbeat_timeout", Some(0)),
            (5, "bus_error", Some(0)),
            (6, "bus_io", Some(0)),
            (7, "protective_stop", Some(2)),
            (8, "supervisor_lost", Some(1)),
            (9, "rom_soft", None),
            (10, "rom_hard", Some(0)),
            (11, "over_speed", Some(0)),
            (12, "interaction_torque", Some(1)),
            (13, "following_error", Some(2)),
            (14, "encoder_disagreement", Some(0)),
            (15, "encoder_jump", Some(0)),
            (16, "encoder_frozen", Some(0)),
            (17, "unclean_restart", Some(0)),
        ]
    );
}

/// Every raw value decodes to `Ok` exactly for the listed variants and to `UnknownValue`
/// otherwise — without panicking.
#[test]
fn decoders_never_panic_and_round_trip() {
    for raw in 0..=u8::MAX {
        for (ok, known) in [
            (DaemonMode::try_from(raw).is_ok(), DaemonMode::ALL.iter().any(|v| v.to_raw() == raw)),
            (Controller::try_from(raw).is_ok(), Controller::ALL.iter().any(|v| v.to_raw() == raw)),
            (JointMode::try_from(raw).is_ok(), JointMode::ALL.iter().any(|v| v.to_raw() == raw)),
            (LoggerHealth::try_from(raw).is_ok(), (1..=2).contains(&raw)),
            (SupervisorStatus::try_from(raw).is_ok(), SupervisorStatus::ALL.iter().any(|v| v.to_raw() == raw)),
            (Fault::try_from(raw).is_ok(), raw <= 17),
            (ExerciseProfile::try_from(raw).is_ok(), (1..=2).contains(&raw)),
            (ExerciseState::try_from(raw).is_ok(), raw <= 5),
            (ExercisePhase::try_from(raw).is_ok(), raw <= 5),
        ] {
            assert_eq!(ok, known, "raw {raw}");
        }
    }
    for raw in 0..=u16::MAX {
        assert_eq!(EventKind::try_from(raw).is_ok(), (1..=12).contains(&raw) || (14..=15).contains(&raw));
        assert_eq!(CommandKind::try_from(raw).is_ok(), (1..=16).contains(&raw));
        assert_eq!(GainId::try_from(raw).is_ok(), (1..=13).contains(&raw));
        assert_eq!(ReasonCode::try_from(raw).is_ok(), raw <= 15 || (20..=23).contains(&raw));
    }
    let err = Controller::try_from(7u8).unwrap_err();
    assert_eq!(err, UnknownValue { type_name: "Controller", value: 7 });
    assert_eq!(err.to_string(), "unknown Controller value 7");

    for &g in GainId::ALL {
        assert_eq!(GainId::from_raw(g.to_raw()), Ok(g));
        assert_eq!(GainId::from_name(g.name()), Ok(g));
        assert_eq!(g.name().parse::<GainId>(), Ok(g));
        assert_eq!(u16::from(g), g.to_raw());
    }
    assert_eq!(GainId::from_name("K1"), Ok(GainId::K1));
    assert_eq!(GainId::from_name("surface-omega-p"), Ok(GainId::SurfaceOmegaP));
    assert_eq!(GainId::from_name("Observer_Bandwidth2"), Ok(GainId::ObserverBandwidth2));
    assert!(GainId::from_name("k4").is_err());
    assert!(GainId::from_name("").is_err());
    assert!(GainId::from_name("k1 ").is_err());
    assert_eq!(Controller::from_name("SOSMCC"), Ok(Controller::Sosmcc));
    assert_eq!(Controller::Sosmcc.to_string(), "sosmcc");
    assert_eq!(Controller::from_name("smc-bl"), Ok(Controller::SmcBl));
    assert_eq!(CommandKind::from_name("reset-fault"), Ok(CommandKind::ResetFault));
}

#[test]
fn typed_accessors_reject_garbage_without_panicking() {
    let mut s = StateSample::new();
    s.mode = 200;
    s.joint_count = 200; // corrupt: more than MAX_JOINTS
    assert!(s.mode().is_err());
    assert_eq!(s.joints().len(), MAX_JOINTS);
    s.joint_count = 2;
    assert_eq!(s.joints().len(), 2);
    s.set_mode(DaemonMode::Fault);
    assert_eq!(s.mode(), Ok(DaemonMode::Fault));
    s.fault_bits = 1 << 5;
    assert!(s.has_fault(5));
    assert!(!s.has_fault(4));
    assert!(!s.has_fault(64));
    assert!(!s.has_fault(u32::MAX));

    let mut j = JointState::ZERO;
    j.controller = 99;
    j.mode = 99;
    assert!(j.controller().is_err());
    assert!(j.mode().is_err());
    j.set_controller(Controller::Smc);
    j.set_mode(JointMode::Holding);
    j.set_trajectory_active(true);
    j.flags = JOINT_FLAG_SATURATED;
    assert_eq!(j.controller(), Ok(Controller::Smc));
    assert_eq!(j.mode(), Ok(JointMode::Holding));
    assert!(j.is_trajectory_active());
    assert!(j.is_saturated());
    assert!(!j.is_non_finite());
    assert!(!j.is_held());
    // The flag bits are wire codes: one bit each, pinned.
    assert_eq!((JOINT_FLAG_SATURATED, JOINT_FLAG_NON_FINITE, JOINT_FLAG_HELD), (1, 2, 4));
    j.flags = JOINT_FLAG_HELD;
    assert!(j.is_held() && !j.is_saturated());

    let mut c = Command::new(CommandKind::SetGains);
    c.gain_count = 255; // corrupt
    assert_eq!(c.gains().len(), MAX_GAINS_PER_COMMAND);
    assert!(c.push_gain(GainId::K1, 1.0).is_err());
    c.gain_count = 0;
    for i in 0..MAX_GAINS_PER_COMMAND {
        c.push_gain(GainId::Kp1, i as f64).unwrap();
    }
    assert_eq!(c.push_gain(GainId::Kp1, 9.0), Err(GainsFull));
    assert_eq!(c.gains().len(), MAX_GAINS_PER_COMMAND);
    c.kind = 0;
    assert!(c.kind().is_err(), "a zeroed kind must not decode as a command");
    c.gains[0].id = 0;
    assert!(c.gains[0].id().is_err(), "an empty gain slot must not decode as a gain");

    let mut e = Event::new(EventKind::CommandRejected);
    assert_eq!(e.joint(), None);
    assert_eq!(e.role(), Ok(Role::Exod));
    e.role = 77;
    assert!(e.role().is_err());
    let mut l = LoggerStatus::new();
    l.health = 0;
    assert!(l.health().is_err() && !l.is_healthy(), "a zeroed health is not healthy");
    l.set_health(LoggerHealth::Degraded, "No space left on device (os error 28)");
    assert_eq!((l.health(), l.reason()), (Ok(LoggerHealth::Degraded), "No space left on device (os error 28)"));
    l.reason[0] = 0xFF;
    assert_eq!(l.reason(), "");
    let mut r = CommandReply::accept(1);
    assert!(r.is_accepted());
    r.reason_code = 1000;
    assert!(r.reason_code().is_err());
}
