"""Pedestrians service: a crowd walking by the Social Force Model."""
