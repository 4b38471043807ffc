# shellcheck shell=bash
# Shared by the cases that run exod itself on the CAN rig (11-13, 18-20): exod ↔ vcan0 ↔
# exo-rig-sim (or the Python drive), with exo-supervisor watching (a CAN rig moves only under a
# fresh supervisor heartbeat), exo-logger recording and exoctl giving the operator's commands.
# `source "$(dirname "$0")/exod-common.bash"`. Not a case itself.
source "$(dirname "${BASH_SOURCE[0]}")/can-rig-common.bash"

EXOD="$EXO_BIN_DIR/exod"
EXOCTL="$EXO_BIN_DIR/exoctl"
LOGGER="$EXO_BIN_DIR/exo-logger"
SUPERVISOR="$EXO_BIN_DIR/exo-supervisor"
for b in "$EXOD" "$EXOCTL" "$LOGGER" "$SUPERVISOR"; do [ -x "$b" ] || vcan_fail "no $b (prebuild skipped?)"; done
EXOD_PREFIX=exocan
# Under TCG on a busy host the guest stalls for seconds at a time (exod + exo-rig-sim +
# exo-supervisor + exo-logger on 2 vCPUs): node heartbeats and the drive's consumer of exod's
# get 5 s and 10 s there: the loop starts seconds after the bring-up when the host is loaded
# (case 13 sets its own consumer time).
if [ "${VCAN_MODE:-native}" = vm ]; then CAN_HB_TIMEOUT=5.0 CAN_CONSUMER=10.0; fi
# The supervisor's heartbeat timeout (exod allows at most 10 s) and its own deadline for exod's state in the VM, s: at host
# load 10-13 the guest ran ~10 % of real time and a heartbeat was 6.9 s old when exod looked (its
# loop's worst wake-up 3.0 s). The supervisor runs at SCHED_FIFO there too (RT, below exod).
VM_SUPERVISOR_S=10
# exoctl waits this long for a reply: exod's bus thread answers within a cycle natively, but a
# TCG guest stalls for hundreds of ms.
if [ "${VCAN_MODE:-native}" = vm ]; then EXOCTL_TIMEOUT=20s; else EXOCTL_TIMEOUT=2s; fi

# exod_write_config FILE: the workspace's exod.toml (the same knee, gains and limits as
# `exod simulate`) on the CAN rig of can_write_config. In the VM the wall-clock period is
# CAN_PERIOD (10 ms) while the law steps 1 ms per cycle (loop.control_dt_s), as the lockstep
# emulator's knee does per SYNC; overruns are counted but do not stop the run (TCG stalls for
# tens of ms: the consecutive-overrun stop has its own tests), and commands may be older when
# exod takes them; the supervisor's state deadline and exod's heartbeat timeout are stretched the
# same way (a TCG stall of either process must not look like a dead one). The supervisor is
# required (the default on a CAN rig), exod's run marker goes to the case's directory.
exod_write_config() {
    local cfg="$1"
    if [ "${VCAN_MODE:-native}" = vm ]; then
        # A sensor timeout after 1 s without a PDO in time (at least 20 cycles): a TCG guest on a
        # loaded host stalls exo-rig-sim (or the Python drive) for hundreds of ms, which must not
        # look like a dead encoder; case 12 drops the PDOs for longer than this.
        CAN_MISSING="$(awk -v p="$CAN_PERIOD" 'BEGIN { m = int(1.0 / p + 0.999); print (m > 20 ? m : 20) }')"
    fi
    can_write_config "$VCAN_OUT/rig.toml"
    awk '/^\[rig\]/ { skip = 1; next } /^\[/ { skip = 0 } !skip' "$EXO_ROOT/config/exod.toml" |
        sed -e "s/^period_s = .*/period_s = $CAN_PERIOD\ncontrol_dt_s = $CAN_DT/" \
            -e "s/^prefix = .*/prefix = \"$EXOD_PREFIX\"/" -e '/^require_supervisor = /d' \
            -e "s|^\\[paths\\]\$|[paths]\nstate_dir = \"$VCAN_OUT/state\"|" >"$cfg"
    if [ "${VCAN_MODE:-native}" = vm ]; then
        sed -i -e 's/^overrun_limit = .*/overrun_limit = 1000000/' \
            -e 's/^command_max_age_s = .*/command_max_age_s = 2.0/' \
            -e "s/^supervisor_timeout_s = .*/supervisor_timeout_s = $VM_SUPERVISOR_S/" "$cfg"
        printf '\n[supervisor]\ndeadline_ms = %d\n' "$((VM_SUPERVISOR_S * 1000))" >>"$cfg"
    fi
    # The cases' exoctl runs as root, whose only group is root: give it the operator and engineer
    # roles (the shipped groups exo-operator/exo-engineer do not exist in the guest).
    sed -i -e 's/^operator = .*/operator = ["root"]/' -e 's/^engineer = .*/engineer = ["root"]/' "$cfg"
    # Motion on hardware needs an explicit enable: auto_start is false on a CAN rig.
    sed -e 's/^kind = "can"$/kind = "can"\nauto_start = false/' "$VCAN_OUT/rig.toml" >>"$cfg"
}

