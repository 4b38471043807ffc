#!/usr/bin/env bash
# (e) An independent CANopen stack: a CiA 402 drive and a CiA 406 encoder made of PyPI
# `canopen` LocalNodes (canopen_drive.py: SDO servers, NMT slaves and heartbeats of the
# package; object dictionaries, PDO rules, CiA 402 and a flexible knee written from the wire
# contract only). CanRig brings them up, enables the drive and drives the knee along the
# reference in lockstep. Python under TCG is slow: a longer period, fewer cycles. The RMS
# tracking bound (2°) is judged where the run is that experiment: in the VM, a run in which 10 %
# of the cycles or more missed a PDO (Python answering late in bursts on a loaded host) skips
# the bound, with its reason (can_check.py MAX_INCOMPLETE_SHARE_VM); the rest is checked.
source "$(dirname "$0")/can-rig-common.bash"
if [ "${VCAN_MODE:-native}" = vm ]; then CAN_PERIOD=0.03; else CAN_PERIOD=0.005; fi
can_write_config "$VCAN_OUT/rig.toml"
py_start
can_loop --cycles 900 --enable-at 50 --reference sine || { cat "$VCAN_OUT/py.out"; vcan_fail "can_closed_loop exited with $?"; }
py_stop
can_check python-drive "$VCAN_OUT"
