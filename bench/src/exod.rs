//! Driving `exod`: temporary configurations (CPU, prefix, number of joints) derived from
//! `config/exod.toml`, a run with `--stats-json`, and reading that file back.

use crate::stats::Percentiles;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// What to change in the base configuration.
#[derive(Clone, Debug, Default)]
pub struct ConfigEdit {
    /// `[loop] cpu`.
    pub cpu: Option<usize>,
    /// `[loop] housekeeping_cpus` (exod's other threads; must leave out `cpu`).
    pub housekeeping_cpus: Option<Vec<usize>>,
    /// `[loop] priority`.
    pub priority: Option<u8>,
    /// `[ipc] prefix` (a benchmark never shares the production `exo/...` services).
    pub prefix: Option<String>,
    /// `[paths] runtime_dir` (a benchmark's exod never uses /run/exo on the build machine).
    pub runtime_dir: Option<PathBuf>,
    /// Number of identical `[[joint]]` tables (copies of the first one).
    pub joints: Option<usize>,
    /// `[loop] period_s`.
    pub period_s: Option<f64>,
    /// `[loop] overrun_limit`.
    pub overrun_limit: Option<u32>,
    /// Drive the CAN rig: `[rig] kind = "can"`, `auto_start = false`, and this `[rig.can]`.
    pub can_rig: Option<toml::Table>,
}

impl ConfigEdit {
    /// An edit that puts exod into `domain` (its prefix and runtime directory); keep `domain`
    /// alive while exod runs (an isolated domain's directory goes with it).
    pub fn in_domain(domain: &exo_ipc_types::domain::Domain) -> ConfigEdit {
        ConfigEdit {
            prefix: Some(domain.ns().prefix().to_owned()),
            runtime_dir: Some(domain.runtime_dir().to_owned()),
            ..ConfigEdit::default()
        }
    }
}

/// A domain of its own for one benchmark run (see `Domain::isolated`).
pub fn bench_domain(label: &str) -> exo_ipc_types::domain::Domain {
    exo_ipc_types::domain::Domain::isolated(&format!("bench-{label}"))
}

/// The base configuration text with `edit` applied (TOML re-serialised; comments dropped).
pub fn edited_config(base: &str, edit: &ConfigEdit) -> Result<String> {
    let mut t: toml::Table = toml::from_str(base).context("the base exod config is not valid TOML")?;
    {
        let lp = t.get_mut("loop").and_then(|v| v.as_table_mut()).context("no [loop] table")?;
        if let Some(cpu) = edit.cpu {
            lp.insert("cpu".into(), toml::Value::Integer(cpu as i64));
        }
        if let Some(cpus) = &edit.housekeeping_cpus {
            let list = cpus.iter().map(|&c| toml::Value::Integer(c as i64)).collect();
            lp.insert("housekeeping_cpus".into(), toml::Value::Array(list));
        }
        if let Some(p) = edit.priority {
            lp.insert("priority".into(), toml::Value::Integer(i64::from(p)));
        }
        if let Some(p) = edit.period_s {
            lp.insert("period_s".into(), toml::Value::Float(p));
        }
        if let Some(n) = edit.overrun_limit {
            lp.insert("overrun_limit".into(), toml::Value::Integer(i64::from(n)));
        }
    }
    if let Some(can) = &edit.can_rig {
        let rig = t.get_mut("rig").and_then(|v| v.as_table_mut()).context("no [rig] table")?;
        rig.insert("kind".into(), toml::Value::String("can".into()));
        rig.insert("auto_start".into(), toml::Value::Boolean(false));
        rig.insert("can".into(), toml::Value::Table(can.clone()));
    }
    if let Some(prefix) = &edit.prefix {
        let ipc = t.get_mut("ipc").and_then(|v| v.as_table_mut()).context("no [ipc] table")?;
        ipc.insert("prefix".into(), toml::Value::String(prefix.clone()));
    }
    if let Some(dir) = &edit.runtime_dir {
        let paths = t.entry("paths").or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let Some(paths) = paths.as_table_mut() {
            paths.insert("runtime_dir".into(), toml::Value::String(dir.display().to_string()));
        }
    }
    if let Some(n) = edit.joints {
        let joints = t.get_mut("joint").and_then(|v| v.as_array_mut()).context("no [[joint]] table")?;
        let Some(first) = joints.first().cloned() else { bail!("no [[joint]] table") };
        joints.clear();
        for i in 0..n {
            let mut j = first.clone();
            if let Some(tab) = j.as_table_mut() {
                if let Some(name) = tab.get("name").and_then(|v| v.as_str()).map(str::to_owned) {
                    tab.insert("name".into(), toml::Value::String(format!("{name}{i}")));
                }
            }
            joints.push(j);
        }
    }
    toml::to_string(&t).context("cannot serialise the edited config")
}

/// Write `base` with `edit` applied to `out`.
pub fn write_config(base: &Path, edit: &ConfigEdit, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(base).with_context(|| format!("cannot read {}", base.display()))?;
    let edited = edited_config(&text, edit)?;
    std::fs::write(out, edited).with_context(|| format!("cannot write {}", out.display()))
}

