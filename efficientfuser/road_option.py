"""CARLA's ``RoadOption``: the navigation command of a route point, by its int value.

The one table of the values and their names: the data (measurements' ``target_command``), the
route planner, the network's one-hot command input and the simulator's plans all use it.
"""

from __future__ import annotations

from typing import Any

VOID, LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT, CHANGELANERIGHT = -1, 1, 2, 3, 4, 5, 6
NAMES = {
    VOID: "VOID",
    LEFT: "LEFT",
    RIGHT: "RIGHT",
    STRAIGHT: "STRAIGHT",
    LANEFOLLOW: "LANEFOLLOW",
    CHANGELANELEFT: "CHANGELANELEFT",
    CHANGELANERIGHT: "CHANGELANERIGHT",
}


def road_option(command: Any) -> int:
    """A RoadOption as its int (accepts ints and enum members with ``.value``)."""
    value = int(getattr(command, "value", command))
    if value not in NAMES:
        raise ValueError(f"unknown RoadOption command {command!r} (known: {sorted(NAMES)})")
    return value
