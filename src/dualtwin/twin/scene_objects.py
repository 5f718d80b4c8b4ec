"""Extra objects of the physical world (known tools, foreign objects), as a scene file describes them:

```toml
[[object]]
shape = "box"                # "box" | "cylinder" | "sphere" | "capsule"
size_m = [0.04, 0.04, 0.04]  # box: full sides; sphere: [diameter]; cylinder, capsule: [diameter, length]
pos_m = [0.05, -0.08, 0.02]  # centre, in the table frame (origin at the table-top centre, z up, x away from
                             # the robot base)
euler_deg = [0, 0, 30]       # extrinsic x, y, z; optional
rgba = [0.5, 0.5, 0.5, 1]    # optional
known = false                # a known tool (the detector's business) or a foreign object

[[object]]                   # a catalogued tool (twin/tools.py): its shape and size come from the catalogue
known = true
kind = "forceps"             # scalpel, forceps, scissors, needle_driver, retractor, suction_tip
pos_m = [0.10, 0.12, 0.003]  # its reference point (the centre of its bounding box), table frame; lying
                             # flat, z = dimensions_m[2] / 2
euler_deg = [0, 0, 30]       # a yaw of 30° about the table's z
```

Only the physical world holds them: the twins learn about them from the camera. The physical world
places catalogued tools in its tool slots (`world.tools`), in the catalogue's one steel colour; a tool
takes neither `shape`, `size_m` nor `rgba`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.twin.shapes import geom_size_from_dimensions
from dualtwin.twin.tools import tool_kind

_DEFAULT_RGBA = (0.55, 0.55, 0.58, 1.0)


@dataclass(frozen=True, kw_only=True)
class SceneObject:
    """One extra object of the physical world; see the module doc for the fields' meaning."""

    pos_m: tuple[float, float, float]
    shape: str = ""  # required unless `kind` is given
    size_m: tuple[float, ...] = ()
    euler_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = _DEFAULT_RGBA
    known: bool = False
    name: str = ""
    kind: str = ""  # a catalogued tool's kind (twin/tools.py); only with known = true

    def __post_init__(self) -> None:
        if self.kind:
            if not self.known:
                raise ConfigError(
                    f"kind = {self.kind!r} names a catalogued known tool: set known = true, or drop kind "
                    "and give shape and size_m for a foreign object"
                )
            tool_kind(self.kind)  # raises listing the catalogue's names
            if self.shape or self.size_m or tuple(self.rgba) != _DEFAULT_RGBA:
                raise ConfigError(
                    f"a {self.kind} takes its shape, size and colour from the tool catalogue: drop shape, "
                    "size_m and rgba"
                )
        elif not self.shape:
            raise ConfigError(
                "an object needs a shape (box, cylinder, sphere, capsule) and size_m, or known = true and a "
                "catalogued tool's kind"
            )
        else:
            geom_size_from_dimensions(self.shape, self.size_m)  # raises with the expected layout
        if len(self.pos_m) != 3 or not np.all(np.isfinite(self.pos_m)):
            raise ConfigError(f"pos_m must be 3 finite numbers (m, table frame), got {list(self.pos_m)}")
        if len(self.euler_deg) != 3 or not np.all(np.isfinite(self.euler_deg)):
            raise ConfigError(f"euler_deg must be 3 finite angles in degrees, got {list(self.euler_deg)}")
        if len(self.rgba) != 4 or not all(0.0 <= c <= 1.0 for c in self.rgba):
            raise ConfigError(f"rgba must be 4 numbers in [0, 1], got {list(self.rgba)}")


def object_table_lines(text: str) -> list[int]:
    """Return the 1-based line number of each `[[object]]` header in a TOML text, in order."""
    return [i + 1 for i, line in enumerate(text.splitlines()) if re.match(r"\s*\[\[\s*object\s*\]\]", line)]
