#!/usr/bin/env bash
# Install the hexapod driver on the PandaBoard (32-bit ARM, Ubuntu/Debian with
# Python >= 3.11), as root, from the bundle `hexapod deploy bundle --wheels` made on the
# laptop (offline), or from a checkout of this repository (needs the package index):
#
#   tar -xf pandaboard-bundle.tar -C /root/hexapod-bundle   # tls/ users/ board/ wheels/
#   sudo /root/hexapod-bundle/board/install.sh --secrets /root/hexapod-bundle \
#        --router tls/LAPTOP:7448 [--servo-serial S] [--imu-serial S] [--robot phantomx] \
#        [--wheels DIR] [--prefix /opt/hexapod] [--no-start]
#   deploy/pandaboard/install.sh --list-adapters     # serial numbers for the udev rule
#
# --secrets is the bundle, as a directory or as the tar itself: the CA certificate, the
# board's certificate and key, the driver's password (never the CA key), and with
# --wheels a wheelhouse (wheels/). LAPTOP must be a name or IP in the router
# certificate (deploy/make-certs.sh --router-host / --router-ip).
#
# What it does: a venv in PREFIX/venv with this package installed as a normal package
# (not editable: nothing points back into a checkout or /home, which the unit's
# ProtectHome=yes hides) and only its board dependencies (pyserial, eclipse-zenoh,
# msgpack; no numpy); from the wheelhouse with `pip --no-index` when there is one; a
# system user "hexapod" in dialout; /etc/hexapod/secrets (mode 0750/0640, group
# hexapod); the rendered zenoh config; the udev rule; the systemd unit, enabled and
# started. ROOT=/some/dir installs into that directory instead of / (an image being
# prepared, tests): the files' contents name the board's paths (/opt/hexapod,
# /etc/hexapod), the user is added to ROOT's passwd (useradd --root), the unit is
# enabled in ROOT (systemctl --root), and nothing is started or reloaded here.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="${ROOT:-}"
ROOT="${ROOT%/}"
prefix=/opt/hexapod
etc=/etc/hexapod
secrets_in=""
wheels=""
router=""
servo_serial=""
imu_serial=""
robot=phantomx
start=1
py="${PYTHON:-python3}"
dist=hexapod-stabiliser

usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "${BASH_SOURCE[0]}"; }
die() { echo "install.sh: $*" >&2; exit 1; }

list_adapters() {
  local found=0
  for dev in /dev/ttyUSB* /dev/ttyACM*; do
    [ -e "$dev" ] || continue
    found=1
    echo "$dev:"
    udevadm info --query=property --name="$dev" |
      grep -E '^(ID_VENDOR_ID|ID_MODEL_ID|ID_VENDOR|ID_MODEL|ID_SERIAL_SHORT)=' | sed 's/^/  /'
  done
  [ "$found" = 1 ] || echo "no /dev/ttyUSB* or /dev/ttyACM* adapters plugged in"
}

while [ $# -gt 0 ]; do
  case "$1" in
    --secrets) secrets_in="$2"; shift 2 ;;
    --wheels) wheels="$2"; shift 2 ;;
    --router) router="$2"; shift 2 ;;
    --servo-serial) servo_serial="$2"; shift 2 ;;
    --imu-serial) imu_serial="$2"; shift 2 ;;
    --robot) robot="$2"; shift 2 ;;
    --prefix) prefix="$2"; shift 2 ;;
    --no-start) start=0; shift ;;
    --list-adapters) list_adapters; exit 0 ;;
    -h|--help) usage; exit 0 ;;
    *) usage >&2; die "unknown argument $1" ;;
  esac
done

# A staging install (ROOT) writes no system state of this machine; a real one needs root.
[ -n "$ROOT" ] || [ "$(id -u)" = 0 ] ||
  die "run as root (it installs a system user, udev rule and unit)"
