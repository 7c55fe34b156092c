"""Localize a camera drive on the device alone, in a map file: nothing is sent while localizing.

    python examples/localize_offline.py MAP SEQ_DIR

MAP is a ``.vlmap`` path, or the URL of a map on a voloc server (``http://HOST:PORT/v1/maps/ID``), which is
downloaded once into ``$VOLOC_CACHE`` (default ``~/.cache/voloc``), checked against the server's SHA-256, and
reused while the server's version does not change (also when the server is down). With the demo's cache (after
``voloc demo``):

    D=~/.cache/voloc/demo/loop-7-300m-1.25laps
    python examples/localize_offline.py $D/map.vlmap $D/sequences/loop
"""

import math
import sys

from voloc.client import VOLocClient

map_source, seq_dir = sys.argv[1], sys.argv[2]
with VOLocClient(map_source, mode="offline") as client:   # verifies the descriptor's top 50 on the device
    print(f"map {client.map_id} (version {client.map_version}) from {client.map_path}")
    results = client.localize_all(seq_dir)
for r in results:
    x, y, z = r.position   # the aligned position of the query (verified), else the sub-map's centre
    heading = "-" if r.heading_rad is None else f"{math.degrees(r.heading_rad):6.1f} deg"
    # sequence_support > 0: the answer agrees with the drive's past windows (the session's sequence filter)
    print(f"frames {r.frames[0]:4d}-{r.frames[1]:4d}: segment {r.segment_id:3d} at ({x:7.1f}, {y:7.1f}) m, "
          f"heading {heading}, verified {r.verified}, support {r.sequence_support:.2f}, "
          f"top-5 {[m.segment_id for m in r.top_k]}")
if results:
    print(f"the drive ends near segment {results[-1].segment_id}")
