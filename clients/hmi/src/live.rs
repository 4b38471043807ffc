//! The bus thread: exod's iceoryx2 streams in, one bounded queue per browser out.
//!
//! Like exo-foxglove it is one more subscriber of `exo/state` and `exo/events`, drained every
//! millisecond, admitting only the exod that holds the prefix lock ([`SessionGate`]); exod
//! never waits for it. The state goes to the browsers decimated to [`PAGE_RATE_HZ`] (by exod's
//! time of the cycle): enough for a plot redrawn at the display's rate (≥ 30 frames/s), little
//! enough for a tablet on Wi-Fi. Each message is turned into JSON once and handed to every
//! browser's queue without waiting; a full queue (a slow browser) drops the message for that
//! browser and counts it ([`Browser::dropped`]).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use exo_client_common::connect::{drain, retry, Bus};
use exo_client_common::format::{event_line, mode_name, supervisor_text};
use exo_client_common::session::{Admission, SessionGate};
use exo_ipc_types::bus::qos;
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{Event, ExerciseState, Fault, StateSample};
use serde_json::{json, Value};

use crate::exercise::Summary;
use crate::rig::Rig;

/// State messages per second to each browser.
pub const PAGE_RATE_HZ: u64 = 50;
/// Messages a browser's queue holds (~1.3 s of state) before it drops.
pub const BROWSER_QUEUE: usize = 64;

/// What the therapist should do about a fault (exhaustive: a new fault does not compile until
/// it has its advice).
pub fn fault_advice(f: Fault) -> &'static str {
    match f {
        Fault::Overrun => "The controller missed its deadline. Call the engineer; do not restart the exercise.",
        Fault::NonFinite | Fault::EncoderJump | Fault::EncoderFrozen | Fault::EncoderDisagreement => {
            "A sensor reading is implausible. Take the patient out of the device and call the engineer."
        }
        Fault::SensorTimeout | Fault::DriveFault | Fault::HeartbeatTimeout | Fault::BusError | Fault::BusIo => {
            "The drive or its bus failed. Check cables and power; call the engineer before resetting."
        }
        Fault::ProtectiveStop | Fault::SupervisorLost => {
            "The independent supervisor stopped the knee. Check the patient, then ask the engineer to reset."
        }
        Fault::RomSoft => "The knee is outside its range of motion. Move it gently back into range.",
        Fault::RomHard => "The knee passed its hard limit. Check the patient for pain before anything else.",
        Fault::OverSpeed => "The knee moved too fast. Check the patient and the straps, then reset.",
        Fault::InteractionTorque => {
            "The patient pushed against the device (spasm or resistance). Pause, reassure, check the straps."
        }
        Fault::FollowingError => "The knee could not follow the exercise. Check for an obstacle or a blocked joint.",
        Fault::UncleanRestart => "The controller restarted after a crash. Call the engineer to reset it.",
    }
}

/// The faults of a fault word for the page: name, meaning, exod's reaction, advice.
pub fn faults_json(bits: u64) -> Vec<Value> {
    Fault::in_bits(bits)
        .map(|f| match f {
            Ok(f) => json!({
                "name": f.name(), "meaning": f.meaning(), "reaction": f.reaction().name(), "advice": fault_advice(f)
            }),
            Err(bit) => json!({
                "name": format!("unknown({bit})"), "meaning": "a fault this exo-hmi does not know",
                "reaction": "", "advice": "Call the engineer: exo-hmi and exod are of different versions."
            }),
        })
        .collect()
}

/// The page's state message for `s`.
pub fn state_json(s: &StateSample, rig: &Rig) -> Value {
    let j = s.joints[0];
    let finite = |v: f64| if v.is_finite() { json!(v) } else { Value::Null };
    json!({
        "type": "state",
        "t": s.monotonic_ns as f64 / 1e9,
        "mode": mode_name(s.mode),
        "supervisor": supervisor_text(s),
        "joints": s.joint_count,
        "knee_angle_deg": finite(j.q.to_degrees()),
        "reference_angle_deg": finite(j.q_r[0].to_degrees()),
        "interaction_torque_nm": finite(rig.stiffness * (j.theta - j.q)),
        "faults": faults_json(s.fault_bits),
        "exercise": crate::exercise::progress_json(s),
    })
}

/// One browser as the bus thread sees it.
pub struct Browser {
    /// The browser's address.
    pub peer: String,
    queue: SyncSender<Arc<str>>,
    closed: AtomicBool,
    dropped: AtomicU64,
    sent: AtomicU64,
}

impl Browser {
    /// A browser and the receiving end of its queue.
    pub fn new(peer: String) -> (Arc<Browser>, Receiver<Arc<str>>) {
        let (queue, rx) = std::sync::mpsc::sync_channel(BROWSER_QUEUE);
        let b = Browser {
            peer,
            queue,
            closed: AtomicBool::new(false),
            dropped: AtomicU64::new(0),
            sent: AtomicU64::new(0),
        };
        (Arc::new(b), rx)
    }

    /// Messages dropped for it because its queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Messages queued for it.
    pub fn sent(&self) -> u64 {
        self.sent.load(Ordering::Relaxed)
    }

    /// Marks it gone (its connection ended).
    pub fn close(&self) {
        self.closed.store(true, Ordering::Relaxed);
    }

    /// Queues `m` without waiting: a full queue drops it (counted).
    fn offer(&self, m: &Arc<str>) {
        match self.queue.try_send(m.clone()) {
            Ok(()) => {
                self.sent.fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Full(_)) => {
                if self.dropped.fetch_add(1, Ordering::Relaxed) == 0 {
                    tracing::warn!(peer = %self.peer, queue = BROWSER_QUEUE, "browser too slow: dropping messages for it");
                }
            }
            Err(TrySendError::Disconnected(_)) => self.close(),
        }
    }
}

