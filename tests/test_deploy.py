"""deploy/ and `hexapod deploy`: secrets, certificates, templates, per-host plans.

The sessions themselves (ACL, auth, mTLS against a real router) are in test_acl.py.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from tools import deploy

REPO = Path(__file__).resolve().parents[1]
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


def run_deploy(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    full = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "tools.cli", "deploy", *args],
                          cwd=REPO, env=full, capture_output=True, text=True, timeout=120)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_deploy_module_imports_neither_numpy_nor_zenoh() -> None:
    code = ("import sys, tools.deploy; "
            "bad = [m for m in ('numpy', 'zenoh', 'mujoco', 'rerun') if m in sys.modules]; "
            "sys.exit(repr(bad) if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_deploy_is_a_hexapod_command() -> None:
    from tools.cli import COMMANDS

    assert COMMANDS["deploy"][0] == "tools.deploy"


def test_secrets_are_ignored_by_git() -> None:
    for path in ("var/secrets/usrpwd.txt", "var/secrets/tls/ca.key",
                 "deploy/pandaboard/pandaboard.key", "deploy/x.password"):
        r = subprocess.run(["git", "check-ignore", "-q", path], cwd=REPO)
        assert r.returncode == 0, f"{path} is not ignored by git"


# --------------------------------------------------------------------------- credentials


def test_credentials_are_private_and_stable(tmp_path: Path) -> None:
    creds = deploy.make_credentials(tmp_path)
    assert set(creds) == set(deploy.USERS)
    assert len(set(creds.values())) == len(creds), "passwords must differ"
    lines = deploy.dictionary_file(tmp_path).read_text().splitlines()
    assert sorted(lines) == sorted(f"{u}:{pw}" for u, pw in creds.items())
    for f in [deploy.dictionary_file(tmp_path), *(tmp_path / "users").iterdir()]:
        assert mode(f) == 0o600, f
    assert mode(tmp_path) == 0o700
    # Re-running keeps what a deployed board already uses; --force replaces.
    assert deploy.make_credentials(tmp_path) == creds
    assert deploy.make_credentials(tmp_path, ["gait"], force=True)["gait"] != creds["gait"]
    assert deploy.read_password(tmp_path, "driver") == creds["driver"]


@pytest.mark.parametrize("bad", ["Gait", "a:b", "with space", "", "x" * 40, "../etc"])
def test_bad_user_names_are_rejected(tmp_path: Path, bad: str) -> None:
    with pytest.raises(deploy.DeployError):
        deploy.make_credentials(tmp_path, [bad])


def test_tampered_password_file_is_rejected(tmp_path: Path) -> None:
    deploy.make_credentials(tmp_path, ["gait"])
    deploy.password_file(tmp_path, "gait").write_text("short\n")
    with pytest.raises(deploy.DeployError, match="16"):
        deploy.read_password(tmp_path, "gait")
    with pytest.raises(deploy.DeployError, match="deploy secrets"):
        deploy.read_password(tmp_path, "monitor")


@needs_openssl
def test_make_certs_chain_names_and_modes(tmp_path: Path) -> None:
    tls = tmp_path / "tls"
    deploy.make_certs(tls, router_hosts=["laptop.local"], router_ips=["192.168.1.10"],
                      quiet=True)
    for role, cn in (("laptop", "laptop"), ("pandaboard", "pandaboard")):
        f = deploy.TlsFiles.of(tmp_path, role)
        f.check()
        r = subprocess.run(["openssl", "verify", "-CAfile", str(f.ca), str(f.cert)],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
        text = subprocess.run(["openssl", "x509", "-in", str(f.cert), "-noout", "-text"],
                              capture_output=True, text=True, check=True).stdout
        assert f"CN = {cn}" in text or f"CN={cn}" in text
        assert mode(f.key) == 0o600
    laptop = subprocess.run(["openssl", "x509", "-in", str(tls / "laptop.pem"), "-noout",
                             "-ext", "subjectAltName"], capture_output=True, text=True,
                            check=True).stdout
    for name in ("DNS:localhost", "DNS:laptop.local", "IP Address:127.0.0.1",
                 "IP Address:192.168.1.10"):
        assert name in laptop
    assert mode(tls / "ca.key") == 0o600
    before = (tls / "pandaboard.pem").read_bytes()
    deploy.make_certs(tls, quiet=True)  # kept unless --force
    assert (tls / "pandaboard.pem").read_bytes() == before


def test_make_certs_rejects_bad_names(tmp_path: Path) -> None:
    r = subprocess.run(["bash", str(REPO / "deploy" / "make-certs.sh"), "--out",
                        str(tmp_path), "--router-host", "bad name;rm"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "bad host name" in r.stderr


# --------------------------------------------------------------------------- templates


def test_render_template_fills_json_values_and_drops_tls_lines() -> None:
    tpl = 'a: ${A},\nb: ${B},  // @tls\nc: "x",\n'
    assert deploy.render_template(tpl, {"A": "p\"q", "B": [1]}, tls=True) == \
        'a: "p\\"q",\nb: [1],  // @tls\nc: "x",\n'
    assert deploy.render_template(tpl, {"A": 1}, tls=False) == 'a: 1,\nc: "x",\n'
    with pytest.raises(deploy.DeployError, match="B"):
        deploy.render_template(tpl, {"A": 1}, tls=True)


def test_every_template_placeholder_is_known() -> None:
    known = {"LISTEN", "DICTIONARY", "TLS_CA", "TLS_CERT", "TLS_KEY", "CONNECT",
             "CONNECT_TIMEOUT_MS", "USER", "PASSWORD", "ACL_RULES", "ACL_SUBJECTS",
             "ACL_POLICIES"}
    for tpl in (REPO / "deploy").rglob("*.json5.in"):
        names = set(re.findall(r"\$\{([A-Z_0-9]+)\}", tpl.read_text()))
        assert names <= known, (tpl, names - known)


def test_onebox_configs_parse_and_have_no_acl() -> None:
    zenoh = pytest.importorskip("zenoh")
    for name in ("router.json5", "client.json5"):
        path = REPO / "deploy" / "onebox" / name
        zenoh.Config.from_file(str(path))
        text = path.read_text()
        assert "access_control" not in text and "usrpwd" not in text
        assert "tcp/127.0.0.1:7447" in text


def test_render_laptop_without_tls(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    deploy.make_credentials(tmp_path)
    files = deploy.render_laptop(deploy.RenderOptions(tmp_path, tls=False,
                                                      tcp_listen="tcp/127.0.0.1:17999"))
    assert set(files) == {"router", *deploy.USERS}
    router = files["router"].read_text()
    code = re.sub(r"//.*", "", router)
    for word in ('"tls/', "enable_mtls", "listen_certificate", "cert_common_names"):
        assert word not in code
    assert str(deploy.dictionary_file(tmp_path)) in router
    gait = files["gait"].read_text()
    assert deploy.read_password(tmp_path, "gait") in gait
    assert deploy.read_password(tmp_path, "driver") not in gait
    assert all(mode(f) == 0o600 for f in files.values())


@needs_openssl
def test_render_laptop_and_pandaboard_with_tls(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    files = deploy.make_local_deployment(tmp_path, "tcp/127.0.0.1:17998",
                                         "tls/127.0.0.1:17997")
    # The driver logs in only over the board's TLS link: no tcp config for it.
    assert files["driver"].parent.name == "local-board"
    driver = files["driver"].read_text()
    assert '"tls/localhost:17997"' in driver and "enable_mtls: true" in driver
    router = files["router"].read_text()
    assert '"tls/127.0.0.1:17997"' in router and '"cert_common_names": ["pandaboard"]' in router


def test_render_rejects_bad_endpoints(tmp_path: Path) -> None:
    deploy.make_credentials(tmp_path)
    with pytest.raises(deploy.DeployError, match="endpoint"):
        deploy.render_laptop(deploy.RenderOptions(tmp_path, tls=False,
                                                  tcp_listen="udp/1.2.3.4:1"))
    with pytest.raises(deploy.DeployError, match="endpoint"):
        deploy.render_pandaboard(deploy.RenderOptions(tmp_path, router="tcp/laptop:7447"))
    with pytest.raises(deploy.DeployError, match="TLS files missing"):
        deploy.render_pandaboard(deploy.RenderOptions(tmp_path, router="tls/laptop:7448"))


@needs_openssl
def test_bundle_holds_only_what_the_board_needs(tmp_path: Path) -> None:
    deploy.make_credentials(tmp_path)
    deploy.make_certs(tmp_path / "tls", quiet=True)
    out = deploy.make_bundle(tmp_path, tmp_path / "b.tar")
    assert mode(out) == 0o600
    with tarfile.open(out) as tar:
        names = sorted(tar.getnames())
    # The secrets, and the installer (no wheelhouse unless asked for: --wheels).
    assert names == ["board/99-hexapod.rules", "board/hexapod-driver.service",
                     "board/install.sh", "tls/ca.pem", "tls/pandaboard.key",
                     "tls/pandaboard.pem", "users/driver.password"]


# --------------------------------------------------------------------------- the ACL's role table


def test_acl_table_has_one_role_per_user() -> None:
    roles = deploy.load_acl()
    assert list(roles) == list(deploy.USERS)
    for user, role in roles.items():
        assert not role.by_hand or user in deploy.PEOPLE, user
        assert (role.cert_common_names == ("pandaboard",)) == (user == "driver"), user


def test_acl_table_keeps_the_safety_rules() -> None:
    """What README / deploy/README.md promise, read off the table itself."""
    roles = {u: r.allowed() for u, r in deploy.load_acl().items()}

    def who(kind: str, key: str) -> set[str]:
        return {u for u, a in roles.items() if key in a.get(kind, ())}

    assert who("put", "servo/cmd") == {"gait", "stabiliser"}
    assert who("query", "servo/owner") == {"gait", "stabiliser"}
    for key in ("servo/state", "imu", "driver/status"):
        assert who("put", key) == {"driver"}, key
    for key in ("servo/owner", "servo/torque"):
        assert who("declare_queryable", key) == who("reply", key) == {"driver"}, key
    assert who("declare_queryable", "gait/control") == who("reply", "gait/control") == {"gait"}
    assert who("query", "gait/control") == {"stabiliser", "operator"}
    for user, allowed in roles.items():
        assert set(allowed.get("liveliness_token", ())) <= {f"alive/{user}"}, user
        # Whoever serves a key can answer on it, and only there.
        assert set(allowed.get("reply", ())) == set(allowed.get("declare_queryable", ())), user
    for person in deploy.PEOPLE:
        acts = {k: v for k, v in roles[person].items()
                if k in ("declare_queryable", "reply", "liveliness_token")}
        assert acts == {}, (person, acts)
    assert set(roles["viewer"].get("put", ())) == set()
    assert set(roles["operator"].get("put", ())) == {"gait/goal"}


_TABLE = (REPO / "deploy" / "laptop" / "acl.toml").read_text()


@pytest.mark.parametrize(("edit", "error"), [
    (lambda t: t.replace("[telemetry]\n", "[telemetry]\nwrite = [\"state\"]\n"),
     "unknown message kind 'write'"),
    (lambda t: t + "\n[mallory]\nput = [\"servo/cmd\"]\n", "unknown: mallory"),
    (lambda t: t.replace("[sim]", "[simulator]"), "missing: sim"),
    (lambda t: t.replace('put = ["sim/truth"]', 'put = ["sim truth"]'), "sim.put"),
    (lambda t: t.replace('put = ["sim/truth"]', 'put = []'), "sim.put"),
    (lambda t: t.replace('put = ["sim/truth"]', 'put = ["sim/truth", "sim/truth"]'), "twice"),
    (lambda t: t + "\n[gait.by_hand]\nput = [\"imu\"]\n", "only people's logins"),
    (lambda t: t.replace("[gait]", "[gait"), "acl.toml"),
])
def test_acl_table_errors_say_what_is_wrong(edit, error: str) -> None:
    with pytest.raises(deploy.DeployError, match=re.escape(error)):
        deploy.parse_acl(edit(_TABLE))


@pytest.mark.parametrize("tls", [True, False])
def test_rendered_acl_is_the_table(tmp_path: Path, tls: bool) -> None:
    """The router config zenoh reads back allows, per subject, exactly the table's flows
    on ingress, delivers on egress, and denies the rest; the driver needs the board's
    certificate only with TLS."""
    zenoh = pytest.importorskip("zenoh")
    import json

    roles = deploy.load_acl()
    blocks = deploy.acl_blocks(roles, tls)
    text = deploy.render_template(
        '{mode: "router", access_control: {enabled: true, default_permission: "deny", '
        "rules: ${ACL_RULES}, subjects: ${ACL_SUBJECTS}, policies: ${ACL_POLICIES}}}",
        blocks)
    acl = json.loads(zenoh.Config.from_json5(text).get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert set(subjects) == set(deploy.USERS)
    for user, role in roles.items():
        assert subjects[user]["usernames"] == [user]
        cns = subjects[user]["cert_common_names"]
        assert cns == (["pandaboard"] if tls and user == "driver" else None), (user, cns)
        ingress: dict[str, set[str]] = {}
        egress: set[str] = set()
        for policy in acl["policies"]:
            if user not in policy["subjects"]:
                continue
            for rid in policy["rules"]:
                rule = rules[rid]
                for kind in rule["messages"]:
                    if rule["flows"] == ["ingress"]:
                        ingress.setdefault(kind, set()).update(rule["key_exprs"])
                    else:
                        assert rule["flows"] == ["egress"] and rule["key_exprs"] == ["hexapod/**"]
                        egress.add(kind)
        expected = {k: {deploy.acl_key(x) for x in v} for k, v in role.allowed().items()}
        assert ingress == expected, user
        assert egress == {k for r in roles.values() for k in r.allowed()}, user


def test_flow_check_finds_what_a_role_lacks_and_what_no_code_uses() -> None:
    """tests/acl_flows.py, the check test_secured_stack.py runs on what the tap recorded."""
    pytest.importorskip("zenoh")
    from tests.acl_flows import flow_problems

    roles = deploy.load_acl()
    # Exactly the code's flows, as a run on robot "phantomx" would record them.
    used = {u: {k: {deploy.acl_key(x).replace("*", "phantomx", 1) for x in v}
                for k, v in r.flows.items()} for u, r in roles.items()}
    assert flow_problems(roles, used) == []
    # The gait serves gait/control, but its role does not let it (the two-writers bug).
    lacking = deploy.parse_acl(_TABLE.replace(
        'declare_queryable = ["gait/control"]\nreply = ["gait/control"]\n', ""))
    problems = flow_problems(lacking, used)
    assert any("gait uses declare_queryable on hexapod/phantomx/gait/control" in p
               for p in problems), problems
    assert any("gait uses reply on hexapod/phantomx/gait/control" in p for p in problems)
    # A kind the role lacks on a key it has for another kind.
    used["monitor"]["put"].add("hexapod/phantomx/imu")
    assert any("monitor uses put on hexapod/phantomx/imu" in p
               for p in flow_problems(roles, used))
    used["monitor"]["put"].discard("hexapod/phantomx/imu")
    # A flow the table grants that no code used.
    used["telemetry"]["declare_subscriber"].discard("hexapod/phantomx/imu")
    assert flow_problems(roles, used) == [
        "telemetry may declare_subscriber on imu (deploy/laptop/acl.toml), but no code of it did"]
    # A login the table does not know.
    assert flow_problems(roles, {"mallory": {"put": {"hexapod/x/state"}}})[0].startswith(
        "mallory: logs in")


# --------------------------------------------------------------------------- bring-up plans


@pytest.mark.parametrize("host", deploy.HOSTS)
def test_dry_run_reports_the_plan(tmp_path: Path, host: str) -> None:
    env = {"HEXAPOD_SECRETS": str(tmp_path / "s"), "HEXAPOD_RUN_DIR": str(tmp_path / "run")}
    r = run_deploy("up", "--host", host, "--dry-run", env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"host {host}:" in r.stdout
    expected = {"onebox": ["router", "sim", "driver", "kinematics", "telemetry"],
                "laptop": ["router", "kinematics", "monitor", "gait", "stabiliser"],
                "pandaboard": ["driver"]}[host]
    for name in expected:
        assert re.search(rf"start\s+{name}\b", r.stdout), (name, r.stdout)
    if host == "pandaboard":
        assert "--servo-port /dev/hexapod-servo --imu-port /dev/hexapod-imu" in r.stdout
    if host == "laptop":
        assert "deploy secrets" in r.stdout  # secrets missing: told what to run
        assert not re.search(r"start\s+driver", r.stdout)


@pytest.mark.parametrize("host", deploy.HOSTS)
def test_a_robot_of_another_name_runs_its_model_on_every_host(tmp_path: Path, host: str) -> None:
    env = {"HEXAPOD_SECRETS": str(tmp_path / "s"), "HEXAPOD_RUN_DIR": str(tmp_path / "run")}
    extra = ["--sim"] if host == "laptop" else []
    r = run_deploy("up", "--host", host, "--dry-run", "--robot", "beta", "--model",
                   "phantomx_long", *extra, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    starts = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("start")]
    assert starts and all("--robot beta --model phantomx_long" in ln for ln in starts
                          if "hexapod router" not in ln), r.stdout
    bad = run_deploy("up", "--host", host, "--dry-run", "--robot", "beta", env=env)
    assert bad.returncode == 1 and "--model M" in bad.stderr  # no model named beta
    bad = run_deploy("up", "--host", host, "--dry-run", "--robot", "a/b", env=env)
    assert bad.returncode == 1 and "only letters" in bad.stderr


def test_laptop_up_without_secrets_fails_with_advice(tmp_path: Path) -> None:
    env = {"HEXAPOD_SECRETS": str(tmp_path), "HEXAPOD_RUN_DIR": str(tmp_path / "run")}
    r = run_deploy("up", "--host", "laptop", env=env)
    assert r.returncode == 1 and "hexapod deploy secrets" in r.stderr


def test_status_with_nothing_running(tmp_path: Path) -> None:
    r = run_deploy("status", "--no-router", env={"HEXAPOD_RUN_DIR": str(tmp_path)})
    assert r.returncode == 0 and "nothing started" in r.stdout


# --------------------------------------------------------------------------- board files


def test_systemd_unit(tmp_path: Path) -> None:
    unit = (REPO / "deploy" / "pandaboard" / "hexapod-driver.service").read_text()
    exec_start = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))
    for part in ("hexapod driver", "--robot", "--servo-port /dev/hexapod-servo",
                 "--imu-port /dev/hexapod-imu", "--zenoh-config @CONFIG@"):
        assert part in exec_start
    assert "Restart=always" in unit and "User=hexapod" in unit
    if shutil.which("systemd-analyze") is None:
        pytest.skip("no systemd-analyze to verify the unit")
    exe = tmp_path / "venv" / "bin" / "hexapod"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    rendered = tmp_path / "hexapod-driver.service"
    rendered.write_text(unit.replace("@PREFIX@", str(tmp_path))
                        .replace("@CONFIG@", str(tmp_path / "driver.json5"))
                        .replace("@DOCS@", str(REPO / "deploy" / "README.md")))
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(rendered)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


_UDEV_TOKEN = re.compile(r'^[A-Z_]+(\{[A-Za-z0-9_/]+\})?(==|!=|\+=|=|:=)"[^"]*"$')


def test_udev_rules_syntax_and_names() -> None:
    text = (REPO / "deploy" / "pandaboard" / "99-hexapod.rules").read_text()
    rules = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert rules
    for line in rules:
        for token in line.split(", "):
            assert _UDEV_TOKEN.match(token.strip()), (token, line)
    joined = "\n".join(rules)
    assert 'SYMLINK+="hexapod-servo"' in joined and 'SYMLINK+="hexapod-imu"' in joined
    assert joined.count('ATTR{latency_timer}="1"') == 2
    assert 'ATTRS{idVendor}=="0403"' in joined  # FTDI (USB2Dynamixel)
    assert 'ATTRS{idVendor}=="16d0", ATTRS{idProduct}=="06a7"' in joined  # USB2AX


def test_install_script() -> None:
    path = REPO / "deploy" / "pandaboard" / "install.sh"
    assert os.access(path, os.X_OK)
    r = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    text = path.read_text()
    # A normal install (never editable: the unit cannot see a checkout under /home),
    # offline from a wheelhouse when there is one. tests/test_board_install.py runs it.
    pip_lines = [ln for ln in text.splitlines() if "pip" in ln and "install" in ln]
    assert pip_lines and not any(" -e " in ln or "--editable" in ln for ln in pip_lines)
    assert "--no-index --find-links" in text
    assert "MSGPACK_PUREPYTHON=1" in text
    r = subprocess.run(["bash", str(path), "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--secrets" in r.stdout


@needs_openssl
def test_bundle_says_which_board_wheels_it_could_not_get(tmp_path: Path, monkeypatch,
                                                         capsys) -> None:
    """No network here: pip is replaced by one that has every wheel but the board's zenoh,
    as when PyPI has no armv7 wheel of the pinned version. It is said, never faked."""
    deploy.make_credentials(tmp_path)
    deploy.make_certs(tmp_path / "tls", quiet=True)

    def own(directory: Path, source: Path | None = None) -> Path:
        path = directory / "hexapod_stabiliser-0.1.0-py3-none-any.whl"
        path.write_bytes(b"own")
        return path

    def pip(args: list[str], env=None) -> subprocess.CompletedProcess[str]:
        dest = Path(args[args.index("--dest" if "--dest" in args else "--wheel-dir") + 1])
        pin = args[-1]
        if pin.startswith("eclipse-zenoh=="):
            assert "--platform" in args and "linux_armv7l" in args
            return subprocess.CompletedProcess(args, 1, "", "ERROR: No matching distribution")
        name = pin.split("==")[0].replace("-", "_")
        (dest / f"{name}-{pin.split('==')[1]}-py3-none-any.whl").write_bytes(b"w")
        return subprocess.CompletedProcess(args, 0, "", "")

    monkeypatch.setattr(deploy, "own_wheel", own)
    monkeypatch.setattr(deploy, "_pip", pip)
    out = tmp_path / "b.tar"
    code = deploy.main(["bundle", "--secrets", str(tmp_path), "--wheels", "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 1 and "incomplete" in printed.err
    assert "MISSING  no manylinux_2_17_armv7l/manylinux2014_armv7l/linux_armv7l wheel of " \
           "eclipse-zenoh==" in printed.out
    with tarfile.open(out) as tar:
        names = tar.getnames()
        manifest = tar.extractfile("wheels/MANIFEST.txt").read().decode()
    assert not any("zenoh" in n for n in names if n.endswith(".whl"))
    assert {"wheels/hexapod_stabiliser-0.1.0-py3-none-any.whl"} < set(names)
    assert "MISSING" in manifest and "eclipse-zenoh" in manifest
