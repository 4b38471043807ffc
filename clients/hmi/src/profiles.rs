//! Patient profiles: a pseudonymous id, the range of motion the therapist allows for this
//! patient, their largest speed and interaction torque, and notes. One JSON file per patient,
//! `<data-dir>/<id>.json`, written atomically. A profile must lie within the rig's limits
//! ([`Rig`]): its ROM inside the rig's soft ROM, its speed and torque at most the rig's.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::rig::Rig;

/// One patient.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Pseudonymous id (no name): 1..=32 of `[A-Za-z0-9_-]`.
    pub id: String,
    /// Allowed range of motion [min, max], degrees.
    pub rom_deg: [f64; 2],
    /// Largest knee speed, °/s.
    pub max_speed_deg_s: f64,
    /// Largest interaction torque, N·m.
    pub max_interaction_torque_nm: f64,
    /// Free text (at most [`MAX_NOTES`] characters).
    #[serde(default)]
    pub notes: String,
}

/// Longest notes.
pub const MAX_NOTES: usize = 2000;

/// Whether `id` is a profile id.
pub fn valid_id(id: &str) -> bool {
    (1..=32).contains(&id.len()) && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

impl Profile {
    /// Why the profile cannot be used on `rig`, if it cannot.
    pub fn check(&self, rig: &Rig) -> Result<(), String> {
        if !valid_id(&self.id) {
            return Err(format!("id {:?}: 1 to 32 letters, digits, '-' or '_' (a pseudonym, no name)", self.id));
        }
        let [lo, hi] = self.rom_deg;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(format!("range of motion {lo}..{hi}°: the minimum must be below the maximum"));
        }
        if lo < rig.rom_deg[0] || hi > rig.rom_deg[1] {
            return Err(format!(
                "range of motion {lo}..{hi}° is outside the rig's {}..{}°",
                rig.rom_deg[0], rig.rom_deg[1]
            ));
        }
        let within = |what: &str, v: f64, max: f64, unit: &str| {
            if v.is_finite() && v > 0.0 && v <= max {
                Ok(())
            } else {
                Err(format!("{what} {v} {unit} must be above 0 and at most the rig's {max} {unit}"))
            }
        };
        within("max speed", self.max_speed_deg_s, rig.max_speed_deg_s, "°/s")?;
        within("max interaction torque", self.max_interaction_torque_nm, rig.max_interaction_torque_nm, "N·m")?;
        if self.notes.chars().count() > MAX_NOTES {
            return Err(format!("notes: at most {MAX_NOTES} characters"));
        }
        Ok(())
    }
}

/// Why a profile could not be read or stored.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// Not a valid profile.
    #[error("{0}")]
    Invalid(String),
    /// No such profile.
    #[error("no profile {0:?}")]
    NotFound(String),
    /// The directory or a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// The profiles directory.
pub struct Store {
    dir: PathBuf,
}

impl Store {
    /// The store in `dir` (created if missing).
    pub fn open(dir: &Path) -> Result<Store, ProfileError> {
        std::fs::create_dir_all(dir).map_err(|source| ProfileError::Io { path: dir.display().to_string(), source })?;
        Ok(Store { dir: dir.to_owned() })
    }

    fn path(&self, id: &str) -> PathBuf {
        self.dir.join(format!("{id}.json"))
    }

    /// Every readable profile, by id.
    pub fn list(&self) -> Vec<Profile> {
        let mut out: Vec<Profile> = std::fs::read_dir(&self.dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let id = name.strip_suffix(".json")?;
                valid_id(id).then(|| self.get(id).ok()).flatten()
            })
            .collect();
        out.sort_by(|a, b| a.id.cmp(&b.id));
        out
    }

    /// The profile `id`.
    pub fn get(&self, id: &str) -> Result<Profile, ProfileError> {
        if !valid_id(id) {
            return Err(ProfileError::NotFound(id.to_owned()));
        }
        let path = self.path(id);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(ProfileError::NotFound(id.to_owned())),
            Err(source) => return Err(ProfileError::Io { path: path.display().to_string(), source }),
        };
        serde_json::from_str(&text).map_err(|e| ProfileError::Invalid(format!("{}: {e}", path.display())))
    }

    /// Checks `p` against `rig` and writes it (replacing a profile of the same id).
    pub fn save(&self, p: &Profile, rig: &Rig) -> Result<(), ProfileError> {
        p.check(rig).map_err(ProfileError::Invalid)?;
        let path = self.path(&p.id);
        let io = |source| ProfileError::Io { path: path.display().to_string(), source };
        let tmp = self.dir.join(format!(".{}.tmp", p.id));
        let text = serde_json::to_string_pretty(p).map_err(|e| ProfileError::Invalid(e.to_string()))?;
        {
            use std::io::Write;
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(text.as_bytes()).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, &path).map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig() -> Rig {
        Rig { stiffness: 114.59, rom_deg: [-5.0, 95.0], max_speed_deg_s: 120.0, max_interaction_torque_nm: 12.0 }
    }

    fn profile() -> Profile {
        Profile {
            id: "P-0042".into(),
            rom_deg: [10.0, 60.0],
            max_speed_deg_s: 30.0,
            max_interaction_torque_nm: 8.0,
            notes: "post-op week 3".into(),
        }
    }

    #[test]
    fn a_profile_must_lie_within_the_rig() {
        assert_eq!(profile().check(&rig()), Ok(()));
        let bad = |f: fn(&mut Profile)| {
            let mut p = profile();
            f(&mut p);
            p.check(&rig()).unwrap_err()
        };
        assert!(bad(|p| p.rom_deg = [10.0, 96.0]).contains("outside the rig's -5..95°"));
        assert!(bad(|p| p.rom_deg = [-6.0, 60.0]).contains("outside the rig's"));
        assert!(bad(|p| p.rom_deg = [60.0, 10.0]).contains("minimum must be below"));
        assert!(bad(|p| p.rom_deg = [f64::NAN, 10.0]).contains("minimum must be below"));
        assert!(bad(|p| p.max_speed_deg_s = 121.0).contains("max speed"));
        assert!(bad(|p| p.max_interaction_torque_nm = 0.0).contains("max interaction torque"));
        assert!(bad(|p| p.id = "../etc".into()).contains("id"));
        assert!(bad(|p| p.notes = "x".repeat(MAX_NOTES + 1)).contains("notes"));
    }

    #[test]
    fn profiles_are_stored_and_listed_and_a_bad_one_is_not_written() {
        let dir = std::env::temp_dir().join(format!("exo-hmi-profiles-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = Store::open(&dir).unwrap();
        store.save(&profile(), &rig()).unwrap();
        let mut bad = profile();
        bad.id = "P-0043".into();
        bad.rom_deg = [0.0, 100.0];
        assert!(matches!(store.save(&bad, &rig()), Err(ProfileError::Invalid(_))));
        assert_eq!(store.list(), vec![profile()]);
        assert!(matches!(store.get("P-0043"), Err(ProfileError::NotFound(_))));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
