"""``hexapod deploy``: per-host bring-up of the split system (DESIGN §2).

Three host roles, one folder each under ``deploy/``:

- ``onebox``: today's default on one machine — loopback router, no access control,
  the simulated robot and every service as clients (``deploy/onebox/*.json5``).
- ``laptop``: the router with access control, user/password authentication and a
  mutual-TLS listener for the board, plus every laptop service and telemetry, each
  logged in as its own user (``deploy/laptop/*.json5.in``; the ACL's rules, subjects and
  policies rendered from the role table ``deploy/laptop/acl.toml``, :func:`acl_blocks`).
- ``pandaboard``: the driver, a client of the laptop's router over mutual TLS
  (``deploy/pandaboard/``: install.sh, systemd unit, udev rule, client template).

Subcommands::

    hexapod deploy secrets [--secrets DIR] [--router-host NAME]...   passwords + certificates
    hexapod deploy render  --host laptop|pandaboard [...]          fill the JSON5 templates
    hexapod deploy bundle  [--out FILE]                             the board's secrets, a tar
    hexapod deploy up      --host pandaboard|laptop|onebox [--dry-run]
    hexapod deploy status                                           what runs, and who is alive

Secrets (passwords, private keys, rendered configs, which hold passwords because zenoh
takes them only inline) live under ``var/secrets/`` (or ``$HEXAPOD_SECRETS``), which git
ignores. This module runs on the PandaBoard: standard library at module level; zenoh is
imported only where a config is checked or the router is asked for liveliness.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import shutil
import subprocess
import sys
import tarfile
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from common.paths import checkout_root, deploy_dir, robot_help, var_dir
from tools.launcher import (
    Interrupted,
    ServiceSpec,
    System,
    available,
    check_robot,
    run_dir,
    telemetry_args,
)

DEPLOY = deploy_dir()  # package data: the same files in a checkout and an installed package
BOARD_FILES = ("install.sh", "hexapod-driver.service", "99-hexapod.rules")
HOSTS = ("pandaboard", "laptop", "onebox")

# Every user of the router's dictionary; the ACL in deploy/laptop/router.json5.in has one
# subject per user. "viewer" is a person's read-only login, "operator" sends goals.
USERS = ("driver", "sim", "kinematics", "monitor", "gait", "stabiliser", "telemetry",
         "viewer", "operator")
# The laptop's services, in start order (the kinematics first: others query it).
LAPTOP_SERVICES = ("kinematics", "monitor", "gait", "stabiliser", "telemetry")

DEFAULT_TCP = "tcp/127.0.0.1:7447"        # laptop services, loopback only
DEFAULT_TLS_LISTEN = "tls/0.0.0.0:7448"   # the board, over the network
DEFAULT_ROUTER_HOST = "laptop.local"      # how the board names the laptop
TLS_PORT = 7448

# Board paths (install.sh creates them; the udev rule makes the device names).
BOARD_SECRETS = Path("/etc/hexapod/secrets")
SERVO_DEVICE = "/dev/hexapod-servo"
IMU_DEVICE = "/dev/hexapod-imu"
DRIVER_UNIT = "hexapod-driver.service"
UNIT_PATH = Path("/etc/systemd/system") / DRIVER_UNIT

_NAME = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")
_PLACEHOLDER = re.compile(r"\$\{([A-Z][A-Z0-9_]*)\}")
_ENDPOINT = re.compile(r"^(tcp|tls)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})$")
TLS_TAG = "// @tls"


class DeployError(RuntimeError):
    """A problem the user has to fix (missing secrets, bad option); printed, exit 1."""


# --------------------------------------------------------------------------- secrets


def default_secrets_dir() -> Path:
    """``$HEXAPOD_SECRETS``; else, on a board install.sh set up, its /etc/hexapod/secrets;
    else ``secrets/`` under var/."""
    env = os.environ.get("HEXAPOD_SECRETS")
    if env:
        return Path(env)
    if UNIT_PATH.is_file() and BOARD_SECRETS.is_dir():
        return BOARD_SECRETS
    return var_dir() / "secrets"


def _write_private(path: Path, text: str) -> None:
    """Write a file only its owner can read, without a window where it is world-readable."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.chmod(path, 0o600)


def password_file(secrets_dir: Path, user: str) -> Path:
    return secrets_dir / "users" / f"{user}.password"


def dictionary_file(secrets_dir: Path) -> Path:
    return secrets_dir / "usrpwd.txt"


def check_user(user: str) -> str:
    # The dictionary is "user:password" per line, so no ':' and no whitespace in names.
    if not _NAME.match(user):
        raise DeployError(f"user name {user!r}: expected lower-case letters, digits, '_', '-'")
    return user


def make_credentials(secrets_dir: Path, users: Iterable[str] = USERS,
                     force: bool = False) -> dict[str, str]:
    """One random password per user, and the router's dictionary of all of them.

    Existing passwords are kept unless ``force`` (a deployed board keeps working).
    Returns user → password.
    """
    users = [check_user(u) for u in users]
    if not users:
        raise DeployError("no users given")
    (secrets_dir / "users").mkdir(parents=True, exist_ok=True)
    os.chmod(secrets_dir, 0o700)
    os.chmod(secrets_dir / "users", 0o700)
    creds: dict[str, str] = {}
    for user in users:
        path = password_file(secrets_dir, user)
        if path.is_file() and not force:
            creds[user] = read_password(secrets_dir, user)
            continue
        # token_urlsafe: letters, digits, '-', '_' — nothing that breaks "user:password".
        creds[user] = secrets.token_urlsafe(24)
        _write_private(path, creds[user] + "\n")
    # The dictionary lists every password file there is, not only this call's users.
    everyone = {p.stem: read_password(secrets_dir, p.stem)
                for p in sorted((secrets_dir / "users").glob("*.password"))}
    _write_private(dictionary_file(secrets_dir),
                   "".join(f"{u}:{pw}\n" for u, pw in sorted(everyone.items())))
    return creds


