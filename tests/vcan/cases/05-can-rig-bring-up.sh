#!/usr/bin/env bash
# (a) CanRig brings up exo-rig-sim (CiA 402 drive node 1, CiA 406 encoder node 2) over vcan:
# the NMT/SDO sequence checked frame by frame in a candump -L capture against the wire contract
# written out in can_check.py, every SDO answered without abort, both nodes Operational; then
# 300 cycles without set_enabled(true): every RPDO1 is Disable voltage with zero torque and the
# drive never leaves Switch on disabled.
source "$(dirname "$0")/can-rig-common.bash"
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim
can_loop --cycles 300 --enable-at 0 || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
hb_ms=$(awk -v s="$CAN_HB_PERIOD" 'BEGIN { printf "%d", s * 1000 + 0.5 }')
consumer_ms=$(awk -v s="$CAN_CONSUMER" 'BEGIN { printf "%d", s * 1000 + 0.5 }')
can_check bring-up "$VCAN_OUT" "$hb_ms" "$consumer_ms"
