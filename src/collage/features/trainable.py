"""Torch-backed encoders, and those trained on the prior dataset (fit, save, load).

A trainable encoder's id covers its configuration (seed included), its weights and the
fingerprint of the data it was fitted on, so vectors from differently trained models
never share a cache entry. Training is deterministic for a given seed and dataset: the
initial weights come from the seed, the sample of frames is evenly spaced, and batches
are shuffled by a seeded generator (the global torch RNG is left untouched).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from abc import abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Self

import numpy as np

from collage.atomic import save_torch
from collage.data.episode import Dataset
from collage.errors import UserError
from collage.features.base import Encoder, hash_state_dict

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "collage-encoder/1"


class TorchEncoder(Encoder):
    """An encoder whose forward pass is a torch module in eval mode, on `device`.

    The module is built (and its weights loaded or seeded) on the CPU, then moved, so
    initial weights do not depend on the device. On CUDA, batches reach the device
    through a pinned host buffer with a non-blocking copy while the store's prefetch
    thread prepares the next ones."""

    def __init__(self, config: Any) -> None:
        from collage.devices import HostStaging

        super().__init__(config)
        self._weights_hash: str | None = None
        self.module = self.build_module()
        self.module.eval()
        self._staging = HostStaging("cpu")

    def to(self, device: str) -> Self:
        from collage.devices import HostStaging

        super().to(device)
        self.module.to(device)
        self._staging = HostStaging(device)
        return self

    @abstractmethod
    def build_module(self) -> Any:
        """The torch module (built once, in `__init__`)."""

    @abstractmethod
    def embed(self, x: Any) -> Any:
        """Tensor `[B, ...]` → tensor `[B, dim]`, under `torch.no_grad`."""

    def weights_hash(self) -> str:
        if self._weights_hash is None:
            self._weights_hash = hash_state_dict(self.module.state_dict())
        return self._weights_hash

    def forward(self, batch: np.ndarray) -> np.ndarray:
        import torch

        from collage.devices import ieee_fp32

        with torch.inference_mode(), ieee_fp32(self.device):
            out = self.embed(self._staging(batch))
            # The blocking copy back also frees the staging buffer for the next batch.
            return out.float().cpu().numpy()


class TrainableEncoder(TorchEncoder):
    """A torch encoder trained on the prior (`fit`) or loaded from a checkpoint (`load`).

    Its `Config` has `seed`, `epochs`, `lr` and `max_train_frames`.
    """

    trainable: ClassVar[bool] = True

    def __init__(self, config: Any) -> None:
        import torch

        # Seeded initial weights without touching the caller's global RNG state.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(config.seed))
            super().__init__(config)
        self.trained_on: dict[str, Any] | None = None

    @property
    def ready(self) -> bool:
        """Whether the weights are meaningful (fitted or loaded)."""
        return self.trained_on is not None

    def identity(self) -> dict[str, Any]:
        return {**super().identity(), "trained_on": self.trained_on}

    @abstractmethod
    def loss(self, x: Any) -> Any:
        """Training loss (a scalar tensor) of a batch of inputs `[B, ...]` (train mode)."""

    def forward(self, batch: np.ndarray) -> np.ndarray:
        if not self.ready:
            raise UserError(
                f"encoder {self.name}: not trained; fit it on the prior dataset "
                "(`collage embed ... --prior PATH`) or load a saved model (--model FILE)"
            )
        return super().forward(batch)

    # -- training -----------------------------------------------------------------

    def training_inputs(
        self,
        dataset: Dataset,
        cameras: Sequence[str] | None,
        max_frames: int,
        progress: bool = False,
    ) -> np.ndarray:
        """Inputs of an evenly spaced sample of at most `max_frames` rows, cameras flattened."""
        from collage.progress import track

        lengths = np.array([self.rows(ep) for ep in dataset], dtype=np.int64)
        total = int(lengths.sum())
        if total == 0:
            raise UserError(f"{dataset.path or 'dataset'}: no frames to train {self.name} on")
        picks = np.unique(np.linspace(0, total - 1, min(total, max_frames)).round().astype(int))
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        parts: list[np.ndarray] = []
        episodes = track(
            dataset, desc=f"inputs for {self.name}", unit="episode", disable=not progress
        )
        for i, ep in enumerate(episodes):
            rows = picks[(picks >= offsets[i]) & (picks < offsets[i + 1])] - offsets[i]
            if not len(rows):
                continue
            # Contiguous runs of picked rows become one `prepare` call each.
            breaks = np.flatnonzero(np.diff(rows) != 1) + 1
            for run in np.split(rows, breaks):
                units = self.prepare(ep, cameras, int(run[0]), int(run[-1]) + 1)
                parts.append(units.reshape(-1, *units.shape[2:]))
        return np.concatenate(parts, axis=0)

    def fit(
        self,
        dataset: Dataset,
        *,
        cameras: Sequence[str] | None = None,
        batch_size: int = 64,
        epochs: int | None = None,
        progress: bool = True,
    ) -> TrainableEncoder:
        """Train on `dataset` (the prior); deterministic for the config's seed."""
        import torch

        from collage.devices import device_type, fork_rng, ieee_fp32, is_cuda
        from collage.progress import bar as progress_bar

        cfg = self.config
        n_epochs = int(cfg.epochs if epochs is None else epochs)
        if n_epochs < 1 or batch_size < 1:
            raise UserError(f"encoder {self.name}: epochs and batch size must be >= 1")
        # The sample is bounded by max_train_frames: it moves to the device once.
        data = torch.from_numpy(
            self.training_inputs(dataset, cameras, int(cfg.max_train_frames), progress)
        )
        self.module.to(self.device)  # a subclass may have rebuilt it for the data
        data = data.to(self.device)
        self.prepare_training(data)
        # Batch order from a CPU generator: the same batches on every device.
        gen = torch.Generator().manual_seed(int(cfg.seed))
        opt = torch.optim.Adam(self.module.parameters(), lr=float(cfg.lr))
        self.module.train()
        steps = n_epochs * ((len(data) + batch_size - 1) // batch_size)
        bar = progress_bar(total=steps, desc=f"fit {self.name}", disable=not progress, unit="step")
        # VAE sampling draws from the global RNG (the device's): seed it, restore it after.
        with fork_rng(self.device), ieee_fp32(self.device):
            torch.manual_seed(int(cfg.seed))
            last = self._train(data, gen, opt, n_epochs, batch_size, bar)
        self._weights_hash = None
        self.trained_on = {
            "data_fingerprint": dataset.fingerprint_of(
                self.reads(), list(cameras) if cameras is not None else None
            ),
            "cameras": list(cameras) if cameras is not None else None,
            "samples": len(data),
            "epochs": n_epochs,
            "batch_size": batch_size,
            "final_loss": last,
            # Provenance where it is not the CPU (CPU-fitted ids stay as they were).
            **({"device": device_type(self.device)} if is_cuda(self.device) else {}),
        }
        log.info("fitted %s on %d samples, final loss %.4g", self.name, len(data), last)
        return self

    def _train(
        self, data: Any, gen: Any, opt: Any, n_epochs: int, batch_size: int, bar: Any
    ) -> float:
        import torch

        last = float("nan")
        try:
            for _ in range(n_epochs):
                order = torch.randperm(len(data), generator=gen)
                for s in range(0, len(data), batch_size):
                    idx = order[s : s + batch_size]
                    if len(idx) == 1 < len(data):
                        continue  # batch norm cannot train on a single sample
                    loss = self.loss(data[idx.to(data.device)])
                    if not torch.isfinite(loss):
                        raise UserError(
                            f"encoder {self.name}: training loss is {float(loss)} at step "
                            f"{bar.n + 1} (non-finite inputs, or lower lr); nothing was saved"
                        )
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    last = float(loss.detach())
                    bar.update(1)
                    bar.set_postfix(loss=f"{last:.4g}")
        finally:
            bar.close()
            self.module.eval()
        return last

    def prepare_training(self, data: Any) -> None:
        """Hook before training (e.g. input normalisation statistics). Default: nothing."""

    # -- persistence --------------------------------------------------------------

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the trained model to `path` (atomically)."""

        if not self.ready:
            raise UserError(f"encoder {self.name}: nothing to save, it is not trained")
        payload = {
            "format": CHECKPOINT_FORMAT,
            "name": self.name,
            "modality": self.family,
            "config": dataclasses.asdict(self.config),
            "trained_on": self.trained_on,
            # CPU tensors: the file loads anywhere, whichever device trained it.
            "state_dict": {k: v.detach().cpu() for k, v in self.module.state_dict().items()},
        }
        save_torch(payload, path, overwrite=overwrite)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TrainableEncoder:
        """A model saved by `save` (of this class; `features.load_encoder` takes any)."""
        payload = read_checkpoint(path)
        if payload.get("name") != cls.name:
            raise UserError(f"{path}: holds a {payload.get('name')} model, not a {cls.name}")
        enc = cls.from_options(**payload["config"])
        assert isinstance(enc, TrainableEncoder)
        enc.load_state(payload)
        return enc

    def load_state(self, payload: dict[str, Any]) -> None:
        self.module.load_state_dict(payload["state_dict"])
        self.module.eval()
        self.trained_on = payload.get("trained_on") or {"checkpoint": True}
        self._weights_hash = None


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint written by `TrainableEncoder.save`, validated."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such model file")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a bad file
        raise UserError(
            f"{p}: not a readable model file (a checkpoint saved by `collage embed --model`; "
            f"torch.load failed with {type(err).__name__})"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{p}: not a collage encoder checkpoint (format {CHECKPOINT_FORMAT})")
    return payload
