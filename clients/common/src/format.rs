//! Human-readable text for state samples, events and replies. Degrees appear here only: the
//! payloads and every computation stay in SI.

use exo_ipc_types::{
    CommandReply, Controller, DaemonMode, Event, EventKind, Fault, GainId, JointMode, JointState, LoggerStatus,
    Percentiles, ReasonCode, StateSample, SupervisorStatus,
};

/// Radians → degrees.
pub fn deg(rad: f64) -> f64 {
    rad.to_degrees()
}

/// `name()` of a raw [`DaemonMode`], or `unknown(N)`.
pub fn mode_name(raw: u8) -> String {
    DaemonMode::from_raw(raw).map(|m| m.name().to_owned()).unwrap_or_else(|_| format!("unknown({raw})"))
}

/// `name()` of a raw [`JointMode`], or `unknown(N)`.
pub fn joint_mode_name(raw: u8) -> String {
    JointMode::from_raw(raw).map(|m| m.name().to_owned()).unwrap_or_else(|_| format!("unknown({raw})"))
}

/// `name()` of a raw [`Controller`] (`pd`, `smc`, `sosmcc`), or `unknown(N)`.
pub fn controller_name(raw: u8) -> String {
    Controller::from_raw(raw).map(|c| c.name().to_owned()).unwrap_or_else(|_| format!("unknown({raw})"))
}

/// The display label of a raw [`Controller`]: `PD`, `SMC`, `SOSMCC`, or `unknown(N)`.
pub fn controller_label(raw: u8) -> String {
    match Controller::from_raw(raw) {
        Ok(Controller::Pd) => "PD".into(),
        Ok(Controller::Smc) => "SMC".into(),
        Ok(Controller::Sosmcc) => "SOSMCC".into(),
        Err(_) => format!("unknown({raw})"),
    }
}

/// The indices of the set bits of a fault word, ascending.
pub fn fault_bit_list(bits: u64) -> Vec<u32> {
    (0..64).filter(|b| bits & (1u64 << b) != 0).collect()
}

/// The fault table's name of fault bit `bit` (`interaction_torque`), or `unknown(N)`.
pub fn fault_name(bit: u32) -> String {
    Fault::from_bit(bit).map(|f| f.name().to_owned()).unwrap_or_else(|| format!("unknown({bit})"))
}

/// `none`, or e.g. `0x1004 (sensor_timeout, interaction_torque)`.
pub fn fault_text(bits: u64) -> String {
    if bits == 0 {
        return "none".into();
    }
    let names: Vec<String> = fault_bit_list(bits).into_iter().map(fault_name).collect();
    format!("{bits:#x} ({})", names.join(", "))
}

/// A duration in ns as `850 ns`, `12.3 µs`, `1.25 ms` or `2.000 s`.
pub fn fmt_ns(ns: u64) -> String {
    if ns < 1_000 {
        format!("{ns} ns")
    } else if ns < 1_000_000 {
        format!("{:.1} µs", ns as f64 / 1e3)
    } else if ns < 1_000_000_000 {
        format!("{:.2} ms", ns as f64 / 1e6)
    } else {
        format!("{:.3} s", ns as f64 / 1e9)
    }
}

/// `p50 … / p99 … / p99.9 … / max …`.
pub fn percentiles_text(p: &Percentiles) -> String {
    format!("p50 {} / p99 {} / p99.9 {} / max {}", fmt_ns(p.p50), fmt_ns(p.p99), fmt_ns(p.p999), fmt_ns(p.max))
}

/// One line about the daemon as a whole.
pub fn sample_header(s: &StateSample) -> String {
    format!(
        "exod: mode {}, faults {}, {}, sequence {}, cycle {}",
        mode_name(s.mode),
        fault_text(s.fault_bits),
        if s.is_no_rt() { "NO REAL-TIME (no_rt)" } else { "real-time" },
        s.sequence,
        s.cycle
    )
}

