"""The files the package ships: the drive's EDS and DBC, and the example plant files.

They are found with ``importlib.resources``, so a pip-installed package has them as well as a clone.
``dbc/`` at the top of the repository is the published copy of ``data/`` (the same bytes; a test checks
it); ``plants/`` there is a link to the packaged plant folder. pip installs a wheel unpacked, so each
resource is a file on disk, which canopen and cantools read by path.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from .plant import PlantFileError

EDS_NAME = "servostar-emu.eds"
"""File name of the drive's EDS (CiA 306), packaged and published."""
DBC_NAME = "servostar-emu.dbc"
"""File name of the DBC of the drive's stream frames, packaged and published."""

DATA_DIR = Path(str(resources.files(__package__) / "data"))
"""The packaged copy of the published files (EDS, DBC)."""
EDS_FILE = DATA_DIR / EDS_NAME
"""The drive's EDS, as the tuner loads it by default."""
DBC_FILE = DATA_DIR / DBC_NAME
"""The DBC describing the stream frames of node 1."""
PLANTS_DIR = Path(str(resources.files("drive_emulator") / "plants"))
"""The packaged plant files (``<name>.toml``)."""


def packaged_plants() -> list[str]:
    """Names of the packaged plants, sorted (``montech-belt``, ``rigid-motor``, ...)."""
    return sorted(path.stem for path in PLANTS_DIR.glob("*.toml"))


def packaged_plant(name: str) -> Path | None:
    """The file of the packaged plant `name` (with or without ``.toml``), or None if there is none."""
    path = PLANTS_DIR / (name if name.endswith(".toml") else f"{name}.toml")
    return path if os.sep not in name and "/" not in name and path.is_file() else None


def plant_file(spec: str | os.PathLike[str]) -> Path:
    """The plant file that `spec` names: an existing file, else a packaged plant by name.

    Raises
    ------
    PlantFileError
        If `spec` is neither a file nor the name of a packaged plant (the message lists those).
    """
    path = Path(spec)
    if path.is_file():
        return path
    packaged = packaged_plant(os.fspath(spec))
    if packaged is not None:
        return packaged
    raise PlantFileError(
        f"{os.fspath(spec)}: no such plant file, nor a packaged plant of that name "
        f"(packaged: {', '.join(packaged_plants())})"
    )
