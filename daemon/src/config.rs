//! exod's configuration: TOML, unknown fields rejected, every error naming the file, the key
//! and what is wrong. The default (the paper's knee on the simulated rig) is embedded in the
//! binary and shipped as `config/exod.toml`.

use exo_control::controller::{AnyController, TRANSFER_S_RANGE};
use exo_control::gains::{check_pd, check_smc, check_sosmcc, CheckBounds, CheckPlant, GainReport};
use exo_control::model::{ActuatorModel, NominalModel};
use exo_control::observer::{Exponents, ObserverGains};
use exo_control::pd::{CascadePd, PdGains};
use exo_control::smc::{ConventionalSmc, SmcGains};
use exo_control::sosmcc::{Sosmcc, SosmccGains};
use exo_control::super_twisting::SuperTwistingGains;
use exo_control::surface::SurfaceGains;
use exo_control::ControllerKind;
use exo_drivers::plant::{Disturbance, LoadParams, PlantParams, SpasticityParams};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The default configuration, embedded so that `exod` runs with no file at all.
pub const DEFAULT_CONFIG: &str = include_str!("../../config/exod.toml");

/// The CAN rig's template (what `systemd/install.sh --can can0` installs): refused until its
/// placeholders are filled in.
pub const CAN_TEMPLATE: &str = include_str!("../../config/exod-can.toml");

/// The whole configuration.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The control loop.
    #[serde(rename = "loop")]
    pub control_loop: LoopConfig,
    /// The rig the daemon drives.
    pub rig: RigConfig,
    /// Inter-process communication.
    pub ipc: IpcConfig,
    /// The simulated rig's plant (the "truth" the simulated rig integrates).
    pub plant: PlantParams,
    /// The offline experiments (`exod simulate`).
    pub experiments: ExperimentConfig,
    /// The joints, 1 to 6.
    #[serde(rename = "joint")]
    pub joints: Vec<JointConfig>,
    /// exo-supervisor's own table (its envelope), kept in the same file; exod only checks the
    /// heartbeat settings here and leaves the rest to the supervisor.
    #[serde(default)]
    pub supervisor: Option<toml::Table>,
    /// Where exod keeps files.
    #[serde(default)]
    pub paths: PathsConfig,
    /// Who may do what: the Unix groups that hold each role.
    #[serde(default)]
    pub roles: RolesConfig,
}

/// Directories exod uses (`[paths]`).
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PathsConfig {
    /// The runtime directory: the prefix and CAN interface locks, the command socket and the
    /// iceoryx2 domain (`docs/ipc.md`). Absent: `$EXO_RUNTIME_DIR`, else /run/exo if it exists
    /// or exod runs as root, else `$XDG_RUNTIME_DIR/exo`. Must be on a tmpfs.
    #[serde(default)]
    pub runtime_dir: Option<PathBuf>,
    /// What must outlive the process: the marker that tells the next start whether this one
    /// ended cleanly. Absent: `$STATE_DIRECTORY` (systemd's `StateDirectory=`), else
    /// `$XDG_STATE_HOME/exo`, else `$HOME/.local/state/exo`.
    #[serde(default)]
    pub state_dir: Option<PathBuf>,
}

/// The Unix groups whose members hold each role (docs/ipc.md, "Roles"). exod takes a sender's
/// groups from the kernel (`SO_PEERCRED`, `SO_PEERGROUPS`), never from the command.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RolesConfig {
    /// Read state and events (`exoctl status`, `watch`). Root and exod's own user always may.
    pub read: Vec<String>,
    /// Enable, disable, start and stop the trajectory, reset a fault.
    pub operator: Vec<String>,
    /// Set gains and the controller.
    pub engineer: Vec<String>,
    /// A stop from a member is a protective stop (latched).
    pub supervisor: Vec<String>,
}

impl Default for RolesConfig {
    fn default() -> Self {
        let one = |g: &str| vec![g.to_owned()];
        RolesConfig {
            read: one("exo"),
            operator: one("exo-operator"),
            engineer: one("exo-engineer"),
            supervisor: one("exo-supervisor"),
        }
    }
}

/// Timing and scheduling of the control loop.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    /// Control period, s (default 0.001).
    pub period_s: f64,
    /// SCHED_FIFO priority of the control thread, 1..=99.
    pub priority: u8,
    /// CPU the control thread is pinned to (clamped to the CPUs that exist).
    pub cpu: usize,
    /// CPUs every other thread of exod (main, bus) is pinned to, so that none of them runs on
    /// the control CPU: their wake-ups, page-table changes and cache traffic would delay it.
    /// Absent: every online CPU but `cpu` (on a one-CPU machine, that one).
    #[serde(default)]
    pub housekeeping_cpus: Option<HousekeepingCpus>,
    /// This many overruns in a row trigger a protective stop.
    pub overrun_limit: u32,
    /// Time over which a controlled stop ramps the torque to zero, s.
    pub stop_ramp_s: f64,
    /// The control law's time step, s, when it is not the wall-clock period: only for a rig
    /// emulator in lockstep (`exo-rig-sim --mode lockstep`), whose knee advances this much per
    /// SYNC however long the wall-clock period is (a slow VM runs the 1 ms problem at 10 ms).
    /// On hardware it must be absent: the knee moves in wall-clock time.
    #[serde(default)]
    pub control_dt_s: Option<f64>,
}

/// `loop.housekeeping_cpus`: a list of CPU numbers (bounded, so that the array stays `Copy`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HousekeepingCpus {
    cpus: [u16; Self::MAX],
    len: usize,
}

impl HousekeepingCpus {
    /// At most this many CPUs are listed.
    pub const MAX: usize = 16;

    /// The CPUs, as listed.
    pub fn as_slice(&self) -> &[u16] {
        &self.cpus[..self.len]
    }
}

impl<'de> Deserialize<'de> for HousekeepingCpus {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let list = Vec::<u16>::deserialize(d)?;
        if list.len() > Self::MAX {
            return Err(serde::de::Error::custom(format!("at most {} CPUs", Self::MAX)));
        }
        let mut cpus = [0; Self::MAX];
        cpus[..list.len()].copy_from_slice(&list);
        Ok(HousekeepingCpus { cpus, len: list.len() })
    }
}

impl LoopConfig {
    /// The control step, s: `control_dt_s` if set, else the period.
    pub fn control_dt(&self) -> f64 {
        self.control_dt_s.unwrap_or(self.period_s)
    }
}

/// Which rig the daemon drives.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum RigKind {
    /// The simulated knee of `[plant]`, advanced one period per cycle.
    Sim,
    /// The CANopen drive and joint encoder of `[rig.can]` over SocketCAN.
    Can,
}

/// The rig.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    /// Which rig.
    pub kind: RigKind,
    /// Enable and start the trajectory right after start-up. Allowed only on the simulated
    /// rig: on hardware, motion needs an explicit enable.
    pub auto_start: bool,
    /// The CAN rig (required when `kind = "can"`).
    pub can: Option<exo_drivers::can::CanRigConfig>,
}

