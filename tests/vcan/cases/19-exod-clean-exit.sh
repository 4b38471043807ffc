#!/usr/bin/env bash
# A clean exit leaves every drive disabled (docs/safety.md): exod drives the knee along its
# trajectory and gets SIGTERM (systemctl stop) or SIGINT (Ctrl-C); against exo-rig-sim and
# against the independent Python drive (canopen_drive.py). On the capture: the stop ramp, then
# Disable voltage (201#00000000) until the drive's statusword shows Switch on disabled, then NMT
# Enter pre-operational to the drive and the encoder as exod's last frames; both nodes report
# pre-operational after it, and the drive ends disabled, not faulted, even once its heartbeat
# consumer has noticed that exod is gone. exod exits 0. A run whose exod is no longer driving
# when the signal is due (a protective stop out of the VM's stalls) is run again, up to
# EXOD_ATTEMPTS times (exod_abandon_run); the last goes on to the signal and its checks.
source "$(dirname "$0")/exod-common.bash"
# Every run is checked; a failed one fails the case (not only the last run, as before).
failed=""
for backend in sim python; do
    for sig in TERM INT; do
        for attempt in $(seq "$EXOD_ATTEMPTS"); do
            exod_run_prepare "$backend" "$backend-$sig"
            # What follows the ramp is this case's subject (the ramp is case 12's and the daemon
            # tests').
            exod_short_stop_ramp "$cfg"
            backend_start "$backend"
            exod_start "$cfg"
            exod_drive
            # Running, the drive in Operation enabled, when the signal comes (300 cycles took
            # 30 s of each Python run in the VM; the exit, not the tracking, is the subject).
            exod_track_cycles 100
            if exod_mode_is enabled || ! exod_abandon_run "$backend" "$attempt"; then break; fi
        done
        signal_ns="$(date +%s%N)"
        exod_signal "$sig"
        [ "$EXOD_RC" -eq 0 ] || vcan_fail "exod exited with $EXOD_RC after SIG$sig"
        exod_rest_stop
        # Past the drive's heartbeat-consumer time: it has noticed that exod is gone.
        sleep "$(awk -v c="$CAN_CONSUMER" 'BEGIN { print 1.5 * c }')"
        backend_stop "$backend"
        exod_check clean-exit "$VCAN_OUT" "$backend" "$signal_ns" || failed="$failed $backend-$sig"
    done
done
[ -z "$failed" ] || vcan_fail "checks failed in:$failed"
