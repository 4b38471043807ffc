#!/usr/bin/env bash
# bench/vcan.sh -- the CAN turnaround on vcan0: exo-can-echo (the reference) answers SYNC with
# 0x201, exo-bench can-rtt sends SYNC and times the answer; then exod drives the CAN rig against
# exo-rig-sim and its reaction (last TPDO -> RPDO1 0x201) is observed the same way. Natively if this kernel can
# create a vcan interface, otherwise inside the vcan VM of tests/vcan (its PREEMPT_RT kernel,
# virtme-ng and virtiofsd, prepared by tests/vcan/run.sh; used read-only, under its lock).
# Writes $BENCH_OUT/vcan/reference.json (+ reference-passive.json, exod.json), or
# $BENCH_OUT/vcan/skip-reason.txt saying why not.
# Always exits 0.
#
#   BENCH_VCAN=auto|native|vm|0   VCAN_COUNT=3000   VCAN_VM_CPUS=2   VCAN_VM_MEMORY=1G
#   BENCH_VCAN_EXOD=0             skip exod's part (by default: exod with rig.kind = "can" on vcan0
#                                 against exo-rig-sim, its reaction observed passively into
#                                 $BENCH_OUT/vcan/exod.json)
#   BENCH_VCAN_EXOD_CMD="..."     run this instead of exod + exo-rig-sim for exod's part
set -uo pipefail

BENCH_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$BENCH_DIR/.." && pwd)"
OUT="${BENCH_OUT:-$BENCH_DIR/out}"
VOUT="$OUT/vcan"
BIN="${EXO_BIN_DIR:-$(dirname "${EXOD_BIN:-$ROOT/target/release/exod}")}"
WORK="$ROOT/tests/vcan/work"
COUNT="${VCAN_COUNT:-3000}"
MODE="${BENCH_VCAN:-auto}"

log() { printf '[vcan-bench %s] %s\n' "$(date +%H:%M:%S)" "$*" >&2; }
skip() {
    log "skipped: $*"
    echo "$*" >"$VOUT/skip-reason.txt"
    exit 0
}

