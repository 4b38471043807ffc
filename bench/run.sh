#!/usr/bin/env bash
# bench/run.sh -- exo's benchmarks, one command.
#
#   bench/run.sh                      install what is missing, build, run everything (~4 min)
#   BENCH_ONLY="wake ipc" bench/run.sh    only these harnesses (then the report, which keeps the
#                                         other harnesses' last figures from bench/out)
#
# Installs rt-tests (cyclictest) and stress-ng with apt if missing, builds exod, exo-bench,
# exo-can-echo (and exo-logger if it builds) with cargo profile ci (BENCH_PROFILE), runs the
# harnesses, writes bench/out/results.json and prints the summary table. It never fails on a number: a figure
# that cannot be measured is null with the reason, and the exit status is 0 unless the build of
# exod/exo-bench itself fails. See bench/README.md for what each figure means. The summary
# (`exo-bench report`) prints every figure beside its goal and writes bench/out/summary.md;
# BENCH_PUBLISH=1 also copies results.json to bench/results.json and regenerates the generated
# part of bench/RESULTS.md from it (bench/tests/results_md.rs checks that the two agree).
#
# Harnesses (BENCH_ONLY picks some): wake ipc churn foxglove hmi scale step simulate logger logger-fsync vcan
#
# Tunables (environment), defaults in brackets:
#   WAKE_CYCLES [15000 per phase]  WAKE_SWAP [1]  WAKE_STRESS ["--cpu 2 --io 1 --vm 1 --vm-bytes 128M"]
#   WAKE_NO_STRESS [0]  IPC_SAMPLES [10000]  IPC_BLOCK [500]  IPC_GAP_US [100]
#   CHURN_SECONDS [6]  CHURN_ROUNDS [2]  CHURN_CLIENTS [3]  CHURN_HZ [10]
#   SCALE_JOINTS [1,2,4,6]  SCALE_SECONDS [5]  STEP_SAMPLES [divan samples, 500]
#   SIM_REPEATS [3]  LOGGER_RATES [1000,...,200000]  LOGGER_STEP_SECONDS [2]
#   BENCH_CALIBRATE [1: also run the wake comparison as cyclictest vs cyclictest, its noise floor]
#   BENCH_VCAN [auto: native if vcan works here, else the vcan VM of tests/vcan; 0 = skip]
#   VCAN_COUNT [3000]  BENCH_NO_INSTALL [0]  BENCH_NO_BUILD [0]  BENCH_OUT [bench/out]
#   BENCH_PROFILE [ci: the test suite's build, release without LTO; release = what ships]  BENCH_PUBLISH [0]
set -uo pipefail

BENCH_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$BENCH_DIR/.." && pwd)"
OUT="${BENCH_OUT:-$BENCH_DIR/out}"
export BENCH_OUT="$OUT"
export BENCH_COMMAND="${BENCH_COMMAND:-bench/run.sh${BENCH_ONLY:+ (BENCH_ONLY=$BENCH_ONLY)}}"
mkdir -p "$OUT"

log() { printf '[bench %s] %s\n' "$(date +%H:%M:%S)" "$*" >&2; }
selected() { [ -z "${BENCH_ONLY:-}" ] || [[ " $BENCH_ONLY " == *" $1 "* ]]; }

# ---- install -------------------------------------------------------------------------------
if [ "${BENCH_NO_INSTALL:-0}" != 1 ]; then
    missing=()
    command -v cyclictest >/dev/null 2>&1 || missing+=(rt-tests)
    command -v stress-ng >/dev/null 2>&1 || missing+=(stress-ng)
    if [ "${#missing[@]}" -gt 0 ]; then
        if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
            log "apt-get install ${missing[*]}"
            { apt-get -o DPkg::Lock::Timeout=600 update -qq &&
                DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends "${missing[@]}"; } \
                >"$OUT/apt.log" 2>&1 || log "apt-get failed (see $OUT/apt.log); the harnesses that need them report null"
        else
            log "not root or no apt-get: cannot install ${missing[*]}; the harnesses that need them report null"
        fi
    fi
fi

# ---- build ---------------------------------------------------------------------------------
TARGET="$(cd "$ROOT" && cargo metadata --format-version 1 --no-deps 2>/dev/null |
    python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])' 2>/dev/null || echo "$ROOT/target")"
