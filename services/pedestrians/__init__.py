"""Pedestrians service: a crowd walking by the Social Force Model (core.py) or by ORCA (orca.py)."""

from __future__ import annotations


def make_crowd(scenario):
    """The crowd of ``scenario.pedestrian_model``: PedestrianCrowd (``sfm``) or OrcaCrowd (``orca``).

    The one place both the in-process runner and the pedestrians node build their crowd, so the
    two agree; the ORCA module (and rvo2) is imported only for ORCA scenarios.
    """
    if scenario.pedestrian_model == "orca":
        from services.pedestrians.orca import OrcaCrowd
        return OrcaCrowd(scenario)
    from services.pedestrians.core import PedestrianCrowd
    return PedestrianCrowd(scenario)
