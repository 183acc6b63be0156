"""Where a warning should point: the first caller outside torchflow (and torch, whose
``torch.compiler.disable`` wraps torchflow's solves in a frame of its own)."""
import os
import sys

import torch

_INSIDE = tuple(os.path.dirname(module.__file__) + os.sep for module in (sys.modules[__package__], torch))


def outside_stacklevel():
    """``stacklevel`` for a ``warnings.warn`` call made by this function's caller: its first frame outside."""
    level, frame = 1, sys._getframe(1)
    while frame.f_back is not None and frame.f_code.co_filename.startswith(_INSIDE):
        frame, level = frame.f_back, level + 1
    return level
