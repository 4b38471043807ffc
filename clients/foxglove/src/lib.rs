//! `exo-foxglove`: a live Foxglove view of exod. It serves the Foxglove WebSocket protocol
//! (`foxglove.websocket.v1`, [`protocol`]) from exod's iceoryx2 streams: `exo/state` (every
//! sample or decimated per client), `exo/events`, and the faults as `foxglove.Log` on
//! `exo/faults`, in the JSON and with the schemas of exo-logger's files, and exod's gains as
//! read-only parameters (asked of exod's command socket like `exoctl get-gains`). It is one more
//! subscriber of exod's streams and never makes exod wait: see [`bridge`] and [`connection`].
//! docs/foxglove.md says how to connect Foxglove to it.

pub mod bridge;
pub mod connection;
pub mod protocol;
