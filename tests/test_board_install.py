"""The board's install, end to end in a fake root: `hexapod deploy bundle --wheels`
(this package's wheel only, nothing downloaded) → the bundle's board/install.sh with
ROOT=<tmp>, stubs for the commands that change the system (systemctl, useradd, usermod,
udevadm, apt-get) recording their calls. Then the files, the unit and the calls.

The venv in the fake root is made beforehand with this environment's dependencies on a
``.pth`` (tests/test_install.py): a board where they were installed earlier; pip checks
them and installs the package itself from the wheelhouse with ``--no-index``.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from tests.test_install import dependency_site, make_venv, needs_backend

REPO = Path(__file__).resolve().parents[1]
GID = 990  # the stub useradd's group id for "hexapod"

pytestmark = [
    needs_backend,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl (certificates)"),
    pytest.mark.skipif(os.geteuid() != 0, reason="install.sh hands files to the hexapod group "
                       "(chown): needs root"),
]

STUB = """#!/bin/sh
# Records its arguments, one JSON list per line.
{python} -c 'import json, sys; print(json.dumps(sys.argv[1:]))' "$@" >>"{log}/$(basename "$0")"
"""
# useradd --root R ... NAME also writes the user and its group into R, as the real one does.
USERADD = STUB + """
root=""
while [ $# -gt 0 ]; do
  case "$1" in --root) root="$2"; shift 2 ;; *) name="$1"; shift ;; esac
