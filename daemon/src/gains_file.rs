//! The gains accepted at run time, kept across restarts, in exod's state directory
//! (`paths.state_dir`, /var/lib/exo on the rig through `StateDirectory=`):
//!
//! * `gains.toml`, written by `save-gains` (every law's gains of every joint, as the command
//!   desk holds them: the configuration's, changed by the set-gains accepted so far), loaded at
//!   start over the configuration's and checked like it: an unknown joint, law or gain, a value
//!   that is not a finite number, or gains the gain checker refuses end exod with the file and
//!   the key (a [`ConfigError`], exit status 78). Removing the file returns to the
//!   configuration's gains.
//! * `gains-audit.log`, appended (and synced) for every accepted gain change, one line per
//!   gain: when (UTC), who (the kernel's uid and the role it held, the origin label), what
//!   (joint, law, gain, old -> new). exod never truncates or rewrites it.

use crate::config::{Config, ConfigError, JointConfig};
use crate::desk::{gain, law_gains, set_gain};
use exo_control::ControllerKind;
use exo_ipc_types::GainId;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The gains file's name in the state directory.
pub const GAINS_FILE: &str = "gains.toml";
/// The audit trail's name in the state directory.
pub const AUDIT_FILE: &str = "gains-audit.log";

fn invalid(file: &Path, key: String, problem: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { file: file.display().to_string(), key, problem: problem.into() }
}

/// The text of the gains file for `joints`: one `[[joint]]` per joint, a table per law.
pub fn render(joints: &[JointConfig], header: &str) -> String {
    let mut text = String::new();
    for line in header.lines() {
        text += &format!("# {line}\n");
    }
    for j in joints {
        text += "\n[[joint]]\n";
        for kind in ControllerKind::ALL {
            text += &format!("[joint.{}]\n", kind.name());
            for &id in law_gains(kind) {
                // `{:?}` of an f64 is the shortest text that reads back as the same number.
                text += &format!("{} = {:?}\n", id.name(), gain(j, id, kind));
            }
        }
    }
    text
}

/// `config` with the gains of `file` applied, if it exists; checked as set-gains checks a
/// change: every law it names within its bounds and stable on the nominal model.
pub fn apply(config: &Config, file: &Path) -> Result<(Config, bool), ConfigError> {
    let text = match std::fs::read_to_string(file) {
        Ok(t) => t,
        // No state directory yet, or one that is not a directory: no gains saved (the run
        // marker, next, creates the directory or names the problem as paths.state_dir's).
        Err(e) if matches!(e.kind(), std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory) => {
            return Ok((config.clone(), false))
        }
        Err(source) => return Err(ConfigError::Read { file: file.display().to_string(), source }),
    };
    let table: toml::Table = text.parse().map_err(|e: toml::de::Error| ConfigError::Parse {
        file: file.display().to_string(),
        message: e.to_string(),
    })?;
    let mut out = config.clone();
    if let Some(key) = table.keys().find(|k| *k != "joint") {
        return Err(invalid(file, key.clone(), "unknown key (the file holds [[joint]] tables only)"));
    }
    let joints = match table.get("joint") {
        Some(toml::Value::Array(a)) => a.as_slice(),
        Some(_) => return Err(invalid(file, "joint".into(), "must be an array of tables ([[joint]])")),
        None => &[],
    };
    if joints.len() != out.joints.len() {
        return Err(invalid(
            file,
            "joint".into(),
            format!("{} joint(s), the configuration has {}", joints.len(), out.joints.len()),
        ));
    }
    let dt = out.control_loop.control_dt();
    for (i, value) in joints.iter().enumerate() {
        let Some(laws) = value.as_table() else {
            return Err(invalid(file, format!("joint[{i}]"), "must be a table"));
        };
        let j = &mut out.joints[i];
        for (law_name, gains) in laws {
            let key = format!("joint[{i}].{law_name}");
            let kind = ControllerKind::ALL
                .into_iter()
                .find(|k| k.name() == law_name)
                .ok_or_else(|| invalid(file, key.clone(), "unknown law (pd, smc, smc_bl, sosmcc)"))?;
            let Some(gains) = gains.as_table() else {
                return Err(invalid(file, key, "must be a table of gains"));
            };
            for (name, v) in gains {
                let key = format!("{key}.{name}");
                let id = GainId::from_name(name)
                    .ok()
                    .filter(|id| law_gains(kind).contains(id))
                    .ok_or_else(|| invalid(file, key.clone(), format!("not a gain of {law_name}")))?;
                let v = match v {
                    toml::Value::Float(f) => *f,
                    toml::Value::Integer(n) => *n as f64,
                    _ => return Err(invalid(file, key, "must be a number")),
                };
                if !v.is_finite() {
                    return Err(invalid(file, key, format!("{v} is not a finite number")));
                }
                set_gain(j, id, kind, v);
            }
            j.check(kind, dt).map_err(|text| invalid(file, key.clone(), format!("{law_name} gains: {text}")))?;
        }
        j.validate(dt).map_err(|(k, text)| invalid(file, format!("joint[{i}].{k}"), text))?;
    }
    Ok((out, true))
}

