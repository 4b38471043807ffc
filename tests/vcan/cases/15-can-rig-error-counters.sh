#!/usr/bin/env bash
# Case 12 of docs/safety.md (rising error counters), as vcan allows it: exo-rig-sim writes a
# controller-problem error frame with the counters in data 6/7 (CAN_ERR_CRTL | CAN_ERR_CNT) on
# vcan0, first error-warning (TX counter 100) at 0.3 s, then error-passive (TX 130, RX 5) at
# 0.8 s. The warning is counted (stats.error_warnings) and the drive stays enabled and driven;
# error-passive latches BusError (exod's fault code 5), the RPDO1 of its detection cycle and
# every later one is Disable voltage / zero torque; the counters' maxima are reported.
source "$(dirname "$0")/can-rig-common.bash"
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim --mode lockstep --inject error-warning:at=0.3:tx=100 --inject error-passive:at=0.8:tx=130:rx=5
can_loop --cycles 1200 --enable-at 50 --reference hold || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
can_check error-counters "$VCAN_OUT" 130 5
