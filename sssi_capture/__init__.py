r"""sssi-capture: Synthetic Shutter Speed Imaging beside a camera.

Pipeline, one module per step::

    drivers/*  ->  ringbuffer  ->  stacker (align, accumulate)  ->  blurfill (at close)  ->  output
                         \________ capture.Exposure wires them ________/
    frames: the types passed between the steps; sim/: the simulated camera and its scenes;
    service/ wraps an Exposure in a ZeroMQ daemon; cli is on top.
"""
import cv2 as _cv2  # noqa: F401  (numpy and OpenCV each bring an OpenBLAS; load both so the limit finds them)
import numpy as _np  # noqa: F401
from threadpoolctl import threadpool_limits

__version__ = "0.1.0"

# The pipeline runs its own threads (registration beside warp+sum, decode pools, fill tiles).
# BLAS threads on registration's small products only spin against them: measured 4.5 ms/frame
# with one BLAS thread, 5.8 with OpenBLAS's default, pipelined at 1080p on 2 cores.
threadpool_limits(1, user_api="blas")
