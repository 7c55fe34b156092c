"""What one query costs on the wire: descriptor, compressed query cloud, JPEG frames, LiDAR; and the map's size.

    python examples/bandwidth.py [SEQ_DIR MAP [LIDAR_SEQ_DIR]] [--json OUT]

Without arguments it measures the demo world (rendered and mapped into the cache on first use, as by
``voloc demo``). The same as ``voloc bench bandwidth``. With the demo's cache:

    D=~/.cache/voloc/demo/loop-7-300m-1.25laps
    python examples/bandwidth.py $D/sequences/loop $D/map.vlmap
"""

import argparse
import json

from voloc.bandwidthbench import QUERY_KEYS, run_bandwidth

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("seq_dir", nargs="?", help="camera sequence (default: the demo world)")
parser.add_argument("map", nargs="?", help="its map (.vlmap)")
parser.add_argument("lidar_dir", nargs="?", help="the drive's LiDAR, when not in SEQ_DIR")
parser.add_argument("--json", help="write the figures here")
args = parser.parse_args()

result = run_bandwidth(args.seq_dir, args.map, lidar_dir=args.lidar_dir)
for key in QUERY_KEYS:
    print(f"{key:<22} {result[key]:>12,} bytes per query (median of {result['queries']})")
print(f"{'map_bytes':<22} {result['map_bytes']:>12,} bytes ({result['map_segments']} sub-maps, "
      f"{result['map_ratio']}x smaller than raw)")
if args.json:
    with open(args.json, "w") as f:
        json.dump(result, f, indent=2)
