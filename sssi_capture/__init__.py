r"""sssi-capture: Synthetic Shutter Speed Imaging beside a camera.

Pipeline, one module per step::

    drivers/*  ->  ringbuffer  ->  stacker (align, accumulate)  ->  blurfill (at close)  ->  output
                         \________ capture.Exposure wires them ________/
    frames: the types passed between the steps; sim/: the simulated camera and its scenes;
    service/ wraps an Exposure in a ZeroMQ daemon; cli is on top.
"""
__version__ = "0.1.0"

# The BLAS thread limit (one thread: BLAS threads only spin against the pipeline's own) is set
# where the pipeline's code is imported, in sssi_capture/_blas.py, so that the client commands
# (status, abort, config), which never touch numpy or OpenCV, start without loading them.