/// What the bus thread shares with the HTTP side.
#[derive(Default)]
pub struct Live {
    browsers: Mutex<Vec<Arc<Browser>>>,
    /// The newest admitted state message (for a browser that just connected).
    latest: Mutex<Option<Arc<str>>>,
    /// State samples admitted.
    pub samples: AtomicU64,
    /// The profile of the exercise exo-hmi started last (the summary's label).
    pub exercise_profile: Mutex<String>,
    /// The summary of the current or last exercise.
    pub summary: Mutex<Option<Summary>>,
}

impl Live {
    /// Adds a browser; it gets the newest state at once.
    pub fn register(&self, b: Arc<Browser>) {
        if let Some(m) = self.latest.lock().unwrap_or_else(|p| p.into_inner()).clone() {
            b.offer(&m);
        }
        self.browsers.lock().unwrap_or_else(|p| p.into_inner()).push(b);
    }

    /// `[{peer, sent, dropped}]` of the connected browsers.
    pub fn browsers_json(&self) -> Value {
        let list = self.browsers.lock().unwrap_or_else(|p| p.into_inner());
        Value::Array(list.iter().map(|b| json!({"peer": b.peer, "sent": b.sent(), "dropped": b.dropped()})).collect())
    }

    /// Folds `s` into the exercise summary: a new one when an exercise starts running, every
    /// sample while it runs or is paused, and the one that ends it.
    fn track(&self, s: &StateSample, was_active: &mut bool, stiffness: f64) {
        let active = matches!(s.exercise.state(), Ok(ExerciseState::Running | ExerciseState::Paused));
        if active || *was_active {
            let mut sum = self.summary.lock().unwrap_or_else(|p| p.into_inner());
            if active && !*was_active {
                let profile = self.exercise_profile.lock().unwrap_or_else(|p| p.into_inner()).clone();
                *sum = Some(Summary::new(profile));
            }
            if let Some(sum) = sum.as_mut() {
                sum.add(s, stiffness);
            }
        }
        *was_active = active;
    }

    fn fan(&self, m: Arc<str>) {
        let mut list = self.browsers.lock().unwrap_or_else(|p| p.into_inner());
        list.retain(|b| !b.closed.load(Ordering::Relaxed));
        for b in list.iter() {
            b.offer(&m);
        }
    }
}

/// Runs the bus thread until `stop`.
pub fn run(domain: &Domain, rig: &Rig, live: &Live, stop: &AtomicBool) {
    let give_up = || stop.load(Ordering::SeqCst);
    let every = Duration::from_millis(500);
    let Some(bus) = retry("create iceoryx2 node", every, &give_up, || Bus::new("exo-hmi", domain)) else {
        return;
    };
    let Some(states) =
        retry("open state subscriber", every, &give_up, || bus.state_subscriber(qos::STATE_SUBSCRIBER_MAX_BUFFER))
    else {
        return;
    };
    let Some(events) =
        retry("open events subscriber", every, &give_up, || bus.events_subscriber(qos::EVENTS_SUBSCRIBER_MAX_BUFFER))
    else {
        return;
    };
    let mut gate = SessionGate::new(domain);
    let period = 1_000_000_000 / PAGE_RATE_HZ;
    let mut due = 0u64;
    let mut exercising = false;
    while !stop.load(Ordering::SeqCst) {
        drain(&states, "state", |s: &StateSample| {
            if gate.admit(s.session) == Admission::Foreign {
                return;
            }
            live.samples.fetch_add(1, Ordering::Relaxed);
            live.track(s, &mut exercising, rig.stiffness);
            // A restarted exod's clock may be behind the last due time.
            if s.monotonic_ns < due && due - s.monotonic_ns <= period {
                return;
            }
            due = s.monotonic_ns + period;
            let m: Arc<str> = state_json(s, rig).to_string().into();
            *live.latest.lock().unwrap_or_else(|p| p.into_inner()) = Some(m.clone());
            live.fan(m);
        });
        drain(&events, "events", |e: &Event| {
            if gate.admit(e.session) != Admission::Foreign {
                live.fan(json!({"type": "event", "line": event_line(e)}).to_string().into());
            }
        });
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_are_named_with_their_advice_and_unknown_bits_are_kept() {
        let f = faults_json(Fault::InteractionTorque.mask() | 1 << 40);
        assert_eq!(f.len(), 2);
        assert_eq!(f[0]["name"], "interaction_torque");
        assert_eq!(f[0]["reaction"], "ramp");
        assert!(f[0]["advice"].as_str().unwrap().contains("Pause"));
        assert_eq!(f[1]["name"], "unknown(40)");
        assert!(Fault::ALL.iter().all(|f| !fault_advice(*f).is_empty()));
    }

    #[test]
    fn the_state_is_in_degrees_and_the_torque_is_k_times_the_deflection() {
        let rig =
            Rig { stiffness: 100.0, rom_deg: [0.0, 90.0], max_speed_deg_s: 60.0, max_interaction_torque_nm: 10.0 };
        let mut s = StateSample::new();
        s.joint_count = 1;
        s.joints[0].q = 0.5;
        s.joints[0].theta = 0.52;
        s.joints[0].q_r[0] = f64::NAN;
        let v = state_json(&s, &rig);
        assert!((v["knee_angle_deg"].as_f64().unwrap() - 0.5f64.to_degrees()).abs() < 1e-12);
        assert!((v["interaction_torque_nm"].as_f64().unwrap() - 2.0).abs() < 1e-9);
        assert!(v["reference_angle_deg"].is_null());
        assert_eq!(v["mode"], "disabled");
    }
}
