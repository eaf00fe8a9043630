"""Where the package's data lives at run time.

Entry points: :func:`config_dir`, :func:`config_file`, :func:`repo_root`, :func:`bags_dir`.

The same code runs from a source checkout (``pip install -e .`` or ``PYTHONPATH=.``), from a
colcon install space (``ros2 run dfls_ros ...``) and from a plain ``pip install``; config files
are looked up in that order of preference:

1. the source tree's ``config/`` beside the ``dfls_ros/`` package (a checkout is recognised by
   ``package.xml`` next to ``config/``), so edits to the YAML take effect without reinstalling;
2. ``share/dfls_ros/config`` of the ament index (``ament_index_python``), i.e. a colcon install;
3. ``<sys.prefix>/share/dfls_ros/config`` (what ``data_files`` gives a pip install).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE_NAME = "dfls_ros"

_PACKAGE_DIR = Path(__file__).resolve().parent


def _source_root() -> Path | None:
    """Root of the source checkout this module was imported from, or None if installed."""
    root = _PACKAGE_DIR.parent
    if (root / "package.xml").is_file() and (root / "config").is_dir():
        return root
    return None


def _ament_share_dir() -> Path | None:
    """``share/dfls_ros`` from the ament index, or None without ament or outside an install."""
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(PACKAGE_NAME))
    except Exception:  # PackageNotFoundError, or no AMENT_PREFIX_PATH set
        return None


def config_dir() -> Path:
    """Directory holding ``plant.yaml``, ``bench_interface.yaml``, ``profiles/``, ``models/``.

    Returns
    -------
    pathlib.Path
        The first of: source-tree ``config/``, ament share ``config/``,
        ``sys.prefix/share/dfls_ros/config``. The last is returned even if it does not exist,
        so that :func:`config_file` can name the place it looked in.
    """
    root = _source_root()
    if root is not None:
        return root / "config"
    share = _ament_share_dir()
    if share is not None and (share / "config").is_dir():
        return share / "config"
    return Path(sys.prefix) / "share" / PACKAGE_NAME / "config"


def config_file(name: str | os.PathLike[str]) -> Path:
    """Path of one config file, e.g. ``config_file("plant.yaml")`` or ``"profiles/hover.yaml"``.

    Raises
    ------
    ValueError
        If ``name`` is absolute or leaves the config directory.
    FileNotFoundError
        If the file does not exist; the message names the directory searched.
    """
    rel = Path(name)
    if rel.is_absolute() or ".." in rel.parts:
        raise ValueError(f"name must be relative to the config directory, got {str(name)!r}")
    base = config_dir()
    path = base / rel
    if not path.is_file():
        raise FileNotFoundError(f"config file {str(rel)!r} not found in {base}")
    return path


def repo_root() -> Path:
    """Root of the source checkout; the current working directory when running installed."""
    root = _source_root()
    return root if root is not None else Path.cwd()


def bags_dir() -> Path:
    """Directory for recorded runs: ``$DFLS_BAGS_DIR`` if set, else ``<repo_root>/bags``.

    The directory is not created here; writers create it when they write.
    """
    env = os.environ.get("DFLS_BAGS_DIR")
    if env:
        return Path(env).expanduser()
    return repo_root() / "bags"
