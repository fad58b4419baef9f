"""What the commands share: argparse types and the readers of --pose, --rig, --scene and
--images, each failing with one line that names the option."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _scene_arg(name: str):
    from viik.scenes import load_scene

    try:
        return load_scene(name)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


def _rig_arg(path: str | None):
    """The rig of ``--rig FILE``, or the default rig."""
    from viik.vision.rig import DEFAULT_RIG, CameraRig

    return DEFAULT_RIG if path is None else CameraRig.from_json(_rig_file(path))


def _read_views(folder: Path) -> dict[str, bytes]:
    """View name -> image bytes: the ``views.json`` map of a ``viik scenes render`` folder, else
    every PNG/JPEG in the folder named by its stem (front.png -> front)."""
    if not folder.is_dir():
        raise SystemExit(f"error: --images {folder}: not a folder")
    meta = folder / "views.json"
    if meta.exists():
        try:
            files = {name: folder / f for name, f in json.loads(meta.read_text())["views"].items()}
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise SystemExit(f"error: --images {meta}: not the views.json of `viik scenes render` "
                             f"({type(exc).__name__}: {exc})") from None
    else:
        files = {f.stem: f for f in sorted(folder.iterdir()) if f.suffix.lower() in (".png", ".jpg", ".jpeg")}
    if not files:
        raise SystemExit(f"error: --images {folder}: no PNG or JPEG views (or views.json) in it")
    missing = [str(f) for f in files.values() if not f.exists()]
    if missing:
        raise SystemExit(f"error: --images {folder}: missing {', '.join(missing)}")
    return {name: f.read_bytes() for name, f in files.items()}


def _position_wxyz(values, xyzw: bool) -> tuple[tuple, tuple]:
    """A ``--pose`` (x, y, z and a quaternion, w first or, with ``--xyzw``, last) as (position, (w, x, y, z)).

    >>> _position_wxyz([1, 2, 3, 0, 0, 0, 1], xyzw=True)
    ((1, 2, 3), (1, 0, 0, 0))
    """
    x, y, z, a, b, c, d = values
    return (x, y, z), ((d, a, b, c) if xyzw else (a, b, c, d))


def _rig_file(path: str) -> dict:
    """A rig file's JSON, checked here so that a bad file fails before any request."""
    from viik.vision.rig import CameraRig, RigError

    try:
        data = json.loads(Path(path).read_text())
        CameraRig.from_json(data)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"error: --rig {path}: {exc}") from None
    except RigError as exc:
        raise SystemExit(f"error: --rig {path}: {exc}") from None
    return data


def _rendered_rig(folder: Path) -> dict | None:
    """The rig a `viik scenes render` folder's views.json names (the cameras of its images)."""
    meta = folder / "views.json"
    if not meta.is_file():
        return None
    return json.loads(meta.read_text()).get("rig")


def _quantile(text: str) -> float:
    """An argparse type: a quantile strictly between 0 and 1."""
    try:
        tau = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < tau < 1.0:
        raise argparse.ArgumentTypeError(f"{tau} is outside (0, 1)")
    return tau


def _seed(text: str) -> int:
    """An argparse type: a seed, an integer 0 .. 2^63 - 1 (numpy's and the service's range)."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= seed <= 2**63 - 1:
        raise argparse.ArgumentTypeError(f"{seed} is outside 0 .. 2^63 - 1")
    return seed


def _port(text: str) -> int:
    """An argparse type: a TCP port number, 0-65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is outside 0-65535")
    return port
