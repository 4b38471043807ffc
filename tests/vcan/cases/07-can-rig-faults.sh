#!/usr/bin/env bash
# (c) Each injected fault, one after the other in one lockstep run (simulated seconds; the loop
# resets and re-enables 100 cycles after each, explicitly): EMCY, statusword fault bit, TPDO
# drop beyond missing_pdo_limit, a node's heartbeat stop, silence of every node, and exod's own
# heartbeat stopping (the loop hangs: the drive's consumer faults it). Each is latched as the
# expected RigFault until reset_fault, and the first RPDO1 after its detection (and every one
# until the reset) commands zero torque / disable. Encoder freeze is not a CAN fault (exod's
# plausibility checks catch it) and bus-off has its own case (08).
source "$(dirname "$0")/can-rig-common.bash"
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim --mode lockstep \
    --inject emcy:node=1:at=0.3:code=0x2310 \
    --inject drive-fault:node=1:at=0.6 \
    --inject drop-pdo:node=2:at=0.9:for=0.03 \
    --inject stop-heartbeat:node=1:at=1.2:for=0.6 \
    --inject silent:at=2.2:for=0.05
hang_s=$(awk -v c="$CAN_CONSUMER" 'BEGIN { printf "%g", 2.5 * c }')
can_loop --cycles 2800 --enable-at 50 --reference hold --recover-after 100 --hang-at 2500 --hang-s "$hang_s" \
    || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
can_check faults "$VCAN_OUT" \
    "DriveFault { joint: 0, code: 8976 }" \
    "DriveFault { joint: 0, code: 0 }" \
    "SensorTimeout { joint: 0 }" \
    "HeartbeatTimeout { node: 1 }" \
    "SensorTimeout { joint: 0 }" \
    "DriveFault { joint: 0, code: 33072 }"
