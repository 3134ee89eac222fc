"""Data shipped with jaxego (see `ATTRIBUTION.md` in this folder).

- `intel.clf.bz2`: the Intel Research Lab (Seattle) CARMEN log, recorded by Dirk Hähnel,
  as distributed with the Freiburg SLAM benchmark (CC BY).
- `intel.relations`: its ground-truth relations, Kümmerle et al., "On measuring the accuracy
  of SLAM algorithms", Autonomous Robots 27(4), 2009 (CC BY).
"""

from pathlib import Path

_HERE = Path(__file__).parent


def intel_log() -> Path:
    """Path of the vendored Intel Research Lab CARMEN log (`.clf.bz2`)."""
    return _HERE / "intel.clf.bz2"


def intel_relations() -> Path:
    """Path of the Intel log's ground-truth relations (Kümmerle et al. 2009)."""
    return _HERE / "intel.relations"