PROFILE="${BENCH_PROFILE:-ci}"
BIN="$TARGET/$PROFILE"
if [ "${BENCH_NO_BUILD:-0}" != 1 ]; then
    log "cargo build --profile $PROFILE -p exo-daemon -p exo-bench --bins"
    if ! (cd "$ROOT" && cargo build --profile "$PROFILE" -p exo-daemon -p exo-bench --bins) >"$OUT/build.log" 2>&1; then
        tail -n 30 "$OUT/build.log" >&2
        log "build failed (see $OUT/build.log)"
        exit 1
    fi
    if selected logger || selected logger-fsync; then
        log "cargo build --profile $PROFILE -p exo-logger (optional)"
        (cd "$ROOT" && cargo build --profile "$PROFILE" -p exo-logger --bins) >"$OUT/build-logger.log" 2>&1 ||
            log "exo-logger did not build (see $OUT/build-logger.log); the logger figure will be null"
    fi
    if selected foxglove; then
        log "cargo build --profile $PROFILE -p exo-foxglove (optional)"
        (cd "$ROOT" && cargo build --profile "$PROFILE" -p exo-foxglove --bins) >"$OUT/build-foxglove.log" 2>&1 ||
            log "exo-foxglove did not build (see $OUT/build-foxglove.log); the foxglove figure will be null"
    fi
    if selected hmi; then
        log "cargo build --profile $PROFILE -p exo-hmi (optional)"
        (cd "$ROOT" && cargo build --profile "$PROFILE" -p exo-hmi --bins) >"$OUT/build-hmi.log" 2>&1 ||
            log "exo-hmi did not build (see $OUT/build-hmi.log); the hmi figure will be null"
    fi
    if selected vcan; then
        log "cargo build --profile $PROFILE -p exo-drivers --bins (exo-rig-sim, optional)"
        (cd "$ROOT" && cargo build --profile "$PROFILE" -p exo-drivers --bins) >"$OUT/build-drivers.log" 2>&1 ||
            log "exo-rig-sim did not build (see $OUT/build-drivers.log); exod's CAN figure will be null"
    fi
    if selected step; then
        log "cargo bench -p exo-bench --bench control_step --no-run"
        (cd "$ROOT" && cargo bench --profile "$PROFILE" -p exo-bench --bench control_step --bench ring --no-run) >"$OUT/build-bench.log" 2>&1 ||
            log "the divan bench did not build (see $OUT/build-bench.log)"
    fi
fi
EXOBENCH="$BIN/exo-bench"
export EXOD_BIN="${EXOD_BIN:-$BIN/exod}"
export EXOD_BASE_CONFIG="${EXOD_BASE_CONFIG:-$ROOT/config/exod.toml}"
[ -x "$EXOBENCH" ] || { log "no $EXOBENCH"; exit 1; }

# Runs one harness, output to the terminal and $OUT/<name>.log; never stops the script.
harness() {
    local name="$1"
    shift
    log "$name: $*"
    local t0=$SECONDS
    "$@" 2>&1 | tee "$OUT/$name.log"
    local rc=${PIPESTATUS[0]}
    log "$name: done in $((SECONDS - t0)) s (rc $rc)"
    return 0
}

# Forget the previous figures of the harnesses that run now (the others' stay for the report).
for h in wake ipc churn foxglove hmi scale step simulate logger logger-fsync vcan; do
    selected "$h" || continue
    case "$h" in
        wake) rm -f "$OUT/wake.json" "$OUT/wake-calibration.json" ;;
        vcan) rm -f "$OUT/can.json" ;;
        *) rm -f "$OUT/$h.json" ;;
    esac
done
rm -f "$OUT/results.json"
T_ALL=$SECONDS

# 1. wake-up latency against cyclictest, under stress-ng
selected wake && harness wake "$EXOBENCH" wake
# ... and the same ratio between two cyclictests (A/A): its noise floor on this machine
if selected wake && [ "${BENCH_CALIBRATE:-1}" != 0 ]; then
    harness wake-calibration "$EXOBENCH" wake --calibrate true
fi
# 3. IPC against a Unix socket, then subscriber churn
selected ipc && harness ipc "$EXOBENCH" ipc
selected churn && harness churn "$EXOBENCH" churn
selected foxglove && harness foxglove "$EXOBENCH" foxglove
selected hmi && harness hmi "$EXOBENCH" hmi
# 5. scale (its 1-joint run is also the in-loop figure of 2.)
selected scale && harness scale "$EXOBENCH" scale
# 2. the control step in isolation (divan), then set beside the in-loop figures
if selected step; then
    log "step: cargo bench -p exo-bench --bench control_step"
    (cd "$ROOT" && DIVAN_SAMPLE_COUNT="${STEP_SAMPLES:-500}" cargo bench --profile "$PROFILE" -q -p exo-bench --bench control_step) \
        >"$OUT/divan.txt" 2>"$OUT/divan.err" || log "the divan bench failed (see $OUT/divan.err)"
    cat "$OUT/divan.txt"
    harness step "$EXOBENCH" step
    # the control→bus ring (rtrb) in units of one StateSample copy, same run
    log "step: cargo bench -p exo-bench --bench ring"
    (cd "$ROOT" && DIVAN_SAMPLE_COUNT="${STEP_SAMPLES:-500}" cargo bench --profile "$PROFILE" -q -p exo-bench --bench ring) \
        >"$OUT/divan-ring.txt" 2>"$OUT/divan-ring.err" || log "the ring bench failed (see $OUT/divan-ring.err)"
    cat "$OUT/divan-ring.txt"
fi
# 5. exod simulate speed, the logger's ceiling
selected simulate && harness simulate "$EXOBENCH" simulate
selected logger && harness logger "$EXOBENCH" logger
selected logger-fsync && harness logger-fsync "$EXOBENCH" logger-fsync
# 4. CAN: the raw-socket reference on vcan (natively or in the vcan VM), the bus-load table
if selected vcan; then
    harness vcan bash "$BENCH_DIR/vcan.sh"
    VCAN_SKIP_REASON="$(cat "$OUT/vcan/skip-reason.txt" 2>/dev/null || true)"
    export VCAN_SKIP_REASON
    harness can "$EXOBENCH" can
fi

"$EXOBENCH" report --command "$BENCH_COMMAND"
log "total $((SECONDS - T_ALL)) s; results in $OUT/results.json"
exit 0
