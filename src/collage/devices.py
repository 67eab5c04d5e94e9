"""Torch devices: the one check that a CUDA device is there, and what CUDA work shares.

Every torch component (encoders and their fits, reference and final policies, the S-DTW
torch backend) takes a device string, "cpu" or "cuda[:N]", checked by `require_device`.
On CUDA, inputs go through pinned host buffers (`HostStaging`) with non-blocking copies,
and float32 stays float32: TF32 (on by default for cuDNN convolutions) is switched off
while our kernels run (`ieee_fp32`), so GPU vectors differ from CPU ones only by
summation order, not by a 10-bit mantissa. The device is still part of every key whose
floats it changes (fit, embed, reference, train, retrieve).
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from typing import Any

from collage.errors import UserError

_DEVICE = re.compile(r"^(cpu|cuda(:[0-9]+)?)$")


def is_cuda(device: str) -> bool:
    return device.startswith("cuda")


def device_type(device: str) -> str:
    """ "cpu" or "cuda" (the index does not change what a device computes)."""
    return device.split(":", 1)[0]


def cuda_problem(device: str) -> str | None:
    """Why `device` cannot be used here (None when it can); imports torch for CUDA only."""
    if not _DEVICE.match(device):
        return f"must be 'cpu' or 'cuda[:N]', got {device!r}"
    if not is_cuda(device):
        return None
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        build = "" if torch.version.cuda else " (this torch is a CPU-only build)"
        return f"{device!r} but no CUDA device is visible here{build}; set it to 'cpu'"
    index = int(device.partition(":")[2] or 0)
    if index >= count:
        return f"{device!r} but this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})"
    return None


def require_device(device: str, what: str) -> None:
    """One line naming `what` (e.g. "[run].device") when `device` is not usable here."""
    if (problem := cuda_problem(device)) is not None:
        raise UserError(f"{what}: {problem}")


@contextlib.contextmanager
def ieee_fp32(device: str) -> Iterator[None]:
    """True float32 products on CUDA (no TF32 in matmuls or cuDNN convolutions)."""
    if not is_cuda(device):
        yield
        return
    import torch

    prev = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = prev


def fork_rng(device: str) -> Any:
    """`torch.random.fork_rng` that also restores the CUDA generator of `device`."""
    import torch

    devices = [torch.device(device).index or 0] if is_cuda(device) else []
    return torch.random.fork_rng(devices=devices)


class HostStaging:
    """Moves numpy batches to a device. On CUDA through one reused pinned host buffer and
    a non-blocking copy; on the CPU the array itself, uncopied.

    The buffer is refilled only after the caller has read the previous result back to
    the host (a blocking copy that waits for the stream), so no copy can still be
    reading it.
    """

    def __init__(self, device: str) -> None:
        self.device = device
        self._buf: Any = None

    def __call__(self, array: Any) -> Any:
        import numpy as np
        import torch

        t = torch.from_numpy(np.ascontiguousarray(array))
        if not is_cuda(self.device):
            return t
        n = t.numel()
        if self._buf is None or self._buf.numel() < n or self._buf.dtype != t.dtype:
            self._buf = torch.empty(n, dtype=t.dtype, pin_memory=True)
        staged = self._buf[:n].view(t.shape)
        staged.copy_(t)
        return staged.to(self.device, non_blocking=True)
