#!/usr/bin/env bash
# tests/systemd/verify.sh -- static checks of the exo systemd integration (systemd/).
#
# Usage: tests/systemd/verify.sh            (as root; a few seconds; no systemd as PID 1 needed)
#
# What it does:
#   1. installs the stack with `systemd/install.sh --root DIR --no-build` into two temporary
#      roots (hardware rig: can0; simulation rig: --can vcan0). The binaries are stub shell
#      scripts in a temporary CARGO_TARGET_DIR (exo-monitor deliberately missing, to exercise the
#      "not built yet" path), so nothing is built and the real target/ is never read.
#      The roots also get a copy of this machine's /usr/lib/systemd/system and the real
#      systemd-tmpfiles, because `systemd-analyze verify --root` resolves sysinit.target & co.
#      and checks that every Exec*= binary exists *inside the root*.
#   2. checks install.sh: idempotency (second run changes nothing), never overwriting
#      /etc/exo/exod.toml (exod.toml.new instead), switching can0 <-> vcan0, --uninstall.
#   3. `systemd-analyze verify --root` on every unit in systemd/ (both CAN variants). verify
#      exits 0 on unknown keys and unparsable values (it only warns), so ANY output is a failure;
#      two self-tests prove that a bogus key in a unit and in a drop-in is caught.
#   4. `systemd-analyze security --offline=true --root` on exod.service: prints the exposure
#      score, fails above 3.0 (and with --threshold=30); on exo-foxglove.service, fails above 1.0.
#      Scores of the other services are printed.
#   5. content checks of the units (Type=notify, WatchdogSec=, LimitRTPRIO=, ... AF_CAN only in
#      exod and exo-rig-sim), the networkd files (every Section.Key must be known to this
#      machine's systemd-networkd) and the sysusers/tmpfiles results.
# Prints PASS/FAIL/SKIP per check (a SKIP with its reason) and, as the very last line,
# `systemd: N passed, M failed, K skipped`. Exit status 0 only if M == 0 and N > 0; a skipped
# check is never counted as passed. EXO_NETWORKD overrides the systemd-networkd binary whose
# keys the networkd files are checked against (tests/skip-accounting.sh points it nowhere).
set -uo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
SD="$REPO/systemd"
INSTALL="$SD/install.sh"
MAX_EXPOSURE="3.0"

PASSED=0
FAILED=0
SKIPPED=0
WORK="$(mktemp -d /tmp/exo-systemd-verify.XXXXXX)"
trap 'rm -rf "$WORK"' EXIT
OUT="$WORK/last.out"

