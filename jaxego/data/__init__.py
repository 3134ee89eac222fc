"""Data shipped with jaxego (see `ATTRIBUTION.md` in this folder).

- `intel.clf.bz2`: the Intel Research Lab (Seattle) CARMEN log, recorded by Dirk Hähnel,
  as distributed with the Freiburg SLAM benchmark (CC BY).
- `intel.relations`: its ground-truth relations, Kümmerle et al., "On measuring the accuracy
  of SLAM algorithms", Autonomous Robots 27(4), 2009 (CC BY).
- `motorcycle_left_grey.jpg`: the left image of the Middlebury 2014 "Motorcycle" pair
  (Scharstein et al., GCPR 2014), quarter resolution as shipped by scikit-image (BSD-3), in grey
  — a texture of the rendered stereo scenes.
"""

from pathlib import Path

_HERE = Path(__file__).parent


def intel_log() -> Path:
    """Path of the vendored Intel Research Lab CARMEN log (`.clf.bz2`)."""
    return _HERE / "intel.clf.bz2"


def intel_relations() -> Path:
    """Path of the Intel log's ground-truth relations (Kümmerle et al. 2009)."""
    return _HERE / "intel.relations"


def motorcycle_texture() -> Path:
    """Path of the vendored grey Middlebury "Motorcycle" left image (741×500 JPEG)."""
    return _HERE / "motorcycle_left_grey.jpg"