# Inside (natively or in the guest): bring vcan0 up, start the echo, measure; then exod.
if [ "${1:-}" = "--inside" ]; then
    VOUT="$2"
    BIN="$3"
    COUNT="$4"
    WHERE="${5:-native}"
    export PATH="/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin:$PATH"
    {
        echo "inside: kernel $(uname -r), $(nproc) CPUs, $WHERE"
        # Under QEMU/TCG the drive emulator needs ~3-5 ms per SYNC: exod runs at 10 ms there (as
        # tests/vcan's CAN cases do), and so do the reference's SYNCs, for the same conditions.
        if [ "$WHERE" = vm ]; then
            period_us=10000 slow=true n_active=$((COUNT / 3)) n_passive=$((COUNT / 6))
        else
            period_us=1000 slow=false n_active=$COUNT n_passive=$((COUNT / 2))
        fi
        modprobe can 2>/dev/null
        modprobe can-raw 2>/dev/null
        created=0
        if ! ip link show vcan0 >/dev/null 2>&1; then
            modprobe vcan 2>/dev/null
            ip link add dev vcan0 type vcan && created=1
        fi
        ip link set up vcan0
        cpus=$(nproc)
        echo_cpu=$((cpus > 1 ? 1 : 0))
        "$BIN/exo-can-echo" vcan0 --fifo 80 --cpu "$echo_cpu" &
        echo_pid=$!
        # Wait for the echo's receiver to be registered (SYNC filter) before sending.
        for _ in $(seq 1 200); do
            grep -qsi "00000080\| 080 " /proc/net/can/rcvlist_fil /proc/net/can/rcvlist_sff 2>/dev/null && break
            sleep 0.05
        done
        "$BIN/exo-bench" can-rtt --interface vcan0 --count "$n_active" --period-us "$period_us" --fifo 80 --cpu 0 \
            --label reference --out "$VOUT/reference.json"
        echo "can-rtt rc=$?"
        # The same reference seen by a passive observer (kernel receive timestamps of SYNC and
        # 0x201): the method exod's turnaround is measured with, since exod sends its own SYNC.
        "$BIN/exo-bench" can-rtt --interface vcan0 --mode passive --count "$n_passive" \
            --label reference-passive --out "$VOUT/reference-passive.json" &
        passive_pid=$!
        sleep 0.5
        "$BIN/exo-bench" can-rtt --interface vcan0 --count $((n_passive + 300)) --period-us "$period_us" --fifo 80 \
            --cpu 0 --label reference-driver --out "$VOUT/reference-driver.json" >/dev/null
        wait "$passive_pid"
        echo "can-rtt passive rc=$?"
        kill "$echo_pid" 2>/dev/null
        wait "$echo_pid" 2>/dev/null
        # exod's part: exod on vcan0 with the CAN rig against exo-rig-sim (the drive and encoder
        # emulator), or $VOUT/exod-cmd.sh (BENCH_VCAN_EXOD_CMD) instead; its reaction (last TPDO
        # of the cycle -> its RPDO1 0x201) is observed passively like the echo's above.
        exod_pid="" sim_pid=""
        if [ -s "$VOUT/exod-cmd.sh" ]; then
            bash "$VOUT/exod-cmd.sh" >"$VOUT/exod.log" 2>&1 &
            exod_pid=$!
            sleep 2
        elif [ "${BENCH_VCAN_EXOD:-1}" != 0 ] && [ -x "$BIN/exod" ] && [ -x "$BIN/exo-rig-sim" ]; then
            period_s=$(awk -v u="$period_us" 'BEGIN { printf "%.6f", u / 1e6 }')
            "$BIN/exo-bench" exod-can-config --interface vcan0 --period-s "$period_s" --slow "$slow" \
                --out "$VOUT/exod-can.toml"
            rt=()
            chrt -f 10 true 2>/dev/null && rt=(chrt -f 50)
            rm -f "$VOUT/sim.ready"
            "${rt[@]}" "$BIN/exo-rig-sim" --interface vcan0 --can-config "$VOUT/exod-can.toml" --period 0.001 \
                --ready-file "$VOUT/sim.ready" >"$VOUT/sim.log" 2>&1 &
            sim_pid=$!
            for _ in $(seq 1 400); do [ -e "$VOUT/sim.ready" ] && break; sleep 0.05; done
            seconds=$(awk -v u="$period_us" -v n="$n_passive" 'BEGIN { printf "%d", (n + 200) * u / 1e6 + 30 }')
            # A private runtime directory (exod's locks, command socket and iceoryx2 domain; an
            # earlier run may have left files), a tmpfs in a private mount namespace.
            unshare -m bash -c 'mkdir -p /run/exo && mount -t tmpfs -o mode=0750 tmpfs /run/exo && exec "$@"' \
                exod "$BIN/exod" run \
                --config "$VOUT/exod-can.toml" --duration "$seconds" --stats-json "$VOUT/exod-stats.json" \
                >"$VOUT/exod.log" 2>&1 &
            exod_pid=$!
            for _ in $(seq 1 1200); do
                grep -q "brought up" "$VOUT/exod.log" 2>/dev/null && break
                kill -0 "$exod_pid" 2>/dev/null || break
                sleep 0.05
            done
            grep -q "brought up" "$VOUT/exod.log" || echo "exod did not bring the CAN rig up (see exod.log)"
        fi
        if [ -n "$exod_pid" ] && kill -0 "$exod_pid" 2>/dev/null; then
            "$BIN/exo-bench" can-rtt --interface vcan0 --mode passive --inputs 080,181,281,182 --count "$n_passive" \
                --label exod --out "$VOUT/exod.json"
            echo "can-rtt exod rc=$?"
        fi
        [ -n "$exod_pid" ] && { kill -TERM "$exod_pid" 2>/dev/null; wait "$exod_pid" 2>/dev/null; }
        [ -n "$sim_pid" ] && { kill -TERM "$sim_pid" 2>/dev/null; wait "$sim_pid" 2>/dev/null; }
        [ "$created" = 1 ] && ip link del vcan0 2>/dev/null
        echo "done" >"$VOUT/inside.done"
    } >"$VOUT/inside.log" 2>&1
    exit 0
