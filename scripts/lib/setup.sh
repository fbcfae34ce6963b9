# Shared by scripts/demo and scripts/test: make .venv and install what the project needs.
# Needs only bash and python3; installs python3-venv, Mosquitto and PostgreSQL from the
# system's packages when they are missing (as root, or through sudo).

VENV="${GUIDELUBE_VENV:-.venv}"

say() { printf 'guidelube setup: %s\n' "$*" >&2; }

as_root() {
  if [ "$(id -u)" -eq 0 ]; then "$@"
  elif command -v sudo >/dev/null 2>&1; then sudo "$@"
  else return 1
  fi
}

apt_install() {
  command -v apt-get >/dev/null 2>&1 || return 1
  say "installing $* from the system packages"
  as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null || return 1
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null || return 1
}

ensure_python() {
  if ! command -v python3 >/dev/null 2>&1; then
    say "python3 is missing: install Python 3.11 or newer (apt-get install python3)"; exit 1
  fi
  if ! python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    say "python3 is $(python3 -V 2>&1 | cut -d' ' -f2): guidelube needs 3.11 or newer"; exit 1
  fi
  if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
    ver=$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    apt_install "python${ver}-venv" || apt_install python3-venv || {
      say "python3 cannot make a virtual environment; install python3-venv (as root)"; exit 1; }
  fi
}

# ensure_venv PARTS: create $VENV if needed and install the edge package (editable) with the
# named parts, comma-separated: "tools" adds the workstation distribution in tools/
# (guidelube-tools, editable), "dev" the test and lint tools (the dev dependency group).
# Reinstalls only when a pyproject.toml or the parts change.
ensure_venv() {
  local extras="$1"
  ensure_python
  if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import sys' >/dev/null 2>&1; then
    say "creating $VENV"
    rm -rf "$VENV"
    python3 -m venv "$VENV" || { say "could not create $VENV"; exit 1; }
  fi
  local want have stamp="$VENV/.guidelube-installed"
  want="$(cat pyproject.toml tools/pyproject.toml | python3 -c 'import hashlib,sys; print(hashlib.sha256(sys.stdin.buffer.read()).hexdigest())') $extras"
  have="$(cat "$stamp" 2>/dev/null || true)"
  # an install with more parts satisfies one with fewer
  case "$have" in
    "${want%% *} "*) local have_extras="${have#* }"; local ok=1
       for e in ${extras//,/ }; do case ",$have_extras," in *",$e,"*) ;; *) ok=0 ;; esac; done
       [ "$ok" = 1 ] && { compile_sources; return 0; } ;;
  esac
  local args=(-e .)
  case ",$extras," in *,tools,*) args+=(-e ./tools) ;; esac
  case ",$extras," in *,dev,*) args+=(--group dev) ;; esac
  say "installing guidelube ($extras) into $VENV (first run takes a few minutes)"
  local log="$VENV/install.log"
  # pip 25.1 or newer reads dependency groups (--group)
  if ! { "$VENV/bin/python" -m pip install -q --upgrade 'pip>=25.1' &&
         "$VENV/bin/python" -m pip install -q "${args[@]}"; } >"$log" 2>&1; then
    tail -n 20 "$log" >&2
    say "pip install failed (full log: $log)"; exit 1
  fi
  printf '%s\n' "$want" >"$stamp"
  compile_sources
}

# The checkout's bytecode, made or brought up to date: the editable install runs the sources
# from here, and where PYTHONDONTWRITEBYTECODE is set (CI images often set it) every command
# would otherwise compile them again at each start (5 % of a default 48-row training's
# instructions; the test suite starts hundreds of commands). Python checks each file's
# stamp, so an edited source is compiled afresh, never run stale.
compile_sources() {
  "$VENV/bin/python" -m compileall -q firmware_py/guidelube tools/guidelube_tools \
    >/dev/null 2>&1 || true
}

ensure_mosquitto() {
  if command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ]; then return 0; fi
  apt_install mosquitto mosquitto-clients || {
    say "Mosquitto is missing and could not be installed: run 'apt-get install mosquitto mosquitto-clients' as root"
    exit 1; }
}

# The fleet store's tests start a private PostgreSQL cluster (initdb, pg_ctl) from Debian's
# packages, as the `postgres` user; the system's own cluster is never touched.
ensure_postgresql() {
  if compgen -G '/usr/lib/postgresql/*/bin/initdb' >/dev/null; then return 0; fi
  apt_install postgresql || {
    say "PostgreSQL is missing and could not be installed: run 'apt-get install postgresql' as root"
    exit 1; }
}

# The web page's browser tests drive Debian's chromium through its chromium-driver.
ensure_chromium() {
  if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then return 0; fi
  apt_install chromium chromium-driver || {
    say "chromium is missing and could not be installed: run 'apt-get install chromium chromium-driver' as root"
    exit 1; }
}