def read_password(secrets_dir: Path, user: str) -> str:
    path = password_file(secrets_dir, check_user(user))
    if not path.is_file():
        raise DeployError(f"no password for user {user!r} ({path}): run `hexapod deploy secrets`")
    pw = path.read_text(encoding="utf-8").strip()
    if not pw or any(c in pw for c in ":\n\r\t ") or len(pw) < 16:
        raise DeployError(f"{path}: expected one password of 16+ characters without ':'")
    return pw


def make_certs(tls_dir: Path, router_hosts: Iterable[str] = (), router_ips: Iterable[str] = (),
               force: bool = False, quiet: bool = False) -> None:
    """Run deploy/make-certs.sh (openssl): CA, router and board certificates."""
    if shutil.which("openssl") is None:
        raise DeployError("openssl is not installed: it makes the TLS certificates")
    cmd = ["bash", str(DEPLOY / "make-certs.sh"), "--out", str(tls_dir)]
    for h in router_hosts:
        cmd += ["--router-host", h]
    for ip in router_ips:
        cmd += ["--router-ip", ip]
    if force:
        cmd.append("--force")
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if not quiet:
        sys.stdout.write(r.stdout)
    if r.returncode != 0:
        raise DeployError(f"make-certs.sh failed ({r.returncode}): {r.stderr.strip()}")


@dataclass(frozen=True)
class TlsFiles:
    ca: Path
    cert: Path
    key: Path

    @classmethod
    def of(cls, secrets_dir: Path, role: str) -> TlsFiles:
        d = secrets_dir / "tls"
        return cls(d / "ca.pem", d / f"{role}.pem", d / f"{role}.key")

    def check(self) -> None:
        missing = [str(p) for p in (self.ca, self.cert, self.key) if not p.is_file()]
        if missing:
            raise DeployError(f"TLS files missing: {', '.join(missing)} "
                              "(run deploy/make-certs.sh or `hexapod deploy secrets`)")


# --------------------------------------------------------------------------- templates


def render_template(text: str, values: Mapping[str, object], tls: bool = True) -> str:
    """Fill ``${NAME}`` placeholders with JSON values; drop ``// @tls`` lines without TLS.

    Every placeholder must have a value (a typo would otherwise reach zenoh as text).
    """
    lines = [ln for ln in text.splitlines(keepends=True)
             if tls or not ln.rstrip().endswith(TLS_TAG)]
    body = "".join(lines)
    missing = sorted({m.group(1) for m in _PLACEHOLDER.finditer(body)} - set(values))
    if missing:
        raise DeployError(f"template values missing: {', '.join(missing)}")
    return _PLACEHOLDER.sub(lambda m: json.dumps(values[m.group(1)]), body)


def check_config(text: str, what: str) -> None:
    """Parse with the installed zenoh: its config parser rejects unknown keys and values."""
    import zenoh  # lazily: `--dry-run` and the templates need no zenoh

    try:
        zenoh.Config.from_json5(text)
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
        raise DeployError(f"{what}: zenoh rejects the config: {exc}") from exc


def check_endpoint(ep: str, schemes: tuple[str, ...] = ("tcp", "tls")) -> str:
    m = _ENDPOINT.match(ep)
    if not m or m.group(1) not in schemes or not 0 < int(m.group(3)) < 65536:
        raise DeployError(f"endpoint {ep!r}: expected {'|'.join(schemes)}/HOST:PORT")
    return ep


# --------------------------------------------------------------------------- the ACL


