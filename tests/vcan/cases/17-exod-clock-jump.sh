#!/usr/bin/env bash
# Safety case 21 (wall-clock jumps): exod times its loop, its timeouts and the supervisor's
# heartbeat only on CLOCK_MONOTONIC, so stepping the wall clock (an NTP step, an operator's
# `date -s`) changes nothing. exod runs on the simulated rig with auto_start, exo-supervisor
# beats and watches it, exo-logger records; the wall clock is stepped +1 h, then -2 h, then
# restored. Checks: no fault bit at any time (in particular no supervisor-lost, no protective
# stop, no overrun stop), the mode stays enabled, the cycles keep counting across each step,
# and the recording's sequences are contiguous. Runs in the guest: the VM is the one place where
# changing the wall clock harms nobody.
source "$VCAN_HELPERS/lib.sh"
# Natively this would step the host's clock: skipped (exit 77, counted as skipped by run.sh).
[ "${VCAN_MODE:-native}" = vm ] || [ "${EXO_ALLOW_CLOCK_STEP:-0}" = 1 ] ||
    vcan_skip "steps the wall clock; only in the VM (or with EXO_ALLOW_CLOCK_STEP=1)"
EXOD="$EXO_BIN_DIR/exod" EXOCTL="$EXO_BIN_DIR/exoctl" LOGGER="$EXO_BIN_DIR/exo-logger"
SUPERVISOR="$EXO_BIN_DIR/exo-supervisor"
for b in "$EXOD" "$EXOCTL" "$LOGGER" "$SUPERVISOR"; do [ -x "$b" ] || vcan_fail "no $b (prebuild skipped?)"; done
PREFIX=exoclock
if [ "${VCAN_MODE:-native}" = vm ]; then TIMEOUT=20s; else TIMEOUT=2s; fi
cfg="$VCAN_OUT/exod.toml"
# The shipped config with auto_start (the sim rig). The loop's own timing is not under test here
# (a loaded host, or the TCG guest, stalls it for tens of ms even at SCHED_FIFO): overruns are
# counted but must not stop the run, so a fault bit can only come from the clock steps. What a
# step would do to a loop timed on the wall clock is checked on the counts instead: +1 h would be
# 3.6 million missed periods at once, -2 h a sleep of two hours (no cycles). In the guest the
# supervisor's state deadline and the heartbeat and command timeouts are stretched for TCG.
sed -e "s/^prefix = .*/prefix = \"$PREFIX\"/" -e 's/^overrun_limit = .*/overrun_limit = 1000000/' \
    -e "s|^\\[paths\\]\$|[paths]\nstate_dir = \"$VCAN_OUT/state\"|" "$EXO_ROOT/config/exod.toml" >"$cfg"
if [ "${VCAN_MODE:-native}" = vm ]; then
    # As in exod-common.bash (VM_SUPERVISOR_S): a guest on a loaded host runs at ~10 % of real
    # time, a heartbeat was seen 6.9 s old there.
    sed -i -e 's/^supervisor_timeout_s = .*/supervisor_timeout_s = 10.0/' \
        -e 's/^command_max_age_s = .*/command_max_age_s = 2.0/' "$cfg"
    deadline_ms=10000
else
    deadline_ms=500
fi
printf '\n[supervisor]\ndeadline_ms = %s\nlatch_file = "%s"\n' "$deadline_ms" "$VCAN_OUT/latch" >>"$cfg"
grep -q '^auto_start = true' "$cfg" || vcan_fail "the shipped config has no auto_start = true"

exoctl_() { "$EXOCTL" --prefix "$PREFIX" --timeout "$TIMEOUT" "$@"; }
field() { exoctl_ status --json 2>/dev/null | "$VCAN_PYTHON" -c 'import json, sys; s = json.load(sys.stdin); print('"$1"')'; }

EXOD_PID="" LOGGER_PID="" SUP_PID="" CLOCK0_NS="$(date +%s%N)" MONO0="$(cut -d' ' -f1 /proc/uptime)"
restore_clock() {
    # Back to where the wall clock would be without the steps (uptime is monotonic).
    local now_mono; now_mono="$(cut -d' ' -f1 /proc/uptime)"
    date -s "@$(awk -v c="$CLOCK0_NS" -v a="$MONO0" -v b="$now_mono" 'BEGIN { printf "%.3f", c / 1e9 + (b - a) }')" >/dev/null
}
trap 'restore_clock; for p in $EXOD_PID $SUP_PID $LOGGER_PID; do kill -TERM "$p" 2>/dev/null; done' EXIT

