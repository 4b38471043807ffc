#!/usr/bin/env bash
# Case 14 of docs/safety.md: a share of the drive's and encoder's frames lost. Two lockstep runs:
# (a) exo-rig-sim drops each TPDO with probability 5 % (deterministic, seed 1) over a
#     closed-loop sine: every loss is counted as a missing TPDO of its cycle, the reading holds
#     the last good value, no fault, and the knee still follows (RMS < 1°);
# (b) 90 % loss from 0.5 s on: missing_pdo_limit misses in a row of one TPDO latch
#     SensorTimeout, and the RPDO1 of the detecting cycle and every later one is safe.
# Natively missing_pdo_limit is raised from 3 to 6 for run (a): with i.i.d. losses of 5 % per
# TPDO, 3 in a row of one of the three TPDOs happen about every 2.7 s at 1 kHz (3 x 0.05^3 per
# cycle), which is the sensor timeout doing its job, not what (a) is about. In the VM the limit
# is 20 anyway.
source "$(dirname "$0")/can-rig-common.bash"
base="$VCAN_OUT"

VCAN_OUT="$base/five-percent"
mkdir -p "$VCAN_OUT"
missing_default="$CAN_MISSING"
[ "$CAN_MISSING" -lt 6 ] && CAN_MISSING=6
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim --mode lockstep --inject lossy:at=0.1:drop=0.05:seed=1
can_loop --cycles 2000 --enable-at 50 --reference sine || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
can_check lossy "$VCAN_OUT" "$CAN_PERIOD" "${VCAN_MODE:-native}" || vcan_fail "5 % loss"

VCAN_OUT="$base/heavy"
mkdir -p "$VCAN_OUT"
CAN_MISSING="$missing_default"
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim --mode lockstep --inject lossy:at=0.5:drop=0.9:seed=2
can_loop --cycles 1000 --enable-at 50 --reference hold || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
can_check faults "$VCAN_OUT" "SensorTimeout { joint: 0 }" || vcan_fail "90 % loss"