ACL_FILE = DEPLOY / "laptop" / "acl.toml"
# The zenoh access-control message kinds a client may send to the router (ingress).
ACL_KINDS = ("put", "declare_subscriber", "declare_queryable", "reply", "query",
             "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
# People's logins, the only ones that may hold flows no code uses (`by_hand`).
PEOPLE = ("viewer", "operator")
_REL_KEY = re.compile(r"^(\*\*|\*|[A-Za-z0-9_-]+)(/(\*\*|\*|[A-Za-z0-9_-]+))*$")


@dataclass(frozen=True)
class AclRole:
    """What one user of the router may send (deploy/laptop/acl.toml): kind → keys
    relative to ``hexapod/{robot}/``; ``by_hand`` are a person's flows no code uses."""

    user: str
    flows: Mapping[str, tuple[str, ...]]
    by_hand: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    cert_common_names: tuple[str, ...] = ()

    def allowed(self) -> dict[str, tuple[str, ...]]:
        """Every key the user may send each kind on (its code's and by hand)."""
        out: dict[str, tuple[str, ...]] = {}
        for kind in ACL_KINDS:
            keys = [*self.flows.get(kind, ()), *self.by_hand.get(kind, ())]
            if keys:
                out[kind] = tuple(dict.fromkeys(keys))
        return out


def acl_key(key: str) -> str:
    """A role table key as the router matches it: relative to every robot's prefix,
    unless written from the top (``hexapod/**``: every key of every robot)."""
    return key if key.startswith("hexapod/") else f"hexapod/*/{key}"


def _acl_flows(table: object, where: str) -> dict[str, tuple[str, ...]]:
    if not isinstance(table, dict):
        raise DeployError(f"{where}: expected a table of message kinds")
    flows: dict[str, tuple[str, ...]] = {}
    for kind, keys in table.items():
        if kind not in ACL_KINDS:
            raise DeployError(f"{where}: unknown message kind {kind!r} "
                              f"(expected one of {', '.join(ACL_KINDS)})")
        if (not isinstance(keys, list) or not keys
                or not all(isinstance(k, str) and _REL_KEY.match(k) for k in keys)):
            raise DeployError(f"{where}.{kind}: expected a non-empty list of key "
                              "expressions relative to hexapod/{robot}/, e.g. \"servo/cmd\"")
        if len(set(keys)) != len(keys):
            raise DeployError(f"{where}.{kind}: a key is listed twice")
        flows[kind] = tuple(keys)
    return flows


def parse_acl(text: str, where: str = "acl.toml") -> dict[str, AclRole]:
    """The role table from its TOML text, checked: one role per user of :data:`USERS`,
    known message kinds, relative key expressions, ``by_hand`` only for people."""
    import tomllib  # lazily: the board renders no ACL

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DeployError(f"{where}: {exc}") from exc
    missing = [u for u in USERS if u not in data]
    unknown = sorted(set(data) - set(USERS))
    if missing or unknown:
        raise DeployError(f"{where}: roles must be exactly the users {', '.join(USERS)} "
                          f"(missing: {', '.join(missing) or '-'}; "
                          f"unknown: {', '.join(unknown) or '-'})")
    roles: dict[str, AclRole] = {}
    for user in USERS:
        body = dict(data[user])
        cns = body.pop("cert_common_names", [])
        if not isinstance(cns, list) or not all(isinstance(c, str) and c for c in cns):
            raise DeployError(f"{where}: {user}.cert_common_names: expected names")
        by_hand = _acl_flows(body.pop("by_hand", {}), f"{where}: {user}.by_hand")
        if by_hand and user not in PEOPLE:
            raise DeployError(f"{where}: {user}.by_hand: only people's logins "
                              f"({', '.join(PEOPLE)}) may hold flows no code uses")
        roles[user] = AclRole(user, _acl_flows(body, f"{where}: {user}"), by_hand,
                              tuple(cns))
    return roles


def load_acl(path: Path = ACL_FILE) -> dict[str, AclRole]:
    return parse_acl(path.read_text(encoding="utf-8"), str(path))


def acl_blocks(roles: Mapping[str, AclRole], tls: bool) -> dict[str, object]:
    """The router's ``access_control`` rules, subjects and policies from the role table.

    Ingress: one allow rule per user and message kind. Egress: delivery of every kind
    the table lets anyone send, to every logged-in user — what reaches a client was
    checked on ingress twice, as the sender's message and as the receiver's
    subscription or queryable. With ``tls`` a subject also needs its certificate names.
    """
    rules: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    subjects: list[dict[str, object]] = []
    used: set[str] = set()
    for user, role in roles.items():
        ids = []
        for kind, keys in role.allowed().items():
            ids.append(f"{user}-{kind}")
            used.add(kind)
            rules.append({"id": ids[-1], "permission": "allow", "flows": ["ingress"],
                          "messages": [kind], "key_exprs": [acl_key(k) for k in keys]})
        subject: dict[str, object] = {"id": user, "usernames": [user]}
        if tls and role.cert_common_names:
            subject["cert_common_names"] = list(role.cert_common_names)
        subjects.append(subject)
        if ids:
            policies.append({"id": user, "rules": ids, "subjects": [user]})
    rules.append({"id": "deliver", "permission": "allow", "flows": ["egress"],
                  "messages": [k for k in ACL_KINDS if k in used],
                  "key_exprs": ["hexapod/**"]})
    policies.append({"id": "deliver", "rules": ["deliver"], "subjects": list(roles)})
    return {"ACL_RULES": rules, "ACL_SUBJECTS": subjects, "ACL_POLICIES": policies}


@dataclass
class RenderOptions:
    secrets_dir: Path
    out_dir: Path | None = None           # default: SECRETS/zenoh
    tls: bool = True
    tcp_listen: str = DEFAULT_TCP         # laptop: loopback listener and its clients' endpoint
    tls_listen: str = DEFAULT_TLS_LISTEN  # laptop: the board's listener
    router: str | None = None             # pandaboard: the router's TLS endpoint
    connect_timeout_ms: int = -1          # -1: clients retry for ever (services)
    users: tuple[str, ...] = USERS
    acl_file: Path = ACL_FILE             # laptop: the role table the ACL is rendered from

    @property
    def out(self) -> Path:
        return self.out_dir if self.out_dir is not None else self.secrets_dir / "zenoh"


def _client_values(opts: RenderOptions, user: str, connect: str) -> dict[str, object]:
    return {"CONNECT": [connect], "CONNECT_TIMEOUT_MS": opts.connect_timeout_ms,
            "USER": user, "PASSWORD": read_password(opts.secrets_dir, user)}


def render_laptop(opts: RenderOptions) -> dict[str, Path]:
    """The router config and one client config per user; returns name → file."""
    check_endpoint(opts.tcp_listen, ("tcp",))
    listen = [opts.tcp_listen]
    values: dict[str, object] = {"DICTIONARY": str(dictionary_file(opts.secrets_dir))}
    if not dictionary_file(opts.secrets_dir).is_file():
        raise DeployError(f"{dictionary_file(opts.secrets_dir)} missing: "
                          "run `hexapod deploy secrets`")
    if opts.tls:
        check_endpoint(opts.tls_listen, ("tls",))
        listen.append(opts.tls_listen)
        tls = TlsFiles.of(opts.secrets_dir, "laptop")
        tls.check()
        values.update(TLS_CA=str(tls.ca), TLS_CERT=str(tls.cert), TLS_KEY=str(tls.key))
    values["LISTEN"] = listen
    values.update(acl_blocks(load_acl(opts.acl_file), opts.tls))
    out: dict[str, Path] = {}
    router = render_template((DEPLOY / "laptop" / "router.json5.in").read_text("utf-8"),
                             values, tls=opts.tls)
    check_config(router, "router.json5")
    out["router"] = opts.out / "router.json5"
    _write_private(out["router"], router)
    client_tpl = (DEPLOY / "laptop" / "client.json5.in").read_text("utf-8")
    # With TLS the driver logs in only over the board's mTLS link (render --host pandaboard).
    for user in [u for u in opts.users if not (opts.tls and u == "driver")]:
        text = render_template(client_tpl, _client_values(opts, check_user(user),
                                                          opts.tcp_listen))
        check_config(text, f"{user}.json5")
        out[user] = opts.out / f"{user}.json5"
        _write_private(out[user], text)
    return out


def render_pandaboard(opts: RenderOptions) -> dict[str, Path]:
    """The driver's client config (TLS to the laptop's router)."""
    router = opts.router or f"tls/{DEFAULT_ROUTER_HOST}:{TLS_PORT}"
    check_endpoint(router, ("tls",) if opts.tls else ("tcp", "tls"))
    values = _client_values(opts, "driver", router)
    if opts.tls:
        tls = TlsFiles.of(opts.secrets_dir, "pandaboard")
        tls.check()
        values.update(TLS_CA=str(tls.ca), TLS_CERT=str(tls.cert), TLS_KEY=str(tls.key))
    text = render_template((DEPLOY / "pandaboard" / "zenoh-client.json5.in").read_text("utf-8"),
                           values, tls=opts.tls)
    check_config(text, "driver.json5")
    path = opts.out / "driver.json5"
    _write_private(path, text)
    return {"driver": path}


def render(host: str, opts: RenderOptions) -> dict[str, Path]:
    if host == "laptop":
        return render_laptop(opts)
    if host == "pandaboard":
        return render_pandaboard(opts)
    raise DeployError(f"host {host!r}: only laptop and pandaboard have templates "
                      "(onebox uses deploy/onebox/*.json5 as they are)")


def make_local_deployment(directory: Path, tcp_listen: str, tls_listen: str,
                          tls: bool = True) -> dict[str, Path]:
    """Secrets, certificates and every rendered config of the split system in one place,
    with the board's driver pointed at this machine (tests, benchmarks, `up --sim`).

    Returns name → config file: "router", one per laptop user, and "driver" (over mTLS to
    ``tls_listen`` on localhost when ``tls``, else over ``tcp_listen``).
    """
    make_credentials(directory)
    if tls:
        make_certs(directory / "tls", quiet=True)
    opts = RenderOptions(directory, tls=tls, tcp_listen=tcp_listen, tls_listen=tls_listen)
    files = render_laptop(opts)
    board = RenderOptions(directory, out_dir=opts.out / "local-board", tls=tls,
                          router=_loopback_tls(tls_listen) if tls else tcp_listen)
    files.update(render_pandaboard(board))
    return files


def client_config(path: Path, connect_timeout_ms: int | None = None):
    """A rendered client config as a ``zenoh.Config``; with ``connect_timeout_ms`` the
    client gives up (raises) instead of retrying for ever — a refused login shows."""
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    if connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", str(int(connect_timeout_ms)))
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


SECRET_MEMBERS = (Path("tls/ca.pem"), Path("tls/pandaboard.pem"), Path("tls/pandaboard.key"),
                  Path("users/driver.password"))

# The board's wheelhouse: how each of the package's dependencies gets a wheel the board
# (32-bit ARM, no compiler needed) can install offline. The versions are the laptop's
# own (the board's zenoh must speak to the laptop's router).
#   pure:        a py3-none-any wheel from PyPI;
#   purepython:  built here with MSGPACK_PUREPYTHON=1 (msgpack has no armv7 wheel; its
#                pure-Python fallback is all the driver needs);
#   binary:      the board's platform wheel from PyPI (eclipse-zenoh is Rust).
BOARD_DEPS: dict[str, str] = {"pyserial": "pure", "msgpack": "purepython",
                              "eclipse-zenoh": "binary"}
BOARD_PLATFORMS = ("manylinux_2_17_armv7l", "manylinux2014_armv7l", "linux_armv7l")
BOARD_PYTHON = "3.11"
OFFLINE_ENV = "HEXAPOD_BUNDLE_NO_DOWNLOAD"


@dataclass
class Wheelhouse:
    """The wheels gathered for the board, and what could not be had (said, never faked)."""

    directory: Path
    wheels: list[Path] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    def manifest(self) -> str:
        lines = [f"wheel    {w.name}" for w in self.wheels]
        lines += [f"MISSING  {m}" for m in self.missing]
        return "\n".join(lines) + "\n"


def _pip(args: list[str], env: Mapping[str, str] | None = None
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True,
                          check=False, env={**os.environ, **(env or {})})


def _new_wheels(directory: Path, before: set[Path]) -> list[Path]:
    return sorted(set(directory.glob("*.whl")) - before)


# What a wheel is built from (pyproject.toml's packages and the files it names).
SOURCE_PARTS = ("pyproject.toml", "README.md", "LICENSE", "common", "services", "tools",
                "experiments", "deploy", "benchmarks")


def own_wheel(directory: Path, source: Path | None = None) -> Path:
    """This package's wheel, built from its checkout (no network: the build backend must
    be installed here, setuptools >= 77).

    Built from a clean copy: setuptools' build/ folder in a checkout keeps files that
    were since deleted, and would put them in the wheel.
    """
    source = source or checkout_root()
    if source is None:
        raise DeployError("--wheels builds this package's wheel from its checkout; none "
                          "found (run it from a clone of the repository)")
    import tempfile

    with tempfile.TemporaryDirectory(prefix="hexapod-wheel-") as tmp:
        copy = Path(tmp) / "src"
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "rendered", "*.key",
                                        "*.password", "*.pem", "usrpwd.txt")
        for part in SOURCE_PARTS:
            src = source / part
            if src.is_dir():
                shutil.copytree(src, copy / part, ignore=ignore)
            elif src.is_file():
                copy.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, copy / part)
        before = set(directory.glob("*.whl"))
        r = _pip(["wheel", "--no-deps", "--no-build-isolation", "--wheel-dir",
                  str(directory), str(copy)])
    new = [w for w in _new_wheels(directory, before) if w.name.startswith("hexapod_")]
    if r.returncode != 0 or not new:
        raise DeployError(f"building the wheel of {source} failed (setuptools >= 77 "
                          f"installed?): {(r.stderr or r.stdout).strip()[-600:]}")
    return new[0]