mkdir -p "$VCAN_OUT/log"
"$LOGGER" record --dir "$VCAN_OUT/log" --prefix "$PREFIX" --exod-config "$cfg" >"$VCAN_OUT/logger.out" 2>&1 &
LOGGER_PID=$!
"$EXOD" run --config "$cfg" --stats-json "$VCAN_OUT/stats.json" >"$VCAN_OUT/exod.out" 2>"$VCAN_OUT/exod.err" &
EXOD_PID=$!
vcan_wait_for 60 bash -c '"$0" --prefix "$1" --timeout "$2" status >/dev/null 2>&1' "$EXOCTL" "$PREFIX" "$TIMEOUT" ||
    { tail -n 20 "$VCAN_OUT/exod.err"; vcan_fail "exod did not come up"; }
# SCHED_FIFO below exod when we can have it (root in the guest): a starved supervisor is not
# what this case is about.
RT=()
if command -v chrt >/dev/null 2>&1 && chrt -f 10 true 2>/dev/null; then RT=(chrt -f 50); fi
"${RT[@]}" "$SUPERVISOR" run --config "$cfg" --prefix "$PREFIX" >"$VCAN_OUT/supervisor.out" 2>&1 &
SUP_PID=$!

# cycles_advance N: waits until exod has run N more cycles, checking all along that it is
# enabled and fault-free; sets CYCLE and OVERRUNS to what it reached.
CYCLE=0 OVERRUNS=0
cycles_advance() {
    local want="$1" c0 c mode faults o
    c0="$(field 's["cycle"]')" || vcan_fail "no state from exod"
    while :; do
        kill -0 "$EXOD_PID" 2>/dev/null || vcan_fail "exod died"
        kill -0 "$SUP_PID" 2>/dev/null || vcan_fail "exo-supervisor died"
        read -r c mode faults o < <(field 's["cycle"], s["mode"], s["fault_bits"], s["timing"]["overruns"]')
        [ -n "${c:-}" ] || vcan_fail "no state from exod"
        [ "$mode" = enabled ] || vcan_fail "mode $mode at cycle $c (fault bits $faults)"
        [ "$faults" = 0 ] || vcan_fail "fault bits $faults at cycle $c"
        if [ $((c - c0)) -ge "$want" ]; then
            CYCLE=$c OVERRUNS=$o
            return
        fi
        sleep 0.5
    done
}
# step WHAT: steps the wall clock by WHAT (a `date -s` expression) and checks the loop's counts
# across the step.
step() {
    local c0="$CYCLE" o0="$OVERRUNS"
    date -s "$1" >/dev/null || vcan_fail "cannot step the wall clock by $1"
    echo "stepped $1: wall clock now $(date -Is)"
    cycles_advance 500
    echo "after $1: cycle $c0 -> $CYCLE, missed periods $o0 -> $OVERRUNS"
    [ $((OVERRUNS - o0)) -lt 1000000 ] || vcan_fail "the step by $1 counted as missed periods: the loop is on the wall clock"
}

cycles_advance 500
echo "before the steps: cycle $CYCLE, missed periods $OVERRUNS, wall clock $(date -Is)"
# The supervisor watching before the steps (exod's supervisor-lost is armed by a fresh heartbeat).
supervisor_fresh() { [ "$(field 's["supervisor"]["state"]')" = fresh ]; }
vcan_wait_for 60 supervisor_fresh || vcan_fail "exod never saw a fresh supervisor"
step '+1 hour'
step '-2 hours'
restore_clock
echo "restored: $(date -Is)"
cycles_advance 200
echo "after the restore: cycle $CYCLE"
[ ! -s "$VCAN_OUT/latch" ] || vcan_fail "the supervisor latched: $(cat "$VCAN_OUT/latch")"

# exod first: while it ramps down it still wants the supervisor's heartbeat.
kill -TERM "$EXOD_PID"; wait "$EXOD_PID"; rc=$?; EXOD_PID=""
kill -TERM "$SUP_PID"; wait "$SUP_PID"; SUP_PID=""
kill -TERM "$LOGGER_PID"; wait "$LOGGER_PID"; LOGGER_PID=""
tail -n 3 "$VCAN_OUT/exod.out"; cat "$VCAN_OUT/exod.err"; tail -n 5 "$VCAN_OUT/supervisor.out"
[ "$rc" -eq 0 ] || vcan_fail "exod exited $rc"
grep -q '"fault_bits": 0' "$VCAN_OUT/stats.json" || vcan_fail "faults at exit: $(cat "$VCAN_OUT/stats.json")"
file="$(ls "$VCAN_OUT"/log/*.mcap | head -n 1)"
[ -n "$file" ] || vcan_fail "exo-logger wrote no file"
"$LOGGER" verify "$file" | tee "$VCAN_OUT/verify.txt" | tail -n 6
grep -q 'lost samples: 0' "$VCAN_OUT/verify.txt" || vcan_fail "the recording lost samples"
grep -q 'sequence check: 0 gaps' "$VCAN_OUT/verify.txt" || vcan_fail "the recording has sequence gaps"
echo "wall clock +1 h / -2 h: no fault, cycles continued, supervisor heartbeat unaffected: OK"
