"""Test points of the region-of-attraction evaluation, which each env owns.

A point set is a regular grid over part of the state, every other coordinate at its
equilibrium value. Its `name` is "main" for the env's default grid (the paper's); other
sets (Fetch's goal box) carry their own name, which the evaluation appends to its keys.
"""

from __future__ import annotations

from typing import NamedTuple

import jax


class PointSet(NamedTuple):
    name: str
    box: float  # half width of the grid, in the units of its axes
    points_per_axis: int
    points: jax.Array  # (n, observation_size)
    goal: tuple[float, ...] | None = None  # the fixed goal the grid is centred on, where there is one

    @property
    def suffix(self) -> str:
        """"" for the main set, "_NAME" otherwise: how its keys are named in roa.json."""
        return "" if self.name == "main" else f"_{self.name}"

    def info(self) -> dict:
        """The set's description, as roa.json records it."""
        out = {"box": self.box, "points_per_axis": self.points_per_axis, "n": int(self.points.shape[0])}
        if self.goal is not None:
            out["goal"] = list(self.goal)
        return out