pass() { PASSED=$((PASSED + 1)); printf 'PASS  %s\n' "$1"; }
# skip NAME REASON: the check could not run here.
skip() { SKIPPED=$((SKIPPED + 1)); printf 'SKIP  %s: %s\n' "$1" "$2"; }
fail() {
    FAILED=$((FAILED + 1)); printf 'FAIL  %s\n' "$1"
    [ $# -ge 2 ] && [ -s "$2" ] && sed 's/^/      | /' "$2" | head -40
    return 0
}
# check NAME CMD...: pass if CMD exits 0 (its output is shown on failure).
check() {
    local name="$1"; shift
    if "$@" >"$OUT" 2>&1; then pass "$name"; else fail "$name" "$OUT"; fi
}
# check_quiet NAME CMD...: pass if CMD exits 0 AND prints nothing (systemd-analyze verify).
check_quiet() {
    local name="$1" rc; shift
    "$@" >"$OUT" 2>&1; rc=$?
    if [ "$rc" -eq 0 ] && [ ! -s "$OUT" ]; then pass "$name"
    else echo "(exit status $rc)" >>"$OUT"; fail "$name" "$OUT"; fi
}
say() { printf '\n== %s\n' "$*"; }

# Last value of KEY= in a unit file (comments and other keys ignored; "" for an empty reset).
unit_value() { awk -F= -v k="$2" '$0 !~ /^[#;]/ && $1 == k { v = substr($0, length(k) + 2) } END { print v }' "$1"; }
# All values of KEY= in a unit file, one per line.
unit_values() { awk -F= -v k="$2" '$0 !~ /^[#;]/ && $1 == k { print substr($0, length(k) + 2) }' "$1"; }
has_line() { grep -qxF -- "$2" "$1"; }

# Exposure of UNIT in ROOT, e.g. "1.2".
exposure() {
    systemd-analyze security --offline=true --root="$1" --no-pager "$2" 2>&1 \
        | sed -n 's/.*Overall exposure level for [^:]*: \([0-9.]*\).*/\1/p' | tail -1
}

# ---------------------------------------------------------------------------------------------
say "environment"
echo "systemd: $(systemctl --version 2>/dev/null | head -1)"
echo "PID 1: $(cat /proc/1/comm 2>/dev/null) (systemd need not run)"
check "running as root (install.sh --root creates users and chowns files)" test "$(id -u)" -eq 0
check "systemd-analyze, systemd-sysusers and systemd-tmpfiles are installed" \
    bash -c 'command -v systemd-analyze && command -v systemd-sysusers && command -v systemd-tmpfiles'

# Stub binaries: everything except exo-monitor.
STUB_TARGET="$WORK/target"
mkdir -p "$STUB_TARGET/release"
for b in exod exo-supervisor exo-logger exoctl exo-rig-sim exo-foxglove exo-hmi; do
    printf '#!/bin/sh\necho "stub %s from tests/systemd/verify.sh"\n' "$b" >"$STUB_TARGET/release/$b"
    chmod 0755 "$STUB_TARGET/release/$b"
done

# prepare_root DIR: what systemd-analyze --root needs beyond what install.sh puts there.
prepare_root() {
    mkdir -p "$1/usr/lib/systemd" "$1/usr/bin"
    cp -a /usr/lib/systemd/system "$1/usr/lib/systemd/"
    cp /usr/bin/systemd-tmpfiles "$1/usr/bin/"
    [ -e "$1/lib" ] || ln -s usr/lib "$1/lib"
}
run_install() { CARGO_TARGET_DIR="$STUB_TARGET" "$INSTALL" --no-build "$@"; }

CAN_ROOT="$WORK/rig"
SIM_ROOT="$WORK/sim"
prepare_root "$CAN_ROOT"
prepare_root "$SIM_ROOT"

# ---------------------------------------------------------------------------------------------
say "install.sh --root (hardware rig, can0)"
check "install.sh --root --no-build succeeds" run_install --root "$CAN_ROOT"
cp "$OUT" "$WORK/install1.out"
check "a binary that is not built yet is skipped with a warning" \
    grep -q 'WARNING: exo-monitor not built yet' "$WORK/install1.out"
check "no systemctl call in --root mode" bash -c "! grep -qi 'daemon-reload' '$WORK/install1.out'"
for b in exod exo-supervisor exo-logger exoctl exo-rig-sim exo-foxglove exo-hmi; do
    check "binary /usr/local/bin/$b installed 0755" test "$(stat -c %a "$CAN_ROOT/usr/local/bin/$b" 2>/dev/null)" = 755
done
UNIT_FILES=()
for f in "$SD"/*.service "$SD"/*.target "$SD"/*.socket "$SD"/*.timer "$SD"/*.path; do
    [ -e "$f" ] && UNIT_FILES+=("$f")
done
for f in "${UNIT_FILES[@]}"; do
    u="$(basename "$f")"
    check "unit $u installed unchanged in /usr/local/lib/systemd/system" \
        cmp "$f" "$CAN_ROOT/usr/local/lib/systemd/system/$u"
done
check "can0 drop-in installed as exod.service.d/10-can.conf" \
    cmp "$SD/dropins/exod-can0.conf" "$CAN_ROOT/etc/systemd/system/exod.service.d/10-can.conf"
check "no networkd file without --can" bash -c "! ls '$CAN_ROOT/etc/systemd/network/'* 2>/dev/null"
check "sysusers entry installed as /usr/lib/sysusers.d/exo.conf" cmp "$SD/exo.sysusers" "$CAN_ROOT/usr/lib/sysusers.d/exo.conf"
check "tmpfiles entry installed as /usr/lib/tmpfiles.d/exo.conf" cmp "$SD/exo.tmpfiles" "$CAN_ROOT/usr/lib/tmpfiles.d/exo.conf"

EXO_UID="$(awk -F: '$1 == "exo" { print $3 }' "$CAN_ROOT/etc/passwd" 2>/dev/null)"
EXO_GID="$(awk -F: '$1 == "exo" { print $3 }' "$CAN_ROOT/etc/group" 2>/dev/null)"
check "systemd-sysusers created user and group exo" test -n "$EXO_UID" -a -n "$EXO_GID"
check "exo is a system user (UID < 1000: logind's RemoveIPC= never touches it)" test "${EXO_UID:-99999}" -lt 1000
check "exo has no login shell" bash -c "awk -F: '\$1 == \"exo\" { print \$7 }' '$CAN_ROOT/etc/passwd' | grep -q nologin"
# The role groups of config/exod.toml's [roles] (docs/ipc.md, "Roles").
for g in exo-operator exo-engineer exo-supervisor; do
    check "systemd-sysusers created the role group $g" grep -q "^$g:" "$CAN_ROOT/etc/group"
    check "config/exod.toml grants a role to group $g" grep -Eq "^[a-z]+ = \[\"$g\"\]" "$REPO/config/exod.toml"
done
check "config/exod.toml: reading needs group exo" grep -qx 'read = \["exo"\]' "$REPO/config/exod.toml"
check "systemd-tmpfiles created /run/exo 0750 exo:exo (the runtime directory: locks, command socket)" \
    test "$(stat -c '%a %u %g' "$CAN_ROOT/run/exo" 2>/dev/null)" = "750 $EXO_UID $EXO_GID"
check "systemd-tmpfiles created /run/exo/iceoryx2 0700 exo:exo (the iceoryx2 domain: exo only)" \
    test "$(stat -c '%a %u %g' "$CAN_ROOT/run/exo/iceoryx2" 2>/dev/null)" = "700 $EXO_UID $EXO_GID"
check "nothing of exo in /tmp/iceoryx2 any more" bash -c "! grep -rq /tmp/iceoryx2 '$SD'"
touch "$CAN_ROOT/run/exo/iceoryx2/iox2_probe.data" "$CAN_ROOT/run/exo/exod.exo.lock"
check "tmpfiles --create (the units' ExecStartPre) keeps the runtime files: safe under running services" \
    bash -c "systemd-tmpfiles --root='$CAN_ROOT' --create exo.conf && test -e '$CAN_ROOT/run/exo/iceoryx2/iox2_probe.data' && test -e '$CAN_ROOT/run/exo/exod.exo.lock'"
rm -f "$CAN_ROOT/run/exo/iceoryx2/iox2_probe.data" "$CAN_ROOT/run/exo/exod.exo.lock"
for u in exod exo-logger exo-supervisor; do
    check "$u: ExecStartPre re-creates /run/exo from the installed tmpfiles entry" \
        has_line "$SD/$u.service" "ExecStartPre=+/usr/bin/systemd-tmpfiles --create /usr/lib/tmpfiles.d/exo.conf"
done
check "/etc/exo is 0750 root:exo" test "$(stat -c '%a %u %g' "$CAN_ROOT/etc/exo" 2>/dev/null)" = "750 0 $EXO_GID"
check "/etc/exo/exod.toml is the CAN template config/exod-can.toml, 0640 root:exo" \
    bash -c "cmp '$REPO/config/exod-can.toml' '$CAN_ROOT/etc/exo/exod.toml' && test \"\$(stat -c '%a %u %g' '$CAN_ROOT/etc/exo/exod.toml')\" = '640 0 $EXO_GID'"
check "  ... the CAN rig without auto_start, with values still to fill in (exod refuses it, exit 78)" \
    bash -c "grep -qx 'kind = \"can\"' '$CAN_ROOT/etc/exo/exod.toml' && grep -qx 'auto_start = false' '$CAN_ROOT/etc/exo/exod.toml' && ! grep -q '^auto_start = true' '$CAN_ROOT/etc/exo/exod.toml' && grep -q '= \"FILL IN' '$CAN_ROOT/etc/exo/exod.toml'"
check "exod.service: StateDirectory=exo (the run marker)" test "$(unit_value "$SD/exod.service" StateDirectory)" = exo
check "exo-supervisor.service: StateDirectory=exo-supervisor (the latch survives a restart)" \
    test "$(unit_value "$SD/exo-supervisor.service" StateDirectory)" = exo-supervisor

check "second install changes nothing (idempotent)" run_install --root "$CAN_ROOT"
cp "$OUT" "$WORK/install2.out"
check "  ... and says so ('done: 0 changed')" grep -q 'done: 0 changed' "$WORK/install2.out"

echo "# edited on the rig" >>"$CAN_ROOT/etc/exo/exod.toml"
cp "$CAN_ROOT/etc/exo/exod.toml" "$WORK/edited.toml"
check "install with an edited /etc/exo/exod.toml succeeds" run_install --root "$CAN_ROOT"
check "  ... keeps the edited exod.toml" cmp "$WORK/edited.toml" "$CAN_ROOT/etc/exo/exod.toml"
check "  ... and puts the new one beside it as exod.toml.new" cmp "$REPO/config/exod-can.toml" "$CAN_ROOT/etc/exo/exod.toml.new"

check "offline 'systemctl enable exo.target' works ([Install] WantedBy=multi-user.target)" \
    bash -c "systemctl --root='$CAN_ROOT' enable exo.target && test -L '$CAN_ROOT/etc/systemd/system/multi-user.target.wants/exo.target' && systemctl --root='$CAN_ROOT' disable exo.target"

# ---------------------------------------------------------------------------------------------
say "systemd-analyze verify --root (hardware rig)"
VERIFY=(systemd-analyze verify --man=no --generators=no --recursive-errors=yes)
for f in "${UNIT_FILES[@]}"; do
    u="$(basename "$f")"
    check_quiet "systemd-analyze verify $u (no error, no warning)" "${VERIFY[@]}" --root="$CAN_ROOT" "$u"
done

# Self-tests: verify only warns (exit 0) on a bogus key, in a unit and in a drop-in; make sure
# such warnings reach us, i.e. that a quiet verify above really means a clean unit/drop-in.
BOGUS="$WORK/bogus"
prepare_root "$BOGUS"
run_install --root "$BOGUS" >/dev/null 2>&1
echo "NoSuchKey=1" >>"$BOGUS/usr/local/lib/systemd/system/exod.service"
"${VERIFY[@]}" --root="$BOGUS" exod.service >"$WORK/bogus1.out" 2>&1
check "self-test: verify reports a bogus key in exod.service" grep -q "Unknown key.*NoSuchKey" "$WORK/bogus1.out"
cp "$SD/exod.service" "$BOGUS/usr/local/lib/systemd/system/exod.service"
echo "NoSuchKey=2" >>"$BOGUS/etc/systemd/system/exod.service.d/10-can.conf"
"${VERIFY[@]}" --root="$BOGUS" exod.service >"$WORK/bogus2.out" 2>&1
check "self-test: verify reads exod.service.d/10-can.conf (bogus key reported)" grep -q "10-can.conf.*NoSuchKey" "$WORK/bogus2.out"

# ---------------------------------------------------------------------------------------------
say "systemd-analyze security --offline=true --root"
SCORE="$(exposure "$CAN_ROOT" exod.service)"
echo "exposure: systemd-analyze security --offline=true --root=<root> exod.service -> ${SCORE:-?}"
check "exod.service exposure ${SCORE:-?} <= $MAX_EXPOSURE" \
    awk -v s="${SCORE:-99}" -v m="$MAX_EXPOSURE" 'BEGIN { exit !(s != "" && s + 0 <= m + 0) }'
check "exod.service passes --threshold=30" \
    systemd-analyze security --offline=true --root="$CAN_ROOT" --threshold=30 --no-pager exod.service
for u in exo-supervisor.service exo-logger.service exo-rig-sim.service exo-hmi.service; do
    echo "exposure (informational): $u -> $(exposure "$CAN_ROOT" "$u")"
done
FOX_SCORE="$(exposure "$CAN_ROOT" exo-foxglove.service)"
echo "exposure: exo-foxglove.service -> ${FOX_SCORE:-?}"
check "exo-foxglove.service exposure ${FOX_SCORE:-?} <= 1.0 (docs/deploy.md: 0.9)" \
    awk -v s="${FOX_SCORE:-99}" 'BEGIN { exit !(s != "" && s + 0 <= 1.0) }'

# ---------------------------------------------------------------------------------------------
say "unit contents"
X="$SD/exod.service"
check "exod: Type=notify" test "$(unit_value "$X" Type)" = notify
check "exod: NotifyAccess=main" test "$(unit_value "$X" NotifyAccess)" = main
check "exod: WatchdogSec= set and parses" bash -c "v='$(unit_value "$X" WatchdogSec)'; test -n \"\$v\" && systemd-analyze timespan \"\$v\" >/dev/null"
check "exod: LimitRTPRIO= in 1..99" bash -c "v='$(unit_value "$X" LimitRTPRIO)'; [ \"\$v\" -ge 1 ] && [ \"\$v\" -le 99 ]"
check "exod: LimitMEMLOCK=infinity" test "$(unit_value "$X" LimitMEMLOCK)" = infinity
check "exod: CPUAffinity= set" test -n "$(unit_value "$X" CPUAffinity)"
check "exod: RestrictAddressFamilies= is an allow list with AF_CAN" \
    bash -c "v='$(unit_values "$X" RestrictAddressFamilies | tr '\n' ' ')'; [[ \"\$v\" != '~'* ]] && [[ \" \$v \" == *' AF_CAN '* ]]"
check "exod: no AF_INET/AF_INET6/AF_NETLINK/AF_PACKET" \
    bash -c "! grep -E '^RestrictAddressFamilies=.*AF_(INET|INET6|NETLINK|PACKET)' '$X'"
check "exod: NoNewPrivileges=yes" test "$(unit_value "$X" NoNewPrivileges)" = yes
check "exod: static non-root User= and Group=" \
    bash -c "u='$(unit_value "$X" User)'; g='$(unit_value "$X" Group)'; [ -n \"\$u\" ] && [ \"\$u\" != root ] && [ -n \"\$g\" ] && ! grep -q '^DynamicUser=yes' '$X'"
check "exod: the user is the one sysusers creates" test "$(unit_value "$X" User)" = exo
check "exod: CapabilityBoundingSet= and AmbientCapabilities= empty" \
    bash -c "has() { grep -qx \"\$1\" '$X'; }; has 'CapabilityBoundingSet=' && has 'AmbientCapabilities=' && ! grep -Eq '^(CapabilityBoundingSet|AmbientCapabilities)=.+' '$X'"
check "exod: Restart=on-failure" test "$(unit_value "$X" Restart)" = on-failure
check "exod: no DynamicUser=yes (the iceoryx2 domain is shared by one static user)" \
    bash -c "! grep -Eq '^DynamicUser=(yes|true|1)' '$X'"
check "exod: no PrivateUsers=yes (SO_PEERCRED would show every client as nobody: no roles)" \
    bash -c "! grep -Eq '^PrivateUsers=(yes|true|1|self|identity)' '$X'"
check "exod: RestrictRealtime=no" test "$(unit_value "$X" RestrictRealtime)" = no
check "exod: ReadWritePaths= includes /run/exo" bash -c "grep -Eq '^ReadWritePaths=(.* )?-?/run/exo/?( |\$)' '$X'"
check "exod: ProtectSystem=strict" test "$(unit_value "$X" ProtectSystem)" = strict
check "exod: PartOf=exo.target" has_line "$X" "PartOf=exo.target"
check "exod: ExecStart runs 'exod run --config /etc/exo/exod.toml'" \
    test "$(unit_value "$X" ExecStart)" = "/usr/local/bin/exod run --config /etc/exo/exod.toml"

for name in exo-logger exo-supervisor exo-foxglove exo-hmi; do
    X="$SD/$name.service"
    check "$name: RestrictAddressFamilies= excludes AF_CAN" \
        bash -c "v='$(unit_values "$X" RestrictAddressFamilies | tr '\n' ' ')'; [ -n \"\$v\" ] && if [[ \"\$v\" == '~'* ]]; then [[ \" \$v \" == *AF_CAN* ]]; else [[ \" \$v \" != *AF_CAN* ]]; fi"
    check "$name: User=exo" test "$(unit_value "$X" User)" = exo
    check "$name: PartOf=exo.target" has_line "$X" "PartOf=exo.target"
    check "$name: After=exod.service" bash -c "grep -Eq '^After=.*exod\.service' '$X'"
    check "$name: Restart=on-failure" test "$(unit_value "$X" Restart)" = on-failure
    check "$name: NoNewPrivileges=yes, no capabilities" \
        bash -c "grep -qx 'NoNewPrivileges=yes' '$X' && grep -qx 'CapabilityBoundingSet=' '$X'"
    check "$name: no DynamicUser=yes (it shares the iceoryx2 domain with exod's user)" \
        bash -c "! grep -Eq '^DynamicUser=(yes|true|1)' '$X'"
    check "$name: ReadWritePaths= includes /run/exo" bash -c "grep -Eq '^ReadWritePaths=(.* )?-?/run/exo/?( |\$)' '$X'"
done
X="$SD/exo-hmi.service"
check "exo-hmi: SupplementaryGroups=exo-operator only (operator at exod, never engineer or supervisor)" \
    test "$(unit_values "$X" SupplementaryGroups | tr '\n' ' ')" = "exo-operator "
check "exo-hmi: no PrivateUsers=yes (it would not map the operator group)" \
    bash -c "! grep -Eq '^PrivateUsers=(yes|true|1|self|identity)' '$X'"
check "exo-hmi: listens on the loopback, and IPAddressAllow=localhost / IPAddressDeny=any enforce it" \
    bash -c "[[ '$(unit_value "$X" ExecStart)' == *' --listen 127.0.0.1:'* ]] && [ '$(unit_value "$X" IPAddressAllow)' = localhost ] && [ '$(unit_value "$X" IPAddressDeny)' = any ]"
check "exo-hmi: --secure-cookie (browsers come through the TLS proxy)" \
    bash -c "[[ ' $(unit_value "$X" ExecStart) ' == *' --secure-cookie '* ]]"
check "exo-hmi: profiles in its StateDirectory, audit in its LogsDirectory" \
    bash -c "v='$(unit_value "$X" ExecStart)'; [ '$(unit_value "$X" StateDirectory)' = exo/patients ] && [ '$(unit_value "$X" LogsDirectory)' = exo ] && [[ \"\$v\" == *' --data-dir /var/lib/exo/patients '* ]] && [[ \"\$v\" == *' --audit /var/log/exo/hmi-audit.log '* ]]"
check "exo-hmi: not wanted by exo.target (a web server is opt-in)" \
    bash -c "! grep -Eq '^Wants=.*exo-hmi' '$SD/exo.target'"
check "exo-hmi: WantedBy=exo.target (so \`systemctl enable exo-hmi\` works and adds it to the stack)" \
    test "$(unit_value "$X" WantedBy)" = exo.target
X="$SD/exo-supervisor.service"
check "exo-supervisor: SupplementaryGroups=exo-supervisor (its stop is a protective stop by this group)" \
    test "$(unit_value "$X" SupplementaryGroups)" = exo-supervisor
check "exo-supervisor: no PrivateUsers=yes (it would not map the supervisor group)" \
    bash -c "! grep -Eq '^PrivateUsers=(yes|true|1|self|identity)' '$X'"
check "only exo-supervisor.service holds the supervisor group" \
    bash -c "[ \"\$(grep -l '^SupplementaryGroups=.*exo-supervisor' '$SD'/*.service | wc -l)\" = 1 ]"
X="$SD/exo-logger.service"
check "exo-logger: LogsDirectory=exo" test "$(unit_value "$X" LogsDirectory)" = exo
check "exo-logger: ExecStart records into the LogsDirectory with rotation and retention on" \
    bash -c "v='$(unit_value "$X" ExecStart)'; [[ \"\$v\" == '/usr/local/bin/exo-logger record --dir /var/log/exo '* ]] && for o in --rotate-mb --max-total-mb --min-free-mb; do [[ \" \$v \" == *\" \$o \"[0-9]* ]] || exit 1; done"
check "exo-logger: TimeoutStopSec >= 15s (time to close the MCAP file)" \
    bash -c "us=\$(systemd-analyze timespan '$(unit_value "$X" TimeoutStopSec)' | sed -n 's/.*μs: *//p'); [ \"\${us:-0}\" -ge 15000000 ]"
X="$SD/exo-foxglove.service"
check "exo-foxglove: off by default (exo.target does not want it; [Install] WantedBy=exo.target)" \
    bash -c "! grep -Eq '^(Wants|Requires)=.*exo-foxglove' '$SD/exo.target' && test '$(unit_value "$X" WantedBy)' = exo.target"
check "exo-foxglove: offline 'systemctl enable exo-foxglove' adds it to exo.target, disable removes it" \
    bash -c "systemctl --root='$CAN_ROOT' enable exo-foxglove.service && test -L '$CAN_ROOT/etc/systemd/system/exo.target.wants/exo-foxglove.service' && systemctl --root='$CAN_ROOT' disable exo-foxglove.service && ! test -e '$CAN_ROOT/etc/systemd/system/exo.target.wants/exo-foxglove.service'"
check "exo-foxglove: TCP on the loopback only (IPAddressDeny=any, IPAddressAllow=localhost, no PrivateNetwork)" \
    bash -c "test '$(unit_value "$X" IPAddressDeny)' = any && test '$(unit_value "$X" IPAddressAllow)' = localhost && ! grep -Eq '^PrivateNetwork=(yes|true|1)' '$X'"
check "exo-foxglove: AF_UNIX and AF_INET/AF_INET6 only" \
    test "$(unit_value "$X" RestrictAddressFamilies)" = "AF_UNIX AF_INET AF_INET6"
check "exo-foxglove: RestrictRealtime=yes" test "$(unit_value "$X" RestrictRealtime)" = yes
check "exo-foxglove: ExecStart serves 127.0.0.1:8765" \
    test "$(unit_value "$X" ExecStart)" = "/usr/local/bin/exo-foxglove --listen 127.0.0.1:8765"
X="$SD/exo-rig-sim.service"
check "exo-rig-sim: AF_CAN allowed, bound to vcan0" \
    bash -c "grep -Eq '^RestrictAddressFamilies=.*AF_CAN' '$X' && grep -qx 'BindsTo=sys-subsystem-net-devices-vcan0.device' '$X'"
check "exo-rig-sim: ExecStart runs 'exo-rig-sim --iface vcan0 --mode realtime'" \
    test "$(unit_value "$X" ExecStart)" = "/usr/local/bin/exo-rig-sim --iface vcan0 --mode realtime"
X="$SD/exo.target"
check "exo.target wants exod, exo-supervisor and exo-logger" \
    bash -c "w='$(unit_values "$X" Wants | tr '\n' ' ')'; for u in exod exo-supervisor exo-logger; do [[ \" \$w \" == *\" \$u.service \"* ]] || exit 1; done"
for v in can0:exod-can0.conf vcan0:exod-vcan0-sim.conf; do
    i="${v%%:*}"; X="$SD/dropins/${v#*:}"
    check "drop-in ${v#*:}: BindsTo= and After= sys-subsystem-net-devices-$i.device" \
        bash -c "grep -qx 'BindsTo=sys-subsystem-net-devices-$i.device' '$X' && grep -qx 'After=sys-subsystem-net-devices-$i.device' '$X'"
done
check "drop-in exod-vcan0-sim.conf pulls in and orders after exo-rig-sim.service" \
    bash -c "grep -qx 'Wants=exo-rig-sim.service' '$SD/dropins/exod-vcan0-sim.conf' && grep -qx 'After=exo-rig-sim.service' '$SD/dropins/exod-vcan0-sim.conf'"

# ---------------------------------------------------------------------------------------------
say "systemd-networkd files"
NETWORKD="${EXO_NETWORKD:-/lib/systemd/systemd-networkd}"
if [ -x "$NETWORKD" ]; then
    strings "$NETWORKD" 2>/dev/null | grep -E '^[A-Z][A-Za-z]*\.[A-Z][A-Za-z0-9]*$' | sort -u >"$WORK/networkd.keys"
    for f in "$SD"/*.network "$SD"/*.netdev; do
        [ -e "$f" ] || continue
        awk '/^\[/ { gsub(/[][]/, ""); s = $0; next } /^[A-Za-z]/ { split($0, kv, "="); print s "." kv[1] }' "$f" >"$WORK/keys"
        check "$(basename "$f"): every Section.Key is known to this systemd-networkd" \
            bash -c "missing=\$(grep -vxFf '$WORK/networkd.keys' '$WORK/keys'); [ -z \"\$missing\" ] || { echo \"unknown: \$missing\"; exit 1; }"
    done
else
    skip "networkd files: every Section.Key is known to systemd-networkd" "$NETWORKD not installed"
fi
X="$SD/80-can0.network"
check "80-can0.network: Name=can0, BitRate=1M, RestartSec= parses" \
    bash -c "grep -qx 'Name=can0' '$X' && grep -qx 'BitRate=1M' '$X' && systemd-analyze timespan '$(unit_value "$X" RestartSec)' >/dev/null"
check "80-vcan0.netdev: Name=vcan0 Kind=vcan" \
    bash -c "grep -qx 'Name=vcan0' '$SD/80-vcan0.netdev' && grep -qx 'Kind=vcan' '$SD/80-vcan0.netdev'"
check "80-vcan0.network matches vcan0" grep -qx 'Name=vcan0' "$SD/80-vcan0.network"

# ---------------------------------------------------------------------------------------------
say "install.sh --root --can vcan0 (simulation rig), switching, --uninstall"
check "install.sh --root --no-build --can vcan0 succeeds" run_install --root "$SIM_ROOT" --can vcan0
check "vcan0 drop-in installed as exod.service.d/10-can.conf" \
    cmp "$SD/dropins/exod-vcan0-sim.conf" "$SIM_ROOT/etc/systemd/system/exod.service.d/10-can.conf"
check "the simulation rig gets config/exod.toml" cmp "$REPO/config/exod.toml" "$SIM_ROOT/etc/exo/exod.toml"
check "80-vcan0.netdev and 80-vcan0.network installed" \
    bash -c "cmp '$SD/80-vcan0.netdev' '$SIM_ROOT/etc/systemd/network/80-vcan0.netdev' && cmp '$SD/80-vcan0.network' '$SIM_ROOT/etc/systemd/network/80-vcan0.network'"
for u in exod.service exo-rig-sim.service; do
    check_quiet "systemd-analyze verify $u on the simulation rig" "${VERIFY[@]}" --root="$SIM_ROOT" "$u"
done
check "exod.service exposure on the simulation rig <= $MAX_EXPOSURE" \
    systemd-analyze security --offline=true --root="$SIM_ROOT" --threshold=30 --no-pager exod.service
check "install without --can keeps the vcan0 binding (0 changed)" \
    bash -c "CARGO_TARGET_DIR='$STUB_TARGET' '$INSTALL' --no-build --root '$SIM_ROOT' | grep -q 'done: 0 changed'"
check "install --can can0 switches the binding" run_install --root "$SIM_ROOT" --can can0
check "  ... to the can0 drop-in" cmp "$SD/dropins/exod-can0.conf" "$SIM_ROOT/etc/systemd/system/exod.service.d/10-can.conf"
check "  ... keeps the simulation config and puts the CAN template beside it as exod.toml.new" \
    bash -c "cmp '$REPO/config/exod.toml' '$SIM_ROOT/etc/exo/exod.toml' && cmp '$REPO/config/exod-can.toml' '$SIM_ROOT/etc/exo/exod.toml.new'"
check "  ... installs 80-can0.network and removes the vcan0 networkd files" \
    bash -c "cmp '$SD/80-can0.network' '$SIM_ROOT/etc/systemd/network/80-can0.network' && ! test -e '$SIM_ROOT/etc/systemd/network/80-vcan0.netdev' && ! test -e '$SIM_ROOT/etc/systemd/network/80-vcan0.network'"
check "an enabled exo-foxglove and exo-hmi on the simulation rig (to be disabled by --uninstall)" \
    systemctl --root="$SIM_ROOT" enable exo-foxglove.service exo-hmi.service
check "install.sh --uninstall --root succeeds" "$INSTALL" --uninstall --root "$SIM_ROOT"
check "  ... removes units, drop-in, binaries, sysusers/tmpfiles entries, networkd files" \
    bash -c "cd '$SIM_ROOT' && for p in usr/local/lib/systemd/system/exod.service usr/local/lib/systemd/system/exo-foxglove.service usr/local/bin/exo-foxglove etc/systemd/system/exo.target.wants/exo-foxglove.service usr/local/lib/systemd/system/exo-hmi.service usr/local/bin/exo-hmi etc/systemd/system/exo.target.wants/exo-hmi.service usr/local/lib/systemd/system/exo.target etc/systemd/system/exod.service.d usr/local/bin/exod usr/local/bin/exo-rig-sim usr/lib/sysusers.d/exo.conf usr/lib/tmpfiles.d/exo.conf etc/systemd/network/80-can0.network; do if [ -e \"\$p\" ] || [ -L \"\$p\" ]; then echo \"still there: \$p\"; exit 1; fi; done"
check "  ... keeps /etc/exo/exod.toml" test -f "$SIM_ROOT/etc/exo/exod.toml"
check "second --uninstall is a no-op" bash -c "'$INSTALL' --uninstall --root '$SIM_ROOT' | grep -q 'done: 0 changed'"

# ---------------------------------------------------------------------------------------------
echo
echo "systemd: $PASSED passed, $FAILED failed, $SKIPPED skipped"
[ "$FAILED" -eq 0 ] && [ "$PASSED" -gt 0 ]