# exoctl_ ARGS...: exoctl for this exod.
exoctl_() { "$EXOCTL" --prefix "$EXOD_PREFIX" --timeout "$EXOCTL_TIMEOUT" "$@"; }

# exod_drive: the operator enables (waiting until exod is enabled) and starts the trajectory.
exod_drive() {
    exoctl_ enable || vcan_fail "enable refused"
    exod_wait_mode enabled 60 || vcan_fail "exod did not reach enabled"
    exoctl_ start-trajectory || vcan_fail "start-trajectory refused"
}

# exod_field EXPR: a field of `exoctl status --json` (Python expression on `s`), on stdout.
exod_field() {
    exoctl_ status --json 2>/dev/null | "$VCAN_PYTHON" -c 'import json, sys; s = json.load(sys.stdin); print('"$1"')'
}

# exod_wait_mode MODE SECS: until exod reports MODE (scaled timeout).
exod_wait_mode() {
    vcan_wait_for "$2" exod_mode_is "$1"
}
exod_mode_is() { [ "$(exod_field 's["mode"]')" = "$1" ]; }

LOGGER_PID="" EXOD_PID="" SUP_PID=""
# exod_start CFG: exo-logger recording into $VCAN_OUT/log, then exod (real-time: root in the
# guest) with --stats-json and exo-supervisor; waits until exod publishes (the CAN bring-up
# done) and reports the supervisor fresh.
exod_start() {
    local cfg="$1"
    mkdir -p "$VCAN_OUT/log"
    "$LOGGER" record --dir "$VCAN_OUT/log" --prefix "$EXOD_PREFIX" --exod-config "$cfg" \
        >"$VCAN_OUT/logger.out" 2>&1 &
    LOGGER_PID=$!
    "$EXOD" run --config "$cfg" --stats-json "$VCAN_OUT/stats.json" >"$VCAN_OUT/exod.out" 2>"$VCAN_OUT/exod.err" &
    EXOD_PID=$!
    local limit; limit="$(vcan_scale 60)"
    local deadline=$((SECONDS + ${limit%.*}))
    until exoctl_ status >/dev/null 2>&1; do
        if ! kill -0 "$EXOD_PID" 2>/dev/null || [ "$SECONDS" -gt "$deadline" ]; then
            tail -n 20 "$VCAN_OUT/exod.out" "$VCAN_OUT/exod.err"
            vcan_fail "exod did not come up"
        fi
        sleep 0.5
    done
    "${RT[@]}" "$SUPERVISOR" run --config "$cfg" --prefix "$EXOD_PREFIX" >"$VCAN_OUT/supervisor.out" 2>&1 &
    SUP_PID=$!
    vcan_wait_for 60 exod_supervisor_is fresh ||
        { tail -n 5 "$VCAN_OUT/supervisor.out"; vcan_fail "exod never saw a fresh supervisor"; }
}
exod_supervisor_is() { [ "$(exod_field 's["supervisor"]["state"]')" = "$1" ]; }

