"""Feed frames one at a time, as a camera app would, and get a place each time a window of travel completes.

    python examples/streaming.py MAP SEQ_DIR

MAP is a ``.vlmap`` path (searched on the device) or a map URL of a voloc server (``http://HOST:PORT/v1/maps/ID``:
descriptors are sent). SEQ_DIR is a KITTI-layout sequence standing in for the camera. With the demo's cache
(after ``voloc demo``):

    D=~/.cache/voloc/demo/loop-7-300m-1.25laps
    python examples/streaming.py $D/map.vlmap $D/sequences/loop
"""

import sys
import time

from voloc.client import VOLocClient
from voloc.kitti import load_sequence

map_source, seq_dir = sys.argv[1], sys.argv[2]
seq = load_sequence(seq_dir)
mode = "descriptor" if map_source.startswith(("http://", "https://")) else "offline"
with VOLocClient(map_source, mode=mode, camera=seq.calib.K) as client:
    session = client.session()
    for i in range(len(seq)):
        frame = seq.image(i)            # in an app: the camera's next grey frame
        t0 = time.perf_counter()
        result = session.add(frame)     # None until a window of ~40 m completes
        if result is not None:
            print(f"frame {i:4d}: segment {result.segment_id:3d}, score {result.score:.3f} "
                  f"({1e3 * (time.perf_counter() - t0):.0f} ms for this frame and its window)")
    while (last := session.flush()) is not None:   # the end of the drive: windows still owed, the partial one
        print(f"end of drive: segment {last.segment_id}, score {last.score:.3f}")
