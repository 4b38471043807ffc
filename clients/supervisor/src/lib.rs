//! exo-supervisor: an independent watch over exod, in its own process.
//!
//! It subscribes to exod's state, checks every sample against a safety envelope
//! ([`envelope::check`]: range of motion, joint velocity between fresh readings, motor
//! torque, interaction torque K·(θ−q), encoder plausibility |θ−q|), and watches the stream's
//! deadline. On a breach, or when samples stop while torque may be on, it latches a fault,
//! sends `Stop` (origin `exo-supervisor`) until exod accepts it, and reports unhealthy. It
//! publishes `exo/supervisor-heartbeat` at 100 Hz: `healthy` = no latched fault and a state
//! sample within the deadline. It never sends `ResetFault`; its latch survives a restart when
//! `latch_file` is configured. exod decides what to do with the heartbeat (and about its own
//! systemd watchdog). See [`config`] for the TOML and [`run`] for the loop.

pub mod config;
pub mod envelope;
pub mod run;
