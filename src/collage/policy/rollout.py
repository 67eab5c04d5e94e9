"""A trained checkpoint as a `RolloutPolicy`: observation history + instruction → action chunk.

The policy keeps the last `frame_stack` observations it was shown; at an episode's start the
history is padded by repeating the first observation, as training windows are. It pickles
without its torch module (the weights travel as a state dict and the module is rebuilt on
first use), so an evaluator can send it to worker processes.

A policy trained on frozen visual features embeds the frames it is shown with the encoder
its checkpoint names (`collage.policy.frozen.live_encoder`: built once per process, never
pickled), and remembers the vectors of the frames still in its window, so each rendered
frame is embedded once.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from collage.data.frames import resize_frames
from collage.errors import UserError
from collage.policy.checkpoint import load_checkpoint
from collage.policy.gmm import gmm_mode_mean, gmm_sample
from collage.policy.model import TransformerGMMPolicy
from collage.policy.text import TextEncoder, resolve_text_encoder
from collage.policy.train import PolicySpec
from collage.policy_api import Observation


class CheckpointPolicy:
    """RolloutPolicy over a trained transformer-GMM policy.

    `sample=False` (the default) returns each step's most probable mode's mean, so rollouts
    are deterministic; `sample=True` draws from the mixture with `seed`.
    """

    def __init__(
        self,
        spec: PolicySpec,
        state: dict[str, torch.Tensor],
        device: str = "cpu",
        *,
        sample: bool = False,
        seed: int = 0,
        text_encoder: TextEncoder | None = None,
        interface: dict[str, Any] | None = None,
        path: Path | None = None,
    ) -> None:
        self.spec = spec
        # What the robot must send (collage.policy.interface); a checkpoint records it.
        self.interface = interface or {}
        self.path = path
        # The cameras the environment must render: the ResNet's and the visual features'.
        self.cameras: tuple[str, ...] = spec.cameras
        # The square frame size the visual features were computed from (0: any size).
        size = spec.visual.frame_size if spec.visual is not None else (0, 0)
        self.render_size = size[0] if size[0] == size[1] else 0
        self.device = device
        self.sample = sample
        self.seed = seed
        self._state = {k: v.detach().cpu() for k, v in state.items()}
        self._text_encoder = text_encoder
        self._encoder_from_name = False
        self._model: TransformerGMMPolicy | None = None
        self._generator: torch.Generator | None = None
        self._text_cache: dict[str, np.ndarray] = {
            k: np.asarray(v, np.float32) for k, v in spec.instructions.items()
        }
        # Content digest of an observation's frames -> their frozen vector, for the frames in
        # the last window (by content, so an environment that reuses its buffers is safe).
        self._feature_cache: dict[bytes, np.ndarray] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_model"] = None
        state["_generator"] = None
        state["_feature_cache"] = {}
        # An encoder built from the checkpoint's name is rebuilt in the worker; a callable
        # the caller passed travels only if it pickles.
        if self._encoder_from_name or not _picklable(state["_text_encoder"]):
            state["_text_encoder"] = None
            state["_encoder_from_name"] = False
        return state

    @property
    def model(self) -> TransformerGMMPolicy:
        if self._model is None:
            if self.device.startswith("cuda") and not torch.cuda.is_available():
                raise UserError(f"device {self.device!r}: CUDA is not available here")
            model = self.spec.build_model()
            model.load_state_dict(self._state)
            self._model = model.to(self.device).eval()
        return self._model

    @property
    def metadata(self) -> dict[str, Any]:
        """The checkpoint's interface (JSON-safe): what a robot sends and gets back."""
        return {
            **self.interface,
            "cameras_rendered": list(self.cameras),
            "action_dim": self.spec.action_dim,
            "checkpoint": str(self.path) if self.path is not None else None,
        }

    def check_observation(self, obs: Observation) -> None:
        """Raise `ObservationError` (one line) where `obs` does not match the interface."""
        from collage.policy.interface import check_observation, minimal_interface

        check_observation(
            self.interface or minimal_interface(self.spec), obs, lowdim_width=self.spec.lowdim_dim
        )

    def reset(self) -> None:
        # History comes with each call; what resets is the sampling stream.
        self._generator = None
        self._feature_cache = {}

    def frame_features(self, window: Sequence[Observation]) -> np.ndarray:
        """The frozen visual vectors [len(window), dim] of the observations' frames (raw,
        before normalisation), embedding only frames not seen in the previous call."""
        from collage.policy.frozen import embed_frames, frames_of

        visual = self.spec.visual
        if visual is None:
            raise ValueError("this policy reads no visual features")
        frames = frames_of(window, visual.cameras)
        keys = [_digest([frames[c][i] for c in visual.cameras]) for i in range(len(window))]
        cache = self._feature_cache
        new = [i for i, k in enumerate(keys) if k not in cache and k not in keys[:i]]
        if new:
            vecs = embed_frames(visual, {c: f[new] for c, f in frames.items()})
            for i, v in zip(new, vecs, strict=True):
                cache[keys[i]] = v
        out = np.stack([cache[k] for k in keys])
        for k in [k for k in cache if k not in keys]:
            del cache[k]
        return out

    def _embed(self, instruction: str) -> np.ndarray:
        if instruction not in self._text_cache:
            if self._text_encoder is None:
                if not self.spec.text_encoder:
                    raise UserError(
                        f"instruction {instruction!r} was not seen in training and the "
                        "checkpoint names no text encoder; pass text_encoder= to load_policy"
                    )
                self._text_encoder = resolve_text_encoder(self.spec.text_encoder)
                self._encoder_from_name = True
            emb = np.asarray(self._text_encoder([instruction]), np.float32)[0]
            self._text_cache[instruction] = emb
        return self._text_cache[instruction]

    def _window(self, history: Sequence[Observation]) -> Sequence[Observation]:
        h = self.spec.model.frame_stack
        if not history:
            raise ValueError("history must hold at least the current observation")
        recent = list(history[-h:])
        return [recent[0]] * (h - len(recent)) + recent

    def __call__(self, history: Sequence[Observation], instruction: str) -> np.ndarray:
        cfg = self.spec.model
        window = self._window(history)
        for obs in window[-len(history) :]:  # the padding repeats one already checked
            self.check_observation(obs)
        lows = []
        for obs in window:
            parts = [np.asarray(obs[key], np.float32).reshape(-1) for key in cfg.obs_keys]
            lows.append(np.concatenate(parts) if parts else np.zeros(0, np.float32))
        low = self.spec.norm.obs(np.stack(lows))[None]
        images = {}
        for cam in cfg.cameras:
            frames = np.stack([np.asarray(o[f"image/{cam}"], np.uint8) for o in window])
            images[cam] = torch.from_numpy(resize_frames(frames, cfg.image_size)[None]).to(
                self.device
            )
        feats = None
        if self.spec.visual is not None:
            raw = self.frame_features(window)
            feats = torch.from_numpy(self.spec.norm.feats(raw)[None]).to(self.device)
        text = torch.from_numpy(self._embed(instruction)[None]).to(self.device)
        with torch.no_grad():
            params = self.model(torch.from_numpy(low).to(self.device), images, text, feats)
            if self.sample:
                if self._generator is None:
                    self._generator = torch.Generator(device=self.device).manual_seed(self.seed)
                acts = gmm_sample(params, self._generator)
            else:
                acts = gmm_mode_mean(params)
        return self.spec.norm.unact(acts[0].cpu().numpy())


