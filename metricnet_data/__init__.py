"""metricnet-data: datasets, training and closed-loop evaluation for metric-scale navigation policies."""

import os as _os

# a crafted JPEG header can declare 30000 x 30000 pixels (2.7 GB decoded) in a few hundred bytes: OpenCV refuses
# to decode more than this many pixels (8192 x 8192: every camera here is far smaller) in this process and its
# workers; callers see an undecodable frame, named, instead of an exhausted memory
_os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(8192 * 8192))

__version__ = "0.1.0"
FORMAT_VERSION = 1
