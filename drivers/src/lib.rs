//! The rig behind one trait ([`Rig`]): the simulated flexible-joint plant ([`plant`], [`sim`])
//! and, on the rehab rig, the CANopen drive and joint encoder over SocketCAN.

pub mod can;
pub mod canopen;
pub mod plant;
pub mod rig;
pub mod sim;

pub use rig::{JointReading, Rig, RigFault, ShutdownReport};
