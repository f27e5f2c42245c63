"""Many drives on Ray (the optional `scale` extra: pip install 'edgetraj[scale]').

- `simulate_many(out_dir, level, seeds, ...)`: one simulation per Ray task into a dataset
  folder with its manifest (edgetraj.data.manifest); re-running skips finished drives.
- `build_frame_stores(paths, width, height, ...)`: the frame store entries
  (edgetraj.data.frame_store) of recordings or datasets, one Ray task per recording.
- `parse_seeds("0-31")`: the seeds of a --seeds option.

Ray runs embedded on this machine unless given an address (or RAY_ADDRESS); see
edgetraj.scale.session. Ray itself is imported only when one of these runs, so importing this
package never needs it (docs/scale.md).
"""

from edgetraj.scale.ray_sim import build_frame_stores, parse_seeds, simulate_many
from edgetraj.scale.session import ray_available

__all__ = ["simulate_many", "build_frame_stores", "parse_seeds", "ray_available"]