def _installed_version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        raise DeployError(f"{dist} is not installed here: its version for the board is "
                          "the laptop's own") from None


def dependency_wheel(dist: str, how: str, directory: Path, platforms: Iterable[str],
                     python: str) -> tuple[list[Path], str | None]:
    """Fetch one dependency's wheel for the board; returns (wheels, why missing or None)."""
    pin = f"{dist}=={_installed_version(dist)}"
    before = set(directory.glob("*.whl"))
    if how == "purepython":
        r = _pip(["wheel", "--no-deps", "--no-binary", dist, "--wheel-dir", str(directory),
                  pin], env={"MSGPACK_PUREPYTHON": "1"})
    else:
        cmd = ["download", "--no-deps", "--only-binary=:all:", "--dest", str(directory),
               "--python-version", python, "--implementation", "cp"]
        if how == "binary":
            for plat in platforms:
                cmd += ["--platform", plat]
        r = _pip([*cmd, pin])
    new = _new_wheels(directory, before)
    if how == "purepython":
        new = [w for w in new if w.name.endswith("-none-any.whl")]
    if r.returncode == 0 and new:
        return new, None
    what = (f"no {'/'.join(platforms)} wheel of {pin} on the package index" if how == "binary"
            else f"no pure-Python wheel of {pin} could be had")
    detail = (r.stderr or r.stdout).strip().splitlines()
    return [], f"{what} ({detail[-1] if detail else 'pip said nothing'})"


