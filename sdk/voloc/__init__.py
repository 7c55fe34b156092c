"""voloc: visual place recognition by querying a compressed LiDAR map (VOLoc).

The package is organised by pipeline stage, one module each (see the README for the data flow):
``kitti`` (dataset I/O), ``sim`` (the synthetic KITTI-twin world), and, as they land, ``vo``, ``qpc``,
``gpc``, ``aggregate``, ``mapfile``, ``mapbuild``, ``client`` and ``server``.
"""

import logging

__version__ = "0.1.0"

logging.getLogger("voloc").addHandler(logging.NullHandler())
