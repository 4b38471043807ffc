#!/usr/bin/env bash
# Raw AF_CAN sockets (python3 stdlib, no packages): 1000 frames from one socket arrive at another,
# in order, none lost, id/len/data identical; the kernel's drop counter stays 0.
source "$VCAN_HELPERS/lib.sh"
exec "$VCAN_PYTHON" "$VCAN_HELPERS/raw_roundtrip.py" --if "$VCAN_IF" --count 1000 \
    --timeout "$(vcan_scale 10)" --json "$VCAN_OUT/raw_roundtrip.json"