/// What exod knew of the supervisor in `s`: `fresh (heartbeat 8 ms old)`, `stale: unhealthy
/// (heartbeat 3 ms old)`, `absent (no heartbeat)`.
pub fn supervisor_text(s: &StateSample) -> String {
    match s.supervisor() {
        Ok(SupervisorStatus::Absent) => "absent (no heartbeat)".into(),
        Ok(st) if st.is_fresh() => format!("fresh (heartbeat {} old)", fmt_ns(s.supervisor_age_ns)),
        Ok(st) => format!("stale: {} (heartbeat {} old)", st.name(), fmt_ns(s.supervisor_age_ns)),
        Err(_) => format!("unknown({})", s.supervisor),
    }
}

/// One line of loop timing.
pub fn timing_text(s: &StateSample) -> String {
    let t = &s.timing;
    format!(
        "cycles {}, overruns {} (consecutive {}), wake latency {}, compute {}, allocations {}, minor faults {}",
        t.cycles,
        t.overruns,
        t.consecutive_overruns,
        percentiles_text(&t.wake_latency_ns),
        percentiles_text(&t.compute_ns),
        t.allocations_in_loop,
        t.minor_faults_in_loop
    )
}

/// One line per joint: `joint 0: sosmcc tracking, q 20.000°, q_r 20.100°, error 0.100°,
/// torque 1.234 N·m, θ−q 0.573°`.
pub fn joint_line(index: usize, j: &JointState) -> String {
    let mut flags = String::new();
    if j.is_trajectory_active() {
        flags.push_str(", trajectory");
    }
    if j.is_saturated() {
        flags.push_str(", SATURATED");
    }
    if j.is_non_finite() {
        flags.push_str(", NON-FINITE");
    }
    format!(
        "joint {index}: {} {}, q {:.3}°, q_r {:.3}°, error {:.3}°, torque {:.3} N·m, θ−q {:.3}°{flags}",
        controller_name(j.controller),
        joint_mode_name(j.mode),
        deg(j.q),
        deg(j.q_r[0]),
        deg(j.e1),
        j.torque_command,
        deg(j.theta - j.q),
    )
}

/// `kind` name of a raw [`EventKind`], or `unknown(N)`.
pub fn event_kind_name(raw: u16) -> String {
    EventKind::from_raw(raw).map(|k| k.name().to_owned()).unwrap_or_else(|_| format!("unknown({raw})"))
}

/// The name of a raw code carried in an event's `old_value`/`new_value` (modes, controllers),
/// or the number itself.
fn event_value(kind: Result<EventKind, exo_ipc_types::UnknownValue>, joint: Option<u8>, v: f64) -> String {
    let raw = if (0.0..=255.0).contains(&v) && v.fract() == 0.0 { Some(v as u8) } else { None };
    match (kind, joint, raw) {
        (Ok(EventKind::ModeChanged), None, Some(r)) => mode_name(r),
        (Ok(EventKind::ModeChanged), Some(_), Some(r)) => joint_mode_name(r),
        (Ok(EventKind::ControllerChanged), _, Some(r)) => controller_name(r),
        (Ok(EventKind::TrajectoryChanged), _, Some(0)) => "off".to_owned(),
        (Ok(EventKind::TrajectoryChanged), _, Some(1)) => "on".to_owned(),
        _ => format!("{v}"),
    }
}

/// One line about an event, e.g. `#12 mode_changed: disabled → enabled by exoctl (enable)` or
/// `#13 parameter_changed joint 0 k1: 15 → 18 by exoctl`.
pub fn event_line(e: &Event) -> String {
    let kind = e.kind();
    let mut s = format!("#{} {}", e.sequence, event_kind_name(e.kind));
    if let Some(j) = e.joint() {
        s.push_str(&format!(" joint {j}"));
    }
    match kind {
        Ok(EventKind::ParameterChanged) => match u16::try_from(e.code).ok().and_then(|c| GainId::from_raw(c).ok()) {
            Some(g) => s.push_str(&format!(" {}", g.name())),
            None => s.push_str(&format!(" gain {}", e.code)),
        },
        Ok(EventKind::CommandRejected) => match u16::try_from(e.code).ok().and_then(|c| ReasonCode::from_raw(c).ok()) {
            Some(r) => s.push_str(&format!(" {}", r.name())),
            None => s.push_str(&format!(" reason {}", e.code)),
        },
        Ok(EventKind::FaultRaised | EventKind::FaultCleared) => s.push_str(&format!(" {}", fault_name(e.code))),
        Ok(EventKind::LoggerDegraded | EventKind::LoggerRecovered) => {
            s.push_str(&format!(": {} samples dropped, {} free", e.old_value, bytes(e.new_value)))
        }
        _ => {}
    }
    let changes = matches!(
        kind,
        Ok(EventKind::ModeChanged
            | EventKind::ParameterChanged
            | EventKind::ControllerChanged
            | EventKind::TrajectoryChanged)
    );
    if changes {
        s.push_str(&format!(
            ": {} → {}",
            event_value(kind, e.joint(), e.old_value),
            event_value(kind, e.joint(), e.new_value)
        ));
    }
    let origin = e.origin_lossy();
    if !origin.is_empty() {
        s.push_str(&format!(" by {origin}"));
    }
    let reason = e.reason_lossy();
    if !reason.is_empty() {
        s.push_str(&format!(" ({reason})"));
    }
    s
}

