"""Underwater scenes: their primitives and exact ray intersection."""

from .intersect import horizontal_plane as horizontal_plane
