//! Timed fault injection for the emulated rig: `KIND[:key=value]...`, e.g.
//! `drop-pdo:node=2:at=2.0:for=0.05`. Times are simulated seconds (`at`, `for`): in lockstep
//! they advance by one period per SYNC, in real-time mode with the wall clock. `at` counts from
//! power-on, or with `enable=N` (any kind) from the first drive's N-th entry into Operation
//! enabled: a fault "2 s into the N-th drive" whatever time the operator took before it.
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
//! | `error-warning` | `at`, `for`, `tx` (default 96), `rx` (default 0) | an error frame CAN_ERR_CRTL (TX or RX warning, by which counter is ≥ 96) with the counters in data 6/7 (CAN_ERR_CNT) at `at`; back to error-active (counters 0) after `for` |
//! | `error-passive` | `at`, `for`, `tx` (default 128), `rx` (default 0) | the same with the TX/RX passive bits (counter ≥ 128) |
//! | `lossy` | `node` (default: every node), `pdo` (1 or 2; default all), `at`, `for`, `drop` (probability, default 0.05), `seed` (default 1) | each TPDO is dropped with probability `drop`, from a deterministic generator per injection (the same seed gives the same losses) |
//! | `delay-pdo` | `node`, `pdo`, `at`, `for`, `by` (s, default 0.0008) | the TPDOs go out `by` seconds of the emulator's clock (the wall clock on vcan) after their SYNC instead of at once |
//!
//! Without `for`, a window lasts to the end.
//!
//! `delay-pdo` delays by time, not by SYNCs, in lockstep too: a late frame is what a loaded or
//! disturbed bus produces, and what the master's deadline (`sync_deadline_fraction`) is there
//! for. Below the deadline the frame still counts for its cycle (only the latency grows);
//! beyond it the cycle misses it and the next cycle's drain counts it late.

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
    /// Error-warning error frame, error-active after the window.
    ErrorWarning,
    /// Error-passive error frame, error-active after the window.
    ErrorPassive,
    /// Each TPDO dropped with a probability.
    Lossy,
    /// TPDOs sent late.
    DelayPdo,
    /// The joint encoder slipped on its shaft: its reading is off by `slip_deg` (a
    /// disagreement with the motor encoder the spring cannot explain).
    SlipEncoder,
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
    /// Start, simulated s (from power-on, or from the N-th enable with `after_enable`).
    pub at: f64,
    /// `enable=N`: `at` counts from the first drive's N-th entry into Operation enabled.
    pub after_enable: Option<u32>,
    /// Length, simulated s (`None`: to the end).
    pub duration: Option<f64>,
    /// EMCY / fault error code.
    pub code: u16,
    /// `drive-fault`: also send an EMCY.
    pub emcy: bool,
    /// `error-warning` / `error-passive`: the TX error counter reported in data\[6\].
    pub tx_errors: u8,
    /// `error-warning` / `error-passive`: the RX error counter reported in data\[7\].
    pub rx_errors: u8,
    /// `lossy`: the probability of dropping each TPDO, 0..=1.
    pub drop: f64,
    /// `lossy`: the generator's seed.
    pub seed: u64,
    /// `delay-pdo`: the delay, s.
    pub delay_s: f64,
    /// `slip-encoder`: the offset of the joint encoder's reading, degrees.
    pub slip_deg: f64,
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
            "error-warning" => InjectKind::ErrorWarning,
            "error-passive" => InjectKind::ErrorPassive,
            "lossy" => InjectKind::Lossy,
            "delay-pdo" => InjectKind::DelayPdo,
            "slip-encoder" => InjectKind::SlipEncoder,
            other => {
                return Err(format!(
                    "{spec:?}: unknown kind {other:?} (drop-pdo, freeze-encoder, emcy, drive-fault, stop-heartbeat, silent, bus-off, error-warning, error-passive, lossy, delay-pdo, slip-encoder)"
                ))
            }
        };
        let mut inj = Injection {
            kind,
            node: None,
            pdo: None,
            at: 0.0,
            after_enable: None,
            duration: None,
            code: 0x2310,
            emcy: false,
            tx_errors: if kind == InjectKind::ErrorPassive { 128 } else { 96 },
            rx_errors: 0,
            drop: 0.05,
            seed: 1,
            delay_s: 0.0008,
            slip_deg: 15.0,
        };
        let pdo_kind = matches!(kind, InjectKind::DropPdo | InjectKind::Lossy | InjectKind::DelayPdo);
        let counter_kind = matches!(kind, InjectKind::ErrorWarning | InjectKind::ErrorPassive);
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
                "enable" => {
                    let n = int(v)?;
                    if n == 0 {
                        return Err(format!("{spec:?}: enable={v} must be 1 or more (the N-th enable)"));
                    }
                    inj.after_enable = Some(n);
                }
                "node" => {
                    let n = int(v)?;
                    if !(1..=127).contains(&n) {
                        return Err(format!("{spec:?}: node={v} is not a node id"));
                    }
                    inj.node = Some(n as u8);
                }
                "pdo" if pdo_kind => {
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
                "tx" | "rx" if counter_kind => {
                    let n = u8::try_from(int(v)?).map_err(|_| format!("{spec:?}: {k}={v} is not a counter 0..=255"))?;
                    if k == "tx" {
                        inj.tx_errors = n;
                    } else {
                        inj.rx_errors = n;
                    }
                }
                "drop" if kind == InjectKind::Lossy => {
                    inj.drop = v
                        .parse::<f64>()
                        .ok()
                        .filter(|p| (0.0..=1.0).contains(p))
                        .ok_or_else(|| format!("{spec:?}: drop={v} is not a probability in 0..=1"))?
                }
                "seed" if kind == InjectKind::Lossy => {
                    inj.seed = v.parse::<u64>().map_err(|_| format!("{spec:?}: seed={v} is not an integer"))?
                }
                "by" if kind == InjectKind::DelayPdo => {
                    inj.delay_s = num(v)?;
                    if inj.delay_s > 10.0 {
                        return Err(format!("{spec:?}: by={v} must be at most 10 s"));
                    }
                }
                "deg" if kind == InjectKind::SlipEncoder => {
                    inj.slip_deg = v
                        .parse::<f64>()
                        .ok()
                        .filter(|d| d.is_finite() && d.abs() <= 360.0)
                        .ok_or_else(|| format!("{spec:?}: deg={v} is not an angle within ±360°"))?
                }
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
        let i = Injection::parse("drive-fault:enable=2:at=1.5").unwrap();
        assert_eq!((i.after_enable, i.at), (Some(2), 1.5));
        assert!(Injection::parse("drive-fault:enable=0:at=1").is_err());
        let i = Injection::parse("freeze-encoder:at=3").unwrap();
        assert!(i.active(1e9) && i.concerns(5));
        let i = Injection::parse("drive-fault:at=4:code=0x4310:emcy=1").unwrap();
        assert_eq!((i.code, i.emcy), (0x4310, true));
        assert_eq!(Injection::parse("emcy:at=4").unwrap().code, 0x2310);
        assert!(Injection::parse("stop-heartbeat:node=1:at=5").is_ok());
        assert!(Injection::parse("silent:at=6").is_ok());
        assert!(Injection::parse("bus-off:at=7:for=0.5").is_ok());
        let i = Injection::parse("error-warning:at=1").unwrap();
        assert_eq!((i.kind, i.tx_errors, i.rx_errors), (InjectKind::ErrorWarning, 96, 0));
        let i = Injection::parse("error-passive:at=1:for=0.2:rx=130:tx=5").unwrap();
        assert_eq!((i.kind, i.tx_errors, i.rx_errors, i.duration), (InjectKind::ErrorPassive, 5, 130, Some(0.2)));
        let i = Injection::parse("lossy:node=1:at=0.5:for=2:drop=0.05:seed=7").unwrap();
        assert_eq!((i.kind, i.node, i.drop, i.seed), (InjectKind::Lossy, Some(1), 0.05, 7));
        assert_eq!(Injection::parse("lossy:pdo=2").unwrap().pdo, Some(2));
        let i = Injection::parse("delay-pdo:node=2:at=0.1:by=0.0008").unwrap();
        assert_eq!((i.kind, i.delay_s), (InjectKind::DelayPdo, 0.0008));
        let i = Injection::parse("slip-encoder:node=2:at=8:deg=-12.5").unwrap();
        assert_eq!((i.kind, i.node, i.slip_deg), (InjectKind::SlipEncoder, Some(2), -12.5));
        assert_eq!(Injection::parse("slip-encoder:at=1").unwrap().slip_deg, 15.0);
        for bad in [
            "nope:at=1",
            "emcy:at=-1",
            "emcy:pdo=1",
            "drop-pdo:pdo=3",
            "silent:node=0",
            "emcy:at",
            "emcy:code=0x1FFFF",
            "lossy:drop=1.5",
            "lossy:drop=-0.1",
            "lossy:drop=nan",
            "lossy:seed=x",
            "delay-pdo:by=-1",
            "delay-pdo:by=11",
            "slip-encoder:deg=400",
            "slip-encoder:deg=nan",
            "emcy:deg=3",
            "error-warning:tx=256",
            "error-passive:drop=0.5",
            "emcy:by=1",
        ] {
            assert!(Injection::parse(bad).is_err(), "{bad}");
        }
    }
}
