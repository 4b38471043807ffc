#!/usr/bin/env bash
# exod on the CAN rig, faults injected by exo-rig-sim while exod drives the knee along its
# trajectory, each 2 simulated seconds into a drive (lockstep; counted from the drive's enable,
# so the operator's pace does not matter): a drive fault (statusword fault bit) in the first, the
# joint encoder's PDOs gone for 40 cycles beyond rig.can.missing_pdo_limit (at least 60 ms) in
# the second, the joint encoder slipping 15° on its shaft in the third (an encoder disagreement
# the spring cannot explain; it stays, so reset is refused). After the first two the operator
# resets, waits until the unpowered knee hangs still, brings the supervisor back if it latched,
# enables and restarts the trajectory. For each: the fault is latched (the expected code, in
# order), the RPDO1 exod sends in the detecting cycle (the first frame after it saw the cause)
# commands zero torque or a disable while the one before drove the knee, and every RPDO1 until
# the reset is safe.
source "$(dirname "$0")/exod-common.bash"
cfg="$VCAN_OUT/exod.toml"
exod_write_config "$cfg"
# The PDOs stay away 40 cycles longer than exod's missing_pdo_limit (one per simulated ms).
drop_s="$(awk -v m="$CAN_MISSING" -v dt="$CAN_DT" 'BEGIN { s = (m + 40) * dt; printf "%.3f", (s > 0.06 ? s : 0.06) }')"
can_start_sim --mode lockstep --plant-config "$cfg" \
    --inject drive-fault:node=1:enable=1:at=2.0 \
    --inject "drop-pdo:node=2:enable=2:at=2.0:for=$drop_s" \
    --inject slip-encoder:node=2:enable=3:at=2.0:deg=15
exod_start "$cfg"

# drive: enable, wait for enabled, start the trajectory. The injection counts from the enable:
# an operator slower than its 2 simulated s (20 s of wall time in the VM; seen under host load 9)
# finds exod already in the fault. It is detected all the same, on the law holding the knee at
# the trajectory's start, so the run goes on (the checks judge it as any other).
drive() {
    exoctl_ enable || vcan_fail "enable refused"
    exod_wait_mode enabled 30 || vcan_fail "exod did not reach enabled"
    exoctl_ start-trajectory && return 0
    exod_mode_is fault || vcan_fail "start-trajectory refused"
    echo "the injected fault came before the trajectory start (a slow operator): $(exod_field 's["faults"]')"
}
drive
for fault in "drive fault" "sensor timeout"; do
    exod_wait_mode fault 120 || vcan_fail "no fault raised (expected: $fault)"
    echo "fault: $(exod_field 's["faults"]')"
    vcan_wait_for 30 exoctl_ reset-fault || vcan_fail "reset-fault refused after $fault"
    exod_wait_mode disabled 30 || vcan_fail "not disabled after the reset"
    # The supervisor may have latched on the fault too (the knee's reading jumps when the PDOs
    # come back, and the unpowered knee swings out of its envelope): the operator waits until
    # the knee hangs still, then brings the supervisor back before enabling again.
    exod_knee_at_rest 300 || vcan_fail "the knee did not come to rest after the $fault"
    echo "knee at rest after the $fault: $KNEE_LAST (sequence, q°, θ°)"
    exod_supervisor_back "$cfg"
    drive
done
exod_wait_mode fault 120 || vcan_fail "no fault raised (expected: encoder disagreement)"
echo "fault: $(exod_field 's["faults"]')"
if exoctl_ reset-fault; then vcan_fail "reset-fault accepted while the encoders disagree"; fi
exod_track_cycles 300
exod_stop
can_stop_sim
exod_check faults "$VCAN_OUT" "$CAN_PERIOD" 3 2 15 14