/// A byte count for people: `512 B`, `3.2 MiB`, `14.0 GiB`.
pub fn bytes(n: f64) -> String {
    const KIB: f64 = 1024.0;
    if n < KIB {
        format!("{n} B")
    } else if n < KIB * KIB * KIB {
        format!("{:.1} MiB", n / (KIB * KIB))
    } else {
        format!("{:.1} GiB", n / (KIB * KIB * KIB))
    }
}

/// One line about exo-logger's status, e.g. `logger: healthy (12 000 written, 14.0 GiB free)` or
/// `logger: DEGRADED: No space left on device (os error 28): 5201 samples and 0 events dropped,
/// 0 B free`.
pub fn logger_status_line(l: &LoggerStatus) -> String {
    let deleted = match l.files_deleted {
        0 => String::new(),
        n => format!(", {n} old files deleted by retention"),
    };
    if l.is_healthy() {
        format!(
            "logger: healthy ({} samples written, {} dropped, {} free{deleted})",
            l.samples_written,
            l.samples_dropped,
            bytes(l.bytes_free as f64)
        )
    } else {
        format!(
            "logger: DEGRADED: {}: {} samples and {} events dropped, {} free{deleted}",
            l.reason_lossy(),
            l.samples_dropped,
            l.events_dropped,
            bytes(l.bytes_free as f64)
        )
    }
}

