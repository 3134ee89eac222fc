r"""Ground-truth relations of Kümmerle et al. 2009 (`t1 t2 x y z roll pitch yaw` per line).

Each relation is the pose at `t2` in the frame of the pose at `t1`:
$\delta = x(t_1)^{-1} \oplus x(t_2)$ (metres, radians, ipc timestamps).
"""

from pathlib import Path

import equinox as eqx
import numpy as np

from ._text import ParseError, open_text


class Relations(eqx.Module):
    """Relations `(R,)`: times `t1`, `t2`, `translations (R, 3)`, `rpy (R, 3)` (NumPy float64)."""

    t1: np.ndarray
    t2: np.ndarray
    translations: np.ndarray
    rpy: np.ndarray

    def __len__(self) -> int:
        return int(self.t1.shape[0])

    @property
    def se2(self) -> np.ndarray:
        """`(R, 3)` planar relations `(x, y, yaw)`."""
        return np.concatenate([self.translations[:, :2], self.rpy[:, 2:]], axis=1)

    def take(self, index) -> "Relations":
        return Relations(self.t1[index], self.t2[index], self.translations[index], self.rpy[index])


def read_relations(path: str | Path) -> Relations:
    """Read a relations file (8 numbers per line; `#` comments and blank lines ignored).

    Raises:
        ParseError: a line without 8 finite numbers (named by number).
        ValueError: an empty file.
    """
    rows = []
    with open_text(path) as fh:
        for number, line in enumerate(fh, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            try:
                values = [float(v) for v in text.split()]
                if len(values) != 8:
                    raise ValueError(f"expected 8 numbers, found {len(values)}")
                if not np.all(np.isfinite(values)):
                    raise ValueError("non-finite value")
            except ValueError as err:
                raise ParseError(path, number, line, str(err)) from None
            rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no relations found")
    a = np.asarray(rows, np.float64)
    return Relations(a[:, 0], a[:, 1], a[:, 2:5], a[:, 5:8])
