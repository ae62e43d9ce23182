"""Where the project's files are: its package data, and ``var/`` (what it writes).

One answer for a checkout and for an installed package (``pip install .``):

- the package data (robot models, deploy templates, benchmark scripts) sits beside the
  code in both cases: the folders ``common/robots/``, ``deploy/`` and ``benchmarks/`` are
  installed as packages next to ``common/``, so :func:`package_root` finds them;
- ``var/`` (calibration, trees, secrets, recordings, run files) is never inside the
  installed code: :func:`var_dir` decides.

Standard library only: the board-side driver imports it.
"""

from __future__ import annotations

import os
from pathlib import Path

HOME_ENV = "HEXAPOD_HOME"
APP_NAME = "hexapod"
DIST_NAME = "hexapod-stabiliser"


def package_root() -> Path:
    """The folder holding the project's top-level packages (a checkout's root, or the
    site-packages folder of an installed package)."""
    return Path(__file__).resolve().parents[1]


def is_checkout(path: Path) -> bool:
    """A source checkout: a ``pyproject.toml`` with the ``common`` package beside it."""
    return (path / "pyproject.toml").is_file() and (path / "common" / "__init__.py").is_file()


def checkout_root() -> Path | None:
    """The checkout this code runs from (editable install or a clone on ``sys.path``),
    else the working directory when that is a checkout, else None."""
    for candidate in (package_root(), Path.cwd()):
        if is_checkout(candidate):
            return candidate
    return None


def user_data_dir(env: dict[str, str] | None = None) -> Path:
    """``$XDG_DATA_HOME/hexapod``, or ``~/.local/share/hexapod`` (XDG base directories)."""
    env = os.environ if env is None else env
    base = env.get("XDG_DATA_HOME", "")
    # The XDG spec: a relative XDG_DATA_HOME is invalid and to be ignored.
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "share"
    return root / APP_NAME


def var_dir(env: dict[str, str] | None = None) -> Path:
    """Where the project writes: ``$HEXAPOD_HOME/var`` when set, else the checkout's
    ``var/`` when running from one, else the user's data directory.

    Nothing creates it here; each writer makes the subfolder it needs.
    """
    env = os.environ if env is None else env
    home = env.get(HOME_ENV, "")
    if home:
        return Path(home).expanduser().resolve() / "var"
    root = checkout_root()
    if root is not None:
        return root / "var"
    return user_data_dir(env)


def robots_dir() -> Path:
    """The robot models shipped with the package (``common/robots/*.toml``)."""
    return package_root() / "common" / "robots"


def model_names() -> list[str]:
    """The names of the shipped robot models, sorted."""
    try:
        return sorted(p.stem for p in robots_dir().glob("*.toml"))
    except OSError:
        return []


def robot_help(what: str = "robot model") -> str:
    """``--robot`` help text listing the shipped models (a model file's path is accepted)."""
    names = ", ".join(model_names()) or "none found"
    return f"{what}: one of {names}, or the path of a model file"


def deploy_dir() -> Path:
    """The deploy templates and scripts (``deploy/``), installed as package data."""
    return package_root() / "deploy"


def benchmarks_dir() -> Path:
    """The benchmark scripts (``benchmarks/``), installed as package data."""
    return package_root() / "benchmarks"


def version() -> str:
    """The installed distribution's version (its metadata), or "unknown" when the code
    runs from a checkout that was never installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version(DIST_NAME)
    except PackageNotFoundError:
        return "unknown (not installed)"
