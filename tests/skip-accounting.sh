#!/usr/bin/env bash
# tests/skip-accounting.sh -- a check that did not run is counted as skipped, never as passed.
#
# 1. tests/vcan/run.sh's report (`run.sh --summarize`, the code every run ends with) on made-up
#    results: a case that exited 77 is listed as SKIP with the reason it printed and counted in
#    `vcan: N passed, M failed, K skipped`; a run with nothing passed fails.
# 2. vcan case 17 run natively (where it must not step the host's clock) exits 77 with a SKIP
#    line, so it can never pass there.
# 3. tests/systemd/verify.sh with no systemd-networkd to check against (EXO_NETWORKD pointing
#    nowhere) counts that check as skipped: `systemd: N passed, 0 failed, 1 skipped`.
# Prints PASS/FAIL per check and, last, `skip-accounting: N passed, M failed, 0 skipped`.
set -uo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
WORK="$(mktemp -d /tmp/exo-skip-accounting.XXXXXX)"
trap 'rm -rf "$WORK"' EXIT
PASSED=0 FAILED=0
check() {
    local name="$1"; shift
    if "$@" >"$WORK/out" 2>&1; then PASSED=$((PASSED + 1)); echo "PASS  $name"
    else FAILED=$((FAILED + 1)); echo "FAIL  $name"; sed 's/^/      | /' "$WORK/out" | tail -n 30; fi
}

# results DIR NAME:STATUS:RC...: a finished vcan run's out dir with these cases (run.sh
# classifies a case by its exit status RC).
results() {
    local dir="$1" c name status rc; shift
    mkdir -p "$dir"
    echo 0 >"$dir/inside.rc"
    : >"$dir/results.tsv"
    for c in "$@"; do
        IFS=: read -r name status rc <<<"$c"
        printf '%s\t%s\t%s\t1.0\n' "$name" "$status" "$rc" >>"$dir/results.tsv"
        case "$status" in
            SKIP) echo "SKIP: $name cannot run here" >"$dir/$name.log" ;;
            *) echo "log of $name" >"$dir/$name.log" ;;
        esac
    done
}
# summary DIR EXPECTED WANT_LINE WANT_RC: run.sh --summarize prints WANT_LINE last, exits WANT_RC.
summary() {
    local out rc
    out="$(bash "$HERE/vcan/run.sh" --summarize "$1" "$2" 2>&1)"; rc=$?
    echo "$out"
    [ "$(tail -n 1 <<<"$out")" = "$3" ] || { echo "last line is not: $3"; return 1; }
    [ "$rc" = "$4" ] || { echo "exit status $rc, not $4"; return 1; }
    [ -z "${5:-}" ] || grep -qF "$5" <<<"$out" || { echo "no line with: $5"; return 1; }
}
results "$WORK/mixed" 01-a:PASS:0 02-b:SKIP:77 03-c:FAIL:1
check "vcan: a pass, a skip and a failure are counted apart; the skip shows its reason" \
    summary "$WORK/mixed" 3 "vcan: 1 passed, 1 failed, 1 skipped" 1 "02-b cannot run here"
results "$WORK/ok" 01-a:PASS:0 02-b:SKIP:77
check "vcan: a pass and a skip: exit 0, the skip not counted as passed" \
    summary "$WORK/ok" 2 "vcan: 1 passed, 0 failed, 1 skipped" 0
results "$WORK/none" 02-b:SKIP:77
check "vcan: only skips: nothing passed, exit status 1" \
    summary "$WORK/none" 1 "vcan: 0 passed, 0 failed, 1 skipped" 1

case17() {
    local out rc
    out="$(VCAN_MODE=native VCAN_HELPERS="$HERE/vcan/helpers" EXO_BIN_DIR=/nonexistent VCAN_OUT="$WORK" \
        bash "$HERE/vcan/cases/17-exod-clock-jump.sh" 2>&1)"; rc=$?
    echo "$out"
    [ "$rc" = 77 ] && grep -q '^SKIP: steps the wall clock' <<<"$out"
}
check "vcan case 17 natively: exit 77 with its SKIP reason, before touching anything" case17

verify_skip() {
    local out
    out="$(EXO_NETWORKD=/nonexistent/systemd-networkd bash "$HERE/systemd/verify.sh" 2>&1)"
    echo "$out" | tail -n 20
    grep -q '^SKIP  networkd files: .*/nonexistent/systemd-networkd not installed' <<<"$out" &&
        tail -n 1 <<<"$out" | grep -Eq '^systemd: [1-9][0-9]* passed, 0 failed, 1 skipped$'
}
if [ "$(id -u)" = 0 ] && command -v systemd-analyze >/dev/null; then
    check "systemd/verify.sh without systemd-networkd: that check counted as skipped" verify_skip
else
    FAILED=$((FAILED + 1))
    echo "FAIL  systemd/verify.sh needs root and systemd-analyze (as in tests/run-all.sh)"
fi

echo "skip-accounting: $PASSED passed, $FAILED failed, 0 skipped"
[ "$FAILED" -eq 0 ] && [ "$PASSED" -gt 0 ]
