#!/usr/bin/env bash
# exod as an unprivileged user: with only the rlimits systemd's exod.service gives it
# (LimitRTPRIO=, LimitMEMLOCK=infinity) and no capabilities at all, it gets SCHED_FIFO and
# mlockall; without them it refuses to start and names the missing limit.
# Runs in the guest because the host container cannot raise RLIMIT_RTPRIO (no CAP_SYS_RESOURCE).
source "$VCAN_HELPERS/lib.sh"
exod="$EXO_BIN_DIR/exod"
[ -x "$exod" ] || vcan_fail "no $exod (prebuild skipped?)"
cfg="$VCAN_OUT/exod.toml"
sed -e 's/^overrun_limit = .*/overrun_limit = 1000000/' -e 's/^prefix = .*/prefix = "exounpriv"/' \
  -e "s|^\\[paths\\]\$|[paths]\nstate_dir = \"$VCAN_OUT/state\"|" "$EXO_ROOT/config/exod.toml" >"$cfg"
chmod 644 "$cfg"
chmod 777 "$VCAN_OUT"
as_nobody=(setpriv --reuid=65534 --regid=65534 --clear-groups --inh-caps=-all --bounding-set=-all --)

# A runtime directory nobody may create (exod's locks, command socket and iceoryx2 domain): a
# private tmpfs in a private mount namespace, named by EXO_RUNTIME_DIR (the root-owned /run/exo of
# the other cases is not nobody's).
unshare -m bash -s "$exod" "$cfg" "$VCAN_OUT" "${as_nobody[@]}" <<'INNER'
set -u
exod=$1 cfg=$2 out=$3; shift 3
mkdir -p /run/exo-unpriv && mount -t tmpfs -o mode=1777 tmpfs /run/exo-unpriv || exit 10
export EXO_RUNTIME_DIR=/run/exo-unpriv/rt
echo "== without the rlimits"
"$@" "$exod" run --duration 1 --config "$cfg" >"$out/refused.out" 2>"$out/refused.err"
rc=$?
cat "$out/refused.err"
[ "$rc" -ne 0 ] || { echo "exod started without privileges"; exit 11; }
grep -q RLIMIT_RTPRIO "$out/refused.err" || { echo "the message does not name RLIMIT_RTPRIO"; exit 12; }
echo "== with LimitRTPRIO=90 LimitMEMLOCK=infinity equivalents"
prlimit --rtprio=90 --memlock=unlimited "$@" "$exod" run --duration 4 --stats-json "$out/stats.json" --config "$cfg" \
  >"$out/run.out" 2>"$out/run.err" &
pid=$!
fifo=0
for _ in $(seq 1 60); do
  sleep 0.5
  for stat in /proc/$pid/task/*/stat; do
    # Field 41 is the scheduling policy (1 = SCHED_FIFO), counted after the command name.
    policy=$(sed 's/.*) //' "$stat" 2>/dev/null | awk '{print $39}')
    [ "$policy" = 1 ] && fifo=1
  done
  [ $fifo = 1 ] && break
done
wait $pid
rc=$?
tail -n 3 "$out/run.out"; cat "$out/run.err"
[ "$rc" -eq 0 ] || { echo "exod exited $rc"; exit 13; }
[ $fifo = 1 ] || { echo "no SCHED_FIFO thread seen"; exit 14; }
grep -q '"no_rt": false' "$out/stats.json" || { echo "stats say no_rt"; exit 15; }
grep -q '"allocations_in_loop": 0' "$out/stats.json" || { echo "allocations in loop"; cat "$out/stats.json"; exit 16; }
grep -q '"minor_faults_in_loop": 0' "$out/stats.json" || { echo "page faults in loop"; cat "$out/stats.json"; exit 17; }
echo "SCHED_FIFO and mlockall as nobody with rlimits only: OK"
INNER
rc=$?
[ "$rc" -eq 0 ] || vcan_fail "unprivileged RT check failed ($rc)"
echo OK