/// The figures `exod run --stats-json` writes (the fields this harness uses; others are kept
/// in [`ExodStats::raw`]).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ExodStats {
    /// Cycles run.
    #[serde(default)]
    pub cycles: u64,
    /// Cycles that overran their period.
    #[serde(default)]
    pub overruns: u64,
    /// Wake-up latency after warm-up, ns.
    #[serde(default)]
    pub wake_latency_ns: Percentiles,
    /// Wake-to-hand-over time after warm-up, ns.
    #[serde(default)]
    pub compute_ns: Percentiles,
    /// Heap allocations of the control thread after warm-up.
    #[serde(default)]
    pub allocations_in_loop: u64,
    /// Minor page faults of the control thread after warm-up.
    #[serde(default)]
    pub minor_faults_in_loop: u64,
    /// RMS tracking error, degrees.
    #[serde(default)]
    pub rms_error_deg: f64,
    /// Whether exod ran without RT privileges.
    #[serde(default)]
    pub no_rt: bool,
    /// The whole file as exod wrote it.
    #[serde(skip_deserializing, default)]
    pub raw: serde_json::Value,
}

/// Read a `--stats-json` file.
pub fn read_stats(path: &Path) -> Result<ExodStats> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let raw: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let mut s: ExodStats =
        serde_json::from_value(raw.clone()).with_context(|| format!("{}: unexpected fields", path.display()))?;
    s.raw = raw;
    Ok(s)
}

/// One `exod run` to start.
#[derive(Clone, Debug)]
pub struct ExodRun {
    /// The exod binary.
    pub bin: PathBuf,
    /// The configuration file.
    pub config: PathBuf,
    /// `--duration`, s.
    pub duration_s: f64,
    /// `--stats-json` target.
    pub stats: PathBuf,
    /// stdout+stderr of exod go here.
    pub log: PathBuf,
    /// Pass `--no-rt`.
    pub no_rt: bool,
}

impl ExodRun {
    /// Start exod (returns at once).
    pub fn spawn(&self) -> Result<Child> {
        let _ = std::fs::remove_file(&self.stats);
        let log = std::fs::File::create(&self.log).with_context(|| format!("cannot create {}", self.log.display()))?;
        let mut cmd = Command::new(&self.bin);
        cmd.arg("run")
            .arg("--config")
            .arg(&self.config)
            .arg("--duration")
            .arg(format!("{}", self.duration_s))
            .arg("--stats-json")
            .arg(&self.stats)
            .env("RUST_LIB_BACKTRACE", "0")
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log);
        if self.no_rt {
            cmd.arg("--no-rt");
        }
        cmd.spawn().with_context(|| format!("cannot start {}", self.bin.display()))
    }

    /// Wait for a started exod and read its statistics.
    pub fn finish(&self, mut child: Child) -> Result<ExodStats> {
        let status = child.wait()?;
        if !status.success() {
            let tail = std::fs::read_to_string(&self.log).unwrap_or_default();
            let tail: Vec<&str> = tail.lines().rev().take(8).collect();
            bail!(
                "exod exited with {status}; last lines of {}:\n{}",
                self.log.display(),
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            );
        }
        read_stats(&self.stats)
    }

    /// Run to completion.
    pub fn run(&self) -> Result<ExodStats> {
        let child = self.spawn()?;
        self.finish(child)
    }
}

/// A service prefix unique to this process and `label` (e.g. `exobench/1234/wake`).
pub fn bench_prefix(label: &str) -> String {
    format!("exobench/{}/{label}", std::process::id())
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "[loop]\ncpu = 1\npriority = 80\n[ipc]\nprefix = \"exo\"\n\
[[joint]]\nname = \"knee\"\n[joint.model]\nstiffness = 1.0\n";

    #[test]
    fn edits_cpu_prefix_and_joints() {
        let edit =
            ConfigEdit { cpu: Some(0), prefix: Some("exobench/x".into()), joints: Some(3), ..Default::default() };
        let out = edited_config(BASE, &edit).unwrap();
        let t: toml::Table = toml::from_str(&out).unwrap();
        assert_eq!(t["loop"]["cpu"].as_integer(), Some(0));
        assert_eq!(t["loop"]["priority"].as_integer(), Some(80));
        assert_eq!(t["ipc"]["prefix"].as_str(), Some("exobench/x"));
        let j = t["joint"].as_array().unwrap();
        assert_eq!(j.len(), 3);
        assert_eq!(j[2]["name"].as_str(), Some("knee2"));
        assert_eq!(j[1]["model"]["stiffness"].as_float(), Some(1.0));
    }

    #[test]
    fn the_shipped_config_can_be_edited_and_still_loads() {
        let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../config/exod.toml")).unwrap();
        let edit = ConfigEdit {
            cpu: Some(0),
            housekeeping_cpus: Some(vec![1]),
            priority: Some(80),
            prefix: Some("exobench/t".into()),
            runtime_dir: Some("/dev/shm/exobench-t".into()),
            joints: Some(6),
            ..Default::default()
        };
        let text = edited_config(&base, &edit).unwrap();
        let c = exo_daemon::config::Config::parse(&text, "edited.toml").unwrap();
        assert_eq!(c.joints.len(), 6);
        assert_eq!(c.control_loop.cpu, 0);
        assert_eq!(c.paths.runtime_dir, Some("/dev/shm/exobench-t".into()));
    }
}
