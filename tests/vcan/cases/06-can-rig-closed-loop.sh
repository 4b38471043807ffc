#!/usr/bin/env bash
# (b) Closed loop over vcan in lockstep: exo-control's cascade PD (standing in for exod) drives
# the simulated knee through CanRig and exo-rig-sim; the knee follows 0° -> 20° -> 0° (RMS error
# < 1°), no fault, no missing TPDO to speak of. From the capture: the SYNC period and its
# jitter, and exactly one RPDO1 after each SYNC, after that cycle's three TPDOs.
source "$(dirname "$0")/can-rig-common.bash"
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim --mode lockstep
can_loop --cycles 2000 --enable-at 50 --reference sine || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
can_check closed-loop "$VCAN_OUT" "$CAN_PERIOD" "${VCAN_MODE:-native}"
