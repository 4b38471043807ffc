#!/usr/bin/env bash
# tests/vcan/run.sh -- the ONE entry point of the vcan (virtual SocketCAN) suite.
#
# Usage:
#   tests/vcan/run.sh [--vm|--native] [--no-install] [--no-build] [CASE_FILTER...]
#   tests/vcan/run.sh --list
#
# What it does, in order (every step is idempotent and skipped when already done):
#   1. installs the Debian packages it needs (qemu, kmod, iproute2, can-utils, busybox-static, ...)
#   2. creates a Python venv in tests/vcan/work/venv with tests/vcan/requirements.txt
#      (virtme-ng, canopen, ...)
#   3. PREBUILD (on the host, never in the VM): cargo build --profile $EXO_PROFILE --workspace --bins, test
#      binaries, and every tests/vcan/prebuild.d/*.sh hook  -> see prebuild() below
#   4. if the running kernel can create a vcan interface, runs the suite natively; otherwise it
#      fetches Debian's PREEMPT_RT kernel into tests/vcan/work/kernel (and builds virtiofsd once
#      into tests/vcan/work/tools), boots it under QEMU (TCG) with virtme-ng sharing the host
#      filesystem read-only and tests/vcan/work/out writable, and runs the suite inside (this
#      script with --inside).
#   5. prints every case's result and, as the very last line,
#      `vcan: N passed, M failed, K skipped`. Exit status is 0 only if M == 0 and N > 0.
#
# Cases are tests/vcan/cases/*.sh, run in lexical order, each with a per-case timeout.
# Exit 0 = pass, 77 = skipped (the case prints `SKIP: <reason>` first: `vcan_skip` in
# helpers/lib.sh; counted as skipped, never as passed), anything else = fail.
# `run.sh --summarize OUT_DIR EXPECTED` prints the report of a finished run's OUT_DIR (the same
# code the run ends with; tests/skip-accounting.sh checks it). Every case gets these
# environment variables:
#   VCAN_IF          the vcan interface, up (vcan0)
#   EXO_BIN_DIR      target/$EXO_PROFILE of the workspace (binaries built by the prebuild step)
#   EXO_PROFILE      the cargo profile of those binaries (default ci: the test suite's build,
#                    shared with tests/run-all.sh's cargo test; release for the shipped build)
#   EXO_ROOT         the workspace root
#   VCAN_OUT         a writable, per-case directory for logs and captures
#   VCAN_TEST_BINS   a TSV (package<TAB>target<TAB>kind<TAB>path) of prebuilt cargo test binaries
#   VCAN_PYTHON      full path of the venv python (has requirements.txt installed)
#   VCAN_HELPERS     tests/vcan/helpers
#   VCAN_MODE        "vm" or "native"
#   VCAN_TIME_SCALE  multiply your own timeouts by this (1 native, ~15 under TCG)
# and can `source "$VCAN_HELPERS/lib.sh"` for small helpers (vcan_wait_for, scaled sleeps).
# Each case's stdout+stderr goes to tests/vcan/work/out/<case>.log (visible on the host).
#
# Tunables (environment):
#   VCAN_FORCE=vm|native       force the mode (same as --vm / --native)
#   VCAN_CASE_TIMEOUT=SECS     per-case timeout (default 300 native, 1800 in the VM)
#   VCAN_VM_TIMEOUT=SECS       whole-VM timeout (default 5400)
#   VCAN_OUT_DIR=DIR           results here instead of tests/vcan/work/out (two runs at once)
#   VCAN_VM_CPUS / VCAN_VM_MEMORY   (default 2 / 2G)
#   VCAN_TIME_SCALE            override the timeout scale given to cases
#   VCAN_KERNEL_PKG            use this kernel package instead of asking apt what
#                              linux-image-rt-amd64 depends on
#   VCAN_KERNEL_REFRESH=1      ask apt again even if a kernel is already extracted
#   VCAN_TRACE=1               run the cases with bash -x (timestamped) into their logs
#   VCAN_VIRTIOFS=0            do not build/use virtiofsd (9p root: slower)
#   VCAN_SKIP_INSTALL=1 / VCAN_SKIP_BUILD=1   same as --no-install / --no-build
set -uo pipefail

