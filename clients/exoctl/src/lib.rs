//! exoctl: the command line to exod. `status` reads one state sample; `get-gains` asks exod for
//! its gains ([`gains`]); `params` needs no exod (the gain checker's own bounds); every other
//! subcommand sends one [`Command`](exo_ipc_types::Command) and waits for its reply.
//!
//! Exit status: 0 accepted (or status shown), 1 rejected by exod, 2 bad command line (checked
//! before anything is sent — e.g. a NaN gain), 3 exod is not running (no server answered / no
//! state within `--timeout`), 4 local iceoryx2 failure. This library holds the argument
//! parsers and the status and gains rendering, so they can be tested without a daemon.

pub mod args;
pub mod gains;
pub mod status;
