#!/usr/bin/env bash
# Builds the cargo-fuzz targets of tests/fuzz and runs each for FUZZ_SECONDS (default 10) on
# stable Rust (no sanitizer: `-s none`; debug assertions and overflow checks on: `-a`).
# Prints one line per target and `fuzz: N targets, M failed`; exits 1 if any target found a
# crash, a panic or a hang. See tests/fuzz/README.md.
#
#   FUZZ_SECONDS=3600 tests/fuzz/run.sh          # long run
#   FUZZ_TARGETS="config cia402" tests/fuzz/run.sh # a subset
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
seconds="${FUZZ_SECONDS:-10}"
targets="${FUZZ_TARGETS:-can_frames cia402 command config}"
# The fuzz project's builds stay in tests/fuzz/target, whatever the caller's environment says.
unset CARGO_TARGET_DIR CARGO_BUILD_TARGET_DIR

if ! cargo fuzz --version >/dev/null 2>&1; then
    echo "fuzz: installing cargo-fuzz" >&2
    cargo install --locked cargo-fuzz >&2
fi
if ! command -v c++ >/dev/null 2>&1; then
    echo "fuzz: libfuzzer-sys needs a C++ compiler (apt-get install g++ or clang)" >&2
    exit 2
fi

cd "$root"
opts=(--fuzz-dir tests/fuzz -s none -a)
cargo fuzz build "${opts[@]}"

logs="$here/target/logs"
mkdir -p "$logs"
failed=0
count=0
for t in $targets; do
    count=$((count + 1))
    corpus="$here/corpus/$t"
    mkdir -p "$corpus"
    dirs=("$corpus")
    [ -d "$here/seeds/$t" ] && dirs+=("$here/seeds/$t")
    log="$logs/$t.log"
    start=$(date +%s)
    # -timeout: an input taking 10 s is a hang, which counts as a failure.
    if cargo fuzz run "${opts[@]}" "$t" "${dirs[@]}" -- \
        -max_total_time="$seconds" -timeout=10 -print_final_stats=1 >"$log" 2>&1; then
        result=ok
    else
        result=FAILED
        failed=$((failed + 1))
    fi
    took=$(($(date +%s) - start))
    runs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | cut -d' ' -f2 || true)
    printf 'fuzz: %-10s %-6s %10s runs in %3ss, coverage %s, corpus %s\n' \
        "$t" "$result" "${runs:-?}" "$took" "${cov:-?}" "$(find "$corpus" -type f | wc -l)"
    if [ "$result" = FAILED ]; then
        { grep -A1 -m1 "panicked at" "$log" || grep -m3 "ERROR: libFuzzer" "$log" || true; } | sed 's/^/    /'
        artifact=$(sed -n 's/.*Test unit written to \(.*\)$/\1/p' "$log" | tail -1)
        echo "    log: $log"
        echo "    reproduce: cargo fuzz run --fuzz-dir tests/fuzz -s none -a $t ${artifact:-<artifact>}"
    fi
done
echo "fuzz: $count targets, $failed failed"
[ "$failed" -eq 0 ]
