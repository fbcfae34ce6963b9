#!/usr/bin/env bash
# Install (or remove) the guidelube controller on Raspberry Pi OS / Debian.
#
#   sudo deploy/install.sh                  install from this source tree
#   sudo deploy/install.sh --uninstall      remove the program and the unit; keep the
#                                           config and the state (oil counters, cycles)
#   sudo deploy/install.sh --uninstall --purge   remove config and state too
#   sudo deploy/install.sh --mqtt-password-file FILE   also install the MQTT password as
#                                           the systemd credential "mqtt-password" (and
#                                           --hmi-password-file FILE: "hmi-password")
#
# Where things go (the usual places):
#   /opt/guidelube/venv                     the virtual environment with guidelube in it
#   /etc/guidelube/guidelube.toml           the config (an example at first; never
#                                           overwritten by a later install)
#   /var/lib/guidelube/                     the state database (systemd StateDirectory)
#   /etc/systemd/system/guidelube.service   the unit
#   /opt/guidelube/install-manifest.txt     what this script installed, for --uninstall
#   /etc/guidelube/mqtt-password            a credential (root only, 0600), loaded by the
#   /etc/systemd/system/guidelube.service.d/credentials.conf   drop-in, which this script
#                                           writes for every credential file it finds; the
#                                           unit itself is replaced on every install, the
#                                           drop-in and the credentials are kept (--purge
#                                           removes them)
#
# --wheelhouse DIR installs from the wheels in DIR only, never from the network (a cabinet
# without internet): DIR holds the guidelube wheel and its dependencies' wheels for the
# box's platform, made on a workstation with (see docs/install.md)
#     pip wheel --no-deps -w DIR .
#     pip download -d DIR -c deploy/constraints.txt --only-binary=:all: \
#         --platform manylinux_2_28_aarch64 --platform manylinux2014_aarch64 \
#         --python-version 3.11 --implementation cp \
#         numpy pymodbus paho-mqtt pydantic pyserial cryptography
# (both platform tags: cffi has only manylinux2014 wheels for aarch64). Either way the
# dependency versions are those of deploy/constraints.txt. Before it changes anything the
# script checks the interpreter and the platform: on 32-bit ARM (armv7l, 32-bit Raspberry
# Pi OS) the package index has no wheels of numpy, cffi, cryptography or pydantic-core, so
# it needs the compilers to build them (or a wheelhouse built once on such a box).
# --destdir DIR installs into DIR as if it were / (packaging, tests): no user is created,
# systemctl is not called. --no-pip creates the venv but does not install into it
# (offline tests). Nothing is left half-done: the new venv is built beside the old one and
# swapped in only when pip succeeded; a failure says why in one line (pip's log tail above
# it) and removes what this run made. --uninstall removes exactly what the manifest lists.
set -euo pipefail

PREFIX=/opt/guidelube
CONF_DIR=/etc/guidelube
STATE_DIR=/var/lib/guidelube
UNIT_DIR=/etc/systemd/system
SERVICE_USER=guidelube
DESTDIR=""
UNINSTALL=0
PURGE=0
NO_PIP=0
WHEELHOUSE=""
MQTT_PASSWORD_FILE=""
HMI_PASSWORD_FILE=""
PYTHON=${PYTHON:-python3}
SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
EXAMPLE="$SRC/deploy/examples/lathe-lb15.toml"

die() { echo "install.sh: $*" >&2; exit 2; }
say() { echo "install.sh: $*"; }

