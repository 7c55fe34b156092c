"""Render a short synthetic drive and track it with voloc's visual odometry.

    python examples/simulate_and_track.py OUT_DIR

Needs the simulator extra: pip install "voloc[sim]".
"""

import sys
from pathlib import Path

from voloc.kitti import load_sequence
from voloc.sim.trajectory import procedural_loop
from voloc.sim.twin import SimSpec, write_sequence
from voloc.vo import run_vo
from voloc.vo.evaluate import evaluate_trajectory

out = Path(sys.argv[1] if len(sys.argv) > 1 else "voloc-example")
drive = procedural_loop(seed=11, length_m=200.0, laps=1.0)
write_sequence(SimSpec(drive, seed=11, lidar=False), out, "drive", overwrite=True)

seq = load_sequence(out / "sequences" / "drive")
result = run_vo((seq.image(i) for i in range(len(seq))), seq.calib.K)
metrics = evaluate_trajectory(result.world_from_cam, seq.poses)
print(f"{len(seq)} frames: tracked {metrics['tracked_fraction']:.0%}, ATE {metrics['ate_rmse_m']:.2f} m "
      f"({metrics['ate_percent']:.2f}% of the path), metric scale off by {metrics['scale_error_percent']:.1f}%")
