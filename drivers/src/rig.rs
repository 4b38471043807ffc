//! The one interface between the control loop and whatever moves the knee.
//!
//! The loop calls, once per cycle and in this order: [`Rig::begin_cycle`] (the simulated rig
//! advances its plant by one period; the CAN rig sends SYNC), [`Rig::read`] (this cycle's
//! encoder readings), then [`Rig::write`] (the torque to hold until the next cycle). Every
//! method is called from the real-time thread: implementations must not allocate, block or log.

/// What the encoders of one joint showed this cycle, in SI units on the joint side.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JointReading {
    /// Joint (link) angle q from the joint encoder, rad.
    pub q: f64,
    /// Motor angle θ referred to the joint (after reducer and cable), rad.
    pub theta: f64,
    /// Motor torque the drive reports, N·m (the commanded one on the simulated rig).
    pub torque_actual: f64,
    /// The same report as the drive gave it, an integer on its torque grid (‰ of the rated
    /// torque on CAN, 0x6077; steps of `torque_quantum_nm` on the simulated rig): what a log
    /// records so that `torque_actual` can be rebuilt bit for bit (docs/replay.md).
    pub torque_steps: i32,
    /// False when this cycle brought no new sample (q and theta then hold the last ones).
    pub fresh: bool,
}

/// Why a rig operation could not complete. Small and `Copy` so that the real-time path can
/// return it without allocating; the daemon turns it into a latched fault.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RigFault {
    /// A measurement did not arrive within its deadline for too many cycles in a row.
    #[error("joint {joint}: sensor timeout")]
    SensorTimeout {
        /// Joint index.
        joint: u8,
    },
    /// The drive reported a fault (statusword fault bit or an EMCY).
    #[error("joint {joint}: drive fault (error code {code:#06x})")]
    DriveFault {
        /// Joint index.
        joint: u8,
        /// CiA 301/402 error code, 0 when none was given.
        code: u16,
    },
    /// A node stopped sending its heartbeat.
    #[error("node {node}: heartbeat timeout")]
    HeartbeatTimeout {
        /// CANopen node id.
        node: u8,
    },
    /// The bus reported bus-off, error-passive or a controller problem.
    #[error("CAN bus error (class {class:#x})")]
    BusError {
        /// Error class bits from the error frame's CAN id.
        class: u32,
    },
    /// A frame arrived with a COB-ID that only exod produces on this bus (NMT 0x000, SYNC
    /// 0x080, a drive's RPDO1 0x200 + n, exod's heartbeat 0x700 + master): a second producer
    /// is on the bus, and the drives may be obeying it.
    #[error("CAN bus conflict: another node sent COB-ID {cob_id:#05x}, which only exod may produce")]
    BusConflict {
        /// The CAN id of the foreign frame.
        cob_id: u32,
    },
    /// Sending failed (ENOBUFS, ENETDOWN, ...): the errno.
    #[error("CAN send failed (errno {errno})")]
    SendFailed {
        /// The OS error number.
        errno: i32,
    },
    /// Receiving failed with an unexpected error: the errno.
    #[error("CAN receive failed (errno {errno})")]
    ReceiveFailed {
        /// The OS error number.
        errno: i32,
    },
}

/// How [`Rig::shutdown`] went: the drives it saw confirm that their power stage is off.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ShutdownReport {
    /// Drives of the rig.
    pub drives: usize,
    /// Drives whose state (statusword) confirmed Disable voltage: Switch on disabled, or Fault.
    pub confirmed: usize,
    /// Cycles (on the CAN rig: SYNC periods, each with one Disable voltage) it ran.
    pub cycles: u32,
    /// From the first Disable voltage to the confirmation of all drives (or to the timeout), ns.
    pub wait_ns: u64,
}

impl ShutdownReport {
    /// Whether every drive confirmed.
    pub const fn all_confirmed(&self) -> bool {
        self.confirmed == self.drives
    }
}

/// A rig: one or more joints whose encoders are read and whose motors take a torque.
pub trait Rig {
    /// Number of joints this rig drives.
    fn joints(&self) -> usize;

    /// Start of a control cycle: the simulated rig advances its plant by one period under the
    /// torque last written; the CAN rig sends SYNC, which makes the nodes sample and send.
    fn begin_cycle(&mut self) -> Result<(), RigFault>;

    /// This cycle's readings, one per joint (`readings.len() == self.joints()`).
    fn read(&mut self, readings: &mut [JointReading]) -> Result<(), RigFault>;

    /// The motor torque for each joint, N·m, held until the next cycle's write.
    fn write(&mut self, torque_nm: &[f64]) -> Result<(), RigFault>;

    /// Enable (`true`) or disable the power stages. A disabled rig applies no torque.
    fn set_enabled(&mut self, enabled: bool) -> Result<(), RigFault>;

    /// Whether the power stages are enabled (and can apply torque) now.
    fn is_enabled(&self) -> bool;

    /// Ask the drives to clear a latched fault (CAN: rising edge of controlword bit 7).
    /// Never called automatically.
    fn reset_fault(&mut self) -> Result<(), RigFault>;

    /// The end, after the last cycle and off the real-time loop (it may block, bounded): leave
    /// every drive disabled and confirmed so, then stop the rig's communication. The CAN rig
    /// cycles Disable voltage until every statusword shows it (at most `shutdown_timeout_s`),
    /// then sends NMT Enter pre-operational. This default disables and checks
    /// [`Rig::is_enabled`].
    fn shutdown(&mut self) -> ShutdownReport {
        let _ = self.set_enabled(false);
        let drives = self.joints();
        ShutdownReport { drives, confirmed: if self.is_enabled() { 0 } else { drives }, ..ShutdownReport::default() }
    }
}
