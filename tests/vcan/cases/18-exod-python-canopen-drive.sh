#!/usr/bin/env bash
# exod itself brings up and drives an independent CANopen stack: canopen_drive.py's CiA 402
# drive and CiA 406 encoder (PyPI `canopen` LocalNodes; object dictionaries, PDO rules, CiA 402
# and the knee written from the wire contract only, see case 09). Enabled and started by exoctl,
# SOSMCC tracks the trajectory in lockstep without a fault. Python under TCG is slow: a 100 ms
# wall-clock period (PY_VM_PERIOD, exod-common.bash), the same 1 ms control step. At 30 ms, on a loaded host, a quarter of the
# cycles overran and enough TPDOs came after the deadline that SOSMCC, stepping on held
# measurements of this frictionless knee, excited the motor mode until the interaction limit
# stopped it: the safety layer did its job, but the case is about the CANopen stack.
source "$(dirname "$0")/exod-common.bash"
if [ "${VCAN_MODE:-native}" = vm ]; then CAN_PERIOD="$PY_VM_PERIOD"; else CAN_PERIOD=0.005; fi
cfg="$VCAN_OUT/exod.toml"
exod_write_config "$cfg"
# The controlled stop at the end is not scored (the ramp is case 12's and the daemon tests'):
# at the Python drive's 100 ms period its 2 s ramp took 200 of the case's 350 s.
exod_short_stop_ramp "$cfg"
py_start
exod_start "$cfg"
exod_drive
exod_track_cycles 1200
exod_stop
py_stop
exod_check python-drive "$VCAN_OUT" "$CAN_PERIOD"
