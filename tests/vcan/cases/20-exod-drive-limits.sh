#!/usr/bin/env bash
# The drive's own limits (docs/safety.md), against exo-rig-sim and the independent Python drive:
# bring-up writes and reads back max torque 0x6072 (here max_torque_nm = 0.2 N·m at the knee,
# 26 per mille, far below exod's torque_limit_nm of 15), 0x6007 = 3 (quick stop on a lost
# master), 0x605A = 2, 0x605E = 0.
# limit: along the trajectory exod commands more than 0.2 N·m (gravity alone needs that from 2.7°
#   on); the drive applies, and reports in its torque actual, 26 per mille at most.
# lost:  exod holds the knee, then is SIGKILLed: no Disable voltage, no NMT, its heartbeat stops.
#   The drive's consumer trips (EMCY 0x8130) and, as 0x6007 says, it quick-stops: Quick stop
#   active, then (0x605A = 2) Switch on disabled, no Fault; an SDO read of 0x6041 shows 0x0250.
#   A run whose exod no longer holds the knee when the kill is due (a protective stop out of the
#   VM's stalls) is run again, up to EXOD_ATTEMPTS times (exod_abandon_run).
source "$(dirname "$0")/exod-common.bash"
LIMIT_NM=0.2
LIMIT_PM=26
# exod_commands_above NM: exod's torque command on the knee exceeds NM now.
exod_commands_above() {
    [ "$(exod_field 'int(abs(s["joints"][0]["torque_command"]) > '"$1"')')" = 1 ]
}
# start_run: a run's config (the drive's limit, a short stop ramp: the stop at the end is not
# this case's subject), the backend and exod.
start_run() {
    exod_run_prepare "$backend" "$backend-$run"
    sed -i "s/^encoder_zero_offset = \(.*\)/encoder_zero_offset = \1\nmax_torque_nm = $LIMIT_NM/" "$cfg"
    grep -q "^max_torque_nm = $LIMIT_NM" "$cfg" || vcan_fail "no max_torque_nm in $cfg"
    exod_short_stop_ramp "$cfg"
    backend_start "$backend"
    exod_start "$cfg"
}
# Every run is checked; a failed one fails the case (not only the last run, as before).
failed=""
for backend in sim python; do
    for run in limit lost; do
        if [ "$run" = limit ]; then
            start_run
            exod_drive
            # Until exod asks for more than the drive may give (gravity needs it from 2.7°: in
            # the VM within ~100-400 cycles of the bring-up), then long enough for the drive to
            # answer in its torque actual: 1500 fixed cycles took 150 s of the Python run.
            vcan_wait_for 300 exod_commands_above "$LIMIT_NM" || vcan_fail "exod never commanded more than $LIMIT_NM N·m"
            exod_track_cycles 100
            exod_signal TERM
            [ "$EXOD_RC" -eq 0 ] || vcan_fail "exod exited with $EXOD_RC"
            exod_rest_stop
            backend_stop "$backend"
            exod_check drive-limit "$VCAN_OUT" "$backend" "$LIMIT_PM" || failed="$failed $backend-$run"
            continue
        fi
        for attempt in $(seq "$EXOD_ATTEMPTS"); do
            start_run
            exoctl_ enable || vcan_fail "enable refused"
            exod_wait_mode enabled 60 || vcan_fail "exod did not reach enabled"
            exod_track_cycles 300
            if exod_mode_is enabled || ! exod_abandon_run "$backend" "$attempt"; then break; fi
        done
        kill_ns="$(date +%s%N)"
        exod_signal KILL
        exod_rest_stop
        # The consumer trips after its time; the quick stop ends after the drive's ramp.
        vcan_wait_for 30 grep -q "^([0-9.]*) $VCAN_IF 081#3081" "$VCAN_OUT/bus.log" ||
            vcan_fail "no EMCY 0x8130 from the drive after exod was killed"
        vcan_sleep 0.5
        cansend "$VCAN_IF" 601#4041600000000000
        vcan_wait_for 10 grep -q "581#4B416000" "$VCAN_OUT/bus.log" || vcan_fail "no answer to the SDO read of 0x6041"
        backend_stop "$backend"
        exod_check lost-master "$VCAN_OUT" "$backend" "$kill_ns" || failed="$failed $backend-$run"
    done
done
[ -z "$failed" ] || vcan_fail "checks failed in:$failed"
