"""Default configs of the experiment scripts, installed with the package.

``<name>.yaml`` holds every key of script ``experiments/<name>.py`` with its default and (as a comment) its
meaning; ``<name>.py`` holds its schema, a frozen dataclass ``Config`` whose annotations type the values (no
defaults there: the YAML states each default once). The YAML files are package data
(pyproject ``[tool.setuptools.package-data]``), read through :mod:`importlib.resources`, so an installed
(non-editable) package finds them from any working folder.
"""

from __future__ import annotations

import importlib.resources


def names() -> list[str]:
    """Names of the configs shipped with the package (``<name>.yaml``)."""
    return sorted(p.name[:-5] for p in importlib.resources.files(__name__).iterdir() if p.name.endswith(".yaml"))


def read_text(name: str) -> str:
    """Text of ``<name>.yaml``; ValueError listing the known names if there is none."""
    res = importlib.resources.files(__name__) / f"{name}.yaml"
    if not res.is_file():
        from experiments.config import ConfigError

        raise ConfigError(f"config {name!r} does not exist; known: {', '.join(names())}")
    return res.read_text()
