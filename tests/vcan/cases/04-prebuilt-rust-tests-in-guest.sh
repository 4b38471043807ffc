#!/usr/bin/env bash
# A cargo test binary built on the host by run.sh's prebuild step (listed in $VCAN_TEST_BINS)
# runs where the suite runs (in the guest): the path later exod <-> rig-emulator cases take.
# Runs exo-drivers' CANopen codec unit tests (pure, no CAN I/O) under the guest kernel.
source "$VCAN_HELPERS/lib.sh"
bin="$(awk -F'\t' '$1 == "exo-drivers" && $3 ~ /lib/ { print $4; exit }' "$VCAN_TEST_BINS")"
[ -n "$bin" ] || vcan_fail "no exo-drivers lib test binary in $VCAN_TEST_BINS (was the prebuild step skipped?)"
[ -x "$bin" ] || vcan_fail "$bin is not executable"
echo "running $bin canopen"
"$bin" canopen --test-threads 2 >"$VCAN_OUT/cargo-test.txt" 2>&1
rc=$?
tail -n 5 "$VCAN_OUT/cargo-test.txt"
[ "$rc" -eq 0 ] || vcan_fail "test binary exited with $rc"
grep -Eq '^test result: ok\. [1-9][0-9]* passed' "$VCAN_OUT/cargo-test.txt" || vcan_fail "no passing test result line"
echo "OK"
