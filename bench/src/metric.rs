//! What every harness writes: its headline figures ([`Metric`], a value or `null` with the
//! reason), the details behind them and the environment, as `bench/out/<harness>.json`;
//! `exo-bench report` merges those into `bench/out/results.json`.

use crate::env::Environment;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// One headline figure.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Metric {
    /// The measured value; `None` (JSON `null`) when it could not be measured.
    pub value: Option<f64>,
    /// Unit ("ratio", "ns", "Hz", "x").
    pub unit: String,
    /// The goal as text (`"<= 1.10"`), from the issue; a benchmark never fails on it.
    pub goal: Option<String>,
    /// Why `value` is null, or a caveat that belongs next to it.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub reason: Option<String>,
}

impl Metric {
    /// A measured value.
    pub fn value(value: f64, unit: &str, goal: Option<&str>) -> Self {
        let value = value.is_finite().then_some(value);
        let reason = value.is_none().then(|| "the computation gave a non-finite number".to_owned());
        Metric { value, unit: unit.into(), goal: goal.map(str::to_owned), reason }
    }

    /// A value that may be missing, with the reason if it is.
    pub fn maybe(value: Option<f64>, unit: &str, goal: Option<&str>, reason_if_none: &str) -> Self {
        match value {
            Some(v) => Self::value(v, unit, goal),
            None => Self::missing(unit, goal, reason_if_none),
        }
    }

    /// A figure that could not be measured, and why.
    pub fn missing(unit: &str, goal: Option<&str>, reason: &str) -> Self {
        Metric { value: None, unit: unit.into(), goal: goal.map(str::to_owned), reason: Some(reason.into()) }
    }

    /// Whether the value meets the goal (`<= x` or `>= x`); `None` without a value or a goal.
    pub fn meets_goal(&self) -> Option<bool> {
        let v = self.value?;
        let goal = self.goal.as_deref()?.trim();
        let (op, rest) = if let Some(r) = goal.strip_prefix("<=") {
            ("<=", r)
        } else if let Some(r) = goal.strip_prefix(">=") {
            (">=", r)
        } else {
            return None;
        };
        let bound: f64 = rest.split_whitespace().next()?.parse().ok()?;
        Some(if op == "<=" { v <= bound } else { v >= bound })
    }
}

/// The file one harness writes.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HarnessOutput {
    /// Harness name (`wake`, `ipc`, ...).
    pub harness: String,
    /// The command that produced it.
    pub command: String,
    /// The environment (as JSON, so that `report` can read files of older layouts).
    pub env: serde_json::Value,
    /// Headline figures by key (the keys of `results.json`).
    pub metrics: BTreeMap<String, Metric>,
    /// Everything behind them.
    pub details: serde_json::Value,
}

impl HarnessOutput {
    /// A new output for `harness`.
    pub fn new(harness: &str, env: &Environment) -> Self {
        let command = std::env::args().collect::<Vec<_>>().join(" ");
        HarnessOutput {
            harness: harness.into(),
            command,
            env: serde_json::to_value(env).unwrap_or_default(),
            metrics: BTreeMap::new(),
            details: serde_json::Value::Null,
        }
    }

    /// Write as pretty JSON to `path` (directories created).
    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(path, serde_json::to_string_pretty(self)? + "\n")?;
        Ok(())
    }

    /// Print the headline figures, one line each.
    pub fn print(&self) {
        for (k, m) in &self.metrics {
            println!("{}", format_metric_line(k, m));
        }
    }
}

/// `key = value unit (goal ...)` or `key = null (reason)`.
pub fn format_metric_line(key: &str, m: &Metric) -> String {
    let goal = m.goal.as_deref().map(|g| format!("  goal {g}")).unwrap_or_default();
    match m.value {
        Some(v) => {
            let verdict = match m.meets_goal() {
                Some(true) => "  (meets goal)",
                Some(false) => "  (misses goal)",
                None => "",
            };
            let note = m.reason.as_deref().map(|r| format!("  [{r}]")).unwrap_or_default();
            format!("{key} = {} {}{goal}{verdict}{note}", format_value(v), m.unit)
        }
        None => format!("{key} = null{goal}  ({})", m.reason.as_deref().unwrap_or("not measured")),
    }
}

/// A number for people: ratios with 3 decimals, large figures without.
pub fn format_value(v: f64) -> String {
    if v.abs() >= 1000.0 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goals() {
        assert_eq!(Metric::value(1.05, "ratio", Some("<= 1.10")).meets_goal(), Some(true));
        assert_eq!(Metric::value(1.2, "ratio", Some("<= 1.10")).meets_goal(), Some(false));
        assert_eq!(Metric::value(30000.0, "Hz", Some(">= 20000")).meets_goal(), Some(true));
        assert_eq!(Metric::missing("ratio", Some("<= 1"), "no rig").meets_goal(), None);
        assert_eq!(Metric::value(f64::NAN, "x", None).value, None);
    }
}