# exod_supervisor_back CFG: what the operator does after a fault, before enabling again. A
# supervisor that latched on the fault too (the knee's reading jumps when the PDOs come back, the
# unpowered knee swings out of its envelope) keeps running and reports unhealthy for good: its
# latch lives in the process (no latch file here), so the operator restarts it, as `systemctl
# restart exo-supervisor` would. One that exod sees fresh is left alone. Motion waits until exod
# sees the new one fresh.
exod_supervisor_back() {
    if exod_supervisor_is fresh; then return 0; fi
    echo "exod sees the supervisor $(exod_field 's["supervisor"]["status"]') (its last words: $(grep -v '^$' "$VCAN_OUT/supervisor.out" | tail -n 1)): restarting it"
    kill -TERM "$SUP_PID" 2>/dev/null
    wait "$SUP_PID"
    "${RT[@]}" "$SUPERVISOR" run --config "$1" --prefix "$EXOD_PREFIX" >>"$VCAN_OUT/supervisor.out" 2>&1 &
    SUP_PID=$!
    vcan_wait_for 60 exod_supervisor_is fresh ||
        { tail -n 5 "$VCAN_OUT/supervisor.out"; vcan_fail "exod never saw the new supervisor fresh"; }
}

# exod_knee_at_rest SECS: the operator's wait after a cut, before the supervisor is brought back:
# the unpowered knee swings on its spring until friction stops it (in lockstep, at the VM's SYNC
# period, that is many wall seconds), and a supervisor started while it swings latches again on
# the swing. At rest: q and θ within 0.05° of the previous read for ten reads in a row while
# exod's cycles advance (each read is one `exoctl status`, tens of simulated ms apart).
exod_knee_at_rest() {
    KNEE_LAST="" KNEE_STILL=0
    vcan_wait_for "$1" exod_knee_still
}
exod_knee_still() {
    local now
    now="$(exod_field '"%d %.3f %.3f" % (s["sequence"], s["joints"][0].get("q", 1e9) * 57.29578, s["joints"][0].get("theta", 1e9) * 57.29578)')" ||
        return 1
    if [ -n "$KNEE_LAST" ] && awk -v a="$KNEE_LAST" -v b="$now" 'BEGIN {
        split(a, x, " "); split(b, y, " ")
        dq = x[2] - y[2]; dt = x[3] - y[3]
        exit !(y[1] > x[1] && dq * dq < 0.0025 && dt * dt < 0.0025)
    }'; then
        KNEE_STILL=$((KNEE_STILL + 1))
    else
        KNEE_STILL=0
    fi
    KNEE_LAST="$now"
    [ "$KNEE_STILL" -ge 10 ]
}

# exod_signal SIG: SIG to exod, waits for its exit; its status in EXOD_RC, its last words shown.
exod_signal() {
    kill "-$1" "$EXOD_PID" 2>/dev/null
    wait "$EXOD_PID"
    EXOD_RC=$?
    EXOD_PID=""
    echo "--- exod (SIG$1, rc=$EXOD_RC):"
    tail -n 4 "$VCAN_OUT/exod.out"
    tail -n 5 "$VCAN_OUT/exod.err"
}

# exod_stop: SIGTERM exod (controlled stop), then the supervisor and the logger; exports the
# recording to $VCAN_OUT/state.csv.
exod_stop() {
    exod_signal TERM
    kill -TERM "$SUP_PID" 2>/dev/null
    wait "$SUP_PID"
    SUP_PID=""
    kill -TERM "$LOGGER_PID" 2>/dev/null
    wait "$LOGGER_PID"
    LOGGER_PID=""
    [ "$EXOD_RC" -eq 0 ] || vcan_fail "exod exited with $EXOD_RC"
    local file
    file="$(ls "$VCAN_OUT"/log/*.mcap | head -n 1)"
    [ -n "$file" ] || vcan_fail "exo-logger wrote no file"
    "$LOGGER" verify "$file" | tail -n 6
    "$LOGGER" export "$file" --csv "$VCAN_OUT/state.csv" || vcan_fail "exporting $file"
}
# exod_rest_stop: the supervisor and the logger, after exod ended some other way.
exod_rest_stop() {
    for p in $SUP_PID $LOGGER_PID; do kill -TERM "$p" 2>/dev/null; wait "$p"; done
    SUP_PID="" LOGGER_PID=""
}

