"""One embryo's indentation record: a frozen dataclass of per-sample arrays.

Units are named in the field names and are the data files' units (ms, µm, mN); the
properties ``time_s`` and ``force_uN`` convert to the library's units (s, µN) at the
boundary.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class IndentationSeries:
    """Force–deformation record of one embryo indented at one micropipette speed.

    Attributes:
        speed_um_s: micropipette speed (µm/s).
        embryo: embryo id (an integer, unique within a speed).
        time_ms: ``[sample]`` time since the touch point (ms).
        deformation_um: ``[sample]`` deformation at the indentation point (µm), increasing.
        force_mN: ``[sample]`` indentation force (mN).
    """

    speed_um_s: float
    embryo: int
    time_ms: np.ndarray
    deformation_um: np.ndarray
    force_mN: np.ndarray

    def __post_init__(self) -> None:
        n = {len(self.time_ms), len(self.deformation_um), len(self.force_mN)}
        if len(n) != 1:
            raise ValueError(
                "IndentationSeries: time_ms, deformation_um and force_mN must have one length; "
                f"found {len(self.time_ms)}, {len(self.deformation_um)}, {len(self.force_mN)}"
            )

    @property
    def key(self) -> tuple[float, int]:
        """``(speed_um_s, embryo)``."""
        return (self.speed_um_s, self.embryo)

    @property
    def n_samples(self) -> int:
        return len(self.force_mN)

    @property
    def time_s(self) -> np.ndarray:
        """``[sample]`` time (s)."""
        return np.asarray(self.time_ms, dtype=float) * 1e-3

    @property
    def force_uN(self) -> np.ndarray:
        """``[sample]`` force (µN)."""
        return np.asarray(self.force_mN, dtype=float) * 1e3

    def take(self, index: slice | np.ndarray) -> IndentationSeries:
        """The series restricted to ``index`` (a slice or an index/boolean array)."""
        return dataclasses.replace(
            self,
            time_ms=self.time_ms[index],
            deformation_um=self.deformation_um[index],
            force_mN=self.force_mN[index],
        )

    def __repr__(self) -> str:
        return (
            f"IndentationSeries(speed_um_s={self.speed_um_s:g}, embryo={self.embryo}, "
            f"n_samples={self.n_samples})"
        )
