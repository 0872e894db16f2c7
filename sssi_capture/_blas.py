"""One BLAS thread for the pipeline, set when the stacker is imported (not at package import, so
that the client commands start without numpy and OpenCV).

The pipeline runs its own threads (registration beside warp+sum, decode pools, fill tiles).
BLAS threads on registration's small products only spin against them: measured 4.5 ms/frame
with one BLAS thread, 5.8 with OpenBLAS's default, pipelined at 1080p on 2 cores.
"""
import cv2 as _cv2  # noqa: F401  (numpy and OpenCV each bring an OpenBLAS; load both so the limit finds them)
import numpy as _np  # noqa: F401
from threadpoolctl import threadpool_limits

threadpool_limits(1, user_api="blas")