def make_wheelhouse(directory: Path, download: bool = True, source: Path | None = None,
                    platforms: Iterable[str] = BOARD_PLATFORMS,
                    python: str = BOARD_PYTHON) -> Wheelhouse:
    """The board's wheels: this package's own, and (``download``) its dependencies'."""
    directory.mkdir(parents=True, exist_ok=True)
    house = Wheelhouse(directory, [own_wheel(directory, source)])
    platforms = tuple(platforms)
    for dist, how in BOARD_DEPS.items():
        if not download:
            house.missing.append(f"{dist} (not downloaded: --no-download or ${OFFLINE_ENV}; "
                                 "the board then needs it from the package index)")
            continue
        wheels, why = dependency_wheel(dist, how, directory, platforms, python)
        house.wheels += wheels
        if why:
            house.missing.append(why)
    return house


def _add_file(tar: tarfile.TarFile, path: Path, arcname: str, mode: int) -> None:
    info = tar.gettarinfo(str(path), arcname=arcname)
    info.uid = info.gid = 0
    info.uname = info.gname = "root"
    info.mode = mode
    with open(path, "rb") as src:
        tar.addfile(info, src)


def make_bundle(secrets_dir: Path, out: Path, wheelhouse: Wheelhouse | None = None) -> Path:
    """A tar of what the board needs: its secrets (never the CA's key or the other users'
    passwords), the installer (``board/``) and, given one, the wheelhouse (``wheels/``)."""
    missing = [str(secrets_dir / m) for m in SECRET_MEMBERS if not (secrets_dir / m).is_file()]
    if missing:
        raise DeployError(f"cannot bundle, missing: {', '.join(missing)}")
    board = DEPLOY / "pandaboard"
    out.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f, tarfile.open(fileobj=f, mode="w") as tar:
        for m in SECRET_MEMBERS:
            _add_file(tar, secrets_dir / m, str(m), 0o600)
        for name in BOARD_FILES:
            _add_file(tar, board / name, f"board/{name}", 0o700 if name.endswith(".sh")
                      else 0o600)
        if wheelhouse is not None:
            for w in wheelhouse.wheels:
                _add_file(tar, w, f"wheels/{w.name}", 0o644)
            manifest = wheelhouse.directory / "MANIFEST.txt"
            manifest.write_text(wheelhouse.manifest(), encoding="utf-8")
            _add_file(tar, manifest, "wheels/MANIFEST.txt", 0o644)
    return out


# --------------------------------------------------------------------------- bring-up


@dataclass
class Plan:
    """What `deploy up` starts on a host: rendered files, services, or a systemd unit."""

    host: str
    specs: list[ServiceSpec] = field(default_factory=list)
    renders: dict[str, Path] = field(default_factory=dict)
    systemd_unit: str | None = None
    notes: list[str] = field(default_factory=list)

    def describe(self) -> str:
        lines = [f"host {self.host}:"]
        for name, path in self.renders.items():
            lines.append(f"  config  {name:<11} {path}")
        if self.systemd_unit:
            lines.append(f"  systemd systemctl start {self.systemd_unit}")
        for s in self.specs:
            state = "" if available(s) else "   (not in this installation: skipped)"
            lines.append(f"  start   {s.name:<11} hexapod {s.name} {' '.join(s.args)}{state}")
        lines += [f"  note    {n}" for n in self.notes]
        return "\n".join(lines)


def _onebox_plan(args: argparse.Namespace) -> Plan:
    router_cfg = str(DEPLOY / "onebox" / "router.json5")
    client_cfg = str(DEPLOY / "onebox" / "client.json5")
    robot = args.robot
    rd = run_dir()
    servo, imu = str(rd / f"{robot}-servo"), str(rd / f"{robot}-imu")
    common = [*robot_args(args), "--zenoh-config", client_cfg]
    specs = [
        ServiceSpec("router", ["--zenoh-config", router_cfg], "router ready",
                    "services.router.main"),
        ServiceSpec("sim", [*common, "--scene", args.scene, "--servo-port", servo,
                            "--imu-port", imu], "sim ready", "services.sim.main"),
        ServiceSpec("driver", [*common, "--servo-port", servo, "--imu-port", imu],
                    "driver ready", "services.driver.main"),
    ]
    specs += _laptop_specs(robot_args(args), lambda _svc: client_cfg, _telemetry(args, robot))
    return Plan("onebox", specs, notes=["loopback router tcp/127.0.0.1:7447, no ACL"])


