"""A real install: this package's wheel in a fresh venv, run from outside the checkout.

The wheel is built from the checkout (tools/deploy.py's ``own_wheel``, the one the
board's bundle carries) and installed with ``pip --no-index`` into a venv made with
``python -m venv``. Its dependencies are not downloaded: the venv sees this test
environment's installed packages through a ``.pth`` file, every one of them except this
package itself (so nothing of the checkout can be imported by mistake), and pip checks
that they satisfy the wheel's requirements. Every command then runs from a folder that
is not a checkout, with a clean environment.
"""

from __future__ import annotations

import site
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

from common import paths
from tools import deploy

REPO = Path(__file__).resolve().parents[1]
OWN = ("common", "services", "tools", "experiments", "deploy", "benchmarks")


def _setuptools_version() -> tuple[int, ...]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return tuple(int(p) for p in version("setuptools").split(".")[:2] if p.isdigit())
    except PackageNotFoundError:
        return (0,)


needs_backend = pytest.mark.skipif(
    _setuptools_version() < (77,),
    reason="building the wheel offline needs setuptools >= 77 here (pip install -e '.[test]')")


def dependency_site(directory: Path) -> Path:
    """A folder of links to every installed distribution of this environment but this
    package (its dist-info, its editable finder, its top-level packages)."""
    directory.mkdir(parents=True, exist_ok=True)
    sources = [Path(p) for p in [*site.getsitepackages(), sysconfig.get_paths()["purelib"],
                                 *(p for p in sys.path if p.endswith("-packages"))]]
    for src in dict.fromkeys(s for s in sources if s.is_dir()):
        for entry in src.iterdir():
            name = entry.name
            if (name.startswith(("hexapod_stabiliser", "__editable__", "_hexapod"))
                    or name in OWN or name.endswith(".pth") or name == "__pycache__"):
                continue
            link = directory / name
            if not link.exists():
                link.symlink_to(entry)
    return directory


