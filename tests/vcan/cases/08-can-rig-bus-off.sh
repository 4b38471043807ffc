#!/usr/bin/env bash
# (d) Bus-off, as vcan allows it: exo-rig-sim writes an error frame with CAN_ERR_BUSOFF (and
# CAN_ERR_RESTARTED 0.3 s later) on vcan0; a CAN_RAW socket with an error mask receives it as a
# real controller's would (checked here first). CanRig latches BusError, the first RPDO1 after
# detection is Disable voltage with zero torque, and after the restart nothing enables the drive
# again (>= 100 cycles observed) until the loop calls reset_fault and set_enabled(true).
source "$(dirname "$0")/can-rig-common.bash"
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim --mode lockstep --inject bus-off:at=0.3:for=0.3
can_loop --cycles 1100 --enable-at 50 --reference hold --recover-after 500 || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
can_check bus-off "$VCAN_OUT"
