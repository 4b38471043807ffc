#!/usr/bin/env bash
# exod itself on the CAN rig: exod ↔ vcan0 ↔ exo-rig-sim (lockstep), the paper's matched
# disturbance, SOSMCC, 10 s of the trajectory. exod brings the drive and encoder up, an operator
# (exoctl) enables and starts the trajectory, exo-logger records. The RMS tracking error over
# those 10 s is within 5 % of `exod simulate --scenario matched` on the same config; the capture
# shows one SYNC per cycle at the configured period and exactly one RPDO1 after each.
source "$(dirname "$0")/exod-common.bash"
cfg="$VCAN_OUT/exod.toml"
exod_write_config "$cfg"
can_start_sim --mode lockstep --scenario matched --plant-config "$cfg"
exod_start "$cfg"
exoctl_ enable || vcan_fail "enable refused"
exod_wait_mode enabled 30 || vcan_fail "exod did not reach enabled"
exoctl_ start-trajectory || vcan_fail "start-trajectory refused"
# 10 s of trajectory at the control step, and a little more.
exod_track_cycles "$(awk -v dt="$CAN_DT" 'BEGIN { printf "%d", 10 / dt + 100 }')"
exod_stop
can_stop_sim
"$EXOD" simulate --config "$cfg" --scenario matched --controller sosmcc --duration 10 --out "$VCAN_OUT/sim" |
    grep -E '^matched' || vcan_fail "exod simulate failed"
exod_check closed-loop "$VCAN_OUT" "$CAN_PERIOD" 10 "$CAN_DT"
