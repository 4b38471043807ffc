#!/usr/bin/env bash
# The independent CANopen stack (PyPI `canopen`, on python-can's socketcan interface) works on
# $VCAN_IF: a LocalNode (slave) answers expedited SDO upload/download from a RemoteNode (master)
# on a second socket, and the master sees the slave's heartbeat.
source "$VCAN_HELPERS/lib.sh"
exec "$VCAN_PYTHON" "$VCAN_HELPERS/canopen_smoke.py" --if "$VCAN_IF" --timeout "$(vcan_scale 2)"
