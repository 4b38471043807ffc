# shellcheck shell=bash
# Shared by the CAN rig cases (05-09, 14-16): `source "$(dirname "$0")/can-rig-common.bash"`.
# Not a case itself (the runner only runs cases/*.sh).
source "$VCAN_HELPERS/lib.sh"

CAN_CASES="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
SIM="$EXO_BIN_DIR/exo-rig-sim"
LOOP="$EXO_BIN_DIR/examples/can_closed_loop"
[ -x "$SIM" ] || vcan_fail "no $SIM (prebuild hook prebuild.d/can-rig.sh)"
[ -x "$LOOP" ] || vcan_fail "no $LOOP (prebuild hook prebuild.d/can-rig.sh)"

# Loop period: 1 kHz natively; under QEMU/TCG (~13x slower, and jittery: the simulator answers
# SYNC in ~3-5 ms on average there, with stalls of up to ~200 ms when the host is busy) 10 ms,
# a 90 % deadline and 20 missing cycles in a row before a sensor fault. The simulator runs in lockstep with a 1 ms plant
# period either way, so the control problem is the same.
if [ "${VCAN_MODE:-native}" = vm ]; then
    CAN_PERIOD="${CAN_PERIOD:-0.01}"
    CAN_DEADLINE=0.9
    CAN_MISSING=20
    CAN_HB_PERIOD=0.1
    CAN_HB_TIMEOUT=1.0
    CAN_CONSUMER=1.0
    CAN_SDO_TIMEOUT=2.0
    CAN_BOOT=20.0
    CAN_SHUTDOWN=5.0
else
    CAN_PERIOD="${CAN_PERIOD:-0.001}"
    CAN_DEADLINE=0.8
    CAN_MISSING=3
    CAN_HB_PERIOD=0.05
    CAN_HB_TIMEOUT=0.3
    CAN_CONSUMER=0.3
    CAN_SDO_TIMEOUT=0.5
    CAN_BOOT=5.0
    CAN_SHUTDOWN=0.5
fi
CAN_DT=0.001
# Real-time priorities when we can have them (root in the guest): less jitter, same logic.
RT=()
if command -v chrt >/dev/null 2>&1 && chrt -f 10 true 2>/dev/null; then
    RT=(chrt -f 50)
fi

# The joint encoder's counts per revolution: config/exod.toml's [plant.encoders] (14 bits), so that
# the CAN rig and `exod simulate` see the same quantisation.
CAN_ENCODER_COUNTS=16384
# can_write_config FILE: the [rig.can] section both sides use.
can_write_config() {
    cat >"$1" <<TOML
# written by $(basename "$0") (VCAN_MODE=${VCAN_MODE:-native})
[rig]
kind = "can"

[rig.can]
interface = "$VCAN_IF"
master_node_id = 127
master_heartbeat_period_s = $CAN_HB_PERIOD
node_heartbeat_period_s = $CAN_HB_PERIOD
heartbeat_timeout_s = $CAN_HB_TIMEOUT
drive_heartbeat_consumer_timeout_s = $CAN_CONSUMER
sync_deadline_fraction = $CAN_DEADLINE
missing_pdo_limit = $CAN_MISSING
sdo_timeout_s = $CAN_SDO_TIMEOUT
sdo_retries = 2
boot_timeout_s = $CAN_BOOT
fault_reset_timeout_s = $CAN_HB_TIMEOUT
nmt_reset = "communication"
shutdown_timeout_s = $CAN_SHUTDOWN

[[rig.can.joint]]
drive_node = 1
encoder_node = 2
motor_increments_per_rev = 4096
gear_ratio = 30.0
pulley_ratio = 1.0
rated_torque_mnm = 250
encoder_counts_per_rev = $CAN_ENCODER_COUNTS
encoder_zero_offset = 1000
TOML
}

