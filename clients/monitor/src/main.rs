//! `exo-monitor [--control] [--prefix exo]`: the terminal UI (see the `exo_monitor` crate
//! documentation and docs/clients.md).

use std::io::IsTerminal;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use exo_client_common::command::{CommandSender, InFlight, Watched, DEFAULT_TIMEOUT};
use exo_client_common::connect::{domain, parse_prefix};
use exo_client_common::format::reply_text;
use exo_ipc_types::bus::Namespace;
use exo_monitor::app::{Action, App, Key};
use exo_monitor::ui;
use ratatui::crossterm::event::{self, Event as TermEvent, KeyCode, KeyEventKind, KeyModifiers};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "exo-monitor", version, about = "Live view of exod: plots, loop timing, mode, faults. s = stop.")]
struct Cli {
    /// Log filter: a level (error, warn, info, debug, trace) and/or TARGET=LEVEL pairs,
    /// comma-separated (default: $RUST_LOG, else info); to the journal under systemd.
    #[arg(long, global = true, value_name = "FILTER")]
    log_level: Option<String>,
    /// Allow e/d (enable/disable) and 1/2/3/4 (controller: pd, smc, sosmcc, smc_bl); without it only s (stop) sends.
    #[arg(long)]
    control: bool,
    /// Service-name prefix of the exod to watch.
    #[arg(long, default_value = "exo", value_parser = parse_prefix)]
    prefix: Namespace,
    /// exod's runtime directory (default: $EXO_RUNTIME_DIR, else /run/exo if it exists, else
    /// $XDG_RUNTIME_DIR/exo).
    #[arg(long, value_name = "DIR")]
    runtime_dir: Option<PathBuf>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = exo_log::init("exo-monitor", cli.log_level.as_deref()) {
        exo_log::fatal("exo-monitor", exo_log::current_sink(), &e.to_string());
        return ExitCode::from(2);
    }
    if !std::io::stdout().is_terminal() {
        tracing::error!("standard output is not a terminal; use exoctl status for scripts");
        return ExitCode::from(2);
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::from(1)
        }
    }
}

fn key_of(code: KeyCode, mods: KeyModifiers) -> Option<Key> {
    Some(match code {
        KeyCode::Char('c') if mods.contains(KeyModifiers::CONTROL) => Key::CtrlC,
        KeyCode::Char(c) => Key::Char(c),
        KeyCode::Left => Key::Left,
        KeyCode::Right => Key::Right,
        KeyCode::Up => Key::Up,
        KeyCode::Down => Key::Down,
        KeyCode::Esc => Key::Esc,
        _ => return None,
    })
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let user = std::env::var("SUDO_USER").or_else(|_| std::env::var("USER")).unwrap_or_default();
    let origin = if user.is_empty() { "exo-monitor".to_owned() } else { format!("exo-monitor/{user}") };
    let domain = domain(cli.runtime_dir.clone(), cli.prefix.clone())?;
    // State (100 Hz), events and exo-logger's status come over exod's command socket, like the
    // commands: the monitor needs no iceoryx2 and works for every user who may read (docs/ipc.md,
    // "Roles").
    let mut sender = CommandSender::new(&domain, &origin);
    sender.watch().context("watching exod")?;
    let stop = exo_client_common::signals::termination_flag().context("signal handlers")?;

    let mut app = App::new(cli.control, cli.prefix.prefix());
    let mut inflight: Vec<(InFlight, String)> = Vec::new();
    let mut terminal = ratatui::try_init().context("terminal")?;
    let result = (|| -> anyhow::Result<()> {
        while !stop.load(Ordering::SeqCst) {
            let now = Instant::now();
            loop {
                match sender.next_packet() {
                    Ok(Some(Watched::State(s))) => app.on_sample(&s, now),
                    Ok(Some(Watched::Event(e))) => app.on_event(&e),
                    Ok(Some(Watched::Logger(l))) => app.on_logger_status(&l),
                    Ok(None) => break,
                    Err(e) => {
                        app.set_message(format!("exod: {e}"), now);
                        break;
                    }
                }
            }
            inflight.retain_mut(|(f, label)| match sender.poll(f) {
                Ok(Some(reply)) => {
                    app.set_message(format!("{label}: {}", reply_text(&reply)), now);
                    false
                }
                Ok(None) if f.elapsed() >= DEFAULT_TIMEOUT => {
                    app.set_message(format!("{label}: {}", sender.timeout_error(f, DEFAULT_TIMEOUT)), now);
                    false
                }
                Ok(None) => true,
                Err(e) => {
                    app.set_message(format!("{label}: {e}"), now);
                    false
                }
            });
            terminal.draw(|frame| ui::render(frame, &app, now))?;
            if event::poll(Duration::from_millis(50))? {
                if let TermEvent::Key(k) = event::read()? {
                    if k.kind != KeyEventKind::Press {
                        continue;
                    }
                    let Some(key) = key_of(k.code, k.modifiers) else { continue };
                    match app.on_key(key, Instant::now()) {
                        Action::Quit => break,
                        Action::None => {}
                        Action::Send(cmd, label) => {
                            if inflight.len() >= 3 {
                                // Stop must always get through: make room for it.
                                inflight.remove(0);
                            }
                            match sender.start(*cmd) {
                                Ok(f) => {
                                    app.set_message(format!("{label}: sent, waiting for exod…"), Instant::now());
                                    inflight.push((f, label));
                                }
                                Err(e) => app.set_message(format!("{label}: {e}"), Instant::now()),
                            }
                        }
                    }
                }
            }
        }
        Ok(())
    })();
    ratatui::restore();
    result
}
