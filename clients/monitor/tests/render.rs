//! exo-monitor rendered into ratatui's TestBackend, from synthetic samples and from the fake
//! exod's live stream; the assertions read the screen's text.

use std::time::{Duration, Instant};

use exo_client_common::command::{CommandSender, Watched};
use exo_client_common::fake::{FakeDaemon, FakeOptions};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{
    CommandKind, Controller, DaemonMode, Event, EventKind, Fault, JointMode, StateSample, SupervisorStatus,
};
use exo_monitor::app::{Action, App, Key};
use exo_monitor::ui::{render, NOT_RUNNING};
use ratatui::backend::TestBackend;
use ratatui::Terminal;

fn screen(app: &App, now: Instant, w: u16, h: u16) -> String {
    let mut t = Terminal::new(TestBackend::new(w, h)).unwrap();
    t.draw(|f| render(f, app, now)).unwrap();
    let b = t.backend().buffer();
    b.content
        .chunks(usize::from(b.area.width))
        .map(|row| row.iter().map(|c| c.symbol()).collect::<String>())
        .collect::<Vec<_>>()
        .join("\n")
}

fn synthetic(seq: u64) -> StateSample {
    let mut s = StateSample::new();
    s.sequence = seq;
    s.monotonic_ns = 5_000_000_000 + seq * 1_000_000;
    s.cycle = seq;
    s.joint_count = 2;
    s.set_mode(DaemonMode::Enabled);
    s.set_no_rt(true);
    s.timing.cycles = seq;
    s.timing.overruns = 2;
    s.timing.wake_latency_ns.p999 = 21_000;
    s.timing.wake_latency_ns.max = 42_000;
    s.timing.compute_ns.p999 = 7_500;
    s.set_supervisor(SupervisorStatus::Lagging);
    s.supervisor_age_ns = 4_000_000;
    let t = seq as f64 * 1e-3;
    for (i, j) in s.joints_mut().iter_mut().enumerate() {
        j.q_r[0] = (20.0 + 10.0 * (0.5 * t).sin() + 15.0 * i as f64).to_radians();
        j.q = j.q_r[0] - 0.1f64.to_radians();
        j.e1 = 0.1f64.to_radians();
        j.theta = j.q + 0.01;
        j.torque_command = 2.0 + (0.5 * t).cos();
        j.z0_hat = 0.1 * t.sin();
        j.eta0_hat = 0.05;
        j.set_mode(JointMode::Tracking);
        j.set_controller(if i == 0 { Controller::Sosmcc } else { Controller::Pd });
    }
    s
}

#[test]
fn live_view_shows_values_controller_mode_timing_and_plots() {
    let now = Instant::now();
    let mut app = App::new(false, "exo");
    for seq in 1..=12_000 {
        app.on_sample(&synthetic(seq), now);
    }
    let mut last = synthetic(12_001);
    last.joints[0].q = 20f64.to_radians();
    app.on_sample(&last, now);
    let mut e = Event::new(EventKind::ControllerChanged);
    e.sequence = 3;
    e.set_origin("exoctl");
    app.on_event(&e);

    let text = screen(&app, now, 140, 42);
    eprintln!("{text}");
    for needle in [
        "q 20.00°",
        "SOSMCC",
        "ENABLED",
        "joint 0/2 (tracking)",
        "no_rt",
        "wake latency p99.9 21.0 µs",
        "max 42.0 µs",
        "overruns 2",
        "supervisor stale: lagging (heartbeat 4.00 ms old)",
        "q and q_r [deg]",
        "error e1 [deg]",
        "torque [N·m]",
        "z0_hat",
        "eta0_hat",
        "controller_changed",
        "[read-only]",
        "s stop",
    ] {
        assert!(text.contains(needle), "{needle:?} missing");
    }
    assert!(!text.contains(NOT_RUNNING));
    // The plots are drawn (braille dots), not empty boxes.
    assert!(text.chars().any(|c| ('\u{2801}'..='\u{28FF}').contains(&c)), "no plotted points");
}

/// A degraded logger is shown in the header in red, whatever exod does; a healthy one not.
#[test]
fn a_degraded_logger_is_in_the_header() {
    let now = Instant::now();
    let mut app = App::new(false, "exo");
    app.on_sample(&synthetic(1), now);
    let mut l = exo_ipc_types::LoggerStatus::new();
    app.on_logger_status(&l);
    assert!(!screen(&app, now, 200, 30).contains("LOGGER"), "healthy: nothing to say");
    l.set_health(exo_ipc_types::LoggerHealth::Degraded, "No space left on device (os error 28)");
    l.samples_dropped = 777;
    app.on_logger_status(&l);
    // Wide enough for the whole header: mode, controller, joint, faults, supervisor, no_rt, logger.
    let text = screen(&app, now, 300, 30);
    assert!(text.contains("LOGGER DEGRADED: 777 samples dropped (No space left on device"), "{text}");
    let stale = screen(&app, now + Duration::from_secs(5), 200, 30);
    assert!(stale.contains(NOT_RUNNING) && stale.contains("LOGGER DEGRADED"), "also while exod is away: {stale}");
}