/// Inter-process communication.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IpcConfig {
    /// Prefix of every iceoryx2 service name ("exo" gives exo/state, exo/events, ...) and of the
    /// command socket and lock file names in the runtime directory.
    pub prefix: String,
    /// A supervisor heartbeat older than this (by its own `monotonic_ns`), or whose
    /// `last_seen_exod_sequence` lags exod by more than this many seconds of cycles, is not
    /// fresh; losing freshness while the drive is driven is a fault (controlled stop), s.
    pub supervisor_timeout_s: f64,
    /// Motion (`enable`, `start_trajectory`) needs a fresh, healthy supervisor heartbeat, and its
    /// loss is watched from every enable (default true). False only on the simulated rig: then a
    /// supervisor is watched once a fresh heartbeat is seen while the drive is driven.
    #[serde(default = "default_require_supervisor")]
    pub require_supervisor: bool,
    /// A command issued (its `issued_ns`, the sender's CLOCK_MONOTONIC) longer ago than this when
    /// exod's bus thread takes it is rejected as stale, s (default 0.25). A command that waited
    /// that long was decided on a state of the knee that no longer holds.
    #[serde(default = "default_command_max_age_s")]
    pub command_max_age_s: f64,
}

/// The default of [`IpcConfig::require_supervisor`]: a knee is never moved unsupervised.
pub const fn default_require_supervisor() -> bool {
    true
}

/// The default of [`IpcConfig::command_max_age_s`]: 250 ms, far above a healthy round trip
/// (sub-millisecond), far below a human's reaction to what the knee is doing.
pub const fn default_command_max_age_s() -> f64 {
    0.25
}

/// The offline experiments (`exod simulate`): the paper's scenarios and the ones that test its
/// claims, as the simulated rig reproduces them.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// The load at the end of the shank in the "load" scenario.
    pub load: LoadParams,
    /// The unmatched (link-side) disturbance: a patient's velocity-dependent resistance.
    pub spasticity: SpasticityParams,
    /// Amplitude of the matched disturbance at the control input, N·m, with the paper's profile.
    pub matched_amplitude_nm: f64,
    /// Initial offsets from the reference of the convergence scenarios, deg.
    pub initial_offsets_deg: [f64; 2],
    /// Duration of one gait cycle of the gait-like trajectory, s.
    pub gait_cycle_s: f64,
    /// Model mismatch of the robustness runs: J, K, B of the plant × (1 ± this).
    pub mismatch: f64,
    /// Standard deviation of both encoders' noise in the noisy-encoder runs, counts.
    pub noisy_encoder_counts: f64,
    /// The saturation scenario: a push on the shank larger than the law's torque limit there.
    pub saturation: SaturationConfig,
    /// Simulated seconds per run.
    pub duration_s: f64,
}

/// The scenario in which the drive's limit really acts: a patient pushing against the knee
/// harder than the law may answer.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SaturationConfig {
    /// The push on the shank, N·m (link side).
    pub push_nm: f64,
    /// When it starts, s.
    pub start_s: f64,
    /// How long it lasts, s.
    pub duration_s: f64,
    /// The law's torque limit in this scenario, N·m.
    pub torque_limit_nm: f64,
    /// How much more following error the scenario allows than `[joint.limits]`, deg.
    pub following_allowance_deg: f64,
}

impl ExperimentConfig {
    /// The unmatched disturbance of the "unmatched" scenario.
    pub fn unmatched(&self) -> Disturbance {
        self.spasticity.disturbance()
    }

    /// The matched disturbance of the "matched" scenario.
    pub fn matched(&self) -> Disturbance {
        Disturbance::PaperProfile { amplitude: self.matched_amplitude_nm }
    }

    /// The push of the saturation scenario.
    pub fn push(&self) -> Disturbance {
        let s = &self.saturation;
        Disturbance::Pulse { amplitude: s.push_nm, start: s.start_s, duration: s.duration_s }
    }
}

/// Which law is active on a joint.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ControllerName {
    /// Cascade PD.
    Pd,
    /// Conventional SMC.
    Smc,
    /// SOSMCC.
    Sosmcc,
    /// Boundary-layer SMC.
    #[serde(rename = "smc_bl")]
    SmcBl,
}

impl From<ControllerKind> for ControllerName {
    fn from(c: ControllerKind) -> Self {
        match c {
            ControllerKind::Pd => ControllerName::Pd,
            ControllerKind::Smc => ControllerName::Smc,
            ControllerKind::SmcBl => ControllerName::SmcBl,
            ControllerKind::Sosmcc => ControllerName::Sosmcc,
        }
    }
}

impl From<ControllerName> for ControllerKind {
    fn from(c: ControllerName) -> Self {
        match c {
            ControllerName::Pd => ControllerKind::Pd,
            ControllerName::Smc => ControllerKind::Smc,
            ControllerName::SmcBl => ControllerKind::SmcBl,
            ControllerName::Sosmcc => ControllerKind::Sosmcc,
        }
    }
}

/// One joint: its active law, the gains of all three (so it can switch live), its nominal
/// model and its limits.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    /// A name for people ("knee").
    pub name: String,
    /// The law that runs at start.
    pub controller: ControllerName,
    /// Output limit of the control law, N·m.
    pub torque_limit_nm: f64,
    /// Time a live switch's transfer from the outgoing to the incoming law takes, s, within
    /// [`exo_control::controller::TRANSFER_S_RANGE`].
    pub transfer_s: f64,
    /// What the controller believes about the plant.
    pub model: ModelConfig,
    /// What the controller believes about the drive.
    pub actuator: ActuatorConfig,
    /// The safety limits the daemon enforces every cycle (docs/safety.md).
    pub limits: LimitsConfig,
    /// Cascade PD gains.
    pub pd: PdConfig,
    /// Conventional SMC gains.
    pub smc: SmcConfig,
    /// Boundary-layer SMC gains.
    pub smc_bl: SmcConfig,
    /// SOSMCC gains.
    pub sosmcc: SosmccConfig,
}

/// The drive between the torque request and the torque that acts, as the controller models it.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ActuatorConfig {
    /// Control periods from writing a torque to the period the drive holds it.
    pub delay_periods: u32,
    /// The drive's torque resolution at the joint, N·m.
    pub torque_quantum_nm: f64,
    /// Time constant of the drive's current loop, s.
    pub torque_lag_s: f64,
}

