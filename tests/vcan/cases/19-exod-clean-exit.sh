#!/usr/bin/env bash
# A clean exit leaves every drive disabled (docs/safety.md): exod drives the knee along its
# trajectory and gets SIGTERM (systemctl stop) or SIGINT (Ctrl-C); against exo-rig-sim and
# against the independent Python drive (canopen_drive.py). On the capture: the stop ramp, then
# Disable voltage (201#00000000) until the drive's statusword shows Switch on disabled, then NMT
# Enter pre-operational to the drive and the encoder as exod's last frames; both nodes report
# pre-operational after it, and the drive ends disabled, not faulted, even once its heartbeat
# consumer has noticed that exod is gone. exod exits 0.
source "$(dirname "$0")/exod-common.bash"
BASE="$VCAN_OUT"
for backend in sim python; do
    for sig in TERM INT; do
        VCAN_OUT="$BASE/$backend-$sig"
        mkdir -p "$VCAN_OUT"
        echo "=== $backend, SIG$sig"
        if [ "$backend" = python ] && [ "${VCAN_MODE:-native}" = vm ]; then CAN_PERIOD=0.05; fi
        cfg="$VCAN_OUT/exod.toml"
        exod_write_config "$cfg"
        if [ "$backend" = sim ]; then can_start_sim --mode lockstep --plant-config "$cfg"; else py_start; fi
        exod_start "$cfg"
        exoctl_ enable || vcan_fail "enable refused"
        exod_wait_mode enabled 60 || vcan_fail "exod did not reach enabled"
        exoctl_ start-trajectory || vcan_fail "start-trajectory refused"
        exod_track_cycles 300
        signal_ns="$(date +%s%N)"
        exod_signal "$sig"
        [ "$EXOD_RC" -eq 0 ] || vcan_fail "exod exited with $EXOD_RC after SIG$sig"
        exod_rest_stop
        # Past the drive's heartbeat-consumer time: it has noticed that exod is gone.
        sleep "$(awk -v c="$CAN_CONSUMER" 'BEGIN { print 3 * c }')"
        if [ "$backend" = sim ]; then can_stop_sim; else py_stop; fi
        exod_check clean-exit "$VCAN_OUT" "$backend" "$signal_ns"
    done
done