VCAN_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
EXO_ROOT="$(cd "$VCAN_DIR/../.." && pwd)"
WORK="$VCAN_DIR/work"
OUT="${VCAN_OUT_DIR:-$WORK/out}"
VENV="$WORK/venv"
KDIR="$WORK/kernel"
SELF="$VCAN_DIR/run.sh"
export EXO_PROFILE="${EXO_PROFILE:-ci}"

APT_PACKAGES=(qemu-system-x86 kmod iproute2 can-utils busybox-static python3-venv util-linux coreutils)

log() { printf '[vcan %s] %s\n' "$(date +%H:%M:%S)" "$*" >&2; }
# A case's exit status when it did not run its check (automake's convention).
SKIP_RC=77
# status_of RC: PASS, SKIP or FAIL for a case's exit status.
status_of() {
    case "$1" in
        0) echo PASS ;;
        "$SKIP_RC") echo SKIP ;;
        *) echo FAIL ;;
    esac
}
# On the host, a fatal error still ends with the summary line (as one failure).
HOST_MODE=0
die() {
    log "ERROR: $*"
    [ "$HOST_MODE" = 1 ] && echo "vcan: 0 passed, 1 failed, 0 skipped"
    exit 2
}
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# ---------------------------------------------------------------------------------------------
# Inside mode: runs where vcan works (in the guest, or natively). Sets up vcan0, runs the cases,
# writes $OUT/results.tsv and $OUT/inside.rc. Prints nothing that the host needs to see: in the
# VM, stdout is not visible; everything goes to files in $OUT.
# ---------------------------------------------------------------------------------------------
inside_main() {
    local out="$1"
    # shellcheck disable=SC1091
    source "$out/env.sh" || { echo 3 >"$out/inside.rc"; return 3; }
    export PATH="/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin:$PATH"
    local ilog="$out/inside.log"
    : >"$out/results.tsv"
    {
        echo "inside: mode=$VCAN_MODE kernel=$(uname -r) nproc=$(nproc) user=$(id -u)"
        # AF_CAN + CAN_RAW are otherwise only auto-loaded by the first socket(); load them now so
        # /proc/net/can/* (receiver lists, stats) exist from the start for the cases.
        modprobe can 2>/dev/null || true
        modprobe can-raw 2>/dev/null || true
        if ! ip link show "$VCAN_IF" >/dev/null 2>&1; then
            modprobe vcan || echo "inside: modprobe vcan failed (maybe built in)"
            ip link add dev "$VCAN_IF" type vcan || { echo "inside: cannot create $VCAN_IF"; echo 4 >"$out/inside.rc"; return 4; }
            echo "$VCAN_IF" >"$out/.created_if"
        fi
        ip link set up "$VCAN_IF" || { echo "inside: cannot bring $VCAN_IF up"; echo 4 >"$out/inside.rc"; return 4; }
        ip -details link show "$VCAN_IF"
    } >>"$ilog" 2>&1 || return $?

    local case_file name t0 rc dur
    for case_file in "$VCAN_DIR"/cases/*.sh; do
        [ -e "$case_file" ] || continue
        name="$(basename "$case_file" .sh)"
        case_selected "$name" || continue
        mkdir -p "$out/$name"
        t0="$(now)"
        echo "inside: running $name (timeout ${VCAN_CASE_TIMEOUT}s)" >>"$ilog"
        # timeout (without --foreground) makes itself a process group, here with the subshell's
        # pid: everything the case starts is in it, whatever the case's own traps do.
        (
            cd "$out/$name" || exit 99
            export VCAN_OUT="$out/$name"
            if [ "${VCAN_TRACE:-0}" = 1 ]; then
                # (bash ignores an exported PS4 when running as root)
                exec timeout -k 10 "$VCAN_CASE_TIMEOUT" bash -c 'PS4="+ [\${EPOCHREALTIME}] "; set -x; source "$0"' "$case_file"
            fi
            exec timeout -k 10 "$VCAN_CASE_TIMEOUT" bash "$case_file"
        ) >"$out/$name.log" 2>&1 </dev/null &
        local group=$!
        wait "$group"
        rc=$?
        dur="$(elapsed "$t0")"
        [ "$rc" -eq 124 ] && echo "vcan harness: case timed out after ${VCAN_CASE_TIMEOUT}s" >>"$out/$name.log"
        end_case_group "$group" >>"$out/$name.log" 2>&1
        printf '%s\t%s\t%s\t%s\n' "$name" "$(status_of "$rc")" "$rc" "$dur" >>"$out/results.tsv"
        echo "inside: $name rc=$rc ${dur}s" >>"$ilog"
        # A case must not leave the interface down for the next one.
        ip link set up "$VCAN_IF" >>"$ilog" 2>&1 || true
    done
    if [ -f "$out/.created_if" ] && [ "$VCAN_MODE" = native ]; then
        ip link del "$(cat "$out/.created_if")" >>"$ilog" 2>&1 || true
    fi
    sync
    echo 0 >"$out/inside.rc"
    return 0
}

# end_case_group PGID: the next case starts on a clean rig. A case that ends early (a failed
# check) may leave its exod, drive or clients running; a leftover exod holds the prefix's lock
# and the next case's exod rightly refuses to start as a second master (seen in CI: case 13 after
# a failed case 12). What is left of the group gets SIGTERM (exod's controlled stop, which can
# take its stop ramp), then SIGKILL if it is still there after VCAN_END_GRACE_S (scaled), and the
# harness waits until the group is empty.
end_case_group() {
    local group="$1" left
    left="$(group_members "$group")"
    [ -n "$left" ] || return 0
    echo "vcan harness: the case left these running; ending them:"
    echo "$left"
    kill -TERM -- "-$group" 2>/dev/null
    local grace deadline killed=0
    grace="$(awk -v s="${VCAN_END_GRACE_S:-20}" -v k="${VCAN_TIME_SCALE:-1}" 'BEGIN { printf "%d", s * k + 1 }')"
    deadline=$((SECONDS + grace))
    while [ -n "$(group_members "$group")" ]; do
        if [ "$killed" = 0 ] && [ "$SECONDS" -ge "$deadline" ]; then
            echo "vcan harness: still running after ${grace}s: SIGKILL"
            kill -KILL -- "-$group" 2>/dev/null
            killed=1
        fi
        sleep 0.2
    done
    echo "vcan harness: the case's processes are gone"
}
# group_members PGID: the live processes of the group (zombies awaiting their reaper are gone).
group_members() {
    ps -e -o pgid=,stat=,pid=,args= | awk -v g="$1" '$1 == g && $2 !~ /^Z/ { $1 = ""; $2 = ""; print }'
}

CASE_FILTERS=()
case_selected() {
    [ "${#CASE_FILTERS[@]}" -eq 0 ] && return 0
    local f
    for f in "${CASE_FILTERS[@]}"; do
        # shellcheck disable=SC2053
        [[ "$1" == $f || "$1" == *"$f"* ]] && return 0
    done
    return 1
}

# ---------------------------------------------------------------------------------------------
# Host side: installs.
# ---------------------------------------------------------------------------------------------
pkg_installed() { [ "$(dpkg-query -W -f='${db:Status-Abbrev}' "$1" 2>/dev/null)" = "ii " ]; }

APT_UPDATED=0
apt_update_once() {
    [ "$APT_UPDATED" = 1 ] && return 0
    log "apt-get update"
    apt-get -o DPkg::Lock::Timeout=600 update -qq >"$WORK/apt-update.log" 2>&1 || die "apt-get update failed (see $WORK/apt-update.log)"
    APT_UPDATED=1
}

ensure_apt() {
    local missing=() p
    for p in "${APT_PACKAGES[@]}"; do pkg_installed "$p" || missing+=("$p"); done
    if [ "${#missing[@]}" -eq 0 ]; then
        log "apt packages: already installed"
        return 0
    fi
    [ "$(id -u)" = 0 ] || die "need root to install: ${missing[*]}"
    apt_update_once
    log "apt-get install ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends "${missing[@]}" \
        >"$WORK/apt-install.log" 2>&1 || die "apt-get install failed (see $WORK/apt-install.log)"
}

# The interpreter itself, not a pyenv shim or a wrapper: the guest has a different PATH.
host_python() {
    local py
    py="$(command -v python3)" || die "python3 not found"
    "$py" -c 'import os, sys; print(os.path.realpath(sys.executable))'
}

ensure_venv() {
    local req="$VCAN_DIR/requirements.txt" stamp="$VENV/.vcan-requirements"
    if [ -x "$VENV/bin/python" ] && [ -f "$stamp" ] && cmp -s "$req" "$stamp"; then
        log "python venv: up to date ($VENV)"
        return 0
    fi
    local py
    py="$(host_python)"
    if [ ! -x "$VENV/bin/python" ]; then
        log "creating venv with $py"
        "$py" -m venv "$VENV" >"$WORK/venv.log" 2>&1 || die "python3 -m venv failed (see $WORK/venv.log)"
    fi
    log "pip install -r requirements.txt"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$req" >>"$WORK/venv.log" 2>&1 \
        || die "pip install failed (see $WORK/venv.log)"
    cp "$req" "$stamp"
}

# Debian's PREEMPT_RT kernel package, extracted into $KDIR/<pkg>/ (boot/ + lib/modules/).
KVER=""
VMLINUZ=""
ensure_kernel() {
    local pkg=""
    if [ -n "${VCAN_KERNEL_PKG:-}" ]; then
        pkg="$VCAN_KERNEL_PKG"
    elif [ -f "$KDIR/current" ] && [ "${VCAN_KERNEL_REFRESH:-0}" != 1 ]; then
        pkg="$(cat "$KDIR/current")"
    else
        pkg="$(apt-cache depends linux-image-rt-amd64 2>/dev/null | awk '/Depends: linux-image-/ { print $2; exit }')"
        if [ -z "$pkg" ]; then
            apt_update_once
            pkg="$(apt-cache depends linux-image-rt-amd64 2>/dev/null | awk '/Depends: linux-image-/ { print $2; exit }')"
        fi
        [ -n "$pkg" ] || die "apt-cache depends linux-image-rt-amd64 gave no kernel package"
    fi
    KVER="${pkg#linux-image-}"
    KVER="${KVER%-unsigned}"
    local root="$KDIR/$pkg"
    VMLINUZ="$root/boot/vmlinuz-$KVER"
    if [ ! -f "$VMLINUZ" ] || [ ! -d "$root/lib/modules/$KVER" ]; then
        mkdir -p "$KDIR/debs"
        if ! ls "$KDIR/debs/${pkg}_"*.deb >/dev/null 2>&1; then
            log "apt-get download $pkg"
            (cd "$KDIR/debs" && apt-get download "$pkg" >"$WORK/kernel-download.log" 2>&1) || {
                apt_update_once
                (cd "$KDIR/debs" && apt-get download "$pkg" >"$WORK/kernel-download.log" 2>&1) \
                    || die "apt-get download $pkg failed (see $WORK/kernel-download.log)"
            }
        fi
        log "extracting $pkg"
        rm -rf "$root.tmp"
        mkdir -p "$root.tmp"
        dpkg -x "$(ls "$KDIR/debs/${pkg}_"*.deb | tail -n1)" "$root.tmp" || die "dpkg -x failed"
        rm -rf "$root"
        mv "$root.tmp" "$root"
    fi
    [ -f "$VMLINUZ" ] || die "no $VMLINUZ in $pkg"
    echo "$pkg" >"$KDIR/current"
    # No copy into the host's /lib/modules is needed: vng finds lib/modules/$KVER next to
    # boot/vmlinuz-$KVER in the extracted package, runs `depmod -b` on it, and bind-links it
    # into the guest's /lib/modules.
    log "kernel: $pkg ready ($VMLINUZ)"
}

# virtiofsd (the Rust one) lets vng share the host root over virtio-fs with caching instead of
# 9p: python3 starts in ~2 s instead of ~7 s under TCG, a whole run is ~1/3 faster. Debian 12
# does not package it (qemu's old C virtiofsd is ignored by vng), so it is built once from
# crates.io into tests/vcan/work/tools. Optional: on failure the suite falls back to 9p.
VIRTIOFSD_VERSION=1.14.0
TOOLS="$WORK/tools"
ensure_virtiofsd() {
    [ "${VCAN_VIRTIOFS:-1}" = 1 ] || { log "virtiofsd: disabled (VCAN_VIRTIOFS=0), using 9p"; return 0; }
    if [ -x "$TOOLS/bin/virtiofsd" ] && "$TOOLS/bin/virtiofsd" --version >/dev/null 2>&1; then
        log "virtiofsd: already built"
        return 0
    fi
    if command -v virtiofsd >/dev/null 2>&1 && virtiofsd --version >/dev/null 2>&1; then
        log "virtiofsd: using $(command -v virtiofsd)"
        return 0
    fi
    command -v cargo >/dev/null 2>&1 || { log "virtiofsd: no cargo, using 9p"; return 0; }
    local missing=() p
    for p in libseccomp-dev libcap-ng-dev pkg-config; do pkg_installed "$p" || missing+=("$p"); done
    if [ "${#missing[@]}" -gt 0 ]; then
        apt_update_once
        DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends "${missing[@]}" \
            >>"$WORK/apt-install.log" 2>&1 || { log "virtiofsd: build deps failed to install, using 9p"; return 0; }
    fi
    log "virtiofsd: cargo install virtiofsd@$VIRTIOFSD_VERSION (once, ~1 min)"
    if cargo install --locked --quiet --root "$TOOLS" --target-dir "$TOOLS/build" "virtiofsd@$VIRTIOFSD_VERSION" \
        >"$WORK/virtiofsd-build.log" 2>&1; then
        rm -rf "$TOOLS/build"
    else
        log "virtiofsd: build failed (see $WORK/virtiofsd-build.log), using 9p"
    fi
    return 0
}

# ---------------------------------------------------------------------------------------------
# PREBUILD -- everything the cases need is built HERE, on the host, before the VM boots.
# The VM must not build anything (it has no writable target dir and would be ~13x slower).
# To extend: add a line at EXTEND HERE below, or drop a bash snippet into
# tests/vcan/prebuild.d/NAME.sh (sourced in a subshell with EXO_ROOT, EXO_BIN_DIR, OUT and
# VCAN_TEST_BINS set; it can call `record_test_bins cargo test --profile "$EXO_PROFILE" -p CRATE --no-run ...`).
# ---------------------------------------------------------------------------------------------
record_test_bins() {
    # Runs a `cargo test --no-run` command and appends its test executables to $VCAN_TEST_BINS.
    local json="$OUT/cargo-test-msgs.json"
    (cd "$EXO_ROOT" && "$@" --message-format=json) >"$json" 2>>"$OUT/prebuild.log" || return 1
    "$VENV/bin/python" - "$json" >>"$VCAN_TEST_BINS" <<'EOF' || return 1
import json, sys
for line in open(sys.argv[1]):
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m.get("profile", {}).get("test"):
        t = m["target"]
        pkg = m["package_id"].split("#")[-1].split("@")[0].split("/")[-1].split(" ")[0]
        print(f"{pkg}\t{t['name']}\t{','.join(t['kind'])}\t{m['executable']}")
EOF
}

prebuild() {
    : >"$VCAN_TEST_BINS"
    log "prebuild: cargo build --profile $EXO_PROFILE --workspace --bins"
    (cd "$EXO_ROOT" && cargo build --profile "$EXO_PROFILE" --workspace --bins) >>"$OUT/prebuild.log" 2>&1 || return 1
    log "prebuild: cargo test --profile $EXO_PROFILE -p exo-drivers --no-run"
    record_test_bins cargo test --profile "$EXO_PROFILE" -p exo-drivers --no-run || return 1
    # ---- EXTEND HERE (or in prebuild.d/) ------------------------------------------------------
    local hook
    for hook in "$VCAN_DIR"/prebuild.d/*.sh; do
        [ -e "$hook" ] || continue
        log "prebuild: hook $(basename "$hook")"
        # shellcheck disable=SC1090
        (source "$hook") >>"$OUT/prebuild.log" 2>&1 || return 1
    done
    return 0
}

target_dir() {
    (cd "$EXO_ROOT" && cargo metadata --format-version 1 --no-deps 2>/dev/null) |
        "$VENV/bin/python" -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])' 2>/dev/null ||
        echo "$EXO_ROOT/target"
}

native_vcan_works() {
    modprobe vcan >/dev/null 2>&1 || true
    if ip link add dev vcantest0 type vcan >/dev/null 2>&1; then
        ip link del dev vcantest0 >/dev/null 2>&1 || true
        return 0
    fi
    return 1
}

write_env() {
    local mode="$1" scale="$2" ctimeout="$3"
    {
        printf 'export VCAN_DIR=%q\n' "$VCAN_DIR"
        printf 'export EXO_ROOT=%q\n' "$EXO_ROOT"
        printf 'export EXO_BIN_DIR=%q\n' "$EXO_BIN_DIR"
        printf 'export VCAN_TEST_BINS=%q\n' "$VCAN_TEST_BINS"
        printf 'export VCAN_PYTHON=%q\n' "$VENV/bin/python"
        printf 'export VCAN_HELPERS=%q\n' "$VCAN_DIR/helpers"
        printf 'export VCAN_IF=%q\n' "${VCAN_IF:-vcan0}"
        printf 'export VCAN_MODE=%q\n' "$mode"
        printf 'export VCAN_TIME_SCALE=%q\n' "$scale"
        printf 'export VCAN_CASE_TIMEOUT=%q\n' "$ctimeout"
        printf 'export RUST_BACKTRACE=1\n'
        printf 'export VCAN_TRACE=%q\n' "${VCAN_TRACE:-0}"
        printf 'CASE_FILTERS=('
        local f
        for f in "${CASE_FILTERS[@]+"${CASE_FILTERS[@]}"}"; do printf '%q ' "$f"; done
        printf ')\n'
    } >"$OUT/env.sh"
}

run_vm() {
    local vng="$VENV/bin/vng"
    [ -x "$vng" ] || die "no vng in $VENV"
    local vm_timeout="${VCAN_VM_TIMEOUT:-5400}"
    log "booting $KVER under QEMU/TCG (vng, timeout ${vm_timeout}s); guest log: $OUT/vng.log"
    # vng's exit code is not the command's: the guest writes $OUT/inside.rc and results.tsv.
    # vng runs virtme-run & co. from PATH: put the venv first.
    PATH="$TOOLS/bin:$VENV/bin:$PATH" timeout -k 30 "$vm_timeout" "$vng" --disable-kvm --cpus "${VCAN_VM_CPUS:-2}" --memory "${VCAN_VM_MEMORY:-2G}" \
        --rwdir "$OUT" --run "$VMLINUZ" --user root \
        --exec "/bin/bash $SELF --inside $OUT" >"$OUT/vng.log" 2>&1 </dev/null
    local rc=$?
    log "vng exited with $rc"
    return 0
}

host_main() {
    local mode="${VCAN_FORCE:-auto}" skip_install="${VCAN_SKIP_INSTALL:-0}" skip_build="${VCAN_SKIP_BUILD:-0}"
    while [ $# -gt 0 ]; do
        case "$1" in
            --vm) mode=vm ;;
            --native) mode=native ;;
            --no-install) skip_install=1 ;;
            --no-build) skip_build=1 ;;
            --list)
                for c in "$VCAN_DIR"/cases/*.sh; do basename "$c" .sh; done
                exit 0
                ;;
            -h | --help)
                sed -n '2,/^set -uo/p' "$SELF" | sed 's/^# \{0,1\}//' | grep -v '^set -uo'
                exit 0
                ;;
            -*) die "unknown option $1" ;;
            *) CASE_FILTERS+=("$1") ;;
        esac
        shift
    done

    local t_all step
    t_all="$(now)"
    HOST_MODE=1
    mkdir -p "$WORK"
    # One run at a time on this machine: the out dir and the kernel/venv/tools dirs are shared.
    exec 9>"$WORK/.lock"
    flock -w 7200 9 || die "could not get $WORK/.lock"

    rm -rf "$OUT.prev"
    [ -d "$OUT" ] && mv "$OUT" "$OUT.prev"
    mkdir -p "$OUT"
    # Kept outside out/ so that a --no-build run reuses the last prebuild's list.
    VCAN_TEST_BINS="$WORK/test-bins.tsv"
    touch "$VCAN_TEST_BINS"

    if [ "$skip_install" != 1 ]; then
        step="$(now)"
        ensure_apt
        ensure_venv
        log "install steps: $(elapsed "$step")s"
    fi

    EXO_BIN_DIR="$(target_dir)/$EXO_PROFILE"
    local extra_fail=0
    if [ "$skip_build" != 1 ]; then
        step="$(now)"
        if prebuild; then
            log "prebuild: ok ($(elapsed "$step")s)"
        else
            log "prebuild: FAILED ($(elapsed "$step")s), see $OUT/prebuild.log; cases still run"
            tail -n 30 "$OUT/prebuild.log" >&2
            extra_fail=1
        fi
    fi
    cp "$VCAN_TEST_BINS" "$OUT/test-bins.tsv"

    if [ "$mode" = auto ]; then
        if native_vcan_works; then mode=native; else mode=vm; fi
        log "running kernel $(uname -r): vcan $([ "$mode" = native ] && echo works || echo unavailable) -> $mode"
    fi

    step="$(now)"
    if [ "$mode" = native ]; then
        write_env native "${VCAN_TIME_SCALE:-1}" "${VCAN_CASE_TIMEOUT:-300}"
        inside_main "$OUT"
    else
        if [ "$skip_install" != 1 ]; then
            ensure_kernel
            ensure_virtiofsd
        else
            ensure_kernel_noinstall
        fi
        write_env vm "${VCAN_TIME_SCALE:-15}" "${VCAN_CASE_TIMEOUT:-1800}"
        run_vm
    fi
    log "suite ($mode): $(elapsed "$step")s"

    local expected=0
    for c in "$VCAN_DIR"/cases/*.sh; do
        [ -e "$c" ] && case_selected "$(basename "$c" .sh)" && expected=$((expected + 1))
    done
    log "total: $(elapsed "$t_all")s (mode $mode, logs in $OUT)"
    report "$OUT" "$expected" "$mode" "$extra_fail"
}

# report OUT EXPECTED MODE PREBUILD_FAILED: every case's result from OUT/results.tsv, the
# harness's own failures, and the last line `vcan: N passed, M failed, K skipped`; returns 0
# only if M == 0 and N > 0.
report() {
    local out="$1" expected="$2" mode="$3" extra_fail="$4"
    local passed=0 failed=0 skipped=0 name status rc dur
    if [ "$extra_fail" = 1 ]; then
        printf 'FAIL  %-40s (see %s)\n' "prebuild" "$out/prebuild.log"
        failed=$((failed + 1))
    fi
    if [ ! -s "$out/inside.rc" ]; then
        printf 'FAIL  %-40s (the suite did not complete; see %s)\n' "harness ($mode)" "$out/vng.log $out/inside.log"
        [ -f "$out/vng.log" ] && tail -n 40 "$out/vng.log" >&2
        [ -f "$out/inside.log" ] && tail -n 20 "$out/inside.log" >&2
        failed=$((failed + 1))
    elif [ "$(cat "$out/inside.rc")" != 0 ]; then
        printf 'FAIL  %-40s (inside rc=%s; see %s)\n' "harness ($mode)" "$(cat "$out/inside.rc")" "$out/inside.log"
        tail -n 20 "$out/inside.log" >&2
        failed=$((failed + 1))
    fi
    local seen=0
    if [ -f "$out/results.tsv" ]; then
        while IFS=$'\t' read -r name status rc dur; do
            [ -n "$name" ] || continue
            seen=$((seen + 1))
            # Classified by the exit status itself (the status column is for people).
            case "$(status_of "$rc")" in
                PASS)
                    passed=$((passed + 1))
                    printf 'PASS  %-40s %7ss\n' "$name" "$dur"
                    ;;
                SKIP)
                    skipped=$((skipped + 1))
                    printf 'SKIP  %-40s %7ss  %s\n' "$name" "$dur" \
                        "$(grep -m1 '^SKIP' "$out/$name.log" 2>/dev/null || echo "SKIP: (no reason printed)")"
                    ;;
                *)
                    failed=$((failed + 1))
                    printf 'FAIL  %-40s %7ss  rc=%s  log: %s\n' "$name" "$dur" "$rc" "$out/$name.log"
                    # Every failed check (with the `=== run` line it belongs to), then the tail:
                    # CI shows only this report, and a case of several runs scrolls its first
                    # failure out of any tail.
                    grep -E '^(=== |FAIL)' "$out/$name.log" 2>/dev/null | grep -B1 '^FAIL' | grep -v '^--$' |
                        sed 's/^/      ! /'
                    tail -n 15 "$out/$name.log" 2>/dev/null | sed 's/^/      | /'
                    ;;
            esac
        done <"$out/results.tsv"
    fi
    if [ "$seen" -lt "$expected" ] && [ -s "$out/inside.rc" ] && [ "$(cat "$out/inside.rc")" = 0 ]; then
        printf 'FAIL  %-40s (%d of %d cases reported)\n' "harness" "$seen" "$expected"
        failed=$((failed + 1))
    fi
    echo "vcan: $passed passed, $failed failed, $skipped skipped"
    [ "$failed" -eq 0 ] && [ "$passed" -gt 0 ]
}

ensure_kernel_noinstall() {
    local pkg
    pkg="${VCAN_KERNEL_PKG:-$(cat "$KDIR/current" 2>/dev/null)}"
    [ -n "$pkg" ] || die "--no-install but no kernel in $KDIR"
    KVER="${pkg#linux-image-}"
    KVER="${KVER%-unsigned}"
    VMLINUZ="$KDIR/$pkg/boot/vmlinuz-$KVER"
    [ -f "$VMLINUZ" ] || die "--no-install but kernel $KVER is not extracted"
}

if [ "${1:-}" = "--summarize" ]; then
    [ -d "${2:-}" ] || die "--summarize needs a finished run's out dir"
    report "$2" "${3:-0}" summarize 0
    exit $?
fi
if [ "${1:-}" = "--inside" ]; then
    [ -n "${2:-}" ] || die "--inside needs the out dir"
    inside_main "$2"
    exit $?
fi
host_main "$@"