done
mkdir -p "$root/etc"
echo "$name:x:{gid}:{gid}::/opt/hexapod:/usr/sbin/nologin" >>"$root/etc/passwd"
echo "$name:x:{gid}:" >>"$root/etc/group"
"""


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def calls(log: Path, name: str) -> list[list[str]]:
    path = log / name
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("board")
    secrets = base / "secrets"
    env = {**os.environ, "HEXAPOD_SECRETS": str(secrets), "HEXAPOD_BUNDLE_NO_DOWNLOAD": "1"}
    for args in (["secrets", "--router-host", "laptop.local"],
                 ["bundle", "--wheels", "--out", str(base / "bundle.tar")]):
        r = subprocess.run([sys.executable, "-m", "tools.cli", "deploy", *args], cwd=REPO,
                           env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
    bundle_out = r.stdout
    unpacked = base / "unpacked"
    with tarfile.open(base / "bundle.tar") as tar:
        tar.extractall(unpacked, filter="data")

    root = base / "root"
    make_venv(root / "opt" / "hexapod" / "venv", dependency_site(base / "deps"))
    log = base / "calls"
    log.mkdir()
    stubs = base / "stubs"
    stubs.mkdir()
    for name in ("systemctl", "usermod", "udevadm", "apt-get", "useradd"):
        template = USERADD if name == "useradd" else STUB
        text = template.format(log=log, gid=GID, python=sys.executable)
        (stubs / name).write_text(text)
        (stubs / name).chmod(0o755)
    run_env = {"PATH": f"{stubs}:/usr/local/bin:/usr/bin:/bin", "HOME": str(base / "home"),
               "LANG": "C.UTF-8", "ROOT": str(root), "PYTHON": sys.executable}
    r = subprocess.run(["bash", str(unpacked / "board" / "install.sh"),
                        "--secrets", str(base / "bundle.tar"),
                        "--router", "tls/laptop.local:7448", "--servo-serial", "A9XYZ01",
                        "--robot", "phantomx"],
                       cwd=base, env=run_env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return {"base": base, "root": root, "log": log, "unpacked": unpacked,
            "bundle_out": bundle_out, "out": r.stdout,
            "env": run_env}


def test_bundle_carries_the_installer_and_the_own_wheel(board: dict) -> None:
    names = sorted(p.relative_to(board["unpacked"]).as_posix()
                   for p in board["unpacked"].rglob("*") if p.is_file())
    wheels = [n for n in names if n.startswith("wheels/") and n.endswith(".whl")]
    assert len(wheels) == 1 and wheels[0].startswith("wheels/hexapod_stabiliser-")
    for need in ("board/install.sh", "board/hexapod-driver.service", "board/99-hexapod.rules",
                 "tls/ca.pem", "tls/pandaboard.key", "users/driver.password",
                 "wheels/MANIFEST.txt"):
        assert need in names
    assert not any(n.endswith("ca.key") or n.startswith("users/") and "driver" not in n
                   for n in names)
    # Nothing downloaded, and said so.
    manifest = (board["unpacked"] / "wheels" / "MANIFEST.txt").read_text()
    for dist in ("pyserial", "msgpack", "eclipse-zenoh"):
        assert f"MISSING  {dist} (not downloaded" in manifest
    assert "not downloaded" in board["bundle_out"]


def test_the_package_is_installed_normally_in_the_prefix(board: dict) -> None:
    venv = board["root"] / "opt" / "hexapod" / "venv"
    assert os.access(venv / "bin" / "hexapod", os.X_OK)
    purelib = next(venv.glob("lib/python*/site-packages"))
    assert (purelib / "common" / "robots" / "phantomx.toml").is_file()
    assert (purelib / "deploy" / "pandaboard" / "zenoh-client.json5.in").is_file()
    assert not list(purelib.glob("__editable__*"))
    dist = next(purelib.glob("hexapod_stabiliser-*.dist-info"))
    direct = dist / "direct_url.json"
    if direct.exists():  # installed from a wheel file, never editable
        assert not json.loads(direct.read_text()).get("dir_info", {}).get("editable")
    assert "offline, from the wheelhouse" in board["out"]
    r = subprocess.run([str(venv / "bin" / "hexapod"), "--version"], capture_output=True,
                       text=True, cwd="/", env=board["env"])
    assert r.returncode == 0 and r.stdout.startswith("hexapod "), r.stderr


def test_secrets_config_and_udev_rule(board: dict) -> None:
    etc = board["root"] / "etc" / "hexapod"
    sec = etc / "secrets"
    for f in ("tls/ca.pem", "tls/pandaboard.pem", "tls/pandaboard.key",
              "users/driver.password", "zenoh/driver.json5"):
        assert (sec / f).is_file(), f
        assert mode(sec / f) == 0o640, f
        assert (sec / f).stat().st_gid == GID, f
    assert mode(sec) == 0o750 and mode(sec / "tls") == 0o750
    assert not (sec / "tls" / "ca.key").exists()
    config = (sec / "zenoh" / "driver.json5").read_text()
    assert '"tls/laptop.local:7448"' in config and "ca.pem" in config
    assert "HEXAPOD_ROBOT=phantomx" in (etc / "driver.env").read_text()
    rules = (board["root"] / "etc" / "udev" / "rules.d" / "99-hexapod.rules").read_text()
    assert 'ATTRS{serial}=="A9XYZ01"' in rules and "@SERVO_SERIAL@" not in rules
    imu = [ln for ln in rules.splitlines() if 'SYMLINK+="hexapod-imu"' in ln]
    assert imu and all(ln.startswith("# (serial not given)") for ln in imu)
    assert (board["root"] / "opt" / "hexapod" / "var" / "calibration").is_dir()


def test_the_unit_points_at_the_prefix_not_home(board: dict) -> None:
    unit_path = board["root"] / "etc" / "systemd" / "system" / "hexapod-driver.service"
    unit = unit_path.read_text()
    settings = "\n".join(ln for ln in unit.splitlines() if not ln.startswith("#"))
    assert "@" not in settings
    assert "/home" not in settings and "ProtectHome=yes" in settings
    exec_start = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))
    assert exec_start.startswith("ExecStart=/opt/hexapod/venv/bin/hexapod driver ")
    assert "--zenoh-config /etc/hexapod/secrets/zenoh/driver.json5" in exec_start
    assert "Environment=HEXAPOD_HOME=/opt/hexapod" in unit
    docs = next(ln for ln in unit.splitlines() if ln.startswith("Documentation="))
    doc_path = docs.removeprefix("Documentation=file://")
    assert doc_path.startswith("/opt/hexapod/venv/") and doc_path.endswith("deploy/README.md")
    assert (board["root"] / doc_path.lstrip("/")).is_file()


def test_system_commands_called(board: dict) -> None:
    root, log = str(board["root"]), board["log"]
    assert calls(log, "systemctl") == [[f"--root={root}", "enable", "hexapod-driver.service"]]
    (useradd,) = calls(log, "useradd")
    assert useradd[:3] == ["--root", root, "--system"] and useradd[-1] == "hexapod"
    assert "/opt/hexapod" in useradd
    assert calls(log, "usermod") == [["--root", root, "-a", "-G", "dialout", "hexapod"]]
    # A staging install touches neither this machine's devices nor its packages.
    assert calls(log, "udevadm") == [] and calls(log, "apt-get") == []


def test_systemd_analyze_verifies_the_installed_unit(board: dict) -> None:
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed (Debian package systemd)")
    system_units = next((d for d in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system"))
                         if (d / "sysinit.target").exists()), None)
    if system_units is None:
        pytest.skip("no systemd unit directory with sysinit.target on this machine")
    # The fake root has only our unit: lend it this machine's own (targets it depends on).
    lent = board["root"] / "usr" / "lib" / "systemd" / "system"
    if not lent.exists():
        lent.parent.mkdir(parents=True, exist_ok=True)
        lent.symlink_to(system_units)
    unit = board["root"] / "etc" / "systemd" / "system" / "hexapod-driver.service"
    # --root: ExecStart's /opt/hexapod/venv/bin/hexapod is looked up in the fake root.
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", f"--root={board['root']}",
                        str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
