//! Bring-up, as a CANopen master does it, off the real-time thread (it blocks, with a timeout
//! on every wait, and allocates):
//!
//! 1. NMT Reset communication (or Reset node, per `nmt_reset`) to each node, then wait for every
//!    boot-up (`boot_timeout_s`). exod's heartbeat runs from the start.
//! 2. Each drive, by expedited SDO (`sdo_timeout_s`, `sdo_retries`; an abort is final):
//!    controlword 0x6040 = 0 (Disable voltage) and target torque 0x6071 = 0; read the rated
//!    torque 0x6076 and compare it with the config; the drive's own limits, each written and
//!    read back: max torque 0x6072 (‰ of rated torque, from `max_torque_nm`), abort connection
//!    option 0x6007 (what a lost master makes it do), quick stop option 0x605A, fault reaction
//!    option 0x605E; mode of operation 0x6060 = 10 (cyclic
//!    synchronous torque) and wait until 0x6061 shows 10; RPDO1, TPDO1 and TPDO2 by the
//!    disable–map–enable sequence ([`pdo::configure`]); heartbeat producer 0x1017; heartbeat
//!    consumer 0x1016:1 = exod's node id and `drive_heartbeat_consumer_timeout_s`.
//! 3. Each joint encoder: TPDO1 likewise, heartbeat producer 0x1017.
//! 4. θ's zero: read 0x6064 and 0x6004 so that θ = q now, unless `motor_offset_increments`
//!    is configured.
//! 5. NMT Start to each node, then wait for a heartbeat showing Operational from each.
//!
//! The drives are left in Switch on disabled with zero torque; nothing enables them until
//! [`Rig::set_enabled`](crate::Rig::set_enabled)`(true)`.

use std::time::Duration;

use super::bus::{BusIoError, CanBus, RxFrame};
use super::config::{ms_u16, ns, CanConfigError, CanRigConfig, NmtReset};
use super::rig::CanRig;
use super::socket::SocketCanBus;
use crate::canopen::error_frame::decode_error_frame;
use crate::canopen::nmt::{encode_command, NmtCommand, NmtState, NmtTarget};
use crate::canopen::pdo::{self, PdoConfig};
use crate::canopen::sdo::{SdoClient, SdoData, SdoDone, SdoError, SdoOp, SdoSize, SdoWrite};
use crate::canopen::units::UnitsError;
use crate::canopen::{classify, CobKind, NodeId};

/// Mode of operation: cyclic synchronous torque.
pub const MODE_CST: i8 = 10;