SIM_PID=""
# can_start_sim ARGS...: exo-rig-sim in the background, recording to $VCAN_OUT/bus.log; waits
# until its sockets are bound.
can_start_sim() {
    rm -f "$VCAN_OUT/sim.ready"
    "${RT[@]}" "$SIM" --interface "$VCAN_IF" --can-config "$VCAN_OUT/rig.toml" --period "$CAN_DT" \
        --record "$VCAN_OUT/bus.log" --summary "$VCAN_OUT/sim.json" --ready-file "$VCAN_OUT/sim.ready" \
        --verbose "$@" 2>"$VCAN_OUT/sim.err" &
    SIM_PID=$!
    vcan_wait_for 20 test -e "$VCAN_OUT/sim.ready" || { cat "$VCAN_OUT/sim.err"; vcan_fail "exo-rig-sim did not start"; }
}

# can_stop_sim: SIGTERM, wait, show its last words.
can_stop_sim() {
    [ -n "$SIM_PID" ] || return 0
    kill -TERM "$SIM_PID" 2>/dev/null
    wait "$SIM_PID"
    local rc=$?
    SIM_PID=""
    echo "--- exo-rig-sim (rc=$rc), last lines:"
    tail -n 5 "$VCAN_OUT/sim.err"
    [ "$rc" -eq 0 ] || vcan_fail "exo-rig-sim exited with $rc"
}
PY_PID="" REC_PID=""
py_ended() { ! kill -0 "$PY_PID" 2>/dev/null; }
# py_start ARGS...: the independent Python drive and encoder (canopen_drive.py) with candump
# recording every frame into $VCAN_OUT/bus.log; waits until both are listening. Its encoder has
# the rig config's resolution (without it, its 17-bit default read as 14 bits showed the knee 8×
# off: encoder disagreement and over-speed at the first cycles of case 18).
py_start() {
    rm -f "$VCAN_OUT/py.ready"
    "$VCAN_PYTHON" "$CAN_CASES/canopen_drive.py" --if "$VCAN_IF" --ready "$VCAN_OUT/py.ready" \
        --summary "$VCAN_OUT/py.json" --dt "$CAN_DT" --encoder-counts "$CAN_ENCODER_COUNTS" "$@" >"$VCAN_OUT/py.out" 2>&1 &
    PY_PID=$!
    vcan_wait_for 60 test -e "$VCAN_OUT/py.ready" || { cat "$VCAN_OUT/py.out"; vcan_fail "canopen_drive.py did not start"; }
    local before; before="$(vcan_rx_count "$VCAN_IF")"
    candump -L "$VCAN_IF" >"$VCAN_OUT/bus.log" 2>"$VCAN_OUT/candump.err" &
    REC_PID=$!
    vcan_wait_receivers "$VCAN_IF" "$before" 10 || vcan_fail "candump did not bind"
}

# py_stop: the Python drive (it writes py.json) and the recorder. A drive that does not end on
# SIGTERM fails the case at once instead of holding it to the harness's timeout.
py_stop() {
    kill -TERM "$REC_PID" "$PY_PID" 2>/dev/null
    if ! vcan_wait_for 60 py_ended; then
        kill -KILL "$PY_PID" 2>/dev/null
        wait "$PY_PID"
        tail -n 5 "$VCAN_OUT/py.out"
        vcan_fail "canopen_drive.py did not end within $(vcan_scale 60) s of SIGTERM"
    fi
    wait "$PY_PID"
    wait "$REC_PID"
    PY_PID="" REC_PID=""
    echo "--- canopen_drive.py:"
    tail -n 3 "$VCAN_OUT/py.out"
}
trap 'for p in $SIM_PID $PY_PID $REC_PID; do kill -TERM "$p" 2>/dev/null; done' EXIT

# can_loop ARGS...: the closed-loop example with the config, period and control step.
can_loop() {
    "${RT[@]}" "$LOOP" --config "$VCAN_OUT/rig.toml" --period "$CAN_PERIOD" --control-dt "$CAN_DT" \
        --json "$VCAN_OUT/loop.json" "$@"
}

# can_check CHECK ARGS...: the capture/report checks in can_check.py (stdlib only).
can_check() {
    "$VCAN_PYTHON" "$CAN_CASES/can_check.py" "$@"
}
