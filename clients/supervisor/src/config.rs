//! The supervisor's TOML configuration.
//!
//! Everything lives under `[supervisor]` (unknown keys there are rejected, naming the file
//! and the key), so the table can be a file of its own or part of exod's config file: other
//! top-level tables are ignored, except that each `[[joint]]`'s `model.stiffness` (exod's K)
//! is used for joints whose envelope sets no `stiffness`.
//!
//! ```toml
//! [supervisor]
//! deadline_ms = 50            # state deadline
//! heartbeat_period_ms = 10    # 100 Hz
//! stop_retry_ms = 200         # re-send Stop while latched
//! latch_file = "/var/lib/exo-supervisor/latch"   # the latch survives restarts (default:
//!                                               # $STATE_DIRECTORY/latch under systemd)
//!
//! [supervisor.envelope]       # every joint (rad, rad/s, N·m, N·m/rad)
//! q_min = -0.1745
//! q_max = 2.0944
//! max_velocity = 3.5
//! max_motor_torque = 15.0
//! stiffness = 114.59
//! max_interaction_torque = 15.0
//! max_deflection = 0.2
//!
//! [[supervisor.joint]]        # optional, by position: overrides for joint 0, 1, ...
//! q_max = 1.6
//! ```
//!
//! Keys left out take the values of the embedded default file (`supervisor.toml` in the
//! crate), except `stiffness`, which must come from the file (envelope, joint override, or
//! exod's `[[joint]] model.stiffness`) when a file is given.

use std::path::{Path, PathBuf};
use std::time::Duration;

use exo_ipc_types::MAX_JOINTS;
use serde::Deserialize;

use crate::envelope::Envelope;

/// The embedded default configuration (used without `--config`).
pub const DEFAULT_CONFIG: &str = include_str!("../supervisor.toml");

/// A configuration error, naming the file and the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown keys / wrong types.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// toml's message (with line, column and key).
        message: String,
    },
    /// A value is out of range.
    #[error("{path}: {key}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// The key, e.g. `supervisor.envelope.q_min`.
        key: String,
        /// What is wrong.
        message: String,
    },
}

/// The resolved configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct SupervisorConfig {
    /// Where it came from (a path or `built-in default`).
    pub source: String,
    /// A state sample must arrive within this.
    pub deadline: Duration,
    /// Heartbeat period.
    pub heartbeat_period: Duration,
    /// Stop re-send interval while latched.
    pub stop_retry: Duration,
    /// Where the latch is persisted, if anywhere.
    pub latch_file: Option<PathBuf>,
    /// One envelope per joint slot ([`MAX_JOINTS`] entries).
    pub envelopes: Vec<Envelope>,
    /// exod's runtime directory when the file is exod's and names one (`[paths] runtime_dir`):
    /// the supervisor then watches that exod.
    pub runtime_dir: Option<PathBuf>,
}

#[derive(Deserialize, Default)]
struct FileToml {
    supervisor: Option<SectionToml>,
    #[serde(default)]
    joint: Vec<ExodJointToml>,
    paths: Option<ExodPathsToml>,
}

#[derive(Deserialize)]
struct ExodPathsToml {
    runtime_dir: Option<PathBuf>,
}

#[derive(Deserialize)]
struct ExodJointToml {
    model: Option<ExodModelToml>,
}

#[derive(Deserialize)]
struct ExodModelToml {
    stiffness: Option<f64>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct SectionToml {
    deadline_ms: Option<f64>,
    heartbeat_period_ms: Option<f64>,
    stop_retry_ms: Option<f64>,
    latch_file: Option<PathBuf>,
    #[serde(default)]
    envelope: EnvelopeToml,
    #[serde(default)]
    joint: Vec<EnvelopeToml>,
}

#[derive(Deserialize, Default, Clone, Copy)]
#[serde(deny_unknown_fields)]
struct EnvelopeToml {
    q_min: Option<f64>,
    q_max: Option<f64>,
    max_velocity: Option<f64>,
    max_motor_torque: Option<f64>,
    stiffness: Option<f64>,
    max_interaction_torque: Option<f64>,
    max_deflection: Option<f64>,
}

fn parse_file(text: &str, path: &str) -> Result<FileToml, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse { path: path.to_owned(), message: e.to_string() })
}

/// Loads `path`, or the embedded default if `None`.
pub fn load(path: Option<&Path>) -> Result<SupervisorConfig, ConfigError> {
    match path {
        None => parse(DEFAULT_CONFIG, "built-in default"),
        Some(p) => {
            let shown = p.display().to_string();
            let text =
                std::fs::read_to_string(p).map_err(|source| ConfigError::Read { path: shown.clone(), source })?;
            parse(&text, &shown)
        }
    }
}

