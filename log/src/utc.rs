//! UTC timestamps for log texts and file names, without a date library: the wall clock
//! appears in exo only there (and in received-frame timestamps).

/// Civil date (year, month 1..=12, day 1..=31) of `days` since 1970-01-01 (Howard Hinnant's
/// `civil_from_days`, proleptic Gregorian).
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

struct Utc {
    year: i64,
    month: u32,
    day: u32,
    hour: u64,
    minute: u64,
    second: u64,
    millis: u64,
}

fn utc(unix_ns: u64) -> Utc {
    let secs = unix_ns / 1_000_000_000;
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let (year, month, day) = civil_from_days(days);
    Utc {
        year,
        month,
        day,
        hour: rem / 3600,
        minute: rem % 3600 / 60,
        second: rem % 60,
        millis: unix_ns % 1_000_000_000 / 1_000_000,
    }
}

/// RFC 3339 UTC time with milliseconds, e.g. `2025-03-01T12:34:56.789Z`.
pub fn utc_rfc3339(unix_ns: u64) -> String {
    let t = utc(unix_ns);
    format!("{:04}-{:02}-{:02}T{:02}:{:02}:{:02}.{:03}Z", t.year, t.month, t.day, t.hour, t.minute, t.second, t.millis)
}

/// Compact UTC time for file names, e.g. `20250301T123456Z`.
pub fn utc_compact(unix_ns: u64) -> String {
    let t = utc(unix_ns);
    format!("{:04}{:02}{:02}T{:02}{:02}{:02}Z", t.year, t.month, t.day, t.hour, t.minute, t.second)
}

/// CLOCK_REALTIME now as [`utc_rfc3339`].
pub fn now_rfc3339() -> String {
    let ns = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    utc_rfc3339(ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_formatting_matches_known_dates() {
        assert_eq!(utc_rfc3339(0), "1970-01-01T00:00:00.000Z");
        // 2000-02-29 (leap day) 12:00:00.5
        assert_eq!(utc_rfc3339(951_825_600_500_000_000), "2000-02-29T12:00:00.500Z");
        // 2024-12-31 23:59:59
        assert_eq!(utc_compact(1_735_689_599_000_000_000), "20241231T235959Z");
        assert_eq!(utc_compact(1_735_689_600_000_000_000), "20250101T000000Z");
    }
}
