"""Level 1 / Level 2 presets: the paper's two recordings (1000 and 5000 frames), ours in SUMO.

Level 1 has few vehicles and pedestrians, Level 2 many more. Rates are totals per hour of
simulated time; demand.write_demand spreads them over its flows (routes, zebras, sidewalks).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Level:
    level: int
    frames: int
    vehicles_per_hour: float      # total over all vehicle flows
    pedestrians_per_hour: float   # over every zebra flow (steady flow across the crossings)
    walkers_per_hour: float       # people who only walk along the sidewalks
    slow_share: float             # share of slow vans/buses that get overtaken
    fast_share: float             # share of cars faster than the ego that overtake it
    warmup_s: float = 90.0        # traffic runs this long before the ego starts


LEVELS = {
    1: Level(1, 1000, vehicles_per_hour=500, pedestrians_per_hour=400, walkers_per_hour=120,
             slow_share=0.2, fast_share=0.25),
    2: Level(2, 5000, vehicles_per_hour=1300, pedestrians_per_hour=900, walkers_per_hour=400,
             slow_share=0.2, fast_share=0.25),
}


def get_level(level: int) -> Level:
    from edgetraj.errors import EdgetrajError

    if level not in LEVELS:
        raise EdgetrajError(f"--level {level}: unknown level (choose 1 or 2)")
    return LEVELS[level]