/// Parses and validates a configuration text; `path` is used in error messages.
pub fn parse(text: &str, path: &str) -> Result<SupervisorConfig, ConfigError> {
    let file = parse_file(text, path)?;
    let defaults = parse_file(DEFAULT_CONFIG, "built-in default")?.supervisor.unwrap_or_default();
    let section = file.supervisor.unwrap_or_default();
    let invalid = |key: String, message: String| ConfigError::Invalid { path: path.to_owned(), key, message };

    let ms = |key: &str, v: Option<f64>, d: Option<f64>, lo: f64, hi: f64| -> Result<Duration, ConfigError> {
        let v = v.or(d).unwrap_or(lo);
        if !v.is_finite() || v < lo || v > hi {
            return Err(invalid(format!("supervisor.{key}"), format!("{v} is outside [{lo}, {hi}] ms")));
        }
        Ok(Duration::from_secs_f64(v / 1000.0))
    };
    let deadline = ms("deadline_ms", section.deadline_ms, defaults.deadline_ms, 2.0, 10_000.0)?;
    let heartbeat_period =
        ms("heartbeat_period_ms", section.heartbeat_period_ms, defaults.heartbeat_period_ms, 1.0, 1000.0)?;
    let stop_retry = ms("stop_retry_ms", section.stop_retry_ms, defaults.stop_retry_ms, 10.0, 10_000.0)?;
    if section.joint.len() > MAX_JOINTS {
        return Err(invalid(
            "supervisor.joint".into(),
            format!("{} entries, but exod has at most {MAX_JOINTS} joints", section.joint.len()),
        ));
    }

    let mut envelopes = Vec::with_capacity(MAX_JOINTS);
    for i in 0..MAX_JOINTS {
        let over = section.joint.get(i).copied().unwrap_or_default();
        let base = section.envelope;
        let dflt = defaults.envelope;
        let exod_k = file.joint.get(i).and_then(|j| j.model.as_ref()).and_then(|m| m.stiffness);
        let key = |name: &str| {
            if section.joint.get(i).is_some() {
                format!("supervisor.joint[{i}].{name} / supervisor.envelope.{name}")
            } else {
                format!("supervisor.envelope.{name}")
            }
        };
        let pick = |name: &str, o: Option<f64>, b: Option<f64>, d: Option<f64>| -> Result<f64, ConfigError> {
            let v = o.or(b).or(d).ok_or_else(|| invalid(key(name), "missing".into()))?;
            if !v.is_finite() {
                return Err(invalid(key(name), format!("{v} is not a finite number")));
            }
            Ok(v)
        };
        let positive = |name: &str, v: f64| -> Result<f64, ConfigError> {
            if v > 0.0 {
                Ok(v)
            } else {
                Err(invalid(key(name), format!("must be > 0, got {v}")))
            }
        };
        let stiffness = over.stiffness.or(base.stiffness).or(exod_k);
        let stiffness = match stiffness {
            Some(k) => k,
            None if path == "built-in default" => dflt.stiffness.unwrap_or(0.0),
            // Slots beyond the joints the file describes take the previous joint's K.
            None if i > 0 => envelopes.last().map(|e: &Envelope| e.stiffness).unwrap_or(0.0),
            None => {
                return Err(invalid(
                    key("stiffness"),
                    format!("no spring stiffness K for joint {i}: set supervisor.envelope.stiffness or the [[joint]] model.stiffness"),
                ))
            }
        };
        if !stiffness.is_finite() || stiffness <= 0.0 {
            return Err(invalid(key("stiffness"), format!("must be a finite number > 0, got {stiffness}")));
        }
        let env = Envelope {
            q_min: pick("q_min", over.q_min, base.q_min, dflt.q_min)?,
            q_max: pick("q_max", over.q_max, base.q_max, dflt.q_max)?,
            max_velocity: positive(
                "max_velocity",
                pick("max_velocity", over.max_velocity, base.max_velocity, dflt.max_velocity)?,
            )?,
            max_motor_torque: positive(
                "max_motor_torque",
                pick("max_motor_torque", over.max_motor_torque, base.max_motor_torque, dflt.max_motor_torque)?,
            )?,
            stiffness,
            max_interaction_torque: positive(
                "max_interaction_torque",
                pick(
                    "max_interaction_torque",
                    over.max_interaction_torque,
                    base.max_interaction_torque,
                    dflt.max_interaction_torque,
                )?,
            )?,
            max_deflection: positive(
                "max_deflection",
                pick("max_deflection", over.max_deflection, base.max_deflection, dflt.max_deflection)?,
            )?,
        };
        if env.q_min >= env.q_max {
            return Err(invalid(key("q_min"), format!("q_min {} must be less than q_max {}", env.q_min, env.q_max)));
        }
        envelopes.push(env);
    }
    Ok(SupervisorConfig {
        runtime_dir: file.paths.and_then(|p| p.runtime_dir),
        source: path.to_owned(),
        deadline,
        heartbeat_period,
        stop_retry,
        latch_file: section.latch_file,
        envelopes,
    })
}