/// `accepted`, or `rejected: <reason>` (the daemon's text, else the reason code's name).
pub fn reply_text(r: &CommandReply) -> String {
    if r.is_accepted() {
        return "accepted".into();
    }
    let code = r.reason_code().map(|c| c.name().to_owned()).unwrap_or_else(|e| e.to_string());
    let text = r.reason_text_lossy();
    if text.is_empty() {
        format!("rejected: {code}")
    } else {
        format!("rejected: {text} ({code})")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_of_unknown_codes_do_not_panic() {
        assert_eq!(mode_name(1), "enabled");
        assert_eq!(mode_name(200), "unknown(200)");
        assert_eq!(controller_label(2), "SOSMCC");
        assert_eq!(controller_name(9), "unknown(9)");
        assert_eq!(event_kind_name(0), "unknown(0)");
    }

    #[test]
    fn faults_and_durations_read_well() {
        assert_eq!(fault_text(0), "none");
        assert_eq!(fault_text(1 << 3), "0x8 (drive_fault)");
        assert_eq!(fault_text(0b101), "0x5 (overrun, sensor_timeout)");
        assert_eq!(fault_text(1 << 12 | 1 << 40), "0x10000001000 (interaction_torque, unknown(40))");
        assert_eq!(fmt_ns(850), "850 ns");
        assert_eq!(fmt_ns(12_340), "12.3 µs");
        assert_eq!(fmt_ns(1_250_000), "1.25 ms");
        assert_eq!(fmt_ns(2_000_000_000), "2.000 s");
    }

    #[test]
    fn joint_line_is_in_degrees() {
        let mut j = JointState::ZERO;
        j.q = 20f64.to_radians();
        j.q_r[0] = 20.1f64.to_radians();
        j.e1 = 0.1f64.to_radians();
        j.torque_command = 1.2345;
        j.set_controller(Controller::Sosmcc);
        let line = joint_line(0, &j);
        assert!(line.contains("q 20.000°"), "{line}");
        assert!(line.contains("q_r 20.100°"), "{line}");
        assert!(line.contains("torque 1.234 N·m") || line.contains("torque 1.235 N·m"), "{line}");
        assert!(line.starts_with("joint 0: sosmcc disabled"), "{line}");
    }

    #[test]
    fn event_lines_name_modes_controllers_and_gains() {
        let mut e = Event::new(EventKind::ModeChanged);
        e.sequence = 12;
        e.old_value = 0.0;
        e.new_value = 1.0;
        e.set_origin("exoctl");
        e.set_reason("enable");
        assert_eq!(event_line(&e), "#12 mode_changed: disabled → enabled by exoctl (enable)");
        let mut e = Event::new(EventKind::ControllerChanged);
        e.joint = 0;
        e.old_value = 2.0;
        e.new_value = 0.0;
        assert_eq!(event_line(&e), "#0 controller_changed joint 0: sosmcc → pd");
        let mut e = Event::new(EventKind::ParameterChanged);
        e.joint = 1;
        e.code = 1;
        e.old_value = 15.0;
        e.new_value = 18.5;
        assert_eq!(event_line(&e), "#0 parameter_changed joint 1 k1: 15 → 18.5");
        let mut e = Event::new(EventKind::CommandRejected);
        e.code = 3;
        assert_eq!(event_line(&e), "#0 command_rejected not_finite");
        let mut e = Event::new(EventKind::FaultRaised);
        e.code = Fault::InteractionTorque.bit_index();
        e.set_origin("safety");
        e.set_reason(Fault::InteractionTorque.meaning());
        assert_eq!(
            event_line(&e),
            format!("#0 fault_raised interaction_torque by safety ({})", Fault::InteractionTorque.meaning())
        );
        let mut e = Event::new(EventKind::ModeChanged);
        e.new_value = f64::NAN;
        assert!(event_line(&e).ends_with("disabled → NaN"), "{}", event_line(&e));
        let mut e = Event::new(EventKind::TrajectoryChanged);
        (e.joint, e.new_value) = (0, 1.0);
        e.set_origin("exoctl/root");
        assert_eq!(event_line(&e), "#0 trajectory_changed joint 0: off → on by exoctl/root");
        let mut e = Event::new(EventKind::LoggerDegraded);
        e.old_value = 12.0;
        e.new_value = 3.0 * 1048576.0;
        e.set_origin("exo-logger");
        e.set_reason("No space left on device (os error 28)");
        assert_eq!(
            event_line(&e),
            "#0 logger_degraded: 12 samples dropped, 3.0 MiB free by exo-logger (No space left on device (os error 28))"
        );
    }

    #[test]
    fn the_logger_status_says_degraded_with_its_reason_and_counts() {
        use exo_ipc_types::LoggerHealth;
        let mut l = LoggerStatus::new();
        l.samples_written = 1200;
        l.bytes_free = 14 << 30;
        assert_eq!(logger_status_line(&l), "logger: healthy (1200 samples written, 0 dropped, 14.0 GiB free)");
        l.set_health(LoggerHealth::Degraded, "No space left on device (os error 28)");
        (l.samples_dropped, l.events_dropped, l.bytes_free, l.files_deleted) = (5201, 1, 512, 3);
        assert_eq!(
            logger_status_line(&l),
            "logger: DEGRADED: No space left on device (os error 28): 5201 samples and 1 events dropped, 512 B free, \
             3 old files deleted by retention"
        );
    }

    #[test]
    fn replies_read_as_accepted_or_rejected_with_reason() {
        assert_eq!(reply_text(&CommandReply::accept(1)), "accepted");
        assert_eq!(
            reply_text(&CommandReply::reject(1, ReasonCode::NotFinite, "k1 is NaN")),
            "rejected: k1 is NaN (not_finite)"
        );
        assert_eq!(reply_text(&CommandReply::reject(1, ReasonCode::WrongMode, "")), "rejected: wrong_mode");
    }
}
