# shellcheck shell=bash
# The CAN rig's vcan cases (05-09) need exo-rig-sim (a bin, built by the main prebuild step too)
# and the closed-loop example that stands in for exod's loop.
cd "$EXO_ROOT" || exit 1
cargo build --profile "$EXO_PROFILE" -p exo-drivers --bins --examples
