#!/usr/bin/env bash
# exod on the CAN rig, faults injected by exo-rig-sim while exod drives the knee along its
# trajectory (simulated seconds, lockstep): a drive fault (statusword fault bit) at 2 s, the
# joint encoder's PDOs gone for 40 cycles beyond rig.can.missing_pdo_limit (at least 60 ms) at 7 s, the joint
# encoder slipping 15° on its shaft at 12 s (an encoder disagreement the spring cannot explain;
# it stays, so reset is refused). After the first two the operator resets, enables and restarts
# the trajectory. For each: the fault is latched (the expected code, in order), the RPDO1 exod
# sends in the detecting cycle (the first frame after it saw the cause) commands zero torque or
# a disable while the one before drove the knee, and every RPDO1 until the reset is safe.
source "$(dirname "$0")/exod-common.bash"
cfg="$VCAN_OUT/exod.toml"
exod_write_config "$cfg"
# The PDOs stay away 40 cycles longer than exod's missing_pdo_limit (one per simulated ms).
drop_s="$(awk -v m="$CAN_MISSING" -v dt="$CAN_DT" 'BEGIN { s = (m + 40) * dt; printf "%.3f", (s > 0.06 ? s : 0.06) }')"
can_start_sim --mode lockstep --plant-config "$cfg" \
    --inject drive-fault:node=1:at=2.0 \
    --inject "drop-pdo:node=2:at=7.0:for=$drop_s" \
    --inject slip-encoder:node=2:at=12.0:deg=15
exod_start "$cfg"

# drive: enable, wait for enabled, start the trajectory.
drive() {
    exoctl_ enable || vcan_fail "enable refused"
    exod_wait_mode enabled 30 || vcan_fail "exod did not reach enabled"
    exoctl_ start-trajectory || vcan_fail "start-trajectory refused"
}
drive
for fault in "drive fault" "sensor timeout"; do
    exod_wait_mode fault 120 || vcan_fail "no fault raised (expected: $fault)"
    echo "fault: $(exod_field 's["faults"]')"
    vcan_wait_for 30 exoctl_ reset-fault || vcan_fail "reset-fault refused after $fault"
    exod_wait_mode disabled 30 || vcan_fail "not disabled after the reset"
    # The supervisor may have latched on the fault too (the knee's reading jumps when the PDOs
    # come back): the operator brings it back before enabling again.
    exod_supervisor_back "$cfg"
    # KNOWN GAP (issue 12, open): after the sensor-timeout cut the simulated shank falls out of
    # the supervisor's envelope (seen: q = -10.03..-12.4° against its -10°, and a 377°/s reading
    # when the PDOs come back), so the supervisor stays latched and exod rightly refuses to
    # enable: this case's reset-and-continue scenario cannot go on under the supervisor gate. The
    # detection of the first two faults above still ran; the rest is skipped, never passed, until
    # the scenario puts the knee back in range as an operator would.
    if ! vcan_wait_for 10 exod_supervisor_is fresh; then
        vcan_skip "after the $fault cut the supervisor stays latched (the knee left its envelope: $(tail -n 1 "$VCAN_OUT/supervisor.out" | cut -c1-120)); re-enabling is refused (supervisor_missing), as it must be: the scenario needs the knee put back in range"
    fi
    drive
done
exod_wait_mode fault 120 || vcan_fail "no fault raised (expected: encoder disagreement)"
echo "fault: $(exod_field 's["faults"]')"
if exoctl_ reset-fault; then vcan_fail "reset-fault accepted while the encoders disagree"; fi
exod_track_cycles 300
exod_stop
can_stop_sim
exod_check faults "$VCAN_OUT" "$CAN_PERIOD" 3 2 15 14
