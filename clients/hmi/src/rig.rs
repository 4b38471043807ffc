//! What exo-hmi reads from exod's config file: the knee's spring stiffness K (the interaction
//! torque it shows is K·(θ − q), the quantity exod's interaction-torque check bounds) and the
//! rig's limits, within which every patient profile must lie.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// The first joint's values from exod's config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rig {
    /// Spring stiffness K, N·m/rad (`[[joint]] model.stiffness`).
    pub stiffness: f64,
    /// The soft range of motion, degrees (`[joint.limits] rom_soft_deg`).
    pub rom_deg: [f64; 2],
    /// Largest speed, °/s (`max_velocity_deg_s`).
    pub max_speed_deg_s: f64,
    /// Largest interaction torque, N·m (`max_interaction_torque_nm`).
    pub max_interaction_torque_nm: f64,
}

/// Why exod's config gave no rig.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    /// The file could not be read.
    #[error("cannot read exod's config {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not exod's config, or lacks a value.
    #[error("exod's config {path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

#[derive(Deserialize)]
struct File {
    #[serde(default)]
    joint: Vec<Joint>,
}

#[derive(Deserialize)]
struct Joint {
    model: Model,
    limits: Limits,
}

#[derive(Deserialize)]
struct Model {
    stiffness: f64,
}

#[derive(Deserialize)]
struct Limits {
    rom_soft_deg: [f64; 2],
    max_velocity_deg_s: f64,
    max_interaction_torque_nm: f64,
}

impl Rig {
    /// Reads the rig from exod's config file at `path`.
    pub fn load(path: &Path) -> Result<Rig, RigError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| RigError::Read { path: shown.clone(), source })?;
        Rig::parse(&text).map_err(|message| RigError::Invalid { path: shown, message })
    }

    /// Parses exod's config text.
    pub fn parse(text: &str) -> Result<Rig, String> {
        let file: File = toml::from_str(text).map_err(|e| e.to_string())?;
        let j = file.joint.into_iter().next().ok_or("no [[joint]]")?;
        let rig = Rig {
            stiffness: j.model.stiffness,
            rom_deg: j.limits.rom_soft_deg,
            max_speed_deg_s: j.limits.max_velocity_deg_s,
            max_interaction_torque_nm: j.limits.max_interaction_torque_nm,
        };
        let positive = [rig.stiffness, rig.max_speed_deg_s, rig.max_interaction_torque_nm];
        if positive.iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return Err("stiffness, max_velocity_deg_s and max_interaction_torque_nm must be finite and > 0".into());
        }
        if !(rig.rom_deg[0].is_finite() && rig.rom_deg[1].is_finite() && rig.rom_deg[0] < rig.rom_deg[1]) {
            return Err(format!("rom_soft_deg {:?} is not an interval", rig.rom_deg));
        }
        Ok(rig)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_config_gives_the_knee() {
        let text = include_str!("../../../config/exod.toml");
        let rig = Rig::parse(text).unwrap();
        assert_eq!(rig.stiffness, 114.59);
        assert_eq!(rig.rom_deg, [-5.0, 95.0]);
        assert_eq!(rig.max_speed_deg_s, 120.0);
        assert_eq!(rig.max_interaction_torque_nm, 12.0);
        assert!(Rig::parse("[loop]\n").unwrap_err().contains("no [[joint]]"));
    }
}