/// Writes `text` to `file` whole or not at all: a temporary file beside it, synced, renamed
/// over it, the directory synced. A crash leaves the old file or the new one.
pub fn write_atomically(file: &Path, text: &str) -> std::io::Result<()> {
    let dir = file.parent().unwrap_or(Path::new("."));
    let tmp: PathBuf = dir.join(format!(".{}.tmp", file.file_name().and_then(|n| n.to_str()).unwrap_or("gains")));
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(text.as_bytes())?;
    f.sync_all()?;
    std::fs::rename(&tmp, file)?;
    std::fs::File::open(dir)?.sync_all()
}

/// Appends `lines` to the audit trail `file` (created 0600 if missing) and syncs it.
pub fn append_audit(file: &Path, lines: &str) -> std::io::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new().append(true).create(true).mode(0o600).open(file)?;
    f.write_all(lines.as_bytes())?;
    f.sync_data()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(label: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("exod-gains-{}-{label}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn the_file_reads_back_as_the_gains_it_was_written_from() {
        let cfg = Config::default_config();
        let mut changed = cfg.joints.clone();
        set_gain(&mut changed[0], GainId::Kp1, ControllerKind::Pd, cfg.joints[0].pd.kp1 * 1.1);
        // A value whose decimal text is long: it must read back bit for bit.
        let bl = cfg.joints[0].smc_bl.boundary_layer * (1.0 + 1.0 / 3.0e6);
        set_gain(&mut changed[0], GainId::BoundaryLayer, ControllerKind::SmcBl, bl);
        let file = dir("roundtrip").join(GAINS_FILE);
        write_atomically(&file, &render(&changed, "test")).unwrap();
        let (got, found) = apply(&cfg, &file).unwrap();
        assert!(found);
        for kind in ControllerKind::ALL {
            for &id in law_gains(kind) {
                assert_eq!(gain(&got.joints[0], id, kind), gain(&changed[0], id, kind), "{}", id.name());
            }
        }
        let (same, found) = apply(&cfg, &file.with_file_name("missing.toml")).unwrap();
        assert!(!found);
        assert_eq!(same.joints[0].pd.kp1, cfg.joints[0].pd.kp1);
    }

    #[test]
    fn a_bad_file_is_a_configuration_error_naming_the_key() {
        let cfg = Config::default_config();
        let d = dir("bad");
        let good = render(&cfg.joints, "");
        let cases = [
            (good.replace("kp1 = ", "kq1 = "), "joint[0].pd.kq1"),
            (good.replace("[joint.smc]", "[joint.lqr]"), "joint[0].lqr"),
            (good.replace("kp2 = ", "kp2 = 1e4 #"), "joint[0].pd"),
            (good.replace("k1 = ", "k1 = \"x\" #"), "joint[0].sosmcc.k1"),
            (good.replace("k1 = ", "k1 = nan #"), "joint[0].sosmcc.k1"),
            (format!("{good}\n[[joint]]\n"), "joint"),
            (format!("extra = 1\n{good}"), "extra"),
            ("[[joint]\n".to_string(), "TOML"),
        ];
        for (text, key) in cases {
            let file = d.join(GAINS_FILE);
            std::fs::write(&file, &text).unwrap();
            let e = apply(&cfg, &file).unwrap_err().to_string();
            let named = key == "TOML" || e.contains(&format!("`{key}`"));
            assert!(named && e.contains(&file.display().to_string()), "{key}: {e}");
        }
    }

    #[test]
    fn the_audit_trail_only_grows() {
        let file = dir("audit").join(AUDIT_FILE);
        append_audit(&file, "one\n").unwrap();
        append_audit(&file, "two\n").unwrap();
        assert_eq!(std::fs::read_to_string(&file).unwrap(), "one\ntwo\n");
    }
}