/// Why bring-up stopped. The drives are not enabled in any of these cases.
#[derive(Debug, thiserror::Error)]
pub enum BringUpError {
    /// The config is invalid.
    #[error("invalid [rig.can] config: {0}")]
    Config(#[from] CanConfigError),
    /// The interface could not be opened (no such device, no AF_CAN in this kernel, ...).
    #[error("cannot open CAN interface {interface:?}: {source}")]
    Open {
        /// The interface.
        interface: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Sending or receiving failed.
    #[error("CAN I/O failed during bring-up ({what}): {error}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The error.
        error: BusIoError,
    },
    /// An error frame reported bus-off, error-passive or a controller problem.
    #[error("CAN bus error during bring-up (error class {class:#x})")]
    Bus {
        /// Error classes of the frame.
        class: u32,
    },
    /// A node sent no boot-up (nor, with `nmt_reset = "none"`, a heartbeat) in time.
    #[error("node {node}: no boot-up within {waited_s} s (is it powered, on this bus, at this node id?)")]
    NoBootUp {
        /// The node.
        node: u8,
        /// How long bring-up waited, s.
        waited_s: f64,
    },
    /// An SDO transfer failed: aborted by the node, or no answer after every retry.
    #[error("node {node}: {step}: {error}")]
    Sdo {
        /// The node.
        node: u8,
        /// The bring-up step.
        step: &'static str,
        /// What went wrong.
        error: SdoError,
    },
    /// The drive did not confirm cyclic synchronous torque mode in 0x6061.
    #[error("node {node}: mode of operation display 0x6061 is {got}, not {wanted} (cyclic synchronous torque), after {waited_s} s")]
    ModeNotConfirmed {
        /// The drive.
        node: u8,
        /// What was written to 0x6060.
        wanted: i8,
        /// What 0x6061 showed last.
        got: i8,
        /// How long bring-up waited, s.
        waited_s: f64,
    },
    /// The drive's rated torque is not the configured one (the torque scaling would be wrong).
    #[error("node {node}: rated torque 0x6076 is {drive} mN·m but rated_torque_mnm = {configured}")]
    RatedTorqueMismatch {
        /// The drive.
        node: u8,
        /// From the config.
        configured: u32,
        /// From the drive.
        drive: u32,
    },
    /// A drive did not keep a value bring-up wrote: reading it back gave another.
    #[error("node {node}: {step}: wrote {wrote:#x}, read back {read:#x}")]
    ReadBack {
        /// The drive.
        node: u8,
        /// The bring-up step.
        step: &'static str,
        /// What was written.
        wrote: u32,
        /// What the drive reported.
        read: u32,
    },
    /// The joint encoder's value cannot be converted (above its configured resolution).
    #[error("node {node}: joint encoder value: {error}")]
    EncoderValue {
        /// The encoder.
        node: u8,
        /// Why.
        error: UnitsError,
    },
    /// A node did not report Operational after NMT Start.
    #[error("node {node}: no heartbeat showing Operational within {waited_s} s of NMT Start (last state: {last:?})")]
    NotOperational {
        /// The node.
        node: u8,
        /// Its last reported state.
        last: Option<NmtState>,
        /// How long bring-up waited, s.
        waited_s: f64,
    },
}

impl CanRig<SocketCanBus> {
    /// Opens `config.interface` and brings the rig up (see the module documentation). Blocks
    /// for at most the configured timeouts; call it before the real-time loop starts, and
    /// start the loop right after it (within `drive_heartbeat_consumer_timeout_s`: the drives
    /// watch exod's heartbeat from now on, and it is sent from the cycle). `period` is the
    /// loop period: one SYNC per [`Rig::begin_cycle`](crate::Rig::begin_cycle).
    pub fn bring_up(config: &CanRigConfig, period: Duration) -> Result<Self, BringUpError> {
        config.validate_for_period(period.as_secs_f64())?;
        let bus = SocketCanBus::open(&config.interface)
            .map_err(|source| BringUpError::Open { interface: config.interface.clone(), source })?;
        Self::bring_up_on(bus, config, period)
    }
}

fn io(what: &'static str) -> impl Fn(BusIoError) -> BringUpError {
    move |error| BringUpError::Io { what, error }
}

impl<B: CanBus> CanRig<B> {
    /// [`CanRig::bring_up`] on any bus (the in-memory one in tests).
    pub fn bring_up_on(bus: B, config: &CanRigConfig, period: Duration) -> Result<Self, BringUpError> {
        config.validate_for_period(period.as_secs_f64())?;
        let mut rig = Self::unconfigured(bus, config, period)?;
        let mut b = BringUp {
            sdo_timeout_ns: ns(config.sdo_timeout_s),
            retries: config.sdo_retries,
            boot_ns: ns(config.boot_timeout_s),
            boot_s: config.boot_timeout_s,
            rig: &mut rig,
        };
        b.run(config)?;
        Ok(rig)
    }
}

struct BringUp<'a, B: CanBus> {
    rig: &'a mut CanRig<B>,
    sdo_timeout_ns: u64,
    retries: u32,
    boot_ns: u64,
    boot_s: f64,
}

