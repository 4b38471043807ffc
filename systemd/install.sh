#!/usr/bin/env bash
# systemd/install.sh -- install (or remove) the exo stack as systemd services.
#
# Usage:
#   systemd/install.sh [--no-build] [--can can0|vcan0] [--root DIR]
#   systemd/install.sh --uninstall [--root DIR]
#
#   --no-build     do not run `cargo build --release --workspace --bins` first
#   --can IFACE    bind exod to IFACE and install its systemd-networkd files:
#                    can0   hardware rig: 80-can0.network (1 Mbit/s, bus-off restart 100 ms)
#                    vcan0  simulation rig: 80-vcan0.netdev/.network + exo-rig-sim.service
#                  Without --can no networkd file is touched and exod stays bound to the link
#                  chosen by an earlier run (can0 on a first install).
#   --root DIR     install into DIR instead of / (for tests and image builds): no build
#                  unless asked, no systemctl calls, users are created in DIR/etc/passwd.
#   --uninstall    stop (if systemd runs) and remove everything this script installs, except
#                  /etc/exo (configuration), /var/log/exo (MCAP logs) and the exo user.
#
# What goes where (all idempotent; a file whose content is unchanged is not rewritten):
#   target/release/{exod,exo-supervisor,exo-logger,exo-monitor,exoctl,exo-rig-sim,exo-foxglove,exo-hmi}
#                                   -> /usr/local/bin/ (binaries not built yet are skipped)
#   systemd/*.service, exo.target   -> /usr/local/lib/systemd/system/ (exo-foxglove.service is
#                                      off until `systemctl enable exo-foxglove`)
#   systemd/dropins/exod-*.conf     -> /etc/systemd/system/exod.service.d/10-can.conf
#   systemd/exo.sysusers            -> /usr/lib/sysusers.d/exo.conf   (+ systemd-sysusers)
#   systemd/exo.tmpfiles            -> /usr/lib/tmpfiles.d/exo.conf   (+ systemd-tmpfiles --create: /run/exo)
#   config/exod-can.toml (can0)     -> /etc/exo/exod.toml (root:exo 0640), never overwritten:
#   config/exod.toml (vcan0)           a different existing file gets exod.toml.new beside it.
#                                      The CAN template refuses to start (exod exits 78, naming
#                                      each key) until the rig's values are filled in.
#   systemd/80-*.network/.netdev    -> /etc/systemd/network/          (only with --can)
#   docs/deploy.md                  -> /usr/local/share/doc/exo/deploy.md
# CARGO_TARGET_DIR is honoured when looking for the binaries.
set -euo pipefail

