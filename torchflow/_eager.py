"""The solves as graph breaks for ``torch.compile``, without importing torch's compiler.

The solves are data-dependent Python (adaptive steps, checks that read values), which dynamo
cannot trace: inside compiled code they run eagerly, through ``torch.compiler.disable``. That
call imports ``torch._dynamo``, which costs every process that imports torchflow (and has kept
processes that use torch.distributed from exiting); where dynamo was never imported, nothing
is compiling, so the function is called as it is.
"""
import functools
import sys

import torch


def eager_under_compile(function):
    """``function``, run eagerly (a graph break) when called from code that ``torch.compile`` traces."""
    disabled = []

    @functools.wraps(function)
    def solve(*args, **kwargs):
        if "torch._dynamo" not in sys.modules:
            return function(*args, **kwargs)
        if not disabled:
            disabled.append(torch.compiler.disable(function))
        return disabled[0](*args, **kwargs)

    return solve
