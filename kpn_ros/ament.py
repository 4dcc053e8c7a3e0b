"""Register kpn_ros in an ament prefix, so ``ros2 run kpn_ros keypoint_node`` finds it.

ros2run resolves a package's prefix through the ament index
(``PREFIX/share/ament_index/resource_index/packages/kpn_ros``, searched along
``AMENT_PREFIX_PATH``) and runs the executable ``PREFIX/lib/kpn_ros/keypoint_node``.

* ``colcon build`` installs both from kpn_ros/setup.py and setup.cfg.
* ``pip install .`` (or a wheel) installs both as data files of the root
  pyproject.toml; ``lib/kpn_ros/keypoint_node`` is a shell script that runs the
  ``PREFIX/bin/keypoint_node`` console script pip wrote.
* ``pip install -e .`` (editable) skips data files with current setuptools, so for
  a development install run ``python -m kpn_ros.ament`` once: it writes the same
  files into ``sys.prefix`` (or ``--prefix``). It is idempotent.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from kpn_core.files import atomic_write

PACKAGE = "kpn_ros"
EXECUTABLE = "keypoint_node"
_HERE = Path(__file__).resolve().parent
#: Shipped with the package into PREFIX/share/kpn_ros/config (parameters with defaults, RViz).
CONFIG_FILES = ("keypoint_node.yaml", "keypoint_node.rviz")


def ament_files(prefix: str | os.PathLike) -> dict[Path, Path]:
    """Destination in ``prefix`` -> source file in this package: index marker, package.xml, executable, config."""
    prefix = Path(prefix)
    return {
        prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE: _HERE / "resource" / PACKAGE,
        prefix / "share" / PACKAGE / "package.xml": _HERE / "package.xml",
        prefix / "lib" / PACKAGE / EXECUTABLE: _HERE / "resource" / "pip" / EXECUTABLE,
        **{prefix / "share" / PACKAGE / "config" / name: _HERE / "config" / name for name in CONFIG_FILES},
    }


def install_ament_index(prefix: str | os.PathLike = sys.prefix) -> list[Path]:
    """Write the ament marker, package.xml, the ros2run executable and the config files into ``prefix``.

    Each file is copied to a unique temporary name and renamed, so a concurrent
    ``ros2 run`` never sees a half-written script.

    Returns:
        the destination paths.
    Raises:
        FileNotFoundError: ``prefix/bin/keypoint_node`` (the console script the
            executable delegates to) does not exist: kpn is not installed there.
    """
    prefix = Path(prefix)
    if not (prefix / "bin" / EXECUTABLE).is_file():
        raise FileNotFoundError(
            f"{prefix / 'bin' / EXECUTABLE}: no keypoint_node console script; install kpn into {prefix} first"
        )
    written = []
    for dest, src in ament_files(prefix).items():
        mode = 0o755 if dest.name == EXECUTABLE else 0o644
        written.append(atomic_write(dest, lambda tmp, src=src: shutil.copyfile(src, tmp), mode=mode))
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kpn_ros.ament", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--prefix", default=sys.prefix, help="install prefix (default: this interpreter's, %(default)s)"
    )
    args = parser.parse_args(argv)
    try:
        for path in install_ament_index(args.prefix):
            print(path)
    except (FileNotFoundError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"ros2 run {PACKAGE} {EXECUTABLE} works with AMENT_PREFIX_PATH containing {args.prefix}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