impl<B: CanBus> BringUp<'_, B> {
    fn run(&mut self, config: &CanRigConfig) -> Result<(), BringUpError> {
        let now = self.rig.bus.now_ns();
        self.rig.next_master_hb = now;
        self.pump_until(now, |_| false)?; // forget what was queued before us
        self.reset_and_wait_boot(config.nmt_reset)?;
        let node_hb = ms_u16(config.node_heartbeat_period_s).unwrap_or(50);
        let consumer = ms_u16(config.drive_heartbeat_consumer_timeout_s).unwrap_or(250);
        let master = u32::from(self.rig.master.get());
        for (i, jc) in config.joints.iter().enumerate() {
            let drive = self.rig.joints[i].drive;
            self.write(drive, SdoWrite::u16(0x6040, 0, 0), "controlword 0x6040 = Disable voltage")?;
            self.write(drive, SdoWrite::i16(0x6071, 0, 0), "target torque 0x6071 = 0")?;
            let rated = self.read(drive, 0x6076, 0, "read rated torque 0x6076")?.as_u32();
            if rated != jc.rated_torque_mnm {
                return Err(BringUpError::RatedTorqueMismatch {
                    node: drive.get(),
                    configured: jc.rated_torque_mnm,
                    drive: rated,
                });
            }
            let max_torque = jc.max_torque_per_mille().ok_or_else(|| CanConfigError {
                key: format!("joint[{i}].max_torque_nm"),
                reason: "does not convert to 1..=65535 ‰ of the rated torque".into(),
            })?;
            for (w, step) in [
                (SdoWrite::u16(0x6072, 0, max_torque), "max torque 0x6072"),
                (SdoWrite::i16(0x6007, 0, jc.abort_connection_option.code()), "abort connection option 0x6007"),
                (SdoWrite::i16(0x605A, 0, jc.quick_stop_option.code()), "quick stop option 0x605A"),
                (SdoWrite::i16(0x605E, 0, jc.fault_reaction_option.code()), "fault reaction option 0x605E"),
            ] {
                self.write_and_read_back(drive, w, step)?;
            }
            self.write(drive, SdoWrite::i8(0x6060, 0, MODE_CST), "mode of operation 0x6060 = 10")?;
            self.confirm_mode(drive)?;
            for cfg in [pdo::drive_rpdo1_config(drive), pdo::drive_tpdo1_config(drive), pdo::drive_tpdo2_config(drive)]
            {
                self.configure_pdo(drive, &cfg)?;
            }
            self.write(drive, SdoWrite::u16(0x1017, 0, node_hb), "heartbeat producer 0x1017")?;
            self.write(
                drive,
                SdoWrite::u32(0x1016, 1, master << 16 | u32::from(consumer)),
                "heartbeat consumer 0x1016:1 (exod's heartbeat)",
            )?;
            let encoder = self.rig.joints[i].encoder;
            self.configure_pdo(encoder, &pdo::encoder_tpdo1_config(encoder))?;
            self.write(encoder, SdoWrite::u16(0x1017, 0, node_hb), "heartbeat producer 0x1017")?;
            if jc.motor_offset_increments.is_none() {
                let position = self.read(drive, 0x6064, 0, "read position actual value 0x6064")?.as_i32();
                let counts = self.read(encoder, 0x6004, 0, "read joint encoder position 0x6004")?.as_u32();
                let j = &mut self.rig.joints[i];
                let q0 = j
                    .scaling
                    .q_from_encoder(counts)
                    .map_err(|error| BringUpError::EncoderValue { node: encoder.get(), error })?;
                j.motor_zero = position.wrapping_sub(j.scaling.increments_from_theta(q0));
                j.q = q0;
                j.theta = j.scaling.theta_from_increments(position.wrapping_sub(j.motor_zero));
            }
        }
        self.start_and_wait_operational()?;
        self.rig.running = true;
        Ok(())
    }

    fn nodes(&self) -> Vec<NodeId> {
        self.rig.nodes.iter().map(|w| w.node).collect()
    }

    /// Receives (and handles) frames until `stop` says so or `deadline` passes, sending exod's
    /// heartbeat on time meanwhile. Returns whether `stop` said so.
    fn pump_until(&mut self, deadline: u64, mut stop: impl FnMut(&RxFrame) -> bool) -> Result<bool, BringUpError> {
        loop {
            while let Some(rx) = self.rig.bus.try_recv().map_err(io("receive"))? {
                if rx.frame.is_error_frame() {
                    if let Ok(e) = decode_error_frame(&rx.frame) {
                        if e.is_bus_off() || e.is_error_passive() {
                            return Err(BringUpError::Bus { class: e.class.0 });
                        }
                    }
                }
                self.rig.on_rx(rx, false);
                if stop(&rx) {
                    return Ok(true);
                }
            }
            let now = self.rig.bus.now_ns();
            self.rig.send_master_heartbeat_if_due(now).map_err(io("send heartbeat"))?;
            if now >= deadline {
                return Ok(false);
            }
            let wake = deadline.min(self.rig.next_master_hb.max(now + 1));
            self.rig.bus.wait(wake).map_err(io("wait"))?;
        }
    }

    fn reset_and_wait_boot(&mut self, reset: NmtReset) -> Result<(), BringUpError> {
        let nodes = self.nodes();
        for w in &mut self.rig.nodes {
            w.booted = false;
            w.seen = false;
        }
        let cmd = match reset {
            NmtReset::Communication => Some(NmtCommand::ResetCommunication),
            NmtReset::Node => Some(NmtCommand::ResetNode),
            NmtReset::None => None,
        };
        if let Some(cmd) = cmd {
            for &n in &nodes {
                self.rig.bus.send(&encode_command(cmd, NmtTarget::Node(n))).map_err(io("send NMT reset"))?;
            }
        }
        let deadline = self.rig.bus.now_ns() + self.boot_ns;
        let need_bootup = cmd.is_some();
        let done = |rig: &CanRig<B>| rig.nodes.iter().all(|w| if need_bootup { w.booted } else { w.seen });
        while !done(self.rig) {
            if !self.pump_until(deadline, |rx| matches!(classify(rx.frame.id), CobKind::Heartbeat(_)))? {
                let missing = self.rig.nodes.iter().find(|w| !(if need_bootup { w.booted } else { w.seen }));
                return Err(BringUpError::NoBootUp {
                    node: missing.map_or(0, |w| w.node.get()),
                    waited_s: self.boot_s,
                });
            }
        }
        Ok(())
    }

    fn start_and_wait_operational(&mut self) -> Result<(), BringUpError> {
        let nodes = self.nodes();
        for w in &mut self.rig.nodes {
            w.state = None;
        }
        for &n in &nodes {
            self.rig.bus.send(&encode_command(NmtCommand::Start, NmtTarget::Node(n))).map_err(io("send NMT start"))?;
        }
        let deadline = self.rig.bus.now_ns() + self.boot_ns;
        let operational = |rig: &CanRig<B>| rig.nodes.iter().all(|w| w.state == Some(NmtState::Operational));
        while !operational(self.rig) {
            if !self.pump_until(deadline, |rx| matches!(classify(rx.frame.id), CobKind::Heartbeat(_)))? {
                let w = self.rig.nodes.iter().find(|w| w.state != Some(NmtState::Operational));
                return Err(BringUpError::NotOperational {
                    node: w.map_or(0, |w| w.node.get()),
                    last: w.and_then(|w| w.state),
                    waited_s: self.boot_s,
                });
            }
        }
        Ok(())
    }

    fn transfer(&mut self, node: NodeId, op: SdoOp, step: &'static str) -> Result<SdoDone, BringUpError> {
        let mut client = SdoClient::new(node, self.sdo_timeout_ns);
        let mut last = SdoError::Timeout { op };
        for _attempt in 0..=self.retries {
            let now = self.rig.bus.now_ns();
            let req = match op {
                SdoOp::Download(w) => client.download(w, now),
                SdoOp::Upload { index, subindex } => client.upload(index, subindex, now),
            }
            .map_err(|error| BringUpError::Sdo { node: node.get(), step, error })?;
            self.rig.bus.send(&req).map_err(io("send SDO request"))?;
            let deadline = now + self.sdo_timeout_ns;
            let mut outcome = None;
            while outcome.is_none() {
                let got = self.pump_until(deadline, |rx| {
                    if let Some(o) = client.on_frame(&rx.frame) {
                        outcome = Some(o);
                        true
                    } else {
                        false
                    }
                })?;
                if !got {
                    let now = self.rig.bus.now_ns();
                    outcome = client.poll(now.max(deadline));
                }
            }
            match outcome {
                Some(Ok(done)) => return Ok(done),
                Some(Err(e)) => {
                    if let Some(abort) = e.abort_frame(node) {
                        self.rig.bus.send(&abort).map_err(io("send SDO abort"))?;
                    }
                    match e {
                        SdoError::Timeout { .. } => last = e,
                        _ => return Err(BringUpError::Sdo { node: node.get(), step, error: e }),
                    }
                }
                None => {}
            }
        }
        Err(BringUpError::Sdo { node: node.get(), step, error: last })
    }

    fn write(&mut self, node: NodeId, w: SdoWrite, step: &'static str) -> Result<(), BringUpError> {
        self.transfer(node, SdoOp::Download(w), step).map(|_| ())
    }

    /// Writes `w`, reads it back and insists on the same value (a drive may clamp or ignore a
    /// value it does not support).
    fn write_and_read_back(&mut self, node: NodeId, w: SdoWrite, step: &'static str) -> Result<(), BringUpError> {
        self.write(node, w, step)?;
        let mask = match w.size {
            SdoSize::One => 0xFF,
            SdoSize::Two => 0xFFFF,
            SdoSize::Four => u32::MAX,
        };
        let read = self.read(node, w.index, w.subindex, step)?.as_u32() & mask;
        let wrote = w.value & mask;
        if read != wrote {
            return Err(BringUpError::ReadBack { node: node.get(), step, wrote, read });
        }
        Ok(())
    }

    fn read(&mut self, node: NodeId, index: u16, subindex: u8, step: &'static str) -> Result<SdoData, BringUpError> {
        match self.transfer(node, SdoOp::Upload { index, subindex }, step)? {
            SdoDone::Uploaded { data, .. } => Ok(data),
            SdoDone::Downloaded { .. } => Err(BringUpError::Sdo {
                node: node.get(),
                step,
                error: SdoError::UnexpectedResponse { index, subindex },
            }),
        }
    }

    fn configure_pdo(&mut self, node: NodeId, cfg: &PdoConfig<'_>) -> Result<(), BringUpError> {
        let writes =
            pdo::configure(cfg).map_err(|e| CanConfigError { key: "(PDO contract)".into(), reason: e.to_string() })?;
        let step = match (cfg.kind, cfg.number) {
            (pdo::PdoKind::Rpdo, 1) => "configure RPDO1 (0x1400/0x1600)",
            (pdo::PdoKind::Tpdo, 1) => "configure TPDO1 (0x1800/0x1A00)",
            (pdo::PdoKind::Tpdo, 2) => "configure TPDO2 (0x1801/0x1A01)",
            _ => "configure PDO",
        };
        for w in writes.iter() {
            self.write(node, *w, step)?;
        }
        Ok(())
    }

    fn confirm_mode(&mut self, drive: NodeId) -> Result<(), BringUpError> {
        let deadline = self.rig.bus.now_ns() + self.boot_ns;
        loop {
            let got = self.read(drive, 0x6061, 0, "read mode of operation display 0x6061")?.as_i32() as i8;
            if got == MODE_CST {
                return Ok(());
            }
            let now = self.rig.bus.now_ns();
            if now >= deadline {
                return Err(BringUpError::ModeNotConfirmed {
                    node: drive.get(),
                    wanted: MODE_CST,
                    got,
                    waited_s: self.boot_s,
                });
            }
            // Ask again a little later.
            self.pump_until((now + self.sdo_timeout_ns / 10).min(deadline), |_| false)?;
        }
    }
}
