#!/usr/bin/env bash
# Install swarm-agent on a companion computer (or into a staging root), idempotently.
#
#   sudo deploy/install.sh                      install into / (venv in /opt/swarm-agent, unit, config skeleton, user)
#   deploy/install.sh --prefix /tmp/root        install into a temporary root (no user, no systemctl)
#   DESTDIR=/tmp/root deploy/install.sh         the same
#   sudo deploy/install.sh --uninstall          remove it again (edited configs, env files and keys are kept)
#   sudo deploy/install.sh --uninstall --purge  remove those too (and the swarm-agent user)
#
# Options:
#   --python PY        interpreter for the venv (default: $PYTHON or python3; needs >= 3.11)
#   --wheel FILE       install this wheel instead of building the checkout (offline installs)
#   --find-links DIR   a wheelhouse for the dependencies; implies --no-index (offline installs)
#   --no-deps          install only swarm-agent itself, not its dependencies (tests, or deps already present)
#   --system-site-packages   let the venv see the interpreter's packages (e.g. a distro's numpy)
#
# Re-running converges: the venv is reused, the package is reinstalled only when the source
# (or wheel) changed, the unit and examples are refreshed, and a config you edited is never
# overwritten (the new skeleton is written next to it as *.dist).
set -euo pipefail

SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
DEPLOY="$SRC/deploy"
ROOT=${DESTDIR:-}
PYTHON_BIN=${PYTHON:-python3}
WHEEL=${SWARM_AGENT_WHEEL:-}
FIND_LINKS=""
NO_DEPS=0
SYSTEM_SITE=0
UNINSTALL=0
PURGE=0

die() { echo "install.sh: $*" >&2; exit 1; }
say() { echo "install.sh: $*"; }

while [ $# -gt 0 ]; do
    case $1 in
        --prefix) [ $# -ge 2 ] || die "--prefix needs a directory"; ROOT=$2; shift 2 ;;
        --prefix=*) ROOT=${1#--prefix=}; shift ;;
        --python) PYTHON_BIN=$2; shift 2 ;;
        --wheel) WHEEL=$2; shift 2 ;;
        --find-links) FIND_LINKS=$2; shift 2 ;;
        --no-deps) NO_DEPS=1; shift ;;
        --system-site-packages) SYSTEM_SITE=1; shift ;;
        --uninstall) UNINSTALL=1; shift ;;
        --purge) PURGE=1; shift ;;
        -h|--help) sed -n '2,21p' "$0"; exit 0 ;;
        *) die "unknown option: $1 (see --help)" ;;
    esac
done
[ "$PURGE" = 0 ] || [ "$UNINSTALL" = 1 ] || die "--purge only goes with --uninstall"

if [ -n "$ROOT" ]; then
    mkdir -p "$ROOT"
    ROOT=$(cd "$ROOT" && pwd)
    [ "$ROOT" != "/" ] || ROOT=""
fi
LIVE=0                      # installing into the running system: create the user, talk to systemd
[ -n "$ROOT" ] || LIVE=1
if [ "$LIVE" = 1 ] && [ "$(id -u)" != 0 ]; then
    die "installing into / needs root (or use --prefix DIR for a staging root)"
fi

OPT="$ROOT/opt/swarm-agent"
VENV="$OPT/venv"
SHARE="$OPT/share"
DIST="$SHARE/dist"                     # pristine copies of the shipped config files
ETC="$ROOT/etc/swarm-agent"
UNIT_DIR="$ROOT/etc/systemd/system"
UNIT="$UNIT_DIR/swarm-agent@.service"
USER_NAME=swarm-agent

have_systemd() { [ "$LIVE" = 1 ] && [ -d /run/systemd/system ] && command -v systemctl >/dev/null; }

# config file name (relative to $ETC) -> shipped source
CONFIGS=("swarm.yaml:$DEPLOY/swarm-agent.yaml" "zenoh/drone-client.json5:$DEPLOY/zenoh/drone-client.json5")

# ---------------------------------------------------------------------------------------------
if [ "$UNINSTALL" = 1 ]; then
    if have_systemd; then
        active=$(systemctl list-units --state=active --plain --no-legend 'swarm-agent@*.service' 2>/dev/null | awk '{print $1}')
        [ -z "$active" ] || die "stop these first (a running agent may be flying): $active"
        systemctl disable 'swarm-agent@*.service' >/dev/null 2>&1 || true
    fi
    rm -f "$UNIT"
    rmdir "$UNIT_DIR/swarm-agent@.service.d" 2>/dev/null || true
    for entry in "${CONFIGS[@]}"; do
        name=${entry%%:*}
        f="$ETC/$name"
        rm -f "$f.dist"
        if [ -f "$f" ]; then
            if [ "$PURGE" = 1 ] || { [ -f "$DIST/$name" ] && cmp -s "$f" "$DIST/$name"; }; then
                rm -f "$f"
            else
                say "kept edited $f (use --purge to remove)"
            fi
        fi
    done
    rm -f "$ETC/example.env"
    if [ "$PURGE" = 1 ]; then
        rm -rf "$ETC"
        # Flight logs are data, not configuration: never deleted here.
        [ ! -d "$ROOT/var/log/swarm-agent" ] || say "kept flight logs in $ROOT/var/log/swarm-agent"
        if [ "$LIVE" = 1 ] && getent passwd "$USER_NAME" >/dev/null; then
            userdel "$USER_NAME" || say "could not remove user $USER_NAME"
        fi
    else
        rmdir "$ETC/zenoh" "$ETC/tls" "$ETC" 2>/dev/null || true
        [ ! -d "$ETC" ] || say "kept $ETC (env files, keys or edited configs; --purge removes them)"
    fi
    rm -rf "$OPT"
    have_systemd && systemctl daemon-reload || true
    say "uninstalled from ${ROOT:-/}"
    exit 0