/// A joint's safety limits, in degrees at this edge (SI inside).
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// Soft range of motion [min, max], deg: reaching it makes the joint transparent.
    pub rom_soft_deg: [f64; 2],
    /// Hard range of motion [min, max], deg: crossing it cuts the torque.
    pub rom_hard_deg: [f64; 2],
    /// Largest joint speed, deg/s.
    pub max_velocity_deg_s: f64,
    /// Largest torque slew, N·m/s.
    pub max_torque_rate_nm_s: f64,
    /// Largest interaction torque K·|θ − q|, N·m.
    pub max_interaction_torque_nm: f64,
    /// Following error allowed at standstill, deg.
    pub following_error_floor_deg: f64,
    /// Additional following error per deg/s of reference speed, s.
    pub following_error_per_speed_s: f64,
    /// Largest θ − q the spring can show, deg.
    pub max_deflection_deg: f64,
    /// Largest change of an encoder in one period, deg.
    pub max_encoder_step_deg: f64,
    /// Cycles the joint encoder may stay unchanged while the motor moves.
    pub encoder_freeze_cycles: u32,
    /// Motor motion over those cycles that must show at the joint, deg.
    pub encoder_freeze_motion_deg: f64,
    /// Coulomb friction compensated in transparent mode, N·m.
    pub friction_compensation_nm: f64,
}

/// Which normalisation of eqs. 2, 3 the model-based laws use.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Normalisation {
    /// b1 = 1, a3 = 0 (the paper as printed).
    Paper,
    /// b1 = K/M, a3 = K/J + K/M.
    Physical,
}

/// The controller's nominal plant.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// J, kg·m².
    pub motor_inertia: f64,
    /// K, N·m/rad.
    pub stiffness: f64,
    /// M, kg·m² (without any load: the controller does not know the load).
    pub link_inertia: f64,
    /// B, N·m·s/rad: not in any law, only in the gain checker's nominal loop.
    pub motor_damping: f64,
}

/// Cascade PD gains (SI).
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PdConfig {
    /// Outer proportional gain, rad/rad.
    pub kp1: f64,
    /// Outer derivative gain, s.
    pub kd1: f64,
    /// Inner proportional gain, N·m/rad.
    pub kp2: f64,
    /// Inner derivative gain, N·m·s/rad.
    pub kd2: f64,
    /// Derivative filter cut-off, rad/s.
    pub derivative_cutoff: f64,
}

/// Conventional SMC gains.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SmcConfig {
    /// Normalisation of the model.
    pub normalisation: Normalisation,
    /// Surface zero z (eq. 11 pole placement).
    pub z: f64,
    /// Surface double pole ω_p.
    pub omega_p: f64,
    /// Reaching gain k_s.
    pub k_s: f64,
    /// Boundary layer φ in units of s (0 or absent: the conventional sign(s)).
    #[serde(default)]
    pub boundary_layer: f64,
    /// Velocity filter cut-off, rad/s.
    pub velocity_cutoff: f64,
}

/// One observer's gains.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObserverConfig {
    /// λ1..λ5 of the Hurwitz polynomial before scaling.
    pub lambda: [f64; 5],
    /// Root scaling ω (λj → λj ω^(6−j)); 1 keeps λ as given.
    pub bandwidth: f64,
    /// γ of the exponents.
    pub gamma: f64,
    /// "homogeneous" (1 + iγ, default) or "printed" ((6−i)γ + 1).
    pub exponents: ExponentReading,
    /// Euler substeps per period.
    pub substeps: u32,
}

/// Which reading of Lemma 2's exponents.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ExponentReading {
    /// Row i: 1 + iγ.
    Homogeneous,
    /// Row i: (6 − i)γ + 1.
    Printed,
}

/// SOSMCC gains.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SosmccConfig {
    /// Normalisation of the model.
    pub normalisation: Normalisation,
    /// Surface zero z.
    pub z: f64,
    /// Surface double pole ω_p.
    pub omega_p: f64,
    /// Super-twisting k1.
    pub k1: f64,
    /// Super-twisting k2.
    pub k2: f64,
    /// Super-twisting k3.
    pub k3: f64,
    /// Unmatched observer (eq. 8).
    pub observer_unmatched: ObserverConfig,
    /// Matched observer (eq. 9).
    pub observer_matched: ObserverConfig,
    /// The bounds the super-twisting conditions are checked with, measured on the scenarios.
    pub design: DesignBounds,
    /// Gain of the linear surface feedback u_m = −k_lin·s that replaces the super-twisting
    /// term in the "observers only" ablation of `exod simulate`, 1/s.
    pub ablation_k_lin: f64,
}

/// φ_max and the |s| bound of eqs. 24 and 29, as `exod check-gains --measure` found them.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DesignBounds {
    /// φ_max of eq. 24, rad/s⁵.
    pub phi_max: f64,
    /// The largest |s| of the operating region (eq. 29), rad/s³.
    pub s_max: f64,
}

/// A configuration error: where and what.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Read {
        /// The file.
        file: String,
        /// Why.
        source: std::io::Error,
    },
    /// TOML syntax or schema error (unknown key, wrong type, missing key).
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// toml's message, which names the key and shows the line.
        message: String,
    },
    /// A template whose rig-specific values are still placeholders (`"FILL IN: ..."`).
    #[error("{file}: not filled in for this rig yet: {} (each placeholder says what it needs)", keys.join(", "))]
    Unfilled {
        /// The file.
        file: String,
        /// The dotted keys still holding a placeholder.
        keys: Vec<String>,
    },
    /// A value outside what exod accepts.
    #[error("{file}: key `{key}`: {problem}")]
    Invalid {
        /// The file.
        file: String,
        /// The dotted key.
        key: String,
        /// What is wrong.
        problem: String,
    },
}

impl Config {
    /// The embedded default.
    pub fn default_config() -> Self {
        Self::parse(DEFAULT_CONFIG, "<built-in exod.toml>").expect("the embedded config is valid (tested)")
    }

