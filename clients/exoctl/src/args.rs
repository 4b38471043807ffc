//! Parsers for exoctl's arguments (used as clap `value_parser`s: a bad value is reported with
//! exit status 2 before anything is sent).

use std::time::Duration;

use exo_ipc_types::{GainId, ALL_JOINTS, MAX_GAINS_PER_COMMAND, MAX_JOINTS};

/// A joint index `0..MAX_JOINTS`, or `all` ([`ALL_JOINTS`]).
pub fn parse_joint(s: &str) -> Result<u8, String> {
    if s.eq_ignore_ascii_case("all") {
        return Ok(ALL_JOINTS);
    }
    match s.parse::<u8>() {
        Ok(j) if usize::from(j) < MAX_JOINTS => Ok(j),
        _ => Err(format!("joint must be 0..{} or 'all', got {s:?}", MAX_JOINTS - 1)),
    }
}

/// A joint index `0..MAX_JOINTS`, not `all`: for the commands that address one joint's law
/// (set-controller, set-gains), as exod requires.
pub fn parse_one_joint(s: &str) -> Result<u8, String> {
    if s.eq_ignore_ascii_case("all") {
        return Err("this command addresses one joint's law: give its index, not 'all'".into());
    }
    parse_joint(s)
}

/// `NAME=VALUE` with `NAME` a [`GainId`] name (case-insensitive, `-` = `_`) and `VALUE` a
/// finite number (`f64` syntax). NaN, infinities and overflowing literals are rejected.
pub fn parse_gain(s: &str) -> Result<(GainId, f64), String> {
    let (name, value) = s.split_once('=').ok_or_else(|| format!("expected NAME=VALUE (e.g. k1=18.5), got {s:?}"))?;
    let id = GainId::from_name(name.trim()).map_err(|_| {
        let known: Vec<&str> = GainId::ALL.iter().map(|g| g.name()).collect();
        format!("unknown gain {name:?}; known: {}", known.join(", "))
    })?;
    let v: f64 = value.trim().parse().map_err(|_| format!("{}: {value:?} is not a number", id.name()))?;
    if !v.is_finite() {
        return Err(format!("{}: {value:?} is not a finite number", id.name()));
    }
    Ok((id, v))
}

/// A finite number (`f64` syntax): NaN, infinities and overflowing literals are rejected.
pub fn parse_finite(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(format!("{s:?} is not a finite number")),
    }
}

/// Checks a whole gain list: 1..=8 entries, no gain twice.
pub fn check_gains(gains: &[(GainId, f64)]) -> Result<(), String> {
    if gains.is_empty() {
        return Err("no gains given".into());
    }
    if gains.len() > MAX_GAINS_PER_COMMAND {
        return Err(format!("at most {MAX_GAINS_PER_COMMAND} gains per command, got {}", gains.len()));
    }
    for (i, (id, _)) in gains.iter().enumerate() {
        if gains[..i].iter().any(|(other, _)| other == id) {
            return Err(format!("gain {} given twice", id.name()));
        }
    }
    Ok(())
}

/// A timeout: seconds (`2`, `1.5`, `2s`) or milliseconds (`500ms`), in (0, 3600] s.
pub fn parse_timeout(s: &str) -> Result<Duration, String> {
    let t = s.trim();
    let (num, scale) = if let Some(ms) = t.strip_suffix("ms") {
        (ms, 1e-3)
    } else if let Some(sec) = t.strip_suffix('s') {
        (sec, 1.0)
    } else {
        (t, 1.0)
    };
    let v: f64 = num.trim().parse().map_err(|_| format!("timeout must be like 2, 1.5s or 500ms, got {s:?}"))?;
    let secs = v * scale;
    if !secs.is_finite() || secs <= 0.0 || secs > 3600.0 {
        return Err(format!("timeout must be > 0 and at most 3600 s, got {s:?}"));
    }
    Ok(Duration::from_secs_f64(secs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joints_are_indices_or_all() {
        assert_eq!(parse_joint("0"), Ok(0));
        assert_eq!(parse_joint("5"), Ok(5));
        assert_eq!(parse_joint("ALL"), Ok(ALL_JOINTS));
        assert!(parse_joint("6").is_err());
        assert!(parse_joint("-1").is_err());
        assert!(parse_joint("knee").is_err());
        assert_eq!(parse_one_joint("3"), Ok(3));
        assert!(parse_one_joint("all").unwrap_err().contains("one joint"));
        assert!(parse_one_joint("6").is_err());
    }

    #[test]
    fn gains_must_be_known_names_with_finite_values() {
        assert_eq!(parse_gain("k1=18.5"), Ok((GainId::K1, 18.5)));
        assert_eq!(parse_gain("Surface-Omega-P=96"), Ok((GainId::SurfaceOmegaP, 96.0)));
        assert_eq!(parse_gain("kp2 = -1e2"), Ok((GainId::Kp2, -100.0)));
        for bad in ["k1=nan", "k1=NaN", "k1=inf", "k1=-infinity", "k1=1e999"] {
            let e = parse_gain(bad).unwrap_err();
            assert!(e.contains("not a finite number"), "{bad}: {e}");
        }
        assert!(parse_gain("k1=abc").unwrap_err().contains("not a number"));
        assert!(parse_gain("k1=").unwrap_err().contains("not a number"));
        assert!(parse_gain("k1").unwrap_err().contains("NAME=VALUE"));
        assert!(parse_gain("k9=1").unwrap_err().contains("unknown gain"));
    }

    #[test]
    fn gain_lists_are_checked_as_a_whole() {
        assert!(check_gains(&[(GainId::K1, 1.0), (GainId::K2, 2.0)]).is_ok());
        assert!(check_gains(&[]).is_err());
        assert!(check_gains(&[(GainId::K1, 1.0), (GainId::K1, 2.0)]).unwrap_err().contains("twice"));
        let nine: Vec<_> = GainId::ALL.iter().take(9).map(|g| (*g, 1.0)).collect();
        assert!(check_gains(&nine).unwrap_err().contains("at most 8"));
    }

    #[test]
    fn timeouts_accept_seconds_and_milliseconds() {
        assert_eq!(parse_timeout("2"), Ok(Duration::from_secs(2)));
        assert_eq!(parse_timeout("1.5s"), Ok(Duration::from_millis(1500)));
        assert_eq!(parse_timeout("500ms"), Ok(Duration::from_millis(500)));
        for bad in ["0", "-1", "nan", "inf", "x", "5000"] {
            assert!(parse_timeout(bad).is_err(), "{bad}");
        }
    }
}