def _telemetry(args: argparse.Namespace, robot: str) -> list[str] | None:
    """``hexapod telemetry`` arguments from ``deploy up``'s flags (as ``hexapod up``)."""
    if args.no_telemetry:
        return None
    return telemetry_args(args.record.format(robot=robot), live=args.live, viewer=args.viewer)


def robot_args(args: argparse.Namespace) -> list[str]:
    """``--robot NAME`` (the keys) and ``--model M`` when the model is not named so."""
    model = getattr(args, "model", None)
    return ["--robot", args.robot, *(["--model", model] if model else [])]


def _laptop_specs(robot: list[str], config_of, telemetry: list[str] | None
                  ) -> list[ServiceSpec]:
    specs = []
    for svc in LAPTOP_SERVICES:
        extra = (telemetry or []) if svc == "telemetry" else []
        if svc == "telemetry" and telemetry is None:
            continue
        specs.append(ServiceSpec(svc, [*robot, "--zenoh-config", config_of(svc),
                                       *extra], f"{svc} ready", f"services.{svc}.main",
                                 timeout=900.0 if svc == "stabiliser" else 60.0))
    return specs


def _laptop_plan(args: argparse.Namespace, dry_run: bool) -> Plan:
    opts = RenderOptions(args.secrets, tls=not args.no_tls, tcp_listen=args.tcp,
                         tls_listen=args.tls_listen)
    plan = Plan("laptop")
    if dry_run:
        names = ["router", *[u for u in USERS if not (opts.tls and u == "driver")]]
        plan.renders = {n: opts.out / f"{n}.json5" for n in names}
        if not dictionary_file(args.secrets).is_file():
            plan.notes.append(f"{dictionary_file(args.secrets)} missing: "
                              "run `hexapod deploy secrets` first")
    else:
        plan.renders = render_laptop(opts)
    cfg = {n: str(opts.out / f"{n}.json5") for n in ["router", *USERS]}
    plan.specs.append(ServiceSpec("router", ["--zenoh-config", cfg["router"]], "router ready",
                                  "services.router.main"))
    if args.sim:
        # The simulated robot on the laptop, with a local driver that logs in exactly as
        # the board's does (mTLS over loopback): the secured system on one machine.
        rd = run_dir()
        servo, imu = str(rd / f"{args.robot}-servo"), str(rd / f"{args.robot}-imu")
        board = RenderOptions(args.secrets, out_dir=opts.out / "local-board", tls=opts.tls,
                              router=_loopback_tls(args.tls_listen) if opts.tls else args.tcp)
        driver_cfg = board.out / "driver.json5"
        if not dry_run:
            plan.renders["driver (local)"] = render_pandaboard(board)["driver"]
        plan.specs.append(ServiceSpec("sim", [*robot_args(args), "--zenoh-config",
                                              cfg["sim"], "--scene", args.scene,
                                              "--servo-port", servo, "--imu-port", imu],
                                      "sim ready", "services.sim.main"))
        plan.specs.append(ServiceSpec("driver", [*robot_args(args), "--zenoh-config",
                                                 str(driver_cfg), "--servo-port", servo,
                                                 "--imu-port", imu],
                                      "driver ready", "services.driver.main"))
    plan.specs += _laptop_specs(robot_args(args), lambda svc: cfg[svc],
                                _telemetry(args, args.robot))
    plan.notes.append(f"board connects to {args.tls_listen} (mTLS + user driver)"
                      if opts.tls else "TLS off: the board cannot connect")
    return plan


def _loopback_tls(listen: str) -> str:
    port = check_endpoint(listen, ("tls",)).rsplit(":", 1)[1]
    return f"tls/localhost:{port}"  # the router certificate's SAN has localhost


def _pandaboard_plan(args: argparse.Namespace, dry_run: bool) -> Plan:
    plan = Plan("pandaboard")
    config = (Path(args.zenoh_config) if args.zenoh_config
              else args.secrets / "zenoh" / "driver.json5")
    systemd = shutil.which("systemctl") is not None and UNIT_PATH.is_file()
    if systemd and not args.foreground:
        plan.systemd_unit = DRIVER_UNIT
        plan.notes.append(f"{UNIT_PATH} runs the driver with {config}")
        return plan
    if not dry_run and not config.is_file():
        raise DeployError(f"{config} missing: `hexapod deploy render --host pandaboard "
                          f"--secrets {args.secrets} --router tls/LAPTOP:{TLS_PORT}`")
    plan.specs.append(ServiceSpec("driver", [*robot_args(args), "--servo-port",
                                             args.servo_port, "--imu-port", args.imu_port,
                                             "--zenoh-config", str(config)],
                                  "driver ready", "services.driver.main"))
    if not systemd:
        plan.notes.append(f"no {UNIT_PATH}: the driver runs in the foreground "
                          "(deploy/pandaboard/install.sh installs the unit)")
    return plan


def state_file(host: str) -> Path:
    return run_dir() / f"deploy-{host}.json"


def _write_state(host: str, system: System) -> None:
    state = {"host": host, "started": time.time(), "deploy_pid": os.getpid(),
             "services": [{"name": r.spec.name, "pid": r.popen.pid,
                           "args": r.spec.args} for r in system.running]}
    path = state_file(host)
    path.write_text(json.dumps(state, indent=1) + "\n", encoding="utf-8")


