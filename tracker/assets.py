"""Where the bundled MJCF models and scenarios are.

They live at the top of the repository (``models/``, ``scenarios/``); the build maps them
into the wheel as the data packages ``tracker.data.models`` and ``tracker.data.scenarios``
(pyproject.toml, ``[tool.setuptools] package-dir``). Installed, they are found with
:mod:`importlib.resources`; in a source checkout (the repository's ``pyproject.toml``
beside the package), the checkout's own folders are used, so an edit there shows at once.
"""

from __future__ import annotations

import importlib.resources
import re
from functools import cache
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parent.parent
#: A file each data folder always holds: it turns the package's resource root into a path.
_MARKERS = {"models": "scene.xml", "scenarios": "pn_straight_target.toml"}


@cache
def data_dir(name: str) -> Path:
    """The folder of bundled ``name`` ("models" or "scenarios") as a filesystem path.

    Raises:
      FileNotFoundError: the installation holds no such folder (a broken install).
    """
    marker = _MARKERS[name]
    checkout = _CHECKOUT / name
    if (_CHECKOUT / "pyproject.toml").is_file() and (checkout / marker).is_file():
        return checkout
    try:
        path = Path(str(importlib.resources.files(f"tracker.data.{name}").joinpath(marker)))
    except ModuleNotFoundError:
        path = None
    if path is None or not path.is_file():
        raise FileNotFoundError(f"the bundled {name}/ folder is missing from this installation "
                                f"of tracker (looked for {marker}); reinstall the package")
    return path.parent


def models_dir() -> Path:
    """The bundled MJCF models (``scene.xml``, ``robot.xml``)."""
    return data_dir("models")


def scenarios_dir() -> Path:
    """The bundled scenarios (``*.toml``)."""
    return data_dir("scenarios")


#: A bundled scenario's name: a file name in scenarios/, never a path.
BUNDLED_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_+-]*(\.[A-Za-z0-9_+-]+)*")


def bundled_scenario_files() -> list[Path]:
    """The bundled scenario files, sorted by name."""
    folder = scenarios_dir()
    return sorted(folder.glob("*.toml"))


def bundled_scenario(name: str) -> Path | None:
    """The bundled scenario called ``name`` (with or without ``.toml``), or None.

    Only names are looked up, only inside the scenarios folder: no separators, no ``..``.
    """
    stem = name.removesuffix(".toml")
    if len(stem) > 200 or not BUNDLED_NAME.fullmatch(stem):  # (a longer name: ENAMETOOLONG)
        return None
    folder = scenarios_dir()
    path = folder / f"{stem}.toml"
    if path.parent.resolve() == folder.resolve() and path.is_file():
        return path
    return None
