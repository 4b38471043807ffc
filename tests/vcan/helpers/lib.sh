# shellcheck shell=bash
# Small helpers for vcan cases: `source "$VCAN_HELPERS/lib.sh"`.
# Everything time-related is scaled by $VCAN_TIME_SCALE (1 natively, ~15 under QEMU/TCG).

set -u

# vcan_scale SECS -> SECS * VCAN_TIME_SCALE (may be fractional), on stdout.
vcan_scale() { awk -v s="$1" -v k="${VCAN_TIME_SCALE:-1}" 'BEGIN { printf "%g", s * k }'; }

# vcan_sleep SECS: sleeps SECS * VCAN_TIME_SCALE.
vcan_sleep() { sleep "$(vcan_scale "$1")"; }

# vcan_wait_for SECS CMD...: polls CMD every 50 ms until it succeeds; SECS is scaled.
# Returns 1 on timeout.
vcan_wait_for() {
    local limit deadline
    limit="$(vcan_scale "$1")"
    shift
    deadline="$(awk -v l="$limit" -v n="$(date +%s.%N)" 'BEGIN { printf "%.3f", n + l }')"
    while ! "$@"; do
        if awk -v d="$deadline" -v n="$(date +%s.%N)" 'BEGIN { exit !(n > d) }'; then
            return 1
        fi
        sleep 0.05
    done
}

# vcan_rx_count IF: number of CAN_RAW receivers registered on IF (all /proc/net/can/rcvlist_*).
# Prints -1 if the kernel does not expose the lists.
vcan_rx_count() {
    local ifname="$1"
    if ! ls /proc/net/can/rcvlist_* >/dev/null 2>&1; then
        echo -1
        return
    fi
    cat /proc/net/can/rcvlist_* 2>/dev/null | awk -v d="$ifname" '$1 == d { n++ } END { print n + 0 }'
}

# vcan_wait_receivers IF BEFORE SECS: waits until IF has more than BEFORE receivers, i.e. a
# just-started candump/listener has bound its socket (no sleep-and-hope). Falls back to a scaled
# 1 s sleep when /proc/net/can is not there.
vcan_wait_receivers() {
    local ifname="$1" before="$2" secs="$3"
    if [ "$before" -lt 0 ]; then
        vcan_sleep 1
        return 0
    fi
    # shellcheck disable=SC2016
    vcan_wait_for "$secs" bash -c '[ "$(cat /proc/net/can/rcvlist_* 2>/dev/null | awk -v d="$1" '"'"'$1 == d { n++ } END { print n + 0 }'"'"')" -gt "$2" ]' _ "$ifname" "$before"
}

vcan_fail() {
    echo "FAIL: $*" >&2
    exit 1
}

# vcan_skip REASON: the case cannot run its check here. Prints `SKIP: REASON` and exits 77,
# which run.sh counts as skipped (never as passed).
vcan_skip() {
    echo "SKIP: $*"
    exit 77
}