def _systemctl(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["systemctl", *args], capture_output=True, text=True, check=False)


def cmd_up(args: argparse.Namespace) -> int:
    try:
        check_robot(args.robot, args.model)
    except ValueError as exc:
        raise DeployError(str(exc)) from None
    if args.host == "onebox":
        plan = _onebox_plan(args)
    elif args.host == "laptop":
        plan = _laptop_plan(args, args.dry_run)
    else:
        plan = _pandaboard_plan(args, args.dry_run)
    print(plan.describe(), flush=True)
    if args.dry_run:
        return 0
    if plan.systemd_unit:
        r = _systemctl("start", plan.systemd_unit)
        if r.returncode != 0:
            print(f"systemctl start {plan.systemd_unit} failed: {r.stderr.strip()}",
                  file=sys.stderr)
            return 1
        print(_unit_status(plan.systemd_unit), flush=True)
        return 0
    system = System([], quiet=args.quiet)
    # A signal is honoured at every stage, a service still starting included (the
    # stabiliser's trees can take minutes); the services die with this process.
    system.handle_signals()
    try:
        # One at a time, so `deploy status` sees what already runs while the rest starts.
        for spec in plan.specs:
            system.specs = [spec]
            system.start()
            _write_state(args.host, system)
        print(f"deploy up ({args.host}): " + ", ".join(
            f"{r.spec.name} (pid {r.popen.pid})" for r in system.running), flush=True)
        return system.supervise()
    except Interrupted as exc:
        system.log.info("%s; stopping", exc)
        return 1
    except RuntimeError as exc:
        system.log.error("%s", exc)
        return 1
    finally:
        system.stop()
        state_file(args.host).unlink(missing_ok=True)


# --------------------------------------------------------------------------- status


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _unit_status(unit: str) -> str:
    r = _systemctl("show", unit, "-p", "ActiveState", "-p", "SubState", "-p", "MainPID")
    fields = dict(ln.split("=", 1) for ln in r.stdout.splitlines() if "=" in ln)
    return (f"  systemd {unit}: {fields.get('ActiveState', '?')}/{fields.get('SubState', '?')}"
            f" (pid {fields.get('MainPID', '?')})")


def alive_tokens(config: Path, timeout: float = 2.0) -> dict[str, list[str]]:
    """robot → services whose liveliness tokens the router knows (any user may ask)."""
    import zenoh

    from common.session import close_quietly

    # Fail fast here, whatever the service config says about retrying for ever.
    session = zenoh.open(client_config(config, int(timeout * 1000)))
    try:
        found: dict[str, list[str]] = {}
        for r in session.liveliness().get("hexapod/*/alive/*", timeout=timeout):
            if r.ok is not None:
                parts = str(r.ok.key_expr).split("/")
                found.setdefault(parts[1], []).append(parts[-1])
        return {k: sorted(v) for k, v in sorted(found.items())}
    finally:
        close_quietly(session)


def _status_config(args: argparse.Namespace, hosts: list[str]) -> Path | None:
    if args.zenoh_config:
        return Path(args.zenoh_config)
    candidates = []
    if "laptop" in hosts:
        candidates.append(args.secrets / "zenoh" / "viewer.json5")
    if "pandaboard" in hosts or (UNIT_PATH.is_file() and not hosts):
        candidates.append(args.secrets / "zenoh" / "driver.json5")
    candidates.append(DEPLOY / "onebox" / "client.json5")
    return next((c for c in candidates if c.is_file()), None)


def cmd_status(args: argparse.Namespace) -> int:
    hosts = []
    lines = []
    for host in HOSTS:
        path = state_file(host)
        if not path.is_file():
            continue
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
            services = state["services"]
        except (OSError, ValueError, KeyError) as exc:
            lines.append(f"{host}: unreadable state file {path}: {exc}")
            continue
        if not _pid_alive(int(state.get("deploy_pid", 0)) or -1):
            lines.append(f"{host}: stale state file {path} (deploy up is not running)")
            continue
        hosts.append(host)
        since = time.strftime("%H:%M:%S", time.localtime(state["started"]))
        lines.append(f"{host}: up since {since}")
        for s in services:
            mark = "running" if _pid_alive(int(s["pid"])) else "EXITED"
            lines.append(f"  {s['name']:<11} pid {s['pid']:<7} {mark}")
    if shutil.which("systemctl") is not None and UNIT_PATH.is_file():
        lines.append(_unit_status(DRIVER_UNIT))
    if not lines:
        lines.append("nothing started by `hexapod deploy up` on this host")
    print("\n".join(lines), flush=True)
    config = _status_config(args, hosts)
    if config is None or args.no_router:
        return 0
    try:
        alive = alive_tokens(config, args.timeout)
    except Exception as exc:  # noqa: BLE001 - report, do not crash the status
        print(f"router ({config.name}): not reachable: {exc}")
        return 1 if hosts else 0
    if not alive:
        print(f"router ({config.name}): reachable, no liveliness tokens")
    for robot, names in alive.items():
        print(f"router ({config.name}): {robot} alive: {', '.join(names)}")
    return 0