while [ $# -gt 0 ]; do
    case "$1" in
        --destdir) [ $# -ge 2 ] || die "--destdir needs a directory"; DESTDIR="$2"; shift 2 ;;
        --destdir=*) DESTDIR="${1#*=}"; shift ;;
        --uninstall) UNINSTALL=1; shift ;;
        --purge) PURGE=1; shift ;;
        --no-pip) NO_PIP=1; shift ;;
        --wheelhouse) [ $# -ge 2 ] || die "--wheelhouse needs a directory"; WHEELHOUSE="$2"; shift 2 ;;
        --wheelhouse=*) WHEELHOUSE="${1#*=}"; shift ;;
        --python) [ $# -ge 2 ] || die "--python needs an interpreter"; PYTHON="$2"; shift 2 ;;
        --config) [ $# -ge 2 ] || die "--config needs a file"; EXAMPLE="$2"; shift 2 ;;
        --mqtt-password-file) [ $# -ge 2 ] || die "--mqtt-password-file needs a file"
            MQTT_PASSWORD_FILE="$2"; shift 2 ;;
        --hmi-password-file) [ $# -ge 2 ] || die "--hmi-password-file needs a file"
            HMI_PASSWORD_FILE="$2"; shift 2 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
done
[ "$PURGE" = 1 ] && [ "$UNINSTALL" = 0 ] && die "--purge only goes with --uninstall"
if [ -n "$WHEELHOUSE" ]; then
    [ "$NO_PIP" = 0 ] || die "--wheelhouse and --no-pip exclude each other"
    [ -d "$WHEELHOUSE" ] || die "--wheelhouse $WHEELHOUSE is not a directory"
    WHEELHOUSE="$(cd "$WHEELHOUSE" && pwd)"
    ls "$WHEELHOUSE"/guidelube-*.whl >/dev/null 2>&1 \
        || die "--wheelhouse $WHEELHOUSE has no guidelube-*.whl (pip wheel --no-deps -w DIR .)"
fi
if [ -n "$DESTDIR" ]; then
    DESTDIR="$(mkdir -p "$DESTDIR" && cd "$DESTDIR" && pwd)"
elif [ "$(id -u)" != 0 ]; then
    die "run as root (or give --destdir DIR to install into a directory)"
fi

ROOT="$DESTDIR"
MANIFEST="$ROOT$PREFIX/install-manifest.txt"
SYSTEM=1
[ -n "$DESTDIR" ] && SYSTEM=0
have_systemctl() { [ "$SYSTEM" = 1 ] && command -v systemctl >/dev/null 2>&1 && [ -d /run/systemd/system ]; }

do_uninstall() {
    if have_systemctl; then
        systemctl disable --now guidelube.service guidelube-cnc.service 2>/dev/null || true
    fi
    if [ -f "$MANIFEST" ]; then
        # files first, then the directories this script made, deepest first
        while IFS= read -r path; do
            [ -n "$path" ] || continue
            if [ -f "$ROOT$path" ] || [ -L "$ROOT$path" ]; then rm -f "$ROOT$path"; fi
        done < "$MANIFEST"
    fi
    rm -rf "$ROOT$PREFIX/venv"
    rm -f "$MANIFEST"
    rmdir "$ROOT$PREFIX" 2>/dev/null || true
    if have_systemctl; then systemctl daemon-reload; fi
    if [ "$PURGE" = 1 ]; then
        rm -rf "$ROOT$CONF_DIR" "$ROOT$STATE_DIR" "$ROOT$UNIT_DIR/guidelube.service.d"
        if [ "$SYSTEM" = 1 ] && id "$SERVICE_USER" >/dev/null 2>&1; then
            userdel "$SERVICE_USER" || true
        fi
        say "removed guidelube, its config and its state"
    else
        say "removed guidelube; kept $CONF_DIR and $STATE_DIR (--purge removes them)"
    fi
}

# The box's platform, before anything is changed: pip finds prebuilt wheels of numpy, cffi,
# cryptography and pydantic-core for x86_64 and aarch64, none for 32-bit ARM.
check_platform() {
    local arch
    arch="$("$PYTHON" -c 'import platform; print(platform.machine())')"
    case "$arch" in
        x86_64|amd64|aarch64|arm64) ;;
        armv7l|armv6l|armhf|arm)
            if ! command -v "${CC:-cc}" >/dev/null 2>&1 || ! command -v pkg-config >/dev/null 2>&1 \
                || ! "$PYTHON" -c 'import sysconfig, os, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))'; then
                die "32-bit ARM ($arch): the package index has no wheels of numpy, cffi, cryptography or pydantic-core for it; install the compilers first (apt install build-essential python3-dev libffi-dev libssl-dev pkg-config cargo; builds take about an hour) or use --wheelhouse with wheels built once on such a box (docs/install.md)"
            fi
            say "32-bit ARM ($arch): numpy, cffi, cryptography and pydantic-core will be built from source (about an hour)" ;;
        *) say "platform $arch: not one guidelube is tested on; pip may need to build dependencies" ;;
    esac
}

run_pip() {
    local venv="$1"; shift
    "$venv/bin/python" -m pip install --disable-pip-version-check --no-input "$@" \
        >"$PIP_LOG" 2>&1
}