fi

# ---------------------------------------------------------------------------------------------
command -v "$PYTHON_BIN" >/dev/null || die "no python interpreter '$PYTHON_BIN' (use --python)"
"$PYTHON_BIN" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
    || die "$PYTHON_BIN is older than Python 3.11"

if [ "$LIVE" = 1 ] && ! getent passwd "$USER_NAME" >/dev/null; then
    useradd --system --user-group --home-dir /var/lib/swarm-agent --no-create-home \
        --shell /usr/sbin/nologin --comment "swarm-agent" "$USER_NAME"
    say "created system user $USER_NAME"
fi

# 1. the virtual environment and the package
if [ ! -x "$VENV/bin/python" ]; then
    venv_args=()
    [ "$SYSTEM_SITE" = 0 ] || venv_args+=(--system-site-packages)
    "$PYTHON_BIN" -m venv "${venv_args[@]}" "$VENV"
    say "created venv $VENV"
fi
pip_args=(--quiet --disable-pip-version-check)
[ "$NO_DEPS" = 0 ] || pip_args+=(--no-deps)
[ -z "$FIND_LINKS" ] || pip_args+=(--no-index --find-links "$FIND_LINKS")

mkdir -p "$SHARE"
if [ -n "$WHEEL" ]; then
    [ -f "$WHEEL" ] || die "no wheel at $WHEEL"
    stamp=$(sha256sum "$WHEEL" | cut -d' ' -f1)
else
    # hash of the sources that make the package: reinstall only when they change
    stamp=$(cd "$SRC" && find pyproject.toml agent sitl_mock -type f ! -name '*.pyc' ! -path '*/__pycache__/*' \
            -print0 2>/dev/null | LC_ALL=C sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1)
fi
if [ "$(cat "$SHARE/installed.sha256" 2>/dev/null || true)" != "$stamp" ] || [ ! -x "$VENV/bin/agent" ]; then
    if [ -n "$WHEEL" ]; then
        "$VENV/bin/python" -m pip install "${pip_args[@]}" --force-reinstall "$WHEEL"
    else
        # Build from a clean copy: an in-tree build/ could carry stale modules into the install.
        tmp=$(mktemp -d)
        trap 'rm -rf "$tmp"' EXIT
        (cd "$SRC" && tar --exclude=__pycache__ --exclude='*.egg-info' -cf - pyproject.toml agent sitl_mock \
            $( [ -f README.md ] && echo README.md ) ) | (cd "$tmp" && tar -xf -)
        [ -f "$tmp/README.md" ] || echo "swarm-agent" >"$tmp/README.md"
        "$VENV/bin/python" -m pip install "${pip_args[@]}" --force-reinstall "$tmp"
    fi
    echo "$stamp" >"$SHARE/installed.sha256"
    say "installed swarm-agent into $VENV"
else
    say "swarm-agent in $VENV is up to date"
fi
[ -x "$VENV/bin/agent" ] || die "pip did not create $VENV/bin/agent"

# 2. the systemd unit and the optional real-time drop-in
install -D -m 0644 "$DEPLOY/systemd/swarm-agent@.service" "$UNIT"
install -D -m 0644 "$DEPLOY/systemd/realtime.conf" "$SHARE/systemd/realtime.conf"

# 3. config skeleton (never overwriting an edited one), example env, TLS directory
install -d -m 0755 "$ETC" "$ETC/zenoh"
install -d -m 0750 "$ETC/tls"
for entry in "${CONFIGS[@]}"; do
    name=${entry%%:*}
    src=${entry#*:}
    dst="$ETC/$name"
    if [ ! -e "$dst" ] || { [ -f "$DIST/$name" ] && cmp -s "$dst" "$DIST/$name"; }; then
        install -D -m 0644 "$src" "$dst"          # new, or still the unedited shipped copy: update it
        rm -f "$dst.dist"
    elif cmp -s "$dst" "$src"; then
        rm -f "$dst.dist"
    else
        install -m 0644 "$src" "$dst.dist"
        say "kept your edited $dst; the new skeleton is $dst.dist"
    fi
    install -D -m 0644 "$src" "$DIST/$name"
done
install -m 0644 "$DEPLOY/env/example.env" "$ETC/example.env"

# 4. documentation and the router-side tools
install -D -m 0644 "$SRC/docs/operations.md" "$SHARE/doc/operations.md"
install -D -m 0644 "$DEPLOY/zenoh/router.json5" "$SHARE/zenoh/router.json5"
install -D -m 0755 "$DEPLOY/zenoh/gen_router_config.py" "$SHARE/zenoh/gen_router_config.py"
install -D -m 0755 "$DEPLOY/zenoh/make-certs.sh" "$SHARE/zenoh/make-certs.sh"

if [ "$LIVE" = 1 ]; then
    chown root:"$USER_NAME" "$ETC/tls"
    have_systemd && systemctl daemon-reload || true
fi

cat <<EOF

swarm-agent is installed in ${ROOT:-/}.
Next, for drone N (here 3):
  1. edit ${ETC}/swarm.yaml          (swarm name and ids, origin, geofence; agent check-config FILE)
  2. cp ${ETC}/example.env ${ETC}/3.env   and set its flight-controller link
  3. put ca.pem, drone.pem, drone.key (CN=drone3) in ${ETC}/tls/  (see ${SHARE}/zenoh/make-certs.sh)
  4. systemctl enable --now swarm-agent@3  and watch it:  journalctl -u swarm-agent@3 -f
Operator guide: ${SHARE}/doc/operations.md
EOF
