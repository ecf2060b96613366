"""Importing TensorFlow (Keras 3's backend here) without its start-up noise on the terminal.

TensorFlow's C++ core writes log lines to stderr as it loads, before any
setting can stop them. Only the commands that build a model import it, and
they do it through :func:`load`, which keeps stderr shut while it loads and
turns TensorFlow's own Python logger down to errors.
"""

from __future__ import annotations

import os
import sys
from types import ModuleType

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("KERAS_BACKEND", "tensorflow")


def load() -> ModuleType:
    """``tensorflow``, imported once, quietly."""
    if "tensorflow" in sys.modules:
        return sys.modules["tensorflow"]
    sys.stderr.flush()
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        import tensorflow as tf

        tf.constant(0)  # the first op loads the CPU kernels, which log too
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)
    tf.get_logger().setLevel("ERROR")
    return tf
