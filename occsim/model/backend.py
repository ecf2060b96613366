"""Importing TensorFlow (Keras 3's backend here) without its start-up noise on the terminal.

TensorFlow's C++ core writes log lines to stderr as it loads, before any
setting can stop them. Only the commands that build a model import it, and
they do it through :func:`load`, which keeps stderr shut while it loads and
turns TensorFlow's own Python logger down to errors. It also sets how the C
library's allocator grows its heaps (:func:`_pad_heaps`) before TensorFlow
allocates anything.
"""

from __future__ import annotations

import os
import sys
from types import ModuleType

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("KERAS_BACKEND", "tensorflow")


HEAP_PAD_BYTES = 512 << 20
"""What glibc's malloc adds to each heap it grows, and keeps when it trims one (``M_TOP_PAD``)."""


def _pad_heaps() -> None:
    """Have glibc's malloc grow and trim its heaps by :data:`HEAP_PAD_BYTES`, unless ``MALLOC_TOP_PAD_`` says.

    Each training or prediction step allocates its tensors afresh and frees them. With glibc's
    default pad (128 kB) a freed heap top goes back to the kernel and the next step takes it
    again, page by page: on the 2-core machine the tiny model's training spent a third of its
    CPU time in the kernel, on ten million page faults in 150 steps. Padded, the memory stays
    mapped between steps (peak RSS 9 % higher for the tiny model, 1 % for the paper's, in
    benchmarks/train.py), and the steps ran 1.7 times as fast.
    Elsewhere than glibc nothing changes.
    """
    if "MALLOC_TOP_PAD_" in os.environ or not sys.platform.startswith("linux"):
        return
    import ctypes

    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is not None:
        m_top_pad = -2
        mallopt(m_top_pad, HEAP_PAD_BYTES)


def load() -> ModuleType:
    """``tensorflow``, imported once, quietly."""
    if "tensorflow" in sys.modules:
        return sys.modules["tensorflow"]
    _pad_heaps()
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