/// Faults are shown by the fault table's names, in the header and in the event list.
#[test]
fn faults_are_named_from_the_fault_table() {
    let now = Instant::now();
    let mut app = App::new(false, "exo");
    let mut s = synthetic(1);
    s.set_mode(DaemonMode::Fault);
    s.fault_bits = Fault::InteractionTorque.mask() | Fault::SupervisorLost.mask();
    app.on_sample(&s, now);
    let mut e = Event::new(EventKind::FaultRaised);
    e.sequence = 4;
    e.code = Fault::InteractionTorque.bit_index();
    app.on_event(&e);
    let text = screen(&app, now, 140, 42);
    assert!(text.contains("faults 0x1100 (supervisor_lost, interaction_torque)"), "{text}");
    assert!(text.contains("fault_raised interaction_torque"), "{text}");
}

#[test]
fn no_data_says_exod_is_not_running_and_stale_data_too() {
    let now = Instant::now();
    let app = App::new(false, "exo");
    let text = screen(&app, now, 100, 30);
    assert!(text.contains(NOT_RUNNING), "{text}");
    assert!(text.contains("exo/state"), "{text}");

    let mut app = App::new(false, "exo");
    app.on_sample(&synthetic(1), now);
    assert!(!screen(&app, now, 100, 30).contains(NOT_RUNNING));
    let later = screen(&app, now + Duration::from_secs(3), 100, 30);
    assert!(later.contains(NOT_RUNNING), "stale after 1 s: {later}");
    assert!(later.contains("last sample 3.0 s ago"), "{later}");
}

#[test]
fn arrow_keys_select_the_joint_shown() {
    let now = Instant::now();
    let mut app = App::new(true, "exo");
    let mut s = synthetic(10);
    s.joints[1].q = 35f64.to_radians();
    app.on_sample(&s, now);
    assert_eq!(app.on_key(Key::Right, now), Action::None);
    let text = screen(&app, now, 140, 42);
    assert!(text.contains("q 35.00°") && text.contains("controller PD") && text.contains("joint 1/2"), "{text}");
    assert!(text.contains("[control]") && text.contains("3 SOSMCC"));
}

#[test]
fn a_tiny_terminal_does_not_panic() {
    let now = Instant::now();
    let mut app = App::new(false, "exo");
    for seq in 1..100 {
        app.on_sample(&synthetic(seq), now);
    }
    for (w, h) in [(20, 5), (1, 1), (40, 12)] {
        let _ = screen(&app, now, w, h);
    }
}

#[test]
fn live_samples_from_the_fake_exod_and_stop_from_a_read_only_monitor() {
    let domain = Domain::isolated("monitor_live");
    let fake = FakeDaemon::spawn(&domain, FakeOptions { initial_mode: DaemonMode::Enabled, ..FakeOptions::default() });
    fake.set_mutator(|s| s.joints[0].q = 12.5f64.to_radians());
    // Like the monitor: state and events watched over the command socket.
    let mut sender = CommandSender::new(&domain, "exo-monitor");
    sender.watch().unwrap();
    let mut app = App::new(false, domain.ns().prefix());
    let start = Instant::now();
    while app.history.len() <= 50 {
        assert!(start.elapsed() < Duration::from_secs(30), "no samples from the fake exod");
        while let Ok(Some(w)) = sender.next_packet() {
            if let Watched::State(s) = w {
                assert_eq!(s.session, fake.session(), "the watched stream is the lock holder's");
                app.on_sample(&s, Instant::now());
            }
        }
        sender.wait(Duration::from_millis(2));
    }
    let text = screen(&app, Instant::now(), 140, 42);
    assert!(text.contains("q 12.50°") && text.contains("SOSMCC") && text.contains("ENABLED"), "{text}");

    // Read-only: enable is refused locally, stop goes out.
    assert_eq!(app.on_key(Key::Char('e'), Instant::now()), Action::None);
    let Action::Send(cmd, _) = app.on_key(Key::Char('s'), Instant::now()) else { panic!("s must send") };
    let reply = sender.send_and_wait(*cmd, Duration::from_secs(10)).unwrap();
    assert!(reply.is_accepted());
    let cmds: Vec<_> = fake.commands().into_iter().filter(|c| c.kind() != Ok(CommandKind::Watch)).collect();
    assert_eq!(cmds.len(), 1, "only the stop: {cmds:?}");
    assert_eq!(cmds[0].kind(), Ok(CommandKind::Stop));
    assert_eq!(cmds[0].origin(), "exo-monitor");
}