def cmd_bundle(args: argparse.Namespace) -> int:
    import tempfile

    out = args.out or args.secrets / "pandaboard-bundle.tar"
    if not args.wheels:
        print(make_bundle(args.secrets, out))
        return 0
    with tempfile.TemporaryDirectory(prefix="hexapod-wheels-") as tmp:
        house = make_wheelhouse(Path(tmp), download=not args.no_download,
                                platforms=args.platform or BOARD_PLATFORMS,
                                python=args.python_version)
        print(make_bundle(args.secrets, out, house))
    print(house.manifest(), end="")
    fetched = [m for m in house.missing if "not downloaded" not in m]
    if fetched:
        print("hexapod deploy bundle: the wheelhouse is incomplete (above): the board "
              "cannot install offline without these", file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------- CLI


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--secrets", type=Path, default=default_secrets_dir(), metavar="DIR",
                   help="secrets directory (default $HEXAPOD_SECRETS, else the board's "
                        f"{BOARD_SECRETS} where install.sh made it, else var/secrets)")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hexapod deploy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("secrets", help="passwords, the router's dictionary, TLS certificates")
    _add_common(s)
    s.add_argument("--users", nargs="+", default=list(USERS))
    s.add_argument("--router-host", action="append", default=[], metavar="NAME",
                   help="a name the board uses for the laptop (certificate subjectAltName)")
    s.add_argument("--router-ip", action="append", default=[], metavar="IP")
    s.add_argument("--no-tls", action="store_true", help="passwords only, no certificates")
    s.add_argument("--force", action="store_true", help="replace existing secrets")

    r = sub.add_parser("render", help="fill the JSON5 templates of a host (into SECRETS/zenoh)")
    _add_common(r)
    r.add_argument("--host", required=True, choices=["laptop", "pandaboard"])
    r.add_argument("--out", type=Path, default=None, metavar="DIR")
    r.add_argument("--no-tls", action="store_true")
    r.add_argument("--tcp", default=DEFAULT_TCP, help="laptop: loopback listener")
    r.add_argument("--tls-listen", default=DEFAULT_TLS_LISTEN, help="laptop: the board's listener")
    r.add_argument("--router", default=None,
                   help=f"pandaboard: router endpoint (default tls/{DEFAULT_ROUTER_HOST}:"
                        f"{TLS_PORT})")

    b = sub.add_parser("bundle", help="tar for the board: its secrets (CA cert, its key, "
                       "password), the installer, and with --wheels a wheelhouse")
    _add_common(b)
    b.add_argument("--out", type=Path, default=None, metavar="FILE")
    b.add_argument("--wheels", action="store_true",
                   help="add wheels/ so the board installs offline: this package's wheel "
                        "(built from the checkout) and its dependencies' for the board")
    b.add_argument("--no-download", action="store_true",
                   default=os.environ.get(OFFLINE_ENV, "") not in ("", "0"),
                   help=f"--wheels: this package's wheel only, nothing fetched (also "
                        f"${OFFLINE_ENV}=1)")
    b.add_argument("--platform", action="append", default=None, metavar="TAG",
                   help=f"--wheels: the board's wheel platform tags (default "
                        f"{' '.join(BOARD_PLATFORMS)}; repeatable)")
    b.add_argument("--python-version", default=BOARD_PYTHON, metavar="X.Y",
                   help="--wheels: the board's Python (default %(default)s)")

    u = sub.add_parser("up", help="bring a host up and report what runs")
    _add_common(u)
    u.add_argument("--host", required=True, choices=HOSTS)
    u.add_argument("--dry-run", action="store_true", help="print the plan, start nothing")
    u.add_argument("--robot", default=os.environ.get("HEXAPOD_ROBOT", "phantomx"),
                   metavar="NAME", help="the robot's name in the keys (hexapod/NAME/...), "
                   "and its model unless --model")
    u.add_argument("--model", default=None, metavar="M",
                   help=f"{robot_help('the robot model')} (default: --robot)")
    u.add_argument("--scene", default="flat", choices=["flat", "plate", "slope"])
    u.add_argument("--record", default=str(var_dir() / "recordings" / "deploy-{robot}.rrd"),
                   metavar="FILE",
                   help="write the telemetry to this .rrd (default %(default)s)")
    u.add_argument("--live", action="store_true", help="also open a rerun viewer")
    u.add_argument("--viewer", default=None, metavar="URL",
                   help="also stream to a running rerun viewer at URL")
    u.add_argument("--no-telemetry", action="store_true", help="start no telemetry service")
    u.add_argument("--sim", action="store_true",
                   help="laptop: also the simulated robot and a local driver (no board)")
    u.add_argument("--no-tls", action="store_true", help="laptop: no TLS listener")
    u.add_argument("--tcp", default=DEFAULT_TCP)
    u.add_argument("--tls-listen", default=DEFAULT_TLS_LISTEN)
    u.add_argument("--servo-port", default=SERVO_DEVICE)
    u.add_argument("--imu-port", default=IMU_DEVICE)
    u.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="pandaboard: the driver's config (default SECRETS/zenoh/driver.json5)")
    u.add_argument("--foreground", action="store_true",
                   help="pandaboard: run the driver here even if the systemd unit exists")
    u.add_argument("--quiet", action="store_true")

    st = sub.add_parser("status", help="what `deploy up` runs here, and who is alive")
    _add_common(st)
    st.add_argument("--zenoh-config", default=None, metavar="FILE",
                    help="log in with this config to ask the router for liveliness tokens")
    st.add_argument("--timeout", type=float, default=2.0)
    st.add_argument("--no-router", action="store_true", help="local processes only")
    return p


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "secrets":
            make_credentials(args.secrets, args.users, args.force)
            print(f"credentials: {dictionary_file(args.secrets)} "
                  f"({len(list((args.secrets / 'users').glob('*.password')))} users)")
            if not args.no_tls:
                make_certs(args.secrets / "tls", args.router_host, args.router_ip, args.force)
            return 0
        if args.cmd == "render":
            opts = RenderOptions(args.secrets, args.out, tls=not args.no_tls,
                                 tcp_listen=args.tcp, tls_listen=args.tls_listen,
                                 router=args.router)
            for name, path in render(args.host, opts).items():
                print(f"{name:<11} {path}")
            return 0
        if args.cmd == "bundle":
            return cmd_bundle(args)
        if args.cmd == "up":
            return cmd_up(args)
        return cmd_status(args)
    except DeployError as exc:
        print(f"hexapod deploy: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
