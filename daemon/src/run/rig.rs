//! The rig the configuration names, behind one type the loop is generic over.

use crate::config::{Config, RigKind};
use anyhow::{bail, Context, Result};
use exo_drivers::can::CanRig;
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_drivers::Rig;
use std::time::Duration;

/// The rig the config names: one type for the loop, statically dispatched.
pub enum AnyRig {
    Sim(SimRig),
    Can(Box<CanRig>),
}

macro_rules! delegate {
    ($self:ident, $r:ident => $e:expr) => {
        match $self {
            AnyRig::Sim($r) => $e,
            AnyRig::Can($r) => $e,
        }
    };
}

impl Rig for AnyRig {
    fn joints(&self) -> usize {
        delegate!(self, r => r.joints())
    }
    fn begin_cycle(&mut self) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.begin_cycle())
    }
    fn read(&mut self, readings: &mut [exo_drivers::JointReading]) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.read(readings))
    }
    fn write(&mut self, torque_nm: &[f64]) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.write(torque_nm))
    }
    fn set_enabled(&mut self, enabled: bool) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.set_enabled(enabled))
    }
    fn is_enabled(&self) -> bool {
        delegate!(self, r => r.is_enabled())
    }
    fn reset_fault(&mut self) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.reset_fault())
    }
    fn shutdown(&mut self) -> exo_drivers::ShutdownReport {
        delegate!(self, r => r.shutdown())
    }
}

/// Build the rig the config names. The CAN rig is brought up here, off the control thread
/// (it blocks on SDO answers), and left disabled with zero torque.
pub fn build_rig(config: &Config) -> Result<AnyRig> {
    let period = config.control_loop.period_s;
    match (config.rig.kind, &config.rig.can) {
        (RigKind::Sim, _) => {
            let plants = config.joints.iter().map(|_| Plant::new(config.plant, LoadParams::default(), 0.0)).collect();
            tracing::info!(rig = "sim", joints = config.joints.len(), "rig up");
            Ok(AnyRig::Sim(SimRig::new(plants, period, config.plant.actuation_delay_periods as usize)))
        }
        (RigKind::Can, Some(can)) => {
            let rig = CanRig::bring_up(can, Duration::from_secs_f64(period))
                .with_context(|| format!("bringing up the CAN rig on {}", can.interface))?;
            tracing::info!(rig = "can", interface = can.interface, "CAN rig brought up: drives disabled, torque zero");
            Ok(AnyRig::Can(Box::new(rig)))
        }
        (RigKind::Can, None) => bail!("rig.kind = \"can\" without [rig.can]"),
    }
}
