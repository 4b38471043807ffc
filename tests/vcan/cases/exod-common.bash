# shellcheck shell=bash
# Shared by the cases that run exod itself on the CAN rig (11-13): exod ↔ vcan0 ↔ exo-rig-sim,
# with exo-logger recording and exoctl giving the operator's commands.
# `source "$(dirname "$0")/exod-common.bash"`. Not a case itself.
source "$(dirname "${BASH_SOURCE[0]}")/can-rig-common.bash"

EXOD="$EXO_BIN_DIR/exod"
EXOCTL="$EXO_BIN_DIR/exoctl"
LOGGER="$EXO_BIN_DIR/exo-logger"
for b in "$EXOD" "$EXOCTL" "$LOGGER"; do [ -x "$b" ] || vcan_fail "no $b (prebuild skipped?)"; done
EXOD_PREFIX=exocan
# exoctl waits this long for a reply: exod's bus thread answers within a cycle natively, but a
# TCG guest stalls for hundreds of ms.
if [ "${VCAN_MODE:-native}" = vm ]; then EXOCTL_TIMEOUT=20s; else EXOCTL_TIMEOUT=2s; fi

# exod_write_config FILE: the workspace's exod.toml (the same knee, gains and limits as
# `exod simulate`) on the CAN rig of can_write_config. In the VM the wall-clock period is
# CAN_PERIOD (10 ms) while the law steps 1 ms per cycle (loop.control_dt_s), as the lockstep
# emulator's knee does per SYNC; overruns are counted but do not stop the run (TCG stalls for
# tens of ms: the consecutive-overrun stop has its own tests), and commands may be older when
# exod takes them.
exod_write_config() {
    local cfg="$1"
    can_write_config "$VCAN_OUT/rig.toml"
    awk '/^\[rig\]/ { skip = 1; next } /^\[/ { skip = 0 } !skip' "$EXO_ROOT/config/exod.toml" |
        sed -e "s/^period_s = .*/period_s = $CAN_PERIOD\ncontrol_dt_s = $CAN_DT/" \
            -e "s/^prefix = .*/prefix = \"$EXOD_PREFIX\"/" >"$cfg"
    if [ "${VCAN_MODE:-native}" = vm ]; then
        sed -i -e 's/^overrun_limit = .*/overrun_limit = 1000000/' \
            -e 's/^command_max_age_s = .*/command_max_age_s = 2.0/' "$cfg"
    fi
    # The cases' exoctl runs as root, whose only group is root: give it the operator and engineer
    # roles (the shipped groups exo-operator/exo-engineer do not exist in the guest).
    sed -i -e 's/^operator = .*/operator = ["root"]/' -e 's/^engineer = .*/engineer = ["root"]/' "$cfg"
    # Motion on hardware needs an explicit enable: auto_start is false on a CAN rig.
    sed -e 's/^kind = "can"$/kind = "can"\nauto_start = false/' "$VCAN_OUT/rig.toml" >>"$cfg"
}

# exoctl_ ARGS...: exoctl for this exod.
exoctl_() { "$EXOCTL" --prefix "$EXOD_PREFIX" --timeout "$EXOCTL_TIMEOUT" "$@"; }

# exod_field EXPR: a field of `exoctl status --json` (Python expression on `s`), on stdout.
exod_field() {
    exoctl_ status --json 2>/dev/null | "$VCAN_PYTHON" -c 'import json, sys; s = json.load(sys.stdin); print('"$1"')'
}

# exod_wait_mode MODE SECS: until exod reports MODE (scaled timeout).
exod_wait_mode() {
    vcan_wait_for "$2" exod_mode_is "$1"
}
exod_mode_is() { [ "$(exod_field 's["mode"]')" = "$1" ]; }

LOGGER_PID="" EXOD_PID=""
# exod_start CFG: exo-logger recording into $VCAN_OUT/log, then exod (real-time: root in the
# guest) with --stats-json; waits until exod publishes (the CAN bring-up done).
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
}

# exod_stop: SIGTERM exod (controlled stop), then the logger; exports the recording to
# $VCAN_OUT/state.csv.
exod_stop() {
    local rc
    kill -TERM "$EXOD_PID" 2>/dev/null
    wait "$EXOD_PID"
    rc=$?
    EXOD_PID=""
    echo "--- exod (rc=$rc):"
    tail -n 4 "$VCAN_OUT/exod.out"
    tail -n 5 "$VCAN_OUT/exod.err"
    kill -TERM "$LOGGER_PID" 2>/dev/null
    wait "$LOGGER_PID"
    LOGGER_PID=""
    [ "$rc" -eq 0 ] || vcan_fail "exod exited with $rc"
    local file
    file="$(ls "$VCAN_OUT"/log/*.mcap | head -n 1)"
    [ -n "$file" ] || vcan_fail "exo-logger wrote no file"
    "$LOGGER" verify "$file" | tail -n 6
    "$LOGGER" export "$file" --csv "$VCAN_OUT/state.csv" || vcan_fail "exporting $file"
}
trap 'for p in $EXOD_PID $LOGGER_PID $SIM_PID; do kill -TERM "$p" 2>/dev/null; done' EXIT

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