SELF_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$SELF_DIR/.." && pwd)"
TARGET_DIR="${CARGO_TARGET_DIR:-$REPO/target}"
case "$TARGET_DIR" in /*) ;; *) TARGET_DIR="$REPO/$TARGET_DIR" ;; esac

BINARIES=(exod exo-supervisor exo-logger exo-monitor exoctl exo-rig-sim exo-foxglove exo-hmi)
UNITS=(exod.service exo-supervisor.service exo-logger.service exo-rig-sim.service exo-foxglove.service exo-hmi.service exo.target)
SERVICE_UNITS=(exo-foxglove.service exo-hmi.service exo-logger.service exo-supervisor.service exod.service exo-rig-sim.service)

BUILD=1
ROOT=""
CAN=""
UNINSTALL=0
CHANGED=0

log() { printf 'install.sh: %s\n' "$*"; }
warn() { printf 'install.sh: WARNING: %s\n' "$*" >&2; }
die() { printf 'install.sh: ERROR: %s\n' "$*" >&2; exit 1; }
usage() { sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "${BASH_SOURCE[0]}"; }

while [ $# -gt 0 ]; do
    case "$1" in
        --no-build) BUILD=0 ;;
        --root) [ $# -ge 2 ] || die "--root needs a directory"; ROOT="$2"; shift ;;
        --root=*) ROOT="${1#--root=}" ;;
        --can) [ $# -ge 2 ] || die "--can needs can0 or vcan0"; CAN="$2"; shift ;;
        --can=*) CAN="${1#--can=}" ;;
        --uninstall) UNINSTALL=1 ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; die "unknown argument: $1" ;;
    esac
    shift
done

case "$CAN" in
    ""|can0|vcan0) ;;
    *) die "--can must be can0 or vcan0 (for another interface copy systemd/dropins/exod-can0.conf and edit it)" ;;
esac

ROOT_MODE=0
if [ -n "$ROOT" ]; then
    ROOT_MODE=1
    mkdir -p "$ROOT"
    ROOT="$(cd "$ROOT" && pwd)"
    [ "$ROOT" != / ] || { ROOT=""; ROOT_MODE=0; }
fi
IS_ROOT_USER=0
[ "$(id -u)" -eq 0 ] && IS_ROOT_USER=1
if [ "$ROOT_MODE" -eq 0 ] && [ "$IS_ROOT_USER" -eq 0 ]; then
    die "installing into / needs root (or use --root DIR)"
fi

# systemd is PID 1 (sd_booted(3) and /proc/1/comm) and we are not writing into a root.
SYSTEMD_RUNNING=0
if [ "$ROOT_MODE" -eq 0 ] && [ -d /run/systemd/system ] \
    && [ "$(cat /proc/1/comm 2>/dev/null)" = systemd ]; then
    SYSTEMD_RUNNING=1
fi

BIN_DIR="$ROOT/usr/local/bin"
UNIT_DIR="$ROOT/usr/local/lib/systemd/system"
DROPIN_DIR="$ROOT/etc/systemd/system/exod.service.d"
DROPIN="$DROPIN_DIR/10-can.conf"
SYSUSERS="$ROOT/usr/lib/sysusers.d/exo.conf"
TMPFILES="$ROOT/usr/lib/tmpfiles.d/exo.conf"
NETWORK_DIR="$ROOT/etc/systemd/network"
CONF_DIR="$ROOT/etc/exo"
DOC_DIR="$ROOT/usr/local/share/doc/exo"

root_args=()
[ "$ROOT_MODE" -eq 1 ] && root_args=(--root="$ROOT")

# put SRC DST MODE [OWNER:GROUP]: atomically install SRC as DST unless DST already has the same
# content (then only mode/owner are corrected). Counts changes in CHANGED.
put() {
    local src="$1" dst="$2" mode="$3" owner="${4:-0:0}" tmp
    mkdir -p "$(dirname "$dst")"
    if [ -f "$dst" ] && cmp -s "$src" "$dst"; then
        chmod "$mode" "$dst"
        [ "$IS_ROOT_USER" -eq 1 ] && chown "$owner" "$dst"
        log "unchanged  ${dst#"$ROOT"}"
        return 0
    fi
    local verb=installed
    [ -e "$dst" ] && verb=updated
    tmp="$(dirname "$dst")/.$(basename "$dst").tmp.$$"
    cp "$src" "$tmp"
    chmod "$mode" "$tmp"
    [ "$IS_ROOT_USER" -eq 1 ] && chown "$owner" "$tmp"
    mv -f "$tmp" "$dst"
    CHANGED=$((CHANGED + 1))
    log "$verb  ${dst#"$ROOT"}"
}

# remove_file DST [SRC]: remove DST; with SRC only if DST still has SRC's content (ours).
remove_file() {
    local dst="$1" src="${2:-}"
    [ -e "$dst" ] || [ -L "$dst" ] || return 0
    if [ -n "$src" ] && ! cmp -s "$src" "$dst"; then
        warn "kept ${dst#"$ROOT"}: it differs from $src (edited locally?)"
        return 0
    fi
    rm -f "$dst"
    CHANGED=$((CHANGED + 1))
    log "removed  ${dst#"$ROOT"}"
}

exo_gid() { awk -F: '$1 == "exo" { print $3; exit }' "$ROOT/etc/group" 2>/dev/null || true; }

networkd_files() {
    case "$1" in
        can0) echo 80-can0.network ;;
        vcan0) echo 80-vcan0.netdev 80-vcan0.network ;;
    esac
}

systemctl_quiet() { systemctl "$@" >/dev/null 2>&1 || true; }

# ---------------------------------------------------------------------------------------------
do_uninstall() {
    if [ "$SYSTEMD_RUNNING" -eq 1 ]; then
        log "stopping exo.target and its services"
        systemctl_quiet stop exo.target "${SERVICE_UNITS[@]}"
    fi
    if [ -L "$ROOT/etc/systemd/system/multi-user.target.wants/exo.target" ]; then
        if [ "$ROOT_MODE" -eq 1 ]; then systemctl_quiet --root="$ROOT" disable exo.target
        else systemctl_quiet disable exo.target; fi
        rm -f "$ROOT/etc/systemd/system/multi-user.target.wants/exo.target"
        log "disabled  exo.target"
    fi
    # The optional clients (off until `systemctl enable`): an enabled one's wants link goes too.
    local opt
    for opt in exo-foxglove.service exo-hmi.service; do
        [ -L "$ROOT/etc/systemd/system/exo.target.wants/$opt" ] || continue
        if [ "$ROOT_MODE" -eq 1 ]; then systemctl_quiet --root="$ROOT" disable "$opt"
        else systemctl_quiet disable "$opt"; fi
        rm -f "$ROOT/etc/systemd/system/exo.target.wants/$opt"
        log "disabled  $opt"
    done
    rmdir "$ROOT/etc/systemd/system/exo.target.wants" 2>/dev/null || true
    local u b f
    for u in "${UNITS[@]}"; do remove_file "$UNIT_DIR/$u"; done
    remove_file "$DROPIN"
    rmdir "$DROPIN_DIR" 2>/dev/null || true
    for b in "${BINARIES[@]}"; do remove_file "$BIN_DIR/$b"; done
    remove_file "$SYSUSERS"
    remove_file "$TMPFILES"
    for f in $(networkd_files can0) $(networkd_files vcan0); do
        remove_file "$NETWORK_DIR/$f" "$SELF_DIR/$f"
    done
    remove_file "$DOC_DIR/deploy.md"
    rmdir "$DOC_DIR" 2>/dev/null || true
    if [ "$SYSTEMD_RUNNING" -eq 1 ]; then systemctl daemon-reload; log "systemctl daemon-reload"; fi
    log "kept: ${ROOT}/etc/exo (configuration), ${ROOT}/var/log/exo (logs), user/group exo"
    log "done: $CHANGED changed"
}

# ---------------------------------------------------------------------------------------------
do_install() {
    if [ "$BUILD" -eq 1 ]; then
        log "cargo build --release --workspace --bins"
        if [ "$IS_ROOT_USER" -eq 1 ] && [ -n "${SUDO_USER:-}" ] && [ "$SUDO_USER" != root ]; then
            # Under sudo: build as the invoking user (their toolchain, their target/ ownership).
            sudo -u "$SUDO_USER" -H bash -lc 'cd "$1" && cargo build --release --workspace --bins' \
                _ "$REPO" || die "build failed (build yourself, then run this with --no-build)"
        else
            command -v cargo >/dev/null || die "cargo not found (use --no-build to install prebuilt binaries)"
            (cd "$REPO" && cargo build --release --workspace --bins) || die "build failed"
        fi
    fi

    # 1. the user first: everything below is owned by group exo.
    put "$SELF_DIR/exo.sysusers" "$SYSUSERS" 0644
    if [ "$IS_ROOT_USER" -eq 0 ]; then
        warn "not root: systemd-sysusers skipped (no exo user in ${ROOT}/etc/passwd)"
    elif command -v systemd-sysusers >/dev/null; then
        mkdir -p "$ROOT/etc"
        systemd-sysusers "${root_args[@]}" exo.conf
    else
        warn "systemd-sysusers not found: create the system user exo by hand"
    fi
    local gid
    gid="$(exo_gid)"
    [ -n "$gid" ] || { [ "$IS_ROOT_USER" -eq 0 ] || die "group exo does not exist in ${ROOT}/etc/group"; gid=0; }

    # 2. exod's runtime directory (/run/exo: locks, command socket, the iceoryx2 domain).
    put "$SELF_DIR/exo.tmpfiles" "$TMPFILES" 0644
    if [ "$IS_ROOT_USER" -eq 0 ]; then
        warn "not root: systemd-tmpfiles skipped"
    elif command -v systemd-tmpfiles >/dev/null; then
        # --create only: --remove would empty /run/exo under running services.
        systemd-tmpfiles "${root_args[@]}" --create exo.conf
    else
        warn "systemd-tmpfiles not found: create /run/exo (0750 exo:exo) and /run/exo/iceoryx2 (0700 exo:exo) by hand"
    fi

    # 3. binaries.
    local b missing=0
    for b in "${BINARIES[@]}"; do
        if [ -x "$TARGET_DIR/release/$b" ] && [ -f "$TARGET_DIR/release/$b" ]; then
            put "$TARGET_DIR/release/$b" "$BIN_DIR/$b" 0755
        else
            warn "$b not built yet ($TARGET_DIR/release/$b missing): skipped"
            missing=$((missing + 1))
        fi
    done

    # 4. units and the CAN binding.
    local u
    for u in "${UNITS[@]}"; do put "$SELF_DIR/$u" "$UNIT_DIR/$u" 0644; done
    local iface="$CAN"
    if [ -z "$iface" ]; then
        if [ -f "$DROPIN" ]; then
            if cmp -s "$DROPIN" "$SELF_DIR/dropins/exod-vcan0-sim.conf" \
                || grep -q '^BindsTo=sys-subsystem-net-devices-vcan0\.device' "$DROPIN"; then
                iface=vcan0
            else
                iface=can0
            fi
        else
            iface=can0
        fi
    fi
    case "$iface" in
        can0) put "$SELF_DIR/dropins/exod-can0.conf" "$DROPIN" 0644 ;;
        vcan0) put "$SELF_DIR/dropins/exod-vcan0-sim.conf" "$DROPIN" 0644 ;;
    esac
    log "exod is bound to $iface (${DROPIN#"$ROOT"})"

    # 5. networkd (only when asked): ours for IFACE, and drop ours for the other variant.
    local f other networkd_changed=$CHANGED
    if [ -n "$CAN" ]; then
        for f in $(networkd_files "$CAN"); do put "$SELF_DIR/$f" "$NETWORK_DIR/$f" 0644; done
        if [ "$CAN" = can0 ]; then other=vcan0; else other=can0; fi
        for f in $(networkd_files "$other"); do remove_file "$NETWORK_DIR/$f" "$SELF_DIR/$f"; done
    fi
    networkd_changed=$((CHANGED - networkd_changed))

    # 6. configuration: never overwrite the rig's own. The hardware rig gets the CAN template
    # (refused until filled in), never the simulated knee with auto_start.
    mkdir -p "$CONF_DIR"
    chmod 0750 "$CONF_DIR"
    [ "$IS_ROOT_USER" -eq 1 ] && chown "0:$gid" "$CONF_DIR"
    local conf="$CONF_DIR/exod.toml" src=config/exod.toml
    [ "$iface" = can0 ] && src=config/exod-can.toml
    if [ ! -f "$REPO/$src" ]; then
        warn "$src not found in the repository: ${conf#"$ROOT"} not installed"
    elif [ ! -e "$conf" ]; then
        put "$REPO/$src" "$conf" 0640 "0:$gid"
        [ "$iface" = can0 ] && log "fill in the rig's values in ${conf#"$ROOT"} (every \"FILL IN\"): exod refuses to start until then"
    elif cmp -s "$REPO/$src" "$conf"; then
        log "unchanged  ${conf#"$ROOT"}"
        [ -e "$conf.new" ] && cmp -s "$REPO/$src" "$conf.new" && remove_file "$conf.new"
    else
        put "$REPO/$src" "$conf.new" 0640 "0:$gid"
        warn "${conf#"$ROOT"} differs from $src: kept it, the new one is ${conf#"$ROOT"}.new"
    fi

    # 7. documentation.
    [ -f "$REPO/docs/deploy.md" ] && put "$REPO/docs/deploy.md" "$DOC_DIR/deploy.md" 0644

    # 8. tell systemd.
    if [ "$SYSTEMD_RUNNING" -eq 1 ]; then
        systemctl daemon-reload
        log "systemctl daemon-reload"
        if [ "$networkd_changed" -gt 0 ] && systemctl -q is-active systemd-networkd.service; then
            networkctl reload && log "networkctl reload"
        fi
    elif [ "$ROOT_MODE" -eq 0 ]; then
        log "systemd is not PID 1 here: no daemon-reload (the units take effect on the next boot)"
    fi

    log "done: $CHANGED changed, $missing binaries skipped"
    if [ "$ROOT_MODE" -eq 0 ]; then
        [ -n "$CAN" ] && log "next: systemctl enable --now systemd-networkd   (configures $CAN)"
        log "next: systemctl enable --now exo.target      (see docs/deploy.md)"
        log "      (the live Foxglove view: systemctl enable --now exo-foxglove)"
        log "      (already running? systemctl restart exo.target picks up new binaries)"
    fi
}

if [ "$UNINSTALL" -eq 1 ]; then do_uninstall; else do_install; fi
