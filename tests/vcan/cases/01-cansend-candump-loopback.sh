#!/usr/bin/env bash
# can-utils loopback on $VCAN_IF: every frame sent with cansend is received by candump with the
# identical id (standard and extended), flags (RTR) and data (0..8 bytes).
source "$VCAN_HELPERS/lib.sh"

frames=(
    "123#DEADBEEF"
    "000#0101"
    "080#"
    "7FF#0011223344556677"
    "1ABCDEF0#A5"
    "00000001#FFFFFFFFFFFFFFFF"
    "456#R"
    "701#7F"
)
capture="$VCAN_OUT/candump.log"

before="$(vcan_rx_count "$VCAN_IF")"
timeout "$(vcan_scale 20)" candump -L -n "${#frames[@]}" "$VCAN_IF" >"$capture" 2>"$VCAN_OUT/candump.err" &
dump_pid=$!
vcan_wait_receivers "$VCAN_IF" "$before" 10 || vcan_fail "candump did not bind to $VCAN_IF"

for f in "${frames[@]}"; do
    cansend "$VCAN_IF" "$f" || vcan_fail "cansend $VCAN_IF $f failed"
done
wait "$dump_pid"
rc=$?
echo "candump rc=$rc, captured:"
cat "$capture"
[ "$rc" -eq 0 ] || vcan_fail "candump exited with $rc (timeout or error): $(cat "$VCAN_OUT/candump.err")"

# candump -L lines: "(sec.usec) vcan0 ID#DATA"
mapfile -t got < <(awk '{ print $2 " " $3 }' "$capture")
[ "${#got[@]}" -eq "${#frames[@]}" ] || vcan_fail "got ${#got[@]} frames, sent ${#frames[@]}"
for i in "${!frames[@]}"; do
    want="$VCAN_IF ${frames[$i]}"
    [ "${got[$i]}" = "$want" ] || vcan_fail "frame $i: sent '$want', received '${got[$i]}'"
done
echo "OK: ${#frames[@]} frames looped back identically"