    /// Read and validate `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { file: file.clone(), source })?;
        Self::parse(&text, &file)
    }

    /// Parse and validate TOML `text` that came from `file`.
    pub fn parse(text: &str, file: &str) -> Result<Self, ConfigError> {
        if text.contains(PLACEHOLDER) {
            let keys = toml::from_str::<toml::Table>(text).map(|t| placeholders(&t)).unwrap_or_default();
            if !keys.is_empty() {
                return Err(ConfigError::Unfilled { file: file.into(), keys });
            }
        }
        let mut c: Config =
            toml::from_str(text).map_err(|e| ConfigError::Parse { file: file.into(), message: e.to_string() })?;
        c.fill_in_drive_limits(file)?;
        c.validate(file)?;
        Ok(c)
    }

    /// The drives' own torque limit (0x6072) is the joint's `torque_limit_nm` unless
    /// `[[rig.can.joint]] max_torque_nm` sets a lower one.
    fn fill_in_drive_limits(&mut self, file: &str) -> Result<(), ConfigError> {
        let Some(can) = &mut self.rig.can else { return Ok(()) };
        for (i, (cj, j)) in can.joints.iter_mut().zip(&self.joints).enumerate() {
            let limit = j.torque_limit_nm;
            match cj.max_torque_nm {
                Some(m) if m > limit => {
                    return Err(ConfigError::Invalid {
                        file: file.into(),
                        key: format!("rig.can.joint[{i}].max_torque_nm"),
                        problem: format!("{m} N·m is above joint[{i}].torque_limit_nm = {limit} N·m"),
                    })
                }
                None if limit.is_finite() && limit > 0.0 => cj.max_torque_nm = Some(limit),
                _ => {}
            }
        }
        Ok(())
    }

    fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let bad = |key: &str, problem: &str| ConfigError::Invalid {
            file: file.into(),
            key: key.into(),
            problem: problem.into(),
        };
        let p = self.control_loop.period_s;
        if !(p.is_finite() && (1e-4..=0.1).contains(&p)) {
            return Err(bad("loop.period_s", "must be between 0.0001 and 0.1 s"));
        }
        let l = &self.control_loop;
        if !(1..=99).contains(&l.priority) {
            return Err(bad("loop.priority", "must be a SCHED_FIFO priority in 1..=99"));
        }
        if l.overrun_limit == 0 {
            return Err(bad("loop.overrun_limit", "must be >= 1"));
        }
        if !(l.stop_ramp_s.is_finite() && (0.0..=10.0).contains(&l.stop_ramp_s)) {
            return Err(bad("loop.stop_ramp_s", "must be between 0 and 10 s"));
        }
        if let Some(h) = &l.housekeeping_cpus {
            if h.as_slice().is_empty() {
                return Err(bad("loop.housekeeping_cpus", "must name at least one CPU (or be absent)"));
            }
            if h.as_slice().contains(&(l.cpu as u16)) {
                return Err(bad(
                    "loop.housekeeping_cpus",
                    "must not contain loop.cpu: the control thread's CPU is kept for it alone",
                ));
            }
        }
        if let Some(dt) = l.control_dt_s {
            if !(dt.is_finite() && 1e-4 <= dt && dt <= p) {
                return Err(bad("loop.control_dt_s", "must be between 0.0001 s and loop.period_s"));
            }
            if dt != p && self.rig.kind != RigKind::Can {
                return Err(bad(
                    "loop.control_dt_s",
                    "differs from loop.period_s only for a lockstep CAN rig emulator (rig.kind = \"can\")",
                ));
            }
        }
        match (self.rig.kind, &self.rig.can) {
            (RigKind::Can, None) => return Err(bad("rig.can", "kind = \"can\" needs a [rig.can] table")),
            (RigKind::Can, Some(_)) if self.rig.auto_start => {
                return Err(bad(
                    "rig.auto_start",
                    "must be false on the CAN rig: motion on hardware needs an explicit enable",
                ))
            }
            (RigKind::Can, Some(can)) => {
                can.validate_for_period(p).map_err(|e| bad("rig.can", &e.to_string()))?;
                if can.joints.len() != self.joints.len() {
                    return Err(bad("rig.can.joint", "needs one [[rig.can.joint]] per [[joint]]"));
                }
                // The drive reports its torque on a grid of 1 ‰ of its rated torque: SOSMCC's
                // anti-windup rounds its request to the same grid before comparing, so any other
                // quantum reads the rounding as saturation (or misses a real one).
                for (i, (cj, j)) in can.joints.iter().zip(&self.joints).enumerate() {
                    let step = cj.scaling().map_err(|e| bad("rig.can", &e.to_string()))?.joint_torque_from_per_mille(1);
                    let q = j.actuator.torque_quantum_nm;
                    if (q - step).abs() > 1e-9 * step {
                        return Err(bad(
                            &format!("joint[{i}].actuator.torque_quantum_nm"),
                            &format!(
                                "is {q} N·m, but the drive of rig.can.joint[{i}] reports torque in steps of 1 ‰ of \
                                 rated_torque_mnm, {step} N·m at the knee"
                            ),
                        ));
                    }
                }
            }
            (RigKind::Sim, _) => {}
        }
        if !self.ipc.require_supervisor && self.rig.kind != RigKind::Sim {
            return Err(bad(
                "ipc.require_supervisor",
                "may be false only on the simulated rig (rig.kind = \"sim\"): a person's knee moves only under a fresh supervisor heartbeat",
            ));
        }
        if self.rig.auto_start && self.ipc.require_supervisor {
            return Err(bad(
                "rig.auto_start",
                "needs ipc.require_supervisor = false: the enable at start-up cannot wait for a supervisor",
            ));
        }
        if !(self.ipc.supervisor_timeout_s.is_finite() && (0.01..=10.0).contains(&self.ipc.supervisor_timeout_s)) {
            return Err(bad("ipc.supervisor_timeout_s", "must be between 0.01 and 10 s"));
        }
        if !(self.ipc.command_max_age_s.is_finite() && (0.01..=2.0).contains(&self.ipc.command_max_age_s)) {
            return Err(bad(
                "ipc.command_max_age_s",
                "must be between 0.01 and 2 s: older commands are a stale stream, not a slow client",
            ));
        }
        if self.ipc.prefix.is_empty()
            || !self.ipc.prefix.chars().all(|c| c.is_ascii_alphanumeric() || "-_/".contains(c))
        {
            return Err(bad("ipc.prefix", "must be non-empty ASCII letters, digits, '-', '_' or '/'"));
        }
        if let Some(dir) = &self.paths.runtime_dir {
            if !dir.is_absolute() {
                return Err(bad("paths.runtime_dir", "must be an absolute path"));
            }
        }
        for (role, groups) in [
            ("read", &self.roles.read),
            ("operator", &self.roles.operator),
            ("engineer", &self.roles.engineer),
            ("supervisor", &self.roles.supervisor),
        ] {
            let valid = |g: &String| {
                !g.is_empty()
                    && g.len() <= 32
                    && g.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
            };
            if let Some(g) = groups.iter().find(|g| !valid(g)) {
                return Err(bad(
                    &format!("roles.{role}"),
                    &format!("{g:?} is not a group name (1..=32 of ASCII letters, digits, '-', '_', '.')"),
                ));
            }
        }
        self.plant.validate().map_err(|m| {
            let (k, what) = m.split_once(' ').unwrap_or((m, ""));
            bad(&format!("plant.{k}"), what)
        })?;
        let e = &self.experiments;
        for (k, v) in [
            ("experiments.load.mass", e.load.mass),
            ("experiments.load.distance", e.load.distance),
            ("experiments.spasticity.peak_nm", e.spasticity.peak_nm),
            ("experiments.matched_amplitude_nm", e.matched_amplitude_nm),
            ("experiments.noisy_encoder_counts", e.noisy_encoder_counts),
            ("experiments.saturation.push_nm", e.saturation.push_nm.abs()),
            ("experiments.saturation.start_s", e.saturation.start_s),
            ("experiments.saturation.duration_s", e.saturation.duration_s),
            ("experiments.saturation.following_allowance_deg", e.saturation.following_allowance_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(k, "must be a finite number >= 0"));
            }
        }
        for (k, v) in [
            ("experiments.spasticity.velocity_scale_rad_s", e.spasticity.velocity_scale_rad_s),
            ("experiments.gait_cycle_s", e.gait_cycle_s),
            ("experiments.saturation.torque_limit_nm", e.saturation.torque_limit_nm),
            ("experiments.duration_s", e.duration_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(k, "must be a finite number > 0"));
            }
        }
        if !(e.mismatch.is_finite() && (0.0..0.9).contains(&e.mismatch)) {
            return Err(bad("experiments.mismatch", "must be in [0, 0.9)"));
        }
        if !e.initial_offsets_deg.iter().all(|o| o.is_finite() && (0.0..=30.0).contains(o)) {
            return Err(bad("experiments.initial_offsets_deg", "must be in [0, 30] deg"));
        }
        if e.duration_s > 3600.0 {
            return Err(bad("experiments.duration_s", "must be at most 3600 s"));
        }
        if self.joints.is_empty() || self.joints.len() > 6 {
            return Err(bad("joint", "there must be 1 to 6 [[joint]] tables"));
        }
        for (i, j) in self.joints.iter().enumerate() {
            j.validate(self.control_loop.control_dt()).map_err(|(k, m)| bad(&format!("joint[{i}].{k}"), &m))?;
        }
        Ok(())
    }
}

