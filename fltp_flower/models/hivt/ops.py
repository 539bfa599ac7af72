"""Small fast building blocks shared by the HiVT modules.

`dropout`: inverted dropout whose mask comes from 15-bit integers (4 per 64-bit draw of torch's default CPU
generator, so it follows `torch.manual_seed`). The drop probability is p rounded to a multiple of 2^-15 (p = 0.1 ->
0.100006) and kept values are scaled by 1/(1 − that p), so E[output] = input exactly. About 4x cheaper on CPU than
`torch.nn.functional.dropout` (whose Bernoulli sampling draws one 32-bit number per element).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_LEVELS = 1 << 15


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Drop each element of x with probability ~p (see module docstring) and scale the rest."""
    if not training or p <= 0.0:
        return x
    threshold = round(p * _LEVELS)
    if threshold >= _LEVELS:
        return x * 0.0
    if threshold == 0 or x.device.type != "cpu":
        return F.dropout(x, p, True)
    words = torch.empty((x.numel() + 3) // 4, dtype=torch.int64).random_()  # 63 random bits each
    bits = words.view(torch.int16)[: x.numel()].view(x.shape)
    keep = torch.bitwise_and(bits, _LEVELS - 1) >= threshold
    return (x * keep).mul_(_LEVELS / (_LEVELS - threshold))


class Dropout(nn.Dropout):
    """`nn.Dropout` (same `p`, train/eval behaviour) using the fast `dropout` above."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)


def retain_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Opt-in, process-wide: let glibc malloc serve large tensors from its heap and keep freed memory.

    PyTorch's CPU allocator does not cache; every tensor above glibc's mmap threshold (<= 32 MiB) is a fresh mmap
    whose pages fault on first touch, which dominates element-wise ops on [E, D] edge tensors (~10 % of a HiVT
    training step here). Calls mallopt(M_MMAP_THRESHOLD) and mallopt(M_TRIM_THRESHOLD); the process keeps its peak
    heap. Returns False where glibc is not available.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3
        return bool(libc.mallopt(m_mmap_threshold, threshold_bytes)) and bool(
            libc.mallopt(m_trim_threshold, 2 * threshold_bytes)
        )
    except (OSError, AttributeError):
        return False
