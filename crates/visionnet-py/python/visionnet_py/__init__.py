"""VisionNet motion prediction from Python.

The engine is Rust (``visionnet-core``); this package is a thin layer over it. Arrays go in
and out as numpy arrays, and all heavy work runs with the GIL released, so several Python
threads can predict or evaluate at once.

Example::

    import numpy as np
    import visionnet_py as vn

    model = vn.Model()                      # the built-in visionnet-compact weights
    history = np.zeros((3, 8, 2))           # 3 agents, 8 observed steps, (x, y) in metres
    future = model.predict(history)         # float64 [3, 12, 2]
    report = vn.evaluate("data/eth_ucy", "zara1", model="cv")
"""

from ._native import (
    Model,
    Tracks,
    __version__,
    ade_fde,
    collisions,
    decode,
    evaluate,
    keep_apart,
    rasterize,
    read_tracks,
    windows,
)

__all__ = [
    "Model",
    "Tracks",
    "__version__",
    "ade_fde",
    "collisions",
    "decode",
    "evaluate",
    "keep_apart",
    "rasterize",
    "read_tracks",
    "windows",
]
