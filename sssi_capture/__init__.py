r"""sssi-capture: Synthetic Shutter Speed Imaging beside a camera.

Pipeline, one module per step::

    drivers/*  ->  ringbuffer  ->  stacker (align, accumulate)  ->  blurfill (at close)  ->  output
                         \________ capture.run_exposure wires them ________/
    service/ wraps run_exposure in a ZeroMQ daemon.
"""
__version__ = "0.1.0"