fi

mkdir -p "$VOUT"
rm -f "$VOUT"/{reference,reference-passive,reference-driver,exod,exod-stats}.json "$VOUT/skip-reason.txt" \
    "$VOUT/inside.done" "$VOUT/exod-cmd.sh"
if [ -n "${BENCH_VCAN_EXOD_CMD:-}" ]; then
    printf '%s\n' "$BENCH_VCAN_EXOD_CMD" >"$VOUT/exod-cmd.sh"
fi
[ "$MODE" = 0 ] && skip "BENCH_VCAN=0"
if [ ! -x "$BIN/exo-can-echo" ] || [ ! -x "$BIN/exo-bench" ]; then
    skip "exo-can-echo/exo-bench not built in $BIN"
fi

native_works() {
    modprobe vcan >/dev/null 2>&1 || true
    if ip link add dev vcanbench0 type vcan >/dev/null 2>&1; then
        ip link del dev vcanbench0 >/dev/null 2>&1
        return 0
    fi
    return 1
}

if [ "$MODE" = auto ]; then
    if native_works; then MODE=native; else MODE=vm; fi
fi

if [ "$MODE" = native ]; then
    log "native vcan on $(uname -r)"
    echo native >"$VOUT/mode.txt"
    bash "$0" --inside "$VOUT" "$BIN" "$COUNT" native
else
    echo vm >"$VOUT/mode.txt"
    pkg="$(cat "$WORK/kernel/current" 2>/dev/null)"
    kver="${pkg#linux-image-}"
    kver="${kver%-unsigned}"
    vmlinuz="$WORK/kernel/$pkg/boot/vmlinuz-$kver"
    vng="$WORK/venv/bin/vng"
    if [ -z "$pkg" ] || [ ! -f "$vmlinuz" ] || [ ! -x "$vng" ]; then
        skip "this kernel has no vcan and the vcan VM is not prepared (run tests/vcan/run.sh once)"
    fi
    # One VM at a time on this machine: share tests/vcan's lock (opened read-only).
    [ -f "$WORK/.lock" ] || skip "no $WORK/.lock (run tests/vcan/run.sh once)"
    exec 9<"$WORK/.lock"
    flock -w "${VCAN_LOCK_WAIT:-180}" 9 || skip "the vcan VM is busy (tests/vcan/work/.lock held by another run for 3 min)"
    log "booting $kver under QEMU/TCG (virtme-ng); log $VOUT/vng.log"
    PATH="$WORK/tools/bin:$WORK/venv/bin:$PATH" timeout -k 30 "${VCAN_VM_TIMEOUT:-900}" "$vng" --disable-kvm \
        --cpus "${VCAN_VM_CPUS:-2}" --memory "${VCAN_VM_MEMORY:-1G}" --rwdir "$VOUT" --run "$vmlinuz" --user root \
        --exec "/bin/bash $BENCH_DIR/vcan.sh --inside $VOUT $BIN $COUNT vm" >"$VOUT/vng.log" 2>&1 </dev/null
    log "vng exited with $?"
fi
if [ -s "$VOUT/reference.json" ]; then
    grep -E "can-rtt|inside:" "$VOUT/inside.log" >&2
    exit 0
fi
skip "the reference measurement did not complete in $MODE mode (see $VOUT/inside.log, $VOUT/vng.log)"
