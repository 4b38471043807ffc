//! State samples to CSV: `exo-logger export FILE --csv OUT`.
//!
//! One row per sample: `t_s` (seconds since the file's first sample, from exod's monotonic
//! time), `seq`, `monotonic_ns`, `mode`, `fault_bits`, then per joint `jN_q, jN_theta, jN_q_r,
//! jN_e1, jN_torque, jN_s, jN_x2_hat, jN_x4_hat, jN_z0_hat, jN_z1_hat, jN_eta0_hat, jN_tracking`
//! (SI: rad, rad/s, N·m; `NaN` where the value was not finite, which the log leaves out of its
//! message; `tracking` is 1 while the joint follows its
//! trajectory, the samples an experiment is scored on). Columns for the largest joint count in
//! the file; a sample with fewer joints leaves its extra cells empty.

use std::io::{self, Write};

use crate::verify::Contents;

/// The per-joint column names, after the `jN_` prefix.
pub const JOINT_COLUMNS: [&str; 12] =
    ["q", "theta", "q_r", "e1", "torque", "s", "x2_hat", "x4_hat", "z0_hat", "z1_hat", "eta0_hat", "tracking"];

/// Writes the CSV of `c`'s state samples to `out`; returns the number of rows.
pub fn write_csv(c: &Contents, out: &mut dyn Write) -> io::Result<u64> {
    let joints = c.states.iter().map(|s| s.state.joints.len()).max().unwrap_or(0);
    let mut header = String::from("t_s,seq,monotonic_ns,mode,fault_bits");
    for j in 0..joints {
        for col in JOINT_COLUMNS {
            header.push_str(&format!(",j{j}_{col}"));
        }
    }
    writeln!(out, "{header}")?;
    let t0 = c.states.first().map(|s| s.state.monotonic_ns).unwrap_or(0);
    let mut rows = 0;
    let mut line = String::with_capacity(512);
    for rec in &c.states {
        let s = &rec.state;
        line.clear();
        let t = s.monotonic_ns.wrapping_sub(t0) as i64 as f64 / 1e9;
        line.push_str(&format!("{t},{},{},{},{}", s.sequence, s.monotonic_ns, s.mode, s.fault_bits));
        for j in 0..joints {
            match s.joints.get(j) {
                Some(js) => {
                    for v in [
                        js.q.0,
                        js.theta.0,
                        js.q_r.0,
                        js.e1.0,
                        js.torque_command.0,
                        js.s.0,
                        js.x2_hat.0,
                        js.x4_hat.0,
                        js.z0_hat.0,
                        js.z1_hat.0,
                        js.eta0_hat.0,
                    ] {
                        line.push_str(&format!(",{v}"));
                    }
                    line.push_str(if js.trajectory_active { ",1" } else { ",0" });
                }
                None => line.push_str(&",".repeat(JOINT_COLUMNS.len())),
            }
        }
        writeln!(out, "{line}")?;
        rows += 1;
    }
    out.flush()?;
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::verify::StateRecord;
    use exo_client_common::json::StateJson;
    use exo_ipc_types::StateSample;

    #[test]
    fn a_value_that_was_not_finite_is_nan_in_its_cell() {
        let mut s = StateSample::new();
        s.joint_count = 1;
        s.joints[0].theta = f64::INFINITY;
        s.joints[0].q = 0.5;
        let text = serde_json::to_vec(&StateJson::from(&s)).unwrap();
        let state: StateJson = serde_json::from_slice(&text).unwrap();
        let c = Contents { states: vec![StateRecord { log_time: 0, publish_time: 0, state }], ..Contents::default() };
        let mut out = Vec::new();
        assert_eq!(write_csv(&c, &mut out).unwrap(), 1);
        let csv = String::from_utf8(out).unwrap();
        let mut lines = csv.lines().map(|l| l.split(',').collect::<Vec<_>>());
        let (header, row) = (lines.next().unwrap(), lines.next().unwrap());
        let cell = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
        assert_eq!((cell("j0_q"), cell("j0_theta")), ("0.5", "NaN"));
    }
}
