//! Which samples come from the one exod: the session gate of the iceoryx2 readers (logger,
//! supervisor).
//!
//! exod writes a random session id into its prefix lock (`<runtime_dir>/exod.<prefix>.lock`)
//! and into every sample and event it publishes. A sample is admitted only if its session is
//! the one of the process holding that lock now; anything else (a forged or stray publisher,
//! e.g. one that grabbed the state service while exod was down) is foreign: the reader rejects
//! it and says so.

use std::time::{Duration, Instant};

use exo_ipc_types::domain::Domain;

/// How often the lock is read again while samples of an unknown session arrive.
pub const RECHECK_INTERVAL: Duration = Duration::from_millis(50);

/// What [`SessionGate::admit`] decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// From the session already admitted.
    Admitted,
    /// From the lock holder's session, which is new (exod started or restarted).
    NewSession,
    /// Not from the exod holding the lock (or no exod holds it): reject.
    Foreign,
}

/// Admits samples by session (see the module documentation).
pub struct SessionGate {
    domain: Domain,
    admitted: Option<u64>,
    last_check: Option<Instant>,
    foreign: u64,
}

impl SessionGate {
    /// A gate for `domain`'s exod.
    pub fn new(domain: &Domain) -> SessionGate {
        SessionGate { domain: domain.clone(), admitted: None, last_check: None, foreign: 0 }
    }

    /// Decides on a sample or event of `session`.
    pub fn admit(&mut self, session: u64) -> Admission {
        if session != 0 && self.admitted == Some(session) {
            return Admission::Admitted;
        }
        if self.last_check.is_none_or(|t| t.elapsed() >= RECHECK_INTERVAL) {
            self.last_check = Some(Instant::now());
            // An unreadable lock admits nothing: better a missing record than a forged one.
            let holder = self.domain.holder().ok().flatten();
            self.admitted = holder.map(|h| h.session);
            if session != 0 && self.admitted == Some(session) {
                return Admission::NewSession;
            }
        }
        self.foreign += 1;
        Admission::Foreign
    }

    /// The admitted session, if any.
    pub fn session(&self) -> Option<u64> {
        self.admitted
    }

    /// Samples rejected so far.
    pub fn foreign(&self) -> u64 {
        self.foreign
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_ipc_types::domain::Holder;

    #[test]
    fn only_the_lock_holders_session_is_admitted() {
        let domain = Domain::isolated("session_gate");
        let mut gate = SessionGate::new(&domain);
        assert_eq!(gate.admit(7), Admission::Foreign, "no exod holds the lock");
        let lock = domain.lock_prefix(&Holder::this_process(7)).unwrap();
        std::thread::sleep(RECHECK_INTERVAL);
        assert_eq!(gate.admit(7), Admission::NewSession);
        assert_eq!(gate.admit(7), Admission::Admitted);
        assert_eq!(gate.admit(8), Admission::Foreign, "another session while 7 holds the lock");
        assert_eq!(gate.admit(0), Admission::Foreign, "unstamped");
        drop(lock);
        let _lock = domain.lock_prefix(&Holder::this_process(9)).unwrap();
        std::thread::sleep(RECHECK_INTERVAL);
        assert_eq!(gate.admit(9), Admission::NewSession, "a restarted exod");
        assert_eq!(gate.admit(7), Admission::Foreign, "the old session is over");
        assert_eq!(gate.foreign(), 4);
    }
}
