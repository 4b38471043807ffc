//! exo-logger's health as exod's events. The logger cannot publish on `exo/events` (exod is its
//! one writer), so it publishes a [`LoggerStatus`] on `exo/logger-status`; the bus thread turns a
//! change of its health into a `logger_degraded` / `logger_recovered` event and a line in exod's
//! log, and hands every status on to the command socket's watchers (exoctl status, exo-monitor:
//! they need no iceoryx2). exod keeps driving either way: the black box is not part of the
//! safety function.

use exo_ipc_types::bus::{self, BusNode, Namespace};
use exo_ipc_types::{Event, EventKind, LoggerStatus};

/// Origin of the events made from the logger's status.
const ORIGIN: &str = "exo-logger";

/// The logger's last known health, and its status subscriber.
pub(super) struct LoggerWatch {
    sub: bus::LoggerStatusSubscriber,
    degraded: bool,
}

impl LoggerWatch {
    /// Subscribes to `{ns}/logger-status` (a logger already running delivers its latest status).
    pub(super) fn open(node: &BusNode, ns: &Namespace) -> Result<Self, bus::BusError> {
        let (sub, _) = bus::open_logger_status_subscriber(node, ns)?;
        Ok(LoggerWatch { sub, degraded: false })
    }

    /// Reads the statuses received up to the next change of health, showing each to `seen`; its
    /// event, if there was one (the caller numbers and publishes it, and polls again next loop:
    /// a degraded period shorter than one loop still gives both events). A receive error is
    /// treated as "nothing new": the logger's status must never disturb the bus thread.
    pub(super) fn poll(&mut self, now_ns: u64, mut seen: impl FnMut(&LoggerStatus)) -> Option<Event> {
        while let Ok(Some(status)) = self.sub.receive() {
            seen(&status);
            if let Some(e) = transition(&mut self.degraded, &status, now_ns) {
                return Some(e);
            }
        }
        None
    }
}

/// The event a status means given the health known so far (`degraded`, updated): one on entering
/// the degraded mode, one on leaving it, nothing while it stays. A status of another protocol is
/// ignored.
fn transition(degraded: &mut bool, s: &LoggerStatus, now_ns: u64) -> Option<Event> {
    if !s.has_current_protocol() || s.is_healthy() != *degraded {
        return None;
    }
    *degraded = !s.is_healthy();
    let mut e = Event::new(if *degraded { EventKind::LoggerDegraded } else { EventKind::LoggerRecovered });
    e.monotonic_ns = now_ns;
    e.set_origin(ORIGIN);
    e.new_value = s.bytes_free as f64;
    e.old_value = s.samples_dropped as f64;
    if *degraded {
        e.reason = s.reason;
    } else {
        e.set_reason("recording again");
    }
    Some(e)
}

/// exod's event numbering: the control thread numbers its events; the bus thread's own events
/// are slotted in after the last one published and shift the later ones, so that a subscriber
/// still sees +1 per event and a gap only where events were really lost.
#[derive(Default)]
pub(super) struct EventNumbers {
    inserted: u64,
    last: u64,
}

impl EventNumbers {
    /// Renumbers an event of the control thread.
    pub(super) fn control(&mut self, e: &mut Event) {
        e.sequence += self.inserted;
        self.last = e.sequence;
    }

    /// Numbers one of the bus thread's own events.
    pub(super) fn own(&mut self, e: &mut Event) {
        self.inserted += 1;
        self.last += 1;
        e.sequence = self.last;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_ipc_types::LoggerHealth;

    fn status(health: LoggerHealth, dropped: u64) -> LoggerStatus {
        let mut s = LoggerStatus::new();
        s.set_health(health, if health == LoggerHealth::Healthy { "" } else { "No space left on device" });
        s.samples_dropped = dropped;
        s.bytes_free = 4096;
        s
    }

    #[test]
    fn one_event_on_entering_and_one_on_leaving_the_degraded_mode() {
        let mut degraded = false;
        assert!(transition(&mut degraded, &status(LoggerHealth::Healthy, 0), 1).is_none(), "healthy: nothing");
        let e = transition(&mut degraded, &status(LoggerHealth::Degraded, 5), 2).expect("degraded");
        assert_eq!((e.kind(), e.joint(), e.monotonic_ns), (Ok(EventKind::LoggerDegraded), None, 2));
        assert_eq!(
            (e.old_value, e.new_value, e.reason(), e.origin()),
            (5.0, 4096.0, "No space left on device", ORIGIN)
        );
        assert!(transition(&mut degraded, &status(LoggerHealth::Degraded, 900), 3).is_none(), "still degraded");
        let e = transition(&mut degraded, &status(LoggerHealth::Healthy, 1200), 4).expect("recovered");
        assert_eq!((e.kind(), e.old_value), (Ok(EventKind::LoggerRecovered), 1200.0));
        assert!(transition(&mut degraded, &status(LoggerHealth::Healthy, 1200), 5).is_none());
        let mut garbage = status(LoggerHealth::Degraded, 1);
        garbage.protocol_version = 1;
        assert!(transition(&mut degraded, &garbage, 6).is_none(), "another protocol is ignored");
        garbage = status(LoggerHealth::Healthy, 0);
        garbage.health = 0;
        assert!(transition(&mut degraded, &garbage, 7).is_some(), "an unknown health is not healthy");
    }

    /// A degraded status and a healthy one read in the same loop: both events, in order.
    #[test]
    fn a_short_degraded_period_still_gives_both_events() {
        let domain = exo_ipc_types::domain::Domain::isolated("logger_watch");
        let ns = domain.ns();
        let node = bus::create_node("logger-watch-test", &domain).unwrap();
        let mut watch = LoggerWatch::open(&node, ns).unwrap();
        let logger = bus::open_logger_status_publisher(&node, ns).unwrap();
        for s in [status(LoggerHealth::Degraded, 3), status(LoggerHealth::Healthy, 40)] {
            logger.send_copy(s).unwrap();
        }
        let mut seen = Vec::new();
        let events: Vec<_> = std::iter::from_fn(|| watch.poll(1, |s| seen.push(s.samples_dropped)))
            .map(|e| (e.kind(), e.old_value))
            .collect();
        assert_eq!(events, [(Ok(EventKind::LoggerDegraded), 3.0), (Ok(EventKind::LoggerRecovered), 40.0)]);
        assert_eq!(seen, [3, 40], "every status is handed on");
    }

    #[test]
    fn own_events_are_slotted_in_without_hiding_a_lost_one() {
        let mut n = EventNumbers::default();
        let mut seqs = Vec::new();
        for (own, control_seq) in [(false, 1), (false, 2), (true, 0), (false, 3), (false, 5), (true, 0)] {
            let mut e = Event::new(EventKind::ModeChanged);
            e.sequence = control_seq;
            if own {
                n.own(&mut e);
            } else {
                n.control(&mut e);
            }
            seqs.push(e.sequence);
        }
        // Control event 4 was lost in the ring: the gap stays visible (4 -> 6).
        assert_eq!(seqs, [1, 2, 3, 4, 6, 7]);
    }
}