/// Where the latch is kept when neither `--latch-file` nor `latch_file` names a file: in systemd's
/// `StateDirectory=` (`$STATE_DIRECTORY`, its first entry: /var/lib/exo-supervisor), so that a
/// supervisor systemd restarts after a crash starts latched; nowhere outside systemd.
pub fn default_latch_file(state_directory: Option<&std::ffi::OsStr>) -> Option<PathBuf> {
    let dirs = state_directory?.to_str()?;
    let first = dirs.split(':').next().filter(|d| !d.is_empty())?;
    Some(Path::new(first).join("latch"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn under_systemd_the_latch_defaults_into_the_state_directory() {
        let dir = |s: &str| default_latch_file(Some(std::ffi::OsStr::new(s)));
        assert_eq!(dir("/var/lib/exo-supervisor"), Some(PathBuf::from("/var/lib/exo-supervisor/latch")));
        assert_eq!(dir("/a:/b"), Some(PathBuf::from("/a/latch")));
        assert_eq!(dir(""), None);
        assert_eq!(default_latch_file(None), None);
    }

    #[test]
    fn the_embedded_default_is_valid_and_used_without_a_file() {
        let c = load(None).unwrap();
        assert_eq!(c.deadline, Duration::from_millis(50));
        assert_eq!(c.heartbeat_period, Duration::from_millis(10));
        assert_eq!(c.envelopes.len(), MAX_JOINTS);
        assert_eq!(c.envelopes[0].stiffness, 114.59);
        assert!(c.latch_file.is_none());
    }

    #[test]
    fn exods_config_supplies_k_and_its_other_tables_are_ignored() {
        // The systemd unit runs `exo-supervisor run --config /etc/exo/exod.toml`: a file shaped
        // like exod's, whose other tables and keys the supervisor ignores.
        let exod = "[loop]\nperiod_s = 0.001\n[plant.spring]\nstiffness = 1.0\n\
                    [[joint]]\nname = \"knee\"\ntorque_limit_nm = 15.0\n[joint.limits]\nrom_hard_deg = [-10.0, 100.0]\n\
                    [joint.model]\nstiffness = 80.0\nmotor_inertia = 2.2e-3\n\
                    [[joint]]\nname = \"hip\"\n[joint.model]\nstiffness = 70.0\n";
        let c = parse(exod, "exod.toml").unwrap();
        assert_eq!(c.envelopes[0].stiffness, 80.0, "from [[joint]] model.stiffness");
        assert_eq!(c.envelopes[1].stiffness, 70.0);
        assert_eq!(c.deadline, Duration::from_millis(50), "defaults for the rest");
        assert!(parse("[loop]\nperiod_s = 0.001\n[[joint]]\nname = \"a\"\n", "x.toml").is_err(), "joint 0 has no K");

        let with_section = format!("{exod}\n[supervisor]\ndeadline_ms = 20\n[supervisor.envelope]\nstiffness = 90.0\n");
        let c = parse(&with_section, "exod.toml").unwrap();
        assert_eq!(c.deadline, Duration::from_millis(20));
        assert_eq!(c.envelopes[0].stiffness, 90.0, "the supervisor's own K wins");
    }

    #[test]
    fn joint_overrides_apply_by_position() {
        let c = parse(
            "[supervisor.envelope]\nstiffness = 100.0\nq_max = 1.0\n[[supervisor.joint]]\n[[supervisor.joint]]\nq_max = 0.5\n",
            "f.toml",
        )
        .unwrap();
        assert_eq!(c.envelopes[0].q_max, 1.0);
        assert_eq!(c.envelopes[1].q_max, 0.5);
        assert_eq!(c.envelopes[2].q_max, 1.0);
        assert_eq!(c.envelopes[1].max_deflection, 0.2, "default for keys left out");
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let e = parse("[supervisor]\ndeadline = 5\n", "s.toml").unwrap_err().to_string();
        assert!(e.starts_with("s.toml:") && e.contains("deadline"), "{e}");

        let e = parse("[supervisor.envelope]\nstiffness = 1.0\nq_min = 2.0\nq_max = 1.0\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("supervisor.envelope.q_min") && e.to_string().contains("less than"), "{e}");

        let e = parse("[supervisor.envelope]\nstiffness = 1.0\nmax_velocity = -1.0\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("supervisor.envelope.max_velocity: must be > 0"), "{e}");

        let e = parse("[supervisor]\ndeadline_ms = 0\n[supervisor.envelope]\nstiffness = 1.0\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("supervisor.deadline_ms"), "{e}");

        let e = parse("[supervisor.envelope]\nq_max = 1.0\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("stiffness") && e.to_string().contains("no spring stiffness"), "{e}");

        let e = parse("[supervisor.envelope]\nstiffness = nan\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("finite"), "{e}");

        let e = parse("this is = = not toml", "s.toml").unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }), "{e}");

        let e = load(Some(Path::new("/nonexistent/s.toml"))).unwrap_err();
        assert!(e.to_string().starts_with("/nonexistent/s.toml:"), "{e}");
    }
}
