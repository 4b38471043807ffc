//! Timed fault injection for the emulated rig: `KIND[:key=value]...`, e.g.
//! `drop-pdo:node=2:at=2.0:for=0.05`. Times are simulated seconds (`at`, `for`): in lockstep
//! they advance by one period per SYNC, in real-time mode with the wall clock.
//!
//! | kind | keys | effect |
//! | --- | --- | --- |
//! | `drop-pdo` | `node`, `pdo` (1 or 2; default all), `at`, `for` | the node sends no TPDO |
//! | `freeze-encoder` | `node` (default: every encoder), `at`, `for` | the joint encoder value stops changing |
//! | `emcy` | `node` (default: first drive), `code` (default 0x2310), `at` | one EMCY frame (the drive's state is unchanged) |
//! | `drive-fault` | `node` (default: first drive), `code` (default 0x2310), `emcy` (0/1, default 0), `at` | the drive goes to Fault (statusword fault bit), torque off; with `emcy=1` also an EMCY |
//! | `stop-heartbeat` | `node` (default: every node), `at`, `for` | no heartbeats |
//! | `silent` | `node` (default: every node), `at`, `for` | the node sends nothing at all (it still receives) |
//! | `bus-off` | `at`, `for` | an error frame CAN_ERR_BUSOFF at `at`, CAN_ERR_RESTARTED after `for` |
//!
//! Without `for`, a window lasts to the end.

/// What is injected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InjectKind {
    /// No TPDOs (all, or only number `pdo`).
    DropPdo,
    /// The joint encoder value is frozen.
    FreezeEncoder,
    /// One EMCY.
    Emcy,
    /// The drive faults.
    DriveFault,
    /// No heartbeats.
    StopHeartbeat,
    /// Nothing sent.
    Silent,
    /// Bus-off error frame, restart after the window.
    BusOff,
}

/// One injection.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Injection {
    /// What.
    pub kind: InjectKind,
    /// Which node (`None`: the kind's default).
    pub node: Option<u8>,
    /// Which PDO (`drop-pdo` only).
    pub pdo: Option<u8>,
    /// Start, simulated s.
    pub at: f64,
    /// Length, simulated s (`None`: to the end).
    pub duration: Option<f64>,
    /// EMCY / fault error code.
    pub code: u16,
    /// `drive-fault`: also send an EMCY.
    pub emcy: bool,
}

impl Injection {
    /// Whether simulated time `t` is inside this injection's window.
    pub fn active(&self, t: f64) -> bool {
        t >= self.at && self.duration.is_none_or(|d| t < self.at + d)
    }

    /// Whether this injection concerns `node` (no node given: every node).
    pub fn concerns(&self, node: u8) -> bool {
        self.node.is_none_or(|n| n == node)
    }

    /// Parses `KIND[:key=value]...`.
    pub fn parse(spec: &str) -> Result<Self, String> {
        let mut parts = spec.split(':');
        let kind = match parts.next().unwrap_or("") {
            "drop-pdo" => InjectKind::DropPdo,
            "freeze-encoder" => InjectKind::FreezeEncoder,
            "emcy" => InjectKind::Emcy,
            "drive-fault" => InjectKind::DriveFault,
            "stop-heartbeat" => InjectKind::StopHeartbeat,
            "silent" => InjectKind::Silent,
            "bus-off" => InjectKind::BusOff,
            other => {
                return Err(format!(
                    "{spec:?}: unknown kind {other:?} (drop-pdo, freeze-encoder, emcy, drive-fault, stop-heartbeat, silent, bus-off)"
                ))
            }
        };
        let mut inj = Injection { kind, node: None, pdo: None, at: 0.0, duration: None, code: 0x2310, emcy: false };
        for p in parts {
            let (k, v) = p.split_once('=').ok_or_else(|| format!("{spec:?}: {p:?} is not key=value"))?;
            let num = |v: &str| -> Result<f64, String> {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite() && *x >= 0.0)
                    .ok_or_else(|| format!("{spec:?}: {k}={v} is not a time >= 0"))
            };
            let int = |v: &str| -> Result<u32, String> {
                let r = match v.strip_prefix("0x").or_else(|| v.strip_prefix("0X")) {
                    Some(h) => u32::from_str_radix(h, 16),
                    None => v.parse::<u32>(),
                };
                r.map_err(|_| format!("{spec:?}: {k}={v} is not an integer"))
            };
            match k {
                "at" => inj.at = num(v)?,
                "for" => inj.duration = Some(num(v)?),
                "node" => {
                    let n = int(v)?;
                    if !(1..=127).contains(&n) {
                        return Err(format!("{spec:?}: node={v} is not a node id"));
                    }
                    inj.node = Some(n as u8);
                }
                "pdo" if kind == InjectKind::DropPdo => {
                    let n = int(v)?;
                    if !(1..=2).contains(&n) {
                        return Err(format!("{spec:?}: pdo={v} must be 1 or 2"));
                    }
                    inj.pdo = Some(n as u8);
                }
                "code" if matches!(kind, InjectKind::Emcy | InjectKind::DriveFault) => {
                    inj.code = u16::try_from(int(v)?).map_err(|_| format!("{spec:?}: code={v} is not a u16"))?
                }
                "emcy" if kind == InjectKind::DriveFault => inj.emcy = int(v)? != 0,
                _ => return Err(format!("{spec:?}: key {k:?} does not apply to this kind")),
            }
        }
        Ok(inj)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse() {
        let i = Injection::parse("drop-pdo:node=2:at=2.0:for=0.05").unwrap();
        assert_eq!((i.kind, i.node, i.at, i.duration), (InjectKind::DropPdo, Some(2), 2.0, Some(0.05)));
        assert!(i.active(2.0) && i.active(2.049) && !i.active(2.05) && !i.active(1.9));
        let i = Injection::parse("freeze-encoder:at=3").unwrap();
        assert!(i.active(1e9) && i.concerns(5));
        let i = Injection::parse("drive-fault:at=4:code=0x4310:emcy=1").unwrap();
        assert_eq!((i.code, i.emcy), (0x4310, true));
        assert_eq!(Injection::parse("emcy:at=4").unwrap().code, 0x2310);
        assert!(Injection::parse("stop-heartbeat:node=1:at=5").is_ok());
        assert!(Injection::parse("silent:at=6").is_ok());
        assert!(Injection::parse("bus-off:at=7:for=0.5").is_ok());
        for bad in
            ["nope:at=1", "emcy:at=-1", "emcy:pdo=1", "drop-pdo:pdo=3", "silent:node=0", "emcy:at", "emcy:code=0x1FFFF"]
        {
            assert!(Injection::parse(bad).is_err(), "{bad}");
        }
    }
}
