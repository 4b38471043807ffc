//! The one logging setup of every exo binary (exod, exo-logger, exo-supervisor, exo-monitor,
//! exoctl, exo-rig-sim): `tracing` events, with levels and fields, written to stderr.
//!
//! * **Filter**: `--log-level` if given, else `RUST_LOG`, else `info`. The syntax is
//!   `tracing_subscriber::filter::Targets`: a level (`debug`), `target=level` pairs
//!   (`exo_daemon=debug`), or both, comma-separated (`warn,exo_daemon::run=debug`). A bad filter
//!   is an error naming it, not a silent default.
//! * **Terminal** (no journal): one line per event, `PROGRAM: message field=value ...`, with
//!   `warning: ` or `error: ` before the message at those levels.
//! * **Journal**: under systemd, when `JOURNAL_STREAM` names the device and inode of stderr (the
//!   check sd-daemon(3) asks for, so a shell started from a unit and piped elsewhere is not
//!   fooled), each line starts with its syslog priority, `<3>` error, `<4>` warning, `<6>` info,
//!   `<7>` debug and trace, which journald takes as the entry's PRIORITY (`SyslogLevelPrefix=`,
//!   on by default) and strips; no program name (the journal has it) and no time (the journal
//!   stamps it). `journalctl -p warning` then shows the warnings and errors.
//!
//! Why not tracing-journald: its structured fields would need a client of journald's socket
//! (and a journal to test against); the priority prefix on stderr costs no dependency beyond
//! tracing-subscriber's formatter and is tested by reading stderr.

pub mod utc;

use std::fmt;
use std::str::FromStr;

use tracing::level_filters::LevelFilter;
use tracing::{Level, Subscriber};
use tracing_subscriber::filter::Targets;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::Layer as _;

/// Where the log lines go.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sink {
    /// A terminal or a file: `PROGRAM: message`.
    Terminal,
    /// The journal (stderr is the unit's journal stream): `<N>message`.
    Journal,
}

/// The filter given to [`init`] does not parse.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BadFilter {
    /// Where it came from: `--log-level` or `RUST_LOG`.
    pub source: &'static str,
    /// The text.
    pub text: String,
    /// Why it does not parse.
    pub why: String,
}

impl fmt::Display for BadFilter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} {:?} is not a log filter ({}): give a level (error, warn, info, debug, trace), \
             TARGET=LEVEL pairs, or both, comma-separated",
            self.source, self.text, self.why
        )
    }
}

impl std::error::Error for BadFilter {}

/// The filter: `--log-level` (`cli`) if given, else `RUST_LOG` (`env`), else `info`.
pub fn filter(cli: Option<&str>, env: Option<&str>) -> Result<Targets, BadFilter> {
    let (source, text) = match (cli, env.filter(|e| !e.trim().is_empty())) {
        (Some(c), _) => ("--log-level", c),
        (None, Some(e)) => ("RUST_LOG", e),
        (None, None) => return Ok(Targets::new().with_default(Level::INFO)),
    };
    let bad = |why: String| BadFilter { source, text: text.to_string(), why };
    // A bare word is a target at TRACE to `Targets`: here it must be a level, or a typo
    // (`--log-level loud`) would turn every message of a target named so on.
    for directive in text.split(',').map(str::trim).filter(|d| !d.is_empty()) {
        if !directive.contains('=') && LevelFilter::from_str(directive).is_err() {
            return Err(bad(format!("{directive:?} is neither a level nor TARGET=LEVEL")));
        }
    }
    Targets::from_str(text).map_err(|e| bad(e.to_string()))
}

/// The sink for a `JOURNAL_STREAM` value (`DEVICE:INODE`) and stderr's device and inode: the
/// journal only if they name the same file.
pub fn sink_of(journal_stream: Option<&str>, stderr: Option<(u64, u64)>) -> Sink {
    let named = journal_stream.and_then(|v| {
        let (dev, ino) = v.trim().split_once(':')?;
        Some((dev.parse::<u64>().ok()?, ino.parse::<u64>().ok()?))
    });
    match (named, stderr) {
        (Some(n), Some(s)) if n == s => Sink::Journal,
        _ => Sink::Terminal,
    }
}

/// The device and inode of stderr, as `JOURNAL_STREAM` spells them.
pub fn stderr_identity() -> Option<(u64, u64)> {
    // SAFETY: fstat writes only into the zeroed stat it is given.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    if unsafe { libc::fstat(libc::STDERR_FILENO, &mut st) } != 0 {
        return None;
    }
    Some((st.st_dev, st.st_ino))
}

