#!/usr/bin/env bash
# exod itself on the CAN rig: exod ↔ vcan0 ↔ exo-rig-sim (lockstep), the paper's matched
# disturbance, SOSMCC, 10 s of the trajectory. exod brings the drive and encoder up, an operator
# (exoctl) enables and starts the trajectory, exo-logger records. The RMS tracking error over
# those 10 s lies within the range of `exod simulate --scenario matched` on the same config with
# the trajectory started as long after the enable as on the rig, give or take 4 steps, widened
# by 5 % (natively; see below for TCG); the
# capture shows one SYNC per cycle on exod's schedule at the configured period and exactly one
# RPDO1 after each.
source "$(dirname "$0")/exod-common.bash"
# This case compares the CAN transport and timing with simulate, so it runs both on a joint
# encoder whose error is smooth: 17 bits (on the wire too), no noise (both runs read this
# config). On the shipped 14-bit encoder with noise the error is the noise and the rounding: the
# noise is drawn every plant step, and the CAN rig's plant runs from power-on and starts its
# trajectory some cycles after the enable, so the two runs see different draws (a run compared
# at 0.906); without the noise the rounding limit-cycles (simulate: 0.223° RMS against 0.142°
# with the noise, 0.049° at 17 bits).
CAN_ENCODER_COUNTS=131072
cfg="$VCAN_OUT/exod.toml"
exod_write_config "$cfg"
sed -i -e 's/^joint_counts_per_rev = .*/joint_counts_per_rev = 131072.0/' \
    -e 's/^joint_noise_counts = .*/joint_noise_counts = 0.0/' -e 's/^motor_noise_counts = .*/motor_noise_counts = 0.0/' "$cfg"
[ "$(grep -c '^joint_counts_per_rev = 131072.0$\|^joint_noise_counts = 0.0$\|^motor_noise_counts = 0.0$' "$cfg")" -eq 3 ] ||
    vcan_fail "no encoder keys in $cfg to set"
# The controlled stop at the end is not scored (the ramp is case 12's and the daemon tests'):
# its 2 s ramp at the 10 ms period took 20 of the case's 157 s.
exod_short_stop_ramp "$cfg"
can_start_sim --mode lockstep --scenario matched --plant-config "$cfg"
exod_start "$cfg"
# The trajectory starts as soon as exod takes it after the enable, as in `exod simulate` where
# both come before the first cycle: the knee waits at rest for as short a time as the operator's
# two round trips allow (the emulator's disturbance counts from the enable).
exoctl_ enable || vcan_fail "enable refused"
vcan_wait_for 30 exoctl_ start-trajectory || vcan_fail "start-trajectory refused"
exod_wait_mode enabled 30 || vcan_fail "exod did not reach enabled"
# 10 s of trajectory at the control step, and a little more.
exod_track_cycles "$(awk -v dt="$CAN_DT" 'BEGIN { printf "%d", 10 / dt + 100 }')"
exod_stop
can_stop_sim
# The emulated drive counts the disturbance from its enable, and the trajectory started an
# operator's round trip later (49-196 cycles in TCG runs): simulate starts it as late, so the
# disturbance's step at 5 s meets the same point of the trajectory (unaligned, its error spike,
# the largest error of the run, fell 54 samples apart in the two). The error being hundredths of
# a degree, a start a few steps off changes simulate's own RMS by up to 9 %: the rig's run is
# compared with simulate's for starts ENSEMBLE_STEPS either side (exod_check.py).
# They run side by side (the guest's two CPUs: one after the other they took 30 s of the case).
sims=()
for start_after in $(exod_check start-after "$VCAN_OUT" "$CAN_DT"); do
    "$EXOD" simulate --nominal --config "$cfg" --scenario matched --controller sosmcc \
        --duration "$(awk -v s="$start_after" 'BEGIN { print 10 + s + 0.01 }')" --start-after "$start_after" \
        --out "$VCAN_OUT/sim/$start_after" >/dev/null &
    sims+=("$!")
done
[ "${#sims[@]}" -gt 0 ] || vcan_fail "no trajectory start in state.csv"
for p in "${sims[@]}"; do wait "$p" || vcan_fail "exod simulate failed (see the starts in $VCAN_OUT/sim)"; done
# A late period (a stall made a TPDO miss its deadline: exod flags the held reading) kicks the
# knee onto another of the trajectories an error that small can take, so the comparison is over
# the whole window, not any part of it (1000-sample blocks of one run: 0.62-2.34 of simulate's).
# The VM allows 15 % beyond simulate's range (its late periods, each a kick, add error: three TCG
# runs came 3.6 % above the range's top, inside it, and 5.9 % above with 45 late periods); a VM
# run with 2 % or more of its tracked periods late is no comparison at all (at load 10-14 with
# stress-ng beside: 39 %, and the law on held measurements ran into the over-speed cut): its
# tracking part is SKIPPED (exit 77), the capture still checked. The SYNC period is checked against exod's own schedule of the same run (each
# sample's deadline), never against a fixed wall-clock bound.
if [ "${VCAN_MODE:-native}" = vm ]; then tolerance=0.15; else tolerance=0.05; fi
exod_check closed-loop "$VCAN_OUT" "$CAN_PERIOD" 10 "$CAN_DT" "$tolerance"