# The wall-clock period with the Python drive in the VM: Python under TCG on a loaded host (load
# 7-14 on 2 cores) answers a SYNC 20-110 ms later, so at 50 ms nearly every cycle missed the
# TPDOs' deadline and the sensor timeout stopped the run before the trajectory started (the
# control step stays 1 ms).
PY_VM_PERIOD=0.1
# One case, several runs against the two drives: exod_run_prepare BACKEND NAME gives the run its
# own directory $VCAN_OUT = $VCAN_BASE/NAME (config, captures, exod's state directory) and the
# loop period for BACKEND (sim: exo-rig-sim, python: canopen_drive.py, slower under TCG), and
# writes exod's config to $cfg; backend_start / backend_stop BACKEND start and stop that drive.
VCAN_BASE="$VCAN_OUT"
exod_run_prepare() {
    VCAN_OUT="$VCAN_BASE/$2"
    mkdir -p "$VCAN_OUT"
    echo "=== $2"
    if [ "$1" = python ] && [ "${VCAN_MODE:-native}" = vm ]; then CAN_PERIOD="$PY_VM_PERIOD"; fi
    cfg="$VCAN_OUT/exod.toml"
    exod_write_config "$cfg"
}
# exod_short_stop_ramp CFG: a 0.2 s stop ramp (200 law steps) instead of the shipped 2 s, for
# cases whose subject is not the ramp: at the VM's 100 ms periods for the Python drive the
# shipped ramp takes 200 s of wall time per run.
exod_short_stop_ramp() {
    sed -i 's/^stop_ramp_s = .*/stop_ramp_s = 0.2/' "$1"
    grep -q '^stop_ramp_s = 0.2$' "$1" || vcan_fail "no stop_ramp_s in $1 to shorten"
}
# exod_abandon_run BACKEND ATTEMPT: for cases whose subject is what follows a signal to a driving
# exod. Under TCG on a loaded host a stall of 100 ms and more can end the run in a protective stop
# before the signal (seen: over_speed after 111 overruns in 580 cycles, the law stepping on held
# readings); such a run tests nothing of what follows the signal. It is set aside (its directory
# kept as .attemptN, the reason printed) and the caller runs it again, up to EXOD_ATTEMPTS
# times; the last attempt goes on to the signal whatever its state, so its checks fail.
EXOD_ATTEMPTS=3
exod_abandon_run() {
    echo "attempt $2: exod is $(exod_field 's["mode"]') before the signal (faults $(exod_field 's["faults"]'), overruns $(exod_field 's["timing"]["overruns"]')): no test of what follows the signal"
    [ "$2" -lt "$EXOD_ATTEMPTS" ] || return 1
    exod_signal TERM
    exod_rest_stop
    backend_stop "$1"
    rm -rf "$VCAN_OUT.attempt$2"
    mv "$VCAN_OUT" "$VCAN_OUT.attempt$2"
}
backend_start() {
    if [ "$1" = sim ]; then can_start_sim --mode lockstep --plant-config "$cfg"; else py_start; fi
}
backend_stop() {
    if [ "$1" = sim ]; then can_stop_sim; else py_stop; fi
}
trap 'for p in $EXOD_PID $SUP_PID $LOGGER_PID $SIM_PID $PY_PID $REC_PID; do kill -TERM "$p" 2>/dev/null; done' EXIT

# exod_track_cycles N: waits until exod has run N cycles since now (scaled: VM cycles are
# slow), polling its state.
exod_track_cycles() {
    local want="$1" c0 c
    c0="$(exod_field 's["cycle"]')" || vcan_fail "no state from exod"
    while :; do
        kill -0 "$EXOD_PID" 2>/dev/null || vcan_fail "exod died"
        c="$(exod_field 's["cycle"]')" || c="$c0"
        [ $((c - c0)) -ge "$want" ] && break
        sleep 1
    done
}

# exod_check CHECK ARGS...: the checks of exod_check.py.
exod_check() {
    "$VCAN_PYTHON" "$CAN_CASES/exod_check.py" "$@"
}
