//! The event sink of the tests that run `ControlLoop` in process: every event kept, in order.

use exo_daemon::control_loop::EventSink;
use exo_ipc_types::Event;

/// Collects events.
#[derive(Default)]
pub struct Events(pub Vec<Event>);

impl EventSink for Events {
    fn emit(&mut self, e: Event) -> bool {
        self.0.push(e);
        true
    }
}
