"""Localize a camera drive against a running map server: only a 268-byte descriptor per window leaves the device.

    python examples/localize_online.py MAP_URL SEQ_DIR [--qpc] [--api-key KEY]

MAP_URL is a map of a voloc server (``http://HOST:PORT/v1/maps/ID``); SEQ_DIR a KITTI-layout sequence
(``image_0/`` + ``calib.txt``, whose P0 gives the intrinsics). ``--qpc`` sends the compressed query cloud
instead (a few KB; the server runs the aggregator). This program starts nothing. With the demo's cache
(after ``voloc demo``):

    D=~/.cache/voloc/demo/loop-7-300m-1.25laps
    voloc serve $D/map.vlmap --port 8000 &
    python examples/localize_online.py http://127.0.0.1:8000/v1/maps/demo-loop $D/sequences/loop
"""

import argparse

from voloc.client import VOLocClient

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("map_url")
parser.add_argument("seq_dir")
parser.add_argument("--qpc", action="store_true", help="send the compressed query cloud, not the descriptor")
parser.add_argument("--api-key")
args = parser.parse_args()

with VOLocClient(args.map_url, mode="qpc" if args.qpc else "descriptor", api_key=args.api_key) as client:
    for r in client.localize_all(args.seq_dir):
        x, y, z = r.position
        print(f"frames {r.frames[0]:4d}-{r.frames[1]:4d}: segment {r.segment_id:3d} at ({x:7.1f}, {y:7.1f}) m, "
              f"score {r.score:.3f}, {r.bytes_sent} B sent, {r.timings.get('request', 0):.0f} ms request")
