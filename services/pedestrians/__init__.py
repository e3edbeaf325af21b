"""Pedestrians service: a crowd walking by the Social Force Model (core.py) or by ORCA (orca.py),
both implementing the one :class:`Crowd` protocol (crowd.py)."""

from __future__ import annotations

from services.pedestrians.crowd import Crowd, make_crowd

__all__ = ["Crowd", "make_crowd"]
