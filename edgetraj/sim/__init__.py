"""The scenario engine: SUMO traffic + a camera-model BEV renderer -> a recording.

`simulate(out, level=1, seed=0)` (in drive.py) writes a folder in the paper's format
(annotations.tsv and 0.png, 1.png, ...) that every later step reads like the published data.
See docs/simulator.md.
"""

from edgetraj.sim.drive import EPOCH, simulate

__all__ = ["simulate", "EPOCH"]