[ -n "$secrets_in" ] || die "--secrets BUNDLE.tar|DIR is required (hexapod deploy bundle)"
# A name, an IPv4 address or a bracketed IPv6 one (']' first: a literal in the bracket).
endpoint_re='^tls/[][A-Za-z0-9.:-]+:[0-9]+$'
[[ "$router" =~ $endpoint_re ]] || die "--router tls/HOST:PORT is required"
[[ "$robot" =~ ^[A-Za-z0-9_-]+$ ]] || die "bad --robot $robot"
for s in "$servo_serial" "$imu_serial"; do
  [[ -z "$s" || "$s" =~ ^[A-Za-z0-9_-]+$ ]] || die "bad adapter serial $s"
done
[[ "$prefix" = /* ]] || die "--prefix must be absolute"
case "$prefix" in
  /home/*|/root/*|/run/user/*) die "--prefix $prefix: the unit's ProtectHome=yes hides it" ;;
esac
[ -z "$ROOT" ] || [[ "$ROOT" = /* ]] || die "ROOT must be absolute"

case "$(uname -m)" in
  armv7l|armv7*|aarch64) ;;
  *) echo "install.sh: note: $(uname -m) is not the PandaBoard's armv7l; continuing" >&2 ;;
esac

# The bundle: a directory as it is, a tar unpacked into a private temporary directory.
bundle="$secrets_in"
if [ -f "$secrets_in" ]; then
  bundle="$(mktemp -d)"
  trap 'rm -rf "$bundle"' EXIT
  tar -C "$bundle" -xf "$secrets_in" --no-same-owner
fi
[ -d "$bundle" ] || die "--secrets $secrets_in: no such file or directory"
for f in tls/ca.pem tls/pandaboard.pem tls/pandaboard.key users/driver.password; do
  [ -f "$bundle/$f" ] || die "--secrets $secrets_in has no $f (hexapod deploy bundle)"
done
if [ -z "$wheels" ] && [ -d "$bundle/wheels" ]; then
  wheels="$bundle/wheels"
fi

P="$ROOT$prefix"   # where the files go; $prefix is what they are called on the board
E="$ROOT$etc"
venv="$P/venv"

"$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
  die "$py >= 3.11 is required (this package's requires-python)"
if [ ! -x "$venv/bin/python" ] && ! "$py" -c 'import venv, ensurepip' 2>/dev/null; then
  [ -z "$wheels" ] || die "$py has no venv module: apt-get install python3-venv first"
  apt-get install -y python3-venv
fi

echo "== user"
if [ -n "$ROOT" ]; then
  # The user goes into ROOT's passwd and group files, not this machine's.
  grep -q '^hexapod:' "$ROOT/etc/passwd" 2>/dev/null ||
    useradd --root "$ROOT" --system --home-dir "$prefix" --shell /usr/sbin/nologin hexapod
  usermod --root "$ROOT" -a -G dialout hexapod
  gid="$(awk -F: '$1 == "hexapod" { print $3 }' "$ROOT/etc/group" 2>/dev/null)"
  [ -n "$gid" ] || die "no group hexapod in $ROOT/etc/group after useradd"
  owner="0:$gid"
else
  id hexapod >/dev/null 2>&1 ||
    useradd --system --home-dir "$prefix" --shell /usr/sbin/nologin hexapod
  usermod -a -G dialout hexapod
  owner=root:hexapod
fi

echo "== venv $venv"
mkdir -p "$P"
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
pip=("$venv/bin/python" -m pip install --no-cache-dir --disable-pip-version-check)
if [ -n "$wheels" ]; then
  ls "$wheels"/hexapod_stabiliser-*.whl >/dev/null 2>&1 ||
    die "wheelhouse $wheels has no hexapod_stabiliser wheel (hexapod deploy bundle --wheels)"
  echo "   offline, from the wheelhouse $wheels"
  [ ! -f "$wheels/MANIFEST.txt" ] || sed 's/^/   /' "$wheels/MANIFEST.txt"
  "${pip[@]}" --no-index --find-links "$wheels" --upgrade "$dist"
else
  src="$(cd "$here/../.." && pwd)"
  { [ -f "$src/pyproject.toml" ] && [ -d "$src/common" ]; } ||
    die "no wheelhouse (--wheels DIR or the bundle's wheels/) and no checkout at $src"
  echo "   from the checkout $src (the package index gives the dependencies)"
  # msgpack has no armv7 wheel: its pure-Python fallback needs no compiler on the board.
  MSGPACK_PUREPYTHON=1 "${pip[@]}" --upgrade "$src"
fi
# The driver and `hexapod deploy` must import without numpy (DESIGN §2), from the venv's
# own copy of the package (not a checkout: run from / so no folder shadows it).
(cd / && "$venv/bin/python" - "$venv" <<'PY'
import os, sys
import common, tools.deploy, services.driver.main  # noqa: F401
bad = [m for m in ("numpy", "rerun", "mujoco") if m in sys.modules]
where = os.path.realpath(common.__file__)
if not where.startswith(os.path.realpath(sys.argv[1]) + os.sep):
    sys.exit(f"the package is imported from {where}, not from the venv")
sys.exit(f"driver imports {bad}" if bad else 0)
PY
)

echo "== secrets $etc/secrets"
install -d -m 0750 "$E" "$E/secrets"
tar -C "$bundle" -cf - tls/ca.pem tls/pandaboard.pem tls/pandaboard.key \
  users/driver.password | tar -C "$E/secrets" -xf - --no-same-owner
HEXAPOD_SECRETS="$E/secrets" "$venv/bin/hexapod" deploy render --host pandaboard \
  --secrets "$E/secrets" --router "$router"
chown -R "$owner" "$E"
find "$E/secrets" -type d -exec chmod 0750 {} +
find "$E/secrets" -type f -exec chmod 0640 {} +
[ -f "$E/driver.env" ] || printf 'HEXAPOD_ROBOT=%s\nHEXAPOD_LOG=INFO\n' "$robot" >"$E/driver.env"
# var/ of the driver (HEXAPOD_HOME=PREFIX in the unit): the servo calibration is read
# from PREFIX/var/calibration/ROBOT.toml (hexapod servo calibrate writes it there).
install -d -m 0755 "$P/var" "$P/var/calibration"

echo "== udev /etc/udev/rules.d/99-hexapod.rules"
rules="$(sed -e "s/@SERVO_SERIAL@/${servo_serial}/g" -e "s/@IMU_SERIAL@/${imu_serial}/g" \
  "$here/99-hexapod.rules")"
# A rule whose serial was not given would match every FTDI adapter: comment it out.
rules="$(sed -e '/ATTRS{serial}==""/s/^/# (serial not given) /' <<<"$rules")"
[ -n "$servo_serial" ] || echo "   no --servo-serial: only a USB2AX gets /dev/hexapod-servo"
[ -n "$imu_serial" ] || echo "   no --imu-serial: no /dev/hexapod-imu (the driver runs without IMU)"
mkdir -p "$ROOT/etc/udev/rules.d"   # mkdir: an existing system folder keeps its mode
printf '%s\n' "$rules" >"$ROOT/etc/udev/rules.d/99-hexapod.rules"
if [ -z "$ROOT" ]; then
  udevadm control --reload-rules
  udevadm trigger --subsystem-match=tty --subsystem-match=usb-serial --action=add || true
fi

echo "== systemd hexapod-driver.service"
mkdir -p "$ROOT/etc/systemd/system"
# The installed package's deploy/README.md, by its name on the board.
docs="$(cd / && "$venv/bin/python" -c 'from common.paths import deploy_dir; print(deploy_dir())')"
docs="${docs#"$ROOT"}/README.md"
sed -e "s|@PREFIX@|$prefix|g" -e "s|@CONFIG@|$etc/secrets/zenoh/driver.json5|g" \
  -e "s|@DOCS@|$docs|g" \
  "$here/hexapod-driver.service" >"$ROOT/etc/systemd/system/hexapod-driver.service"
if [ -n "$ROOT" ]; then
  # A staging install enables the unit in ROOT only; nothing is started.
  systemctl --root="$ROOT" enable hexapod-driver.service
else
  systemctl daemon-reload
  systemctl enable hexapod-driver.service
  if [ "$start" = 1 ]; then
    systemctl restart hexapod-driver.service
    sleep 1
    systemctl --no-pager status hexapod-driver.service || true
  fi
fi
echo "installed: $prefix/venv/bin/hexapod deploy status   shows what runs"
