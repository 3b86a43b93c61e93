"""torchcell: batched particle-system mechanics of cell microinjection.

Units inside the library: micrometres (µm), seconds (s), micronewtons (µN), and so
micrograms (µg) for mass (µN = µg·µm/s²). Data files keep the thesis's units (mN, ms) and
are converted at the boundary (:mod:`torchcell.data`).
"""

__version__ = "0.1.0"
