#!/usr/bin/env bash
# Case 16 of docs/safety.md: a second process sends frames with one of exod's COB-IDs. During a
# closed-loop run, once the drive is enabled, cansend (can-utils) puts three RPDO1 0x201 frames
# on vcan0 (controlword 0x001F, 256 per mille: bit 4 marks them, exod never sets it). exod's
# socket does not receive its own frames, so CanRig sees a foreign producer: BusConflict
# latched (exod's fault code 5), and from the detection cycle on every RPDO1 exod sends is
# Disable voltage / zero torque (the emulated drive obeys the spoofer while it can; exod cannot
# prevent that, only stop driving).
source "$(dirname "$0")/can-rig-common.bash"
CANSEND="$(command -v cansend || true)"
[ -n "$CANSEND" ] || vcan_fail "no cansend (can-utils)"
cycles=$(awk -v p="$CAN_PERIOD" 'BEGIN { printf "%d", 6 / p }') # 6 s of loop, whatever the period
can_write_config "$VCAN_OUT/rig.toml"
can_start_sim --mode lockstep
can_loop --cycles "$cycles" --enable-at 50 --reference sine &
loop_pid=$!
vcan_wait_for 60 grep -q -- "-> Operation enabled" "$VCAN_OUT/sim.err" \
    || { kill "$loop_pid" 2>/dev/null; vcan_fail "the drive was never enabled"; }
sleep 0.5
for _ in 1 2 3; do
    "$CANSEND" "$VCAN_IF" 201#1F000001 || vcan_fail "cansend failed"
    sleep 0.2
done
wait "$loop_pid" || vcan_fail "can_closed_loop exited with $?"
can_stop_sim
can_check spoof "$VCAN_OUT"
