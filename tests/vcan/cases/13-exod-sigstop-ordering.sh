#!/usr/bin/env bash
# Safety case 10: exod frozen with SIGSTOP while it drives the knee. Nothing of exod runs, so
# the motor must be stopped by the drive itself: its heartbeat consumer (0x1016, armed by exod's
# bring-up) misses exod's heartbeat and faults the drive, well before systemd's watchdog
# (WatchdogSec= in systemd/exod.service) would even notice the hang. Measured on the capture:
# SIGSTOP -> the drive's EMCY / fault statusword, against the consumer time and WatchdogSec.
# After SIGCONT exod finds the drive faulted and latches it (and the stall as overruns); nothing
# restarts by itself: the drive stays in Fault, no torque is applied until an operator resets.
source "$(dirname "$0")/exod-common.bash"
# A consumer time the TCG guest can keep with exod's 0.1 s heartbeat (natively the default 0.3).
if [ "${VCAN_MODE:-native}" = vm ]; then CAN_CONSUMER=0.5; fi
cfg="$VCAN_OUT/exod.toml"
exod_write_config "$cfg"
watchdog_s="$(sed -n 's/^WatchdogSec=\([0-9.]*\)s$/\1/p' "$EXO_ROOT/systemd/exod.service")"
[ -n "$watchdog_s" ] || vcan_fail "no WatchdogSec=<N>s in systemd/exod.service"
can_start_sim --mode lockstep --plant-config "$cfg"
exod_start "$cfg"
exod_drive
exod_track_cycles 300
stopped_ns="$(date +%s%N)"
kill -STOP "$EXOD_PID"
# Hold it well past the watchdog time: the drive must already have stopped by then.
sleep "$(awk -v w="$watchdog_s" 'BEGIN { print 2 * w }')"
kill -CONT "$EXOD_PID"
exod_wait_mode fault 60 || vcan_fail "exod did not latch a fault after SIGCONT"
echo "faults after SIGCONT: $(exod_field 's["faults"]')"
exod_track_cycles 100
[ "$(exod_field 's["mode"]')" = fault ] || vcan_fail "the fault did not stay latched"
exod_stop
can_stop_sim
exod_check sigstop "$VCAN_OUT" "$CAN_PERIOD" "$stopped_ns" "$CAN_CONSUMER" "$watchdog_s"
