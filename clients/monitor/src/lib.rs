//! exo-monitor: a terminal UI that shows exod live.
//!
//! [`app::App`] holds what is shown (the last ~10 s of q, q_r, error, torque and the
//! disturbance estimates per joint, the latest sample, recent events, messages) and turns key
//! presses into [`app::Action`]s: `s` sends Stop always; `e`/`d` (enable/disable) and `1`/`2`/`3`
//! (controller PD/SMC/SOSMCC of the selected joint) only with `--control`; arrows select the
//! joint; `q` quits. [`ui::render`] draws it with ratatui — tested against `TestBackend`. The
//! binary (`main.rs`) owns the terminal, its connection to exod's command socket (commands,
//! and the watched state at 100 Hz and events: no iceoryx2, so it works for every user who may
//! read, whatever user exod runs as) and the loop; when no samples arrive it says "exod is not
//! running — waiting…" and connects again to a (re)started exod.

pub mod app;
pub mod ui;