# pip failed: its log's tail, then one line with the cause (the rollback runs on exit)
pip_failed() {
    tail -n 15 "$PIP_LOG" | sed 's/^/  pip: /' >&2
    local cause
    cause="$(grep -E '^(ERROR|error):|Unknown compiler|No matching distribution|Could not find a version|NewConnectionError|Failed to establish|ResolutionImpossible' "$PIP_LOG" \
        | grep -v '^ERROR: Exception:' | tail -n 1 | sed 's/^ERROR: //; s/^error: //' | cut -c1-200)"
    case "$cause" in
        *NewConnectionError*|*"Failed to establish"*|*"No matching distribution"*|*"Could not find a version"*)
            [ -n "$WHEELHOUSE" ] || cause="the package index was not reached or has no wheel for this box: $cause" ;;
    esac
    rm -f "$PIP_LOG"
    die "pip could not install guidelube $1: ${cause:-see the log lines above}"
}

# mkdir -p, remembering the outermost directory it had to make (for the rollback)
make_dir() {
    local d="$1" top=""
    while [ ! -d "$d" ]; do top="$d"; d="$(dirname "$d")"; done
    [ -z "$top" ] && return 0
    mkdir -p "$1"
    MADE+=("$top")
}

# Undo what this run made when it did not finish: the new venv, the half-written manifest,
# the directories and the user it created (a previous install stays as it was).
rollback() {
    local rc=$?
    [ "$rc" = 0 ] && return 0
    if [ -d "$ROOT$PREFIX/venv.old" ]; then
        rm -rf "$ROOT$PREFIX/venv"; mv "$ROOT$PREFIX/venv.old" "$ROOT$PREFIX/venv"
    elif [ "${VENV_STARTED:-0}" = 1 ]; then
        rm -rf "$ROOT$PREFIX/venv"
    fi
    rm -f "$MANIFEST.new"
    [ -n "${PIP_LOG:-}" ] && rm -f "$PIP_LOG"
    local i
    for (( i=${#MADE[@]}-1; i>=0; i-- )); do rm -rf "${MADE[$i]}"; done
    if [ "${MADE_USER:-0}" = 1 ]; then userdel "$SERVICE_USER" 2>/dev/null || true; fi
    exit "$rc"
}

# Credentials (systemd LoadCredential=): a password file given on the command line is
# copied to $CONF_DIR/NAME (root only); the drop-in loads every credential file there, so a
# later install (which replaces the unit) keeps them working.
install_credentials() {
    local dropin_dir="$ROOT$UNIT_DIR/guidelube.service.d"
    local name src
    for pair in "mqtt-password:$MQTT_PASSWORD_FILE" "hmi-password:$HMI_PASSWORD_FILE"; do
        name="${pair%%:*}"; src="${pair#*:}"
        [ -n "$src" ] || continue
        command install -m 0600 "$src" "$ROOT$CONF_DIR/$name"
        [ "$SYSTEM" = 1 ] && chown root:root "$ROOT$CONF_DIR/$name"
        say "credential $name written to $CONF_DIR/$name (root only)"
        grep -Eq "^[[:space:]]*password_credential *= *\"$name\"" "$ROOT$CONF_DIR/guidelube.toml" \
            || say "the config does not name it yet: set password_credential = \"$name\" in its [${name%%-*}] section"
    done
    local lines=()
    for name in mqtt-password hmi-password; do
        [ -f "$ROOT$CONF_DIR/$name" ] && lines+=("LoadCredential=$name:$CONF_DIR/$name")
    done
    if [ ${#lines[@]} -gt 0 ]; then
        mkdir -p "$dropin_dir"
        {
            echo "# written by deploy/install.sh for the credentials in $CONF_DIR; kept on reinstall"
            echo "[Service]"
            printf '%s\n' "${lines[@]}"
        } > "$dropin_dir/credentials.conf"
        chmod 0644 "$dropin_dir/credentials.conf"
        say "credentials loaded by $UNIT_DIR/guidelube.service.d/credentials.conf"
    fi
}

do_install() {
    [ -f "$SRC/pyproject.toml" ] || die "$SRC is not a guidelube source tree"
    for f in "$MQTT_PASSWORD_FILE" "$HMI_PASSWORD_FILE"; do
        [ -z "$f" ] || [ -s "$f" ] || die "password file $f is missing or empty"
    done
    [ -f "$EXAMPLE" ] || die "example config $EXAMPLE not found"
    command -v "$PYTHON" >/dev/null 2>&1 || die "$PYTHON not found (apt install python3)"
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
        || die "$PYTHON is older than 3.11"
    "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
        || die "$PYTHON cannot create virtual environments (apt install python3-venv)"

    [ "$NO_PIP" = 1 ] || [ -n "$WHEELHOUSE" ] || check_platform

    # from here on, a failure removes what this run made (nothing that was there before)
    MADE=()
    trap rollback EXIT
    for d in "$ROOT$PREFIX" "$ROOT$CONF_DIR" "$ROOT$STATE_DIR" "$ROOT$UNIT_DIR"; do
        make_dir "$d"
    done
    if [ "$SYSTEM" = 1 ] && ! id "$SERVICE_USER" >/dev/null 2>&1; then
        say "creating system user $SERVICE_USER"
        useradd --system --no-create-home --home-dir "$STATE_DIR" \
            --shell /usr/sbin/nologin --groups dialout "$SERVICE_USER"
        MADE_USER=1
    fi
    : > "$MANIFEST.new"

    say "virtual environment in $PREFIX/venv"
    # the previous venv waits beside it until the new one is whole (a venv's scripts name
    # its own path, so the new one is built in its final place)
    local venv="$ROOT$PREFIX/venv"
    rm -rf "$venv.old"
    if [ -d "$venv" ]; then mv "$venv" "$venv.old"; fi
    VENV_STARTED=1
    if [ "$NO_PIP" = 0 ]; then
        "$PYTHON" -m venv "$venv" || die "$PYTHON could not create a virtual environment"
        PIP_LOG="$(mktemp)"
        if [ -n "$WHEELHOUSE" ]; then
            say "installing from $WHEELHOUSE only (no network)"
            run_pip "$venv" --no-index --find-links "$WHEELHOUSE" \
                -c "$SRC/deploy/constraints.txt" guidelube \
                || pip_failed "from $WHEELHOUSE (a wheel missing for this platform?)"
        else
            say "installing guidelube and its dependencies (pip; a few minutes)"
            run_pip "$venv" -c "$SRC/deploy/constraints.txt" "$SRC" \
                || pip_failed "from the package index"
        fi
        rm -f "$PIP_LOG"
    else
        "$PYTHON" -m venv --without-pip "$venv"
        say "--no-pip: guidelube itself not installed into the venv"
    fi

    command install -m 0644 "$SRC/deploy/guidelube.service" "$ROOT$UNIT_DIR/guidelube.service"
    echo "$UNIT_DIR/guidelube.service" >> "$MANIFEST.new"
    # the CNC bridge's unit: installed, never enabled by this script (docs/cnc.md)
    command install -m 0644 "$SRC/deploy/guidelube-cnc.service" \
        "$ROOT$UNIT_DIR/guidelube-cnc.service"
    echo "$UNIT_DIR/guidelube-cnc.service" >> "$MANIFEST.new"
    if [ -f "$ROOT$CONF_DIR/guidelube.toml" ]; then
        say "keeping the existing $CONF_DIR/guidelube.toml"
    else
        command install -m 0640 "$EXAMPLE" "$ROOT$CONF_DIR/guidelube.toml"
        # the example's #:schema line points into the source tree: point it at the copy
        sed -i "1s|^#:schema .*|#:schema $PREFIX/config.schema.json|" "$ROOT$CONF_DIR/guidelube.toml"
        say "example config written to $CONF_DIR/guidelube.toml: edit it for this machine"
    fi
    command install -m 0644 "$EXAMPLE" "$ROOT$PREFIX/guidelube.example.toml"
    echo "$PREFIX/guidelube.example.toml" >> "$MANIFEST.new"
    # for editors (the config's #:schema line); `guidelube config schema` prints the same
    command install -m 0644 "$SRC/schemas/config.schema.json" "$ROOT$PREFIX/config.schema.json"
    echo "$PREFIX/config.schema.json" >> "$MANIFEST.new"
    if [ "$SYSTEM" = 1 ]; then
        chown -R "$SERVICE_USER:$SERVICE_USER" "$STATE_DIR"
        chgrp "$SERVICE_USER" "$CONF_DIR" "$CONF_DIR/guidelube.toml"
        chmod 0750 "$STATE_DIR" "$CONF_DIR"
    fi
    install_credentials
    mv "$MANIFEST.new" "$MANIFEST"
    rm -rf "$ROOT$PREFIX/venv.old"
    trap - EXIT
    if have_systemctl; then
        systemctl daemon-reload
        say "installed; check the config, then: systemctl enable --now guidelube"
    else
        say "installed into ${DESTDIR:-/} (systemctl not called)"
    fi
}

if [ "$UNINSTALL" = 1 ]; then do_uninstall; else do_install; fi
