//! The rehab rig over CANopen: [`CanRig`] implements [`Rig`](crate::Rig) for CiA 402 drives in
//! cyclic synchronous torque mode and CiA 406 joint encoders, on SocketCAN.
//!
//! - [`config`]: [`CanRigConfig`], exod's `[rig.can]` section, validated with the key named.
//! - [`bringup`]: [`CanRig::bring_up`]: NMT, SDO configuration, NMT start; [`BringUpError`].
//! - [`rig`]: the per-cycle part (SYNC, TPDO collection with a deadline, RPDO1, faults).
//! - [`bus`]: the [`CanBus`] seam, and [`MemBus`], an in-memory bus on a virtual clock.
//! - [`socket`]: [`SocketCanBus`], the real one.
//! - [`emu`]: an emulated drive and joint encoder with the flexible-joint plant behind them
//!   (what `exo-rig-sim` runs on a CAN interface, and what the host tests run on a [`MemBus`]).
//! - [`candump`]: candump `-L` log lines.
//!
//! The wire contract (node ids configurable): NMT 0x000, SYNC 0x080 (exod, once per cycle),
//! SDO 0x600/0x580 + n, heartbeat 0x700 + n (exod's own on 0x700 + `master_node_id`), EMCY
//! 0x080 + n; the PDOs of [`crate::canopen::pdo`]. `docs/can.md` has the whole story.

pub mod bringup;
pub mod bus;
pub mod candump;
pub mod config;
pub mod emu;
pub mod rig;
pub mod socket;

#[cfg(test)]
mod tests;

pub use bringup::BringUpError;
pub use bus::{CanBus, MemBus, MemPeer, RxFrame};
pub use config::{CanJointConfig, CanRigConfig, NmtReset};
pub use rig::{CanJointStatus, CanRig, CanRigStats};
pub use socket::SocketCanBus;