/// This process's sink: the journal if `JOURNAL_STREAM` names its stderr.
pub fn current_sink() -> Sink {
    sink_of(std::env::var("JOURNAL_STREAM").ok().as_deref(), stderr_identity())
}

/// The syslog priority of a level (sd-daemon(3)'s `SD_ERR` ... `SD_DEBUG`).
pub const fn priority(level: Level) -> u8 {
    match level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        _ => 7,
    }
}

/// Writes a fatal error, whatever the filter: `PROGRAM: text` on a terminal, each line as
/// `<3>text` in the journal. For the one message a binary ends with (exit status != 0), which
/// must reach the user even under `RUST_LOG=off`.
pub fn fatal(program: &str, sink: Sink, text: &str) {
    use std::io::Write;
    let line = match sink {
        Sink::Terminal => format!("{program}: {text}\n"),
        Sink::Journal => text.lines().map(|l| format!("<{}>{l}\n", priority(Level::ERROR))).collect(),
    };
    let _ = std::io::stderr().lock().write_all(line.as_bytes());
}

/// One event, one line, for its sink.
struct Line {
    program: &'static str,
    sink: Sink,
}

impl<S, N> FormatEvent<S, N> for Line
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(&self, ctx: &FmtContext<'_, S, N>, mut w: Writer<'_>, event: &tracing::Event<'_>) -> fmt::Result {
        let level = *event.metadata().level();
        match self.sink {
            Sink::Journal => write!(w, "<{}>", priority(level))?,
            Sink::Terminal => {
                write!(w, "{}: ", self.program)?;
                match level {
                    Level::ERROR => w.write_str("error: ")?,
                    Level::WARN => w.write_str("warning: ")?,
                    _ => {}
                }
            }
        }
        ctx.field_format().format_fields(w.by_ref(), event)?;
        writeln!(w)
    }
}

/// Installs the global subscriber of `program` with the filter of `--log-level` (`log_level`)
/// or `RUST_LOG`; returns the sink it writes to. Call once, first thing in `main`.
pub fn init(program: &'static str, log_level: Option<&str>) -> Result<Sink, BadFilter> {
    let filter = filter(log_level, std::env::var("RUST_LOG").ok().as_deref())?;
    let sink = current_sink();
    let layer = tracing_subscriber::fmt::layer()
        .event_format(Line { program, sink })
        .with_writer(std::io::stderr)
        .with_filter(filter);
    // A second init (a test calling main twice) keeps the first subscriber: not an error.
    let _ = tracing_subscriber::registry().with(layer).try_init();
    Ok(sink)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_journal_is_stderr_only_when_journal_stream_names_it() {
        assert_eq!(sink_of(Some("8:1234"), Some((8, 1234))), Sink::Journal);
        assert_eq!(sink_of(Some("8:1234"), Some((8, 999))), Sink::Terminal, "stderr redirected elsewhere");
        assert_eq!(sink_of(None, Some((8, 1234))), Sink::Terminal);
        assert_eq!(sink_of(Some("garbage"), Some((8, 1234))), Sink::Terminal);
        assert_eq!(sink_of(Some("8:1234"), None), Sink::Terminal);
    }

    #[test]
    fn priorities_are_sd_daemon_s() {
        assert_eq!([Level::ERROR, Level::WARN, Level::INFO, Level::DEBUG, Level::TRACE].map(priority), [3, 4, 6, 7, 7]);
    }

    #[test]
    fn the_command_line_wins_over_rust_log_and_info_is_the_default() {
        let f = filter(None, None).unwrap();
        assert!(f.would_enable("exo_daemon", &Level::INFO) && !f.would_enable("exo_daemon", &Level::DEBUG));
        let f = filter(Some("debug"), Some("error")).unwrap();
        assert!(f.would_enable("exo_daemon", &Level::DEBUG));
        let f = filter(None, Some("warn,exo_daemon=trace")).unwrap();
        assert!(f.would_enable("exo_daemon::run", &Level::TRACE));
        assert!(!f.would_enable("iceoryx2", &Level::INFO));
        assert_eq!(filter(None, Some("  ")).unwrap().default_level(), Some(LevelFilter::INFO));
        let e = filter(Some("loud"), None).unwrap_err();
        assert_eq!(e.source, "--log-level");
        assert!(e.to_string().contains("\"loud\" is not a log filter"), "{e}");
        assert_eq!(filter(None, Some("exo=bogus")).unwrap_err().source, "RUST_LOG");
    }
}
