//! `exo-hmi`: the therapist's station. One more client of exod (like exo-foxglove, a
//! subscriber of `exo/state` and `exo/events`, and a sender on exod's command socket) that
//! serves one page and a WebSocket over HTTP: the live knee (angle and reference plotted over
//! the last 10 s, interaction torque, mode, supervisor, faults with what to do, the exercise's
//! progress), a STOP that needs no login, logins for therapists and engineers
//! ([`auth`]), patient profiles ([`profiles`]) and an audit trail of every mutating action
//! ([`audit`]). docs/hmi.md says how to run and expose it.
//!
//! * [`live`]: the bus thread: exod's streams in, one bounded queue per browser out.
//! * [`http`]: the small HTTP/1.1 server (one request per connection) and the WebSocket upgrade.
//! * [`server`]: the routes.
//! * [`exercise`]: exercises from a profile, and the session summary.
//! * [`rig`]: what exo-hmi takes from exod's config (spring stiffness, the rig's limits).

pub mod audit;
pub mod auth;
pub mod exercise;
pub mod http;
pub mod live;
pub mod profiles;
pub mod rig;
pub mod server;