def make_venv(where: Path, deps: Path) -> Path:
    """A fresh venv whose interpreter also sees ``deps``; returns its python."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(where)], check=True,
                   capture_output=True, timeout=60)
    python = where / "bin" / "python"
    purelib = subprocess.run([str(python), "-c",
                              "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    (Path(purelib) / "_hexapod_test_deps.pth").write_text(f"{deps}\n", encoding="utf-8")
    return python


def clean_env(venv: Path, home: Path, **extra: str) -> dict[str, str]:
    env = {"PATH": f"{venv / 'bin'}:/usr/local/bin:/usr/bin:/bin", "HOME": str(home),
           "LANG": "C.UTF-8", "PYTHONDONTWRITEBYTECODE": "1"}
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("install")
    wheel = deploy.own_wheel(base / "wheels", REPO)
    venv = base / "venv"
    python = make_venv(venv, dependency_site(base / "deps"))
    r = subprocess.run([str(python), "-m", "pip", "install", "--no-index", "--no-cache-dir",
                        "--disable-pip-version-check", str(wheel)],
                       capture_output=True, text=True, timeout=120, cwd=base)
    assert r.returncode == 0, r.stdout + r.stderr
    elsewhere = base / "elsewhere"
    elsewhere.mkdir()
    return {"base": base, "wheel": wheel, "venv": venv, "python": python, "cwd": elsewhere}


def run(inst: dict[str, Path], *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    home = inst["base"] / "home"
    home.mkdir(exist_ok=True)
    return subprocess.run(list(args), cwd=inst["cwd"], capture_output=True, text=True,
                          timeout=120, env=clean_env(inst["venv"], home, **env))


@needs_backend
def test_the_wheel_holds_the_package_data(installed: dict[str, Path]) -> None:
    import zipfile

    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    for need in ("common/robots/phantomx.toml", "common/robots/phantomx_long.toml",
                 "common/paths.py", "deploy/pandaboard/install.sh",
                 "deploy/pandaboard/hexapod-driver.service", "deploy/make-certs.sh",
                 "deploy/laptop/acl.toml", "deploy/onebox/router.json5",
                 "benchmarks/bench_bus.py", "tools/cli.py"):
        assert need in names, need
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert not any(n.startswith("tests/") or n.endswith((".key", ".password")) for n in names)


@needs_backend
def test_installed_package_runs_from_anywhere(installed: dict[str, Path]) -> None:
    inst = installed
    r = run(inst, "python", "-c", "import common, tools; print(common.__file__)")
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()).is_relative_to(inst["venv"]), r.stdout

    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    r = run(inst, "hexapod", "--version")
    assert r.returncode == 0 and r.stdout.strip() == f"hexapod {version}", r.stdout + r.stderr

    r = run(inst, "hexapod", "--help")
    assert r.returncode == 0 and "bench" in r.stdout and "deploy" in r.stdout, r.stderr

    r = run(inst, "hexapod", "bench", "--help")
    assert r.returncode == 0, r.stderr
    for name in ("bus", "sim", "trees", "walk"):
        assert f"  {name} " in r.stdout, r.stdout
    assert "no benchmarks found" not in r.stdout
    # Those driving the system through tests/ say they need a checkout, and refuse.
    assert "walk" in r.stdout and "[needs a checkout" in r.stdout
    r = run(inst, "hexapod", "bench", "walk")
    assert r.returncode == 2 and "only a checkout has" in r.stderr
    r = run(inst, "hexapod", "bench", "bus", "--help")
    assert r.returncode == 0 and "usage" in r.stdout.lower(), r.stderr

    r = run(inst, "hexapod", "model", "urdf", "--robot", "phantomx")
    assert r.returncode == 0, r.stderr
    assert r.stdout.lstrip().startswith("<?xml") and '<robot name="phantomx"' in r.stdout

    for cmd in (("driver",), ("up",), ("trees", "build"), ("deploy", "up"), ("model", "urdf"),
                ("experiment", "leg-slip")):
        r = run(inst, "hexapod", *cmd, "--help")
        assert r.returncode == 0 and "phantomx_long" in r.stdout, (cmd, r.stdout, r.stderr)

    # deploy's templates come from the installed package.
    r = run(inst, "hexapod", "deploy", "up", "--host", "onebox", "--dry-run")
    assert r.returncode == 0, r.stderr
    assert str(inst["venv"]) in r.stdout and "deploy/onebox/router.json5" in r.stdout


@needs_backend
def test_var_goes_to_hexapod_home_or_the_user_data_dir(installed: dict[str, Path]) -> None:
    inst = installed
    hh = inst["base"] / "hexapod-home"
    r = run(inst, "hexapod", "deploy", "secrets", "--no-tls", HEXAPOD_HOME=str(hh))
    assert r.returncode == 0, r.stdout + r.stderr
    assert (hh / "var" / "secrets" / "usrpwd.txt").is_file()
    assert not (inst["cwd"] / "var").exists()

    xdg = inst["base"] / "xdg"
    code = "from common.paths import var_dir; print(var_dir())"
    r = run(inst, "python", "-c", code, XDG_DATA_HOME=str(xdg))
    assert r.returncode == 0 and Path(r.stdout.strip()) == xdg / "hexapod", r.stdout + r.stderr
    r = run(inst, "python", "-c", code)
    assert Path(r.stdout.strip()) == inst["base"] / "home" / ".local" / "share" / "hexapod"
    # Nothing was written inside the installed package.
    purelib = next(inst["venv"].glob("lib/python*/site-packages"))
    assert not (purelib / "var").exists()


def test_var_dir_rules(tmp_path: Path) -> None:
    assert paths.var_dir({"HEXAPOD_HOME": str(tmp_path)}) == tmp_path / "var"
    # This test runs from a checkout: its var/.
    assert paths.var_dir({}) == REPO / "var"
    assert paths.user_data_dir({"XDG_DATA_HOME": str(tmp_path)}) == tmp_path / "hexapod"
    relative = paths.user_data_dir({"XDG_DATA_HOME": "rel/dir"})
    assert relative == Path.home() / ".local" / "share" / "hexapod"
    assert paths.is_checkout(REPO) and not paths.is_checkout(tmp_path)


def test_robot_help_lists_the_shipped_models() -> None:
    names = paths.model_names()
    assert {"phantomx", "phantomx_long"} <= set(names)
    assert names == sorted(p.stem for p in (REPO / "common" / "robots").glob("*.toml"))
    text = paths.robot_help()
    assert all(n in text for n in names) and "path" in text


def test_license_matches_pyproject() -> None:
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "BSD-3-Clause"
    assert meta["project"]["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text()
    assert text.startswith("BSD 3-Clause License") and "the hexapod contributors" in text
    assert meta["build-system"]["requires"] == ["setuptools>=77"]
    assert any(d.startswith("zenoh-cli") for d in meta["project"]["optional-dependencies"]
               ["tools"])


def test_board_dependencies_are_the_package_dependencies() -> None:
    """Every core dependency has a way into the board's wheelhouse, and nothing else."""
    import re

    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    deps = {re.split(r"[<>=!~\[ ;]", d, maxsplit=1)[0].lower()
            for d in meta["project"]["dependencies"]}
    assert deps == set(deploy.BOARD_DEPS)


def test_no_checkout_paths_left(tmp_path: Path) -> None:
    """var/ is built in one place: no module joins "var" to a repository root itself."""
    import re

    pattern = re.compile(r"""(REPO\w*|parents\[\d\])\s*/\s*["']var["']""")
    offenders = []
    for folder in ("common", "services", "tools", "experiments", "benchmarks"):
        for path in (REPO / folder).rglob("*.py"):
            if pattern.search(path.read_text(encoding="utf-8")):
                offenders.append(str(path.relative_to(REPO)))
    assert offenders == []