def _digest(frames: Sequence[np.ndarray]) -> bytes:
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for f in frames:
        h.update(str(f.shape).encode())
        h.update(np.ascontiguousarray(f).data)
    return h.digest()


def _picklable(obj: object) -> bool:
    import pickle

    try:
        pickle.dumps(obj)
    except Exception:
        return False
    return True


def load_policy(
    source: str | Path,
    device: str = "cpu",
    *,
    task: str | None = None,
    method: str | None = None,
    seed: int | None = None,
    sample: bool = False,
    sample_seed: int = 0,
    text_encoder: TextEncoder | None = None,
) -> CheckpointPolicy:
    """Load a policy for rollouts from `source`: an experiment run folder (`task`, `method`
    and `seed`, the training seed, choose among its policies; one line lists them when
    several match), a `policies/<task>/<method>-seed<k>` folder, a `collage train --out`
    folder, a train stage folder or a checkpoint's file. `sample_seed` seeds sampling
    (`sample=True`)."""
    from collage.policy.catalog import resolve_policy

    if device != "cpu" and not device.startswith("cuda"):
        raise UserError(f"device: must be 'cpu' or 'cuda[:N]', got {device!r}")
    ckpt = load_checkpoint(resolve_policy(source, task=task, method=method, seed=seed))
    spec = PolicySpec.from_dict(ckpt.policy)
    return CheckpointPolicy(
        spec,
        ckpt.model,
        device,
        sample=sample,
        seed=sample_seed,
        text_encoder=text_encoder,
        interface=ckpt.interface,
        path=ckpt.path,
    )