/// How a template (config/exod-can.toml) marks a value the rig must supply: a string starting
/// with this, where a number, a bool or an array belongs.
pub const PLACEHOLDER: &str = "FILL IN";

/// The dotted keys of `table` whose value is a placeholder string, sorted.
fn placeholders(table: &toml::Table) -> Vec<String> {
    fn walk(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
        match v {
            toml::Value::String(s) if s.starts_with(PLACEHOLDER) => out.push(prefix.to_string()),
            toml::Value::Table(t) => {
                for (k, v) in t {
                    walk(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                }
            }
            toml::Value::Array(a) => {
                for (i, v) in a.iter().enumerate() {
                    walk(&format!("{prefix}[{i}]"), v, out);
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", &toml::Value::Table(table.clone()), &mut out);
    out
}

fn positive(key: &str, v: f64) -> Result<(), (String, String)> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err((key.into(), format!("must be a finite number > 0 (got {v})")))
    }
}

fn non_negative(key: &str, v: f64) -> Result<(), (String, String)> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err((key.into(), format!("must be a finite number >= 0 (got {v})")))
    }
}

impl JointConfig {
    /// Every value of this joint, its limits and all four laws' gains (bounds and stability), as
    /// exod accepts them: `Err((key, problem))`, the key relative to the joint.
    pub fn validate(&self, dt: f64) -> Result<(), (String, String)> {
        positive("torque_limit_nm", self.torque_limit_nm)?;
        let (lo, hi) = TRANSFER_S_RANGE;
        if !(lo..=hi).contains(&self.transfer_s) {
            return Err(("transfer_s".into(), format!("must be in [{lo}, {hi}] s (got {})", self.transfer_s)));
        }
        let l = &self.limits;
        for (k, v) in [
            ("limits.max_velocity_deg_s", l.max_velocity_deg_s),
            ("limits.max_torque_rate_nm_s", l.max_torque_rate_nm_s),
            ("limits.max_interaction_torque_nm", l.max_interaction_torque_nm),
            ("limits.following_error_floor_deg", l.following_error_floor_deg),
            ("limits.max_deflection_deg", l.max_deflection_deg),
            ("limits.max_encoder_step_deg", l.max_encoder_step_deg),
            ("limits.encoder_freeze_motion_deg", l.encoder_freeze_motion_deg),
        ] {
            positive(k, v)?;
        }
        non_negative("limits.following_error_per_speed_s", l.following_error_per_speed_s)?;
        non_negative("limits.friction_compensation_nm", l.friction_compensation_nm)?;
        if l.encoder_freeze_cycles == 0 {
            return Err(("limits.encoder_freeze_cycles".into(), "must be >= 1".into()));
        }
        let [hard_lo, hard_hi] = l.rom_hard_deg;
        let [soft_lo, soft_hi] = l.rom_soft_deg;
        if !(hard_lo.is_finite() && hard_hi.is_finite() && soft_lo.is_finite() && soft_hi.is_finite()) {
            return Err(("limits.rom_soft_deg".into(), "range limits must be finite".into()));
        }
        if !(hard_lo < soft_lo && soft_lo < soft_hi && soft_hi < hard_hi) {
            return Err((
                "limits.rom_soft_deg".into(),
                format!(
                    "need hard min < soft min < soft max < hard max (got soft {:?}, hard {:?})",
                    l.rom_soft_deg, l.rom_hard_deg
                ),
            ));
        }
        positive("model.motor_inertia", self.model.motor_inertia)?;
        positive("model.stiffness", self.model.stiffness)?;
        positive("model.link_inertia", self.model.link_inertia)?;
        non_negative("model.motor_damping", self.model.motor_damping)?;
        let a = &self.actuator;
        if a.delay_periods > ActuatorModel::MAX_DELAY_PERIODS {
            return Err((
                "actuator.delay_periods".into(),
                format!("must be at most {} (got {})", ActuatorModel::MAX_DELAY_PERIODS, a.delay_periods),
            ));
        }
        non_negative("actuator.torque_quantum_nm", a.torque_quantum_nm)?;
        if !(a.torque_lag_s.is_finite() && (0.0..=0.1).contains(&a.torque_lag_s)) {
            return Err(("actuator.torque_lag_s".into(), format!("must be in [0, 0.1] s (got {})", a.torque_lag_s)));
        }
        positive("pd.derivative_cutoff", self.pd.derivative_cutoff)?;
        for (name, c) in [("smc", &self.smc), ("smc_bl", &self.smc_bl)] {
            positive(&format!("{name}.z"), c.z)?;
            positive(&format!("{name}.omega_p"), c.omega_p)?;
            positive(&format!("{name}.velocity_cutoff"), c.velocity_cutoff)?;
            non_negative(&format!("{name}.boundary_layer"), c.boundary_layer)?;
        }
        if self.smc.boundary_layer != 0.0 {
            return Err(("smc.boundary_layer".into(), "the conventional SMC has none (use [joint.smc_bl])".into()));
        }
        if self.smc_bl.boundary_layer <= 0.0 {
            return Err(("smc_bl.boundary_layer".into(), "must be > 0 (0 is the conventional SMC)".into()));
        }
        let s = &self.sosmcc;
        positive("sosmcc.z", s.z)?;
        positive("sosmcc.omega_p", s.omega_p)?;
        positive("sosmcc.ablation_k_lin", s.ablation_k_lin)?;
        for (name, o) in
            [("sosmcc.observer_unmatched", &s.observer_unmatched), ("sosmcc.observer_matched", &s.observer_matched)]
        {
            for (i, &l) in o.lambda.iter().enumerate() {
                positive(&format!("{name}.lambda[{i}]"), l)?;
            }
            positive(&format!("{name}.bandwidth"), o.bandwidth)?;
            if !(o.gamma.is_finite() && o.gamma > -0.2 && o.gamma < 0.0) {
                return Err((format!("{name}.gamma"), format!("must be in (-1/5, 0) (got {})", o.gamma)));
            }
            if o.substeps == 0 || o.substeps > 100 {
                return Err((format!("{name}.substeps"), "must be in 1..=100".into()));
            }
        }
        // The law runs on λ_k·bandwidth^k: a bandwidth that is positive but extreme (1e-300,
        // 1e100) makes those 0 or inf, an observer that never converges or always blows up.
        let g = self.sosmcc_gains();
        for (name, o) in
            [("sosmcc.observer_unmatched", g.observer_unmatched), ("sosmcc.observer_matched", g.observer_matched)]
        {
            if !o.lambda.iter().all(|l| l.is_finite() && *l >= f64::MIN_POSITIVE) {
                return Err((
                    format!("{name}.bandwidth"),
                    format!("scales the observer gains out of range (λ·bandwidth^k = {:?})", o.lambda),
                ));
            }
        }
        for kind in ControllerKind::ALL {
            if let Err(text) = self.check(kind, dt) {
                return Err((config_section(kind).into(), text));
            }
        }
        Ok(())
    }

    /// The gain checker's report on this joint's gains for `kind` at period `dt` (exo-control's
    /// bounds and stability conditions; SOSMCC with the configured design bounds).
    pub fn report(&self, kind: ControllerKind, dt: f64) -> Result<GainReport, String> {
        let plant = self.check_plant(dt);
        Ok(match kind {
            ControllerKind::Pd => check_pd(&self.pd_gains(), &plant),
            ControllerKind::Smc => check_smc(&self.smc_gains(), &plant),
            ControllerKind::SmcBl => check_smc(&self.smc_bl_gains(), &plant),
            ControllerKind::Sosmcc => {
                let d = &self.sosmcc.design;
                let bounds = CheckBounds::measured(d.phi_max, d.s_max).map_err(|e| {
                    format!(
                        "design bounds {e:?} (phi_max = {}, s_max = {}): must be measured, positive numbers \
                         (exod check-gains --measure); a zero bound makes eq. 24 or 29 hold trivially",
                        d.phi_max, d.s_max
                    )
                })?;
                check_sosmcc(&self.sosmcc_gains(), &bounds, &plant)
            }
        })
    }

    /// `Ok` if every binding condition of `kind`'s gains holds, else the first that fails, in
    /// words with its value and bound.
    pub fn check(&self, kind: ControllerKind, dt: f64) -> Result<(), String> {
        let report = self.report(kind, dt)?;
        match report.first_failure() {
            None => Ok(()),
            Some(c) if c.bound.is_nan() => Err(format!("{} fails: {}", c.source, c.requirement)),
            Some(c) => {
                Err(format!("{} fails: {} (value {:.6e}, bound {:.6e})", c.source, c.requirement, c.value, c.bound))
            }
        }
    }

    /// The nominal loop the checker linearises: the model, the actuator, the torque limit.
    pub fn check_plant(&self, dt: f64) -> CheckPlant {
        let m = &self.model;
        CheckPlant {
            inertia_motor: m.motor_inertia,
            damping_motor: m.motor_damping,
            stiffness: m.stiffness,
            inertia_link: m.link_inertia,
            dt,
            actuator: self.actuator_model(),
            torque_limit: self.torque_limit_nm,
        }
    }

    /// The drive as the controllers model it.
    pub fn actuator_model(&self) -> ActuatorModel {
        let a = &self.actuator;
        ActuatorModel {
            delay_periods: a.delay_periods,
            torque_quantum: a.torque_quantum_nm,
            torque_lag: a.torque_lag_s,
        }
    }

    /// The nominal model under `n`.
    pub fn nominal(&self, n: Normalisation) -> NominalModel {
        let m = &self.model;
        match n {
            Normalisation::Paper => NominalModel::paper(m.motor_inertia),
            Normalisation::Physical => NominalModel::physical(m.motor_inertia, m.stiffness, m.link_inertia),
        }
    }

    /// SOSMCC gains as the control crate takes them.
    pub fn sosmcc_gains(&self) -> SosmccGains {
        let s = &self.sosmcc;
        let obs = |o: &ObserverConfig| {
            let exponents = match o.exponents {
                ExponentReading::Homogeneous => Exponents::Homogeneous { gamma: o.gamma },
                ExponentReading::Printed => Exponents::Printed { gamma: o.gamma },
            };
            ObserverGains { lambda: o.lambda, exponents, substeps: o.substeps }.scaled(o.bandwidth)
        };
        SosmccGains {
            surface: SurfaceGains::from_poles(s.z, s.omega_p),
            super_twisting: SuperTwistingGains { k1: s.k1, k2: s.k2, k3: s.k3 },
            observer_unmatched: obs(&s.observer_unmatched),
            observer_matched: obs(&s.observer_matched),
            model: self.nominal(s.normalisation),
            actuator: self.actuator_model(),
            ablation: Default::default(),
        }
    }

    fn smc_gains_of(&self, s: &SmcConfig) -> SmcGains {
        SmcGains {
            surface: SurfaceGains::from_poles(s.z, s.omega_p),
            k_s: s.k_s,
            boundary_layer: s.boundary_layer,
            velocity_cutoff: s.velocity_cutoff,
            model: self.nominal(s.normalisation),
        }
    }

    /// SMC gains as the control crate takes them.
    pub fn smc_gains(&self) -> SmcGains {
        self.smc_gains_of(&self.smc)
    }

    /// Boundary-layer SMC gains as the control crate takes them.
    pub fn smc_bl_gains(&self) -> SmcGains {
        self.smc_gains_of(&self.smc_bl)
    }

    /// PD gains as the control crate takes them.
    pub fn pd_gains(&self) -> PdGains {
        let p = &self.pd;
        PdGains { kp1: p.kp1, kd1: p.kd1, kp2: p.kp2, kd2: p.kd2, derivative_cutoff: p.derivative_cutoff }
    }

    /// A fresh instance of law `kind` with this joint's gains at period `dt`.
    pub fn build(&self, kind: ControllerKind, dt: f64) -> AnyController {
        match kind {
            ControllerKind::Pd => AnyController::Pd(CascadePd::new(self.pd_gains(), dt)),
            ControllerKind::Smc => AnyController::Smc(ConventionalSmc::new(self.smc_gains(), dt)),
            ControllerKind::SmcBl => AnyController::SmcBl(ConventionalSmc::new(self.smc_bl_gains(), dt)),
            ControllerKind::Sosmcc => AnyController::Sosmcc(Sosmcc::new(self.sosmcc_gains(), dt)),
        }
    }

    /// SOSMCC with this joint's gains, for the observers that run whatever law is active.
    pub fn observers(&self, dt: f64) -> Sosmcc {
        Sosmcc::new(self.sosmcc_gains(), dt)
    }
}

/// The config section of law `kind`'s gains.
pub fn config_section(kind: ControllerKind) -> &'static str {
    match kind {
        ControllerKind::Pd => "pd",
        ControllerKind::Smc => "smc",
        ControllerKind::SmcBl => "smc_bl",
        ControllerKind::Sosmcc => "sosmcc",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped config parses and validates.
    #[test]
    fn default_config_is_valid() {
        let c = Config::default_config();
        assert_eq!(c.joints.len(), 1);
    }

    /// An unknown key is rejected and named.
    #[test]
    fn unknown_key_is_rejected() {
        let text = DEFAULT_CONFIG.replace("[loop]", "[loop]\nperiod_ms = 1");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("period_ms"), "{e}");
    }

    /// A bad value names its key.
    #[test]
    fn bad_value_names_key() {
        let text = DEFAULT_CONFIG.replace("torque_limit_nm = 15.0", "torque_limit_nm = -15.0");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("joint[0].torque_limit_nm"), "{e}");
    }

    /// The command age limit defaults to 0.25 s and is range-checked by name.
    #[test]
    fn command_max_age_defaults_and_is_validated() {
        let text = DEFAULT_CONFIG.replace("command_max_age_s = 0.25\n", "");
        assert_eq!(Config::parse(&text, "x.toml").unwrap().ipc.command_max_age_s, 0.25);
        for bad_value in ["0", "-1", "5.0", "nan"] {
            let text = DEFAULT_CONFIG.replace("command_max_age_s = 0.25", &format!("command_max_age_s = {bad_value}"));
            let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
            assert!(e.contains("ipc.command_max_age_s"), "{bad_value}: {e}");
        }
    }

    /// The supervisor gates motion unless the config says otherwise, which only the simulated
    /// rig may; the shipped (simulated) config says so, so that `exod run` works alone.
    #[test]
    fn require_supervisor_defaults_true_and_may_be_false_only_on_the_sim_rig() {
        assert!(!Config::default_config().ipc.require_supervisor, "the shipped sim config");
        let text = DEFAULT_CONFIG
            .replace("require_supervisor = false\n", "")
            .replace("auto_start = true", "auto_start = false");
        assert!(Config::parse(&text, "x.toml").unwrap().ipc.require_supervisor, "the default");
        let text = DEFAULT_CONFIG.replace("require_supervisor = false\n", "");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("rig.auto_start") && e.contains("require_supervisor"), "{e}");
        let can = filled_can_template().replace("[ipc]\n", "[ipc]\nrequire_supervisor = false\n");
        let e = Config::parse(&can, "x.toml").unwrap_err().to_string();
        assert!(e.contains("ipc.require_supervisor") && e.contains("simulated rig"), "{e}");
    }

    /// config/exod-can.toml as a rig engineer fills it in (the values of exo-rig-sim's knee).
    fn filled_can_template() -> String {
        let mut text = CAN_TEMPLATE.to_string();
        for (key, value) in [
            ("drive_node", "1"),
            ("encoder_node", "2"),
            ("motor_increments_per_rev", "4096"),
            ("gear_ratio", "30.0"),
            ("pulley_ratio", "1.0"),
            ("motor_inverted", "false"),
            ("rated_torque_mnm", "250"),
            ("encoder_counts_per_rev", "131072"),
            ("encoder_zero_offset", "1000"),
            ("encoder_inverted", "false"),
            ("torque_limit_nm", "15.0"),
            ("rom_soft_deg", "[-5.0, 95.0]"),
            ("rom_hard_deg", "[-10.0, 100.0]"),
            ("max_deflection_deg", "10.0"),
            ("motor_inertia", "2.2e-3"),
            ("stiffness", "114.59"),
            ("link_inertia", "0.1088"),
            ("motor_damping", "0.2"),
            ("torque_quantum_nm", "0.0075"),
            ("torque_lag_s", "0.0005"),
        ] {
            let start = text.find(&format!("\n{key} = \"{PLACEHOLDER}")).unwrap_or_else(|| panic!("{key}")) + 1;
            let end = start + text[start..].find('\n').unwrap();
            text.replace_range(start..end, &format!("{key} = {value}"));
        }
        text
    }

    /// The CAN template refuses to load while a placeholder is left, naming every one; filled
    /// in, it is a valid CAN config that never starts motion by itself, and the tables it
    /// shares with config/exod.toml are the same.
    #[test]
    fn the_can_template_names_every_value_to_fill_in_and_then_validates() {
        let e = Config::parse(CAN_TEMPLATE, "exod-can.toml").unwrap_err();
        let ConfigError::Unfilled { keys, .. } = &e else { panic!("{e}") };
        assert_eq!(keys.len(), 20, "{keys:?}");
        for key in ["rig.can.joint[0].drive_node", "rig.can.joint[0].rated_torque_mnm", "joint[0].torque_limit_nm"] {
            assert!(keys.iter().any(|k| k == key), "{key} in {keys:?}");
        }
        assert!(e.to_string().contains("exod-can.toml: not filled in"), "{e}");
        let c = Config::parse(&filled_can_template(), "exod-can.toml").unwrap();
        assert_eq!(c.rig.kind, RigKind::Can);
        assert!(!c.rig.auto_start && c.ipc.require_supervisor);
        let can = c.rig.can.as_ref().unwrap();
        assert_eq!(can.interface, "can0");
        assert_eq!(can.joints[0].max_torque_nm, Some(15.0), "0x6072 from torque_limit_nm");
        let sim = Config::default_config();
        let (a, b) = (&c.joints[0], &sim.joints[0]);
        assert_eq!(
            (a.pd, a.smc, a.smc_bl, &a.sosmcc),
            (b.pd, b.smc, b.smc_bl, &b.sosmcc),
            "the gains are config/exod.toml's"
        );
        assert_eq!((a.model, a.actuator), (b.model, b.actuator), "exo-rig-sim's knee, filled in as config/exod.toml's");
        assert_eq!((c.plant, c.experiments, c.control_loop), (sim.plant, sim.experiments, sim.control_loop));
        assert_eq!((&c.roles, &c.paths), (&sim.roles, &sim.paths), "the roles and paths are config/exod.toml's");
    }

    /// The drive's own torque limit is the joint's unless set lower, never higher.
    #[test]
    fn the_drive_torque_limit_comes_from_torque_limit_nm_and_never_exceeds_it() {
        let text = filled_can_template().replace("velocity_unit = ", "max_torque_nm = 5.0\nvelocity_unit = ");
        let c = Config::parse(&text, "x.toml").unwrap();
        assert_eq!(c.rig.can.unwrap().joints[0].max_torque_nm, Some(5.0));
        let text = filled_can_template().replace("velocity_unit = ", "max_torque_nm = 16.0\nvelocity_unit = ");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("rig.can.joint[0].max_torque_nm") && e.contains("torque_limit_nm = 15"), "{e}");
    }

    /// On a CAN rig the anti-windup's torque grid is the drive's: 1 ‰ of the rated torque at the
    /// knee (0.25 N·m × 30 = 7.5 mN·m here), nothing else.
    #[test]
    fn the_torque_quantum_on_a_can_rig_is_the_drives_per_mille_step() {
        let ok = filled_can_template();
        assert_eq!(Config::parse(&ok, "x.toml").unwrap().joints[0].actuator.torque_quantum_nm, 0.0075);
        for wrong in ["0.0", "0.0074", "0.075"] {
            let text = ok.replace("torque_quantum_nm = 0.0075", &format!("torque_quantum_nm = {wrong}"));
            let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
            assert!(e.contains("joint[0].actuator.torque_quantum_nm") && e.contains("0.0075"), "{wrong}: {e}");
        }
        let text = ok.replace("rated_torque_mnm = 250", "rated_torque_mnm = 500");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("joint[0].actuator.torque_quantum_nm") && e.contains("0.015"), "{e}");
    }

    /// A positive but extreme observer bandwidth is rejected: the scaled gains would vanish or
    /// overflow (found by the config fuzz target).
    #[test]
    fn extreme_observer_bandwidth_is_rejected() {
        for bw in ["1.012e-320", "1e100"] {
            let text = DEFAULT_CONFIG.replacen("bandwidth = 40.0", &format!("bandwidth = {bw}"), 1);
            assert_ne!(text, DEFAULT_CONFIG);
            let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
            assert!(e.contains("observer_unmatched.bandwidth"), "{e}");
        }
    }

    /// The housekeeping CPUs leave the control CPU alone, name at least one CPU and at most
    /// [`HousekeepingCpus::MAX`]; absent is allowed (every CPU but the control CPU).
    #[test]
    fn housekeeping_cpus_never_include_the_control_cpu() {
        let with =
            |list: &str| DEFAULT_CONFIG.replace("housekeeping_cpus = [0]", &format!("housekeeping_cpus = {list}"));
        let c = Config::parse(&with("[0, 2]"), "x.toml").unwrap();
        assert_eq!(c.control_loop.housekeeping_cpus.unwrap().as_slice(), &[0, 2]);
        for (list, problem) in [("[0, 1]", "must not contain loop.cpu"), ("[]", "at least one CPU"), ("[-1]", "")] {
            let e = Config::parse(&with(list), "x.toml").unwrap_err().to_string();
            assert!(e.contains("housekeeping_cpus") && e.contains(problem), "{list}: {e}");
        }
        let many =
            format!("[{}]", (2..2 + HousekeepingCpus::MAX + 1).map(|c| c.to_string()).collect::<Vec<_>>().join(", "));
        let e = Config::parse(&with(&many), "x.toml").unwrap_err().to_string();
        assert!(e.contains("at most 16 CPUs"), "{e}");
        let absent = DEFAULT_CONFIG.replace("housekeeping_cpus = [0]\n", "");
        assert_eq!(Config::parse(&absent, "x.toml").unwrap().control_loop.housekeeping_cpus, None);
    }

    /// [paths] and [roles] default when absent and are checked by key.
    #[test]
    fn paths_and_roles_default_and_are_validated() {
        let c = Config::default_config();
        assert_eq!(c.paths.runtime_dir, None);
        assert_eq!(c.roles, RolesConfig::default());
        assert_eq!(c.roles.operator, ["exo-operator"]);
        assert!(DEFAULT_CONFIG.contains("[paths]\n"));
        let e = Config::parse(&DEFAULT_CONFIG.replace("[paths]\n", "[paths]\nruntime_dir = \"run/exo\"\n"), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("paths.runtime_dir"), "{e}");
        let text = DEFAULT_CONFIG.replace("operator = [\"exo-operator\"]", "operator = [\"exo operator\"]");
        assert_ne!(text, DEFAULT_CONFIG);
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("roles.operator"), "{e}");
        let text = DEFAULT_CONFIG.replace("[roles]", "[roles]\nadmin = [\"wheel\"]");
        assert!(Config::parse(&text, "x.toml").is_err(), "unknown role");
    }

    /// A control step apart from the period is only for the lockstep CAN emulator, and never
    /// longer than the period.
    #[test]
    fn control_dt_only_for_a_can_rig() {
        let text = DEFAULT_CONFIG.replace("period_s = 0.001", "period_s = 0.01\ncontrol_dt_s = 0.001");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("loop.control_dt_s") && e.contains("lockstep"), "{e}");
        let text = DEFAULT_CONFIG.replace("period_s = 0.001", "period_s = 0.001\ncontrol_dt_s = 0.002");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("loop.control_dt_s"), "{e}");
        let text = DEFAULT_CONFIG.replace("period_s = 0.001", "period_s = 0.001\ncontrol_dt_s = 0.001");
        assert_eq!(Config::parse(&text, "x.toml").unwrap().control_loop.control_dt(), 0.001);
    }

    /// The keys this engineer's sections added are validated by name: the drive, the noise, the
    /// actuator model, the boundary layer, the design bounds, the experiments.
    #[test]
    fn new_keys_are_validated_by_name() {
        for (from, to, key) in [
            ("torque_lag_s = 0.0005", "torque_lag_s = -1.0", "plant.drive.torque_lag_s"),
            ("joint_noise_counts = 0.25", "joint_noise_counts = -1.0", "plant.encoders.joint_noise_counts"),
            ("\ndelay_periods = 1", "\ndelay_periods = 99", "joint[0].actuator.delay_periods"),
            ("boundary_layer = 1.0e4", "boundary_layer = 0.0", "joint[0].smc_bl.boundary_layer"),
            ("transfer_s = 0.1", "transfer_s = 0.04", "joint[0].transfer_s"),
            ("transfer_s = 0.1", "transfer_s = 0.6", "joint[0].transfer_s"),
            ("transfer_s = 0.1", "transfer_s = nan", "joint[0].transfer_s"),
            ("design = { phi_max = 2.8e9", "design = { phi_max = 0.0", "joint[0].sosmcc"),
            ("mismatch = 0.3", "mismatch = 2.0", "experiments.mismatch"),
            ("gait_cycle_s = 1.0", "gait_cycle_s = 0.0", "experiments.gait_cycle_s"),
            (
                "initial_offsets_deg = [5.0, 10.0]",
                "initial_offsets_deg = [5.0, 90.0]",
                "experiments.initial_offsets_deg",
            ),
            ("kp2 = ", "kp2 = 4900.0\nkd2_unused = ", "kd2_unused"),
        ] {
            let text = DEFAULT_CONFIG.replacen(from, to, 1);
            assert_ne!(text, DEFAULT_CONFIG, "{from}");
            let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
            assert!(e.contains(key) && e.contains("x.toml"), "{key}: {e}");
        }
    }

    /// A PD set that is unstable on the nominal model is refused at load, naming the law and
    /// the failing condition.
    #[test]
    fn unstable_gains_are_refused_at_load() {
        let text = DEFAULT_CONFIG.replacen("kp2 = ", "kp2 = 4900.0\n# was: kp2 = ", 1);
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("joint[0].pd") && e.contains("closed loop"), "{e}");
    }
}
