"""Export a training mixture as datasets other stacks train on, with exact sampling weights.

`export_mixture(target, sets, mixing, weights, out, fmt)` writes the datasets the mixing
draws from (the target once, then the retrieved sets or the prior) into the folder `out`:
a robomimic HDF5 file (`mixture.hdf5`) or a LeRobot v3.0 dataset, each frame carrying the
probability that the method's own sampler draws it as a window anchor, plus
`collage_export.json` (groups, weights, the sampling recipe, each episode's provenance).
See `collage.export.mixture` for why the weights and the recipes are exact, and
docs/deploy.md for how to train on the files.

Modules: `mixture` (which datasets, groups, per-frame probabilities), `provenance`,
`robomimic` and `lerobot` (the writers).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from collage.atomic import atomic_dir, check_dir_location, dumps_json
from collage.errors import UserError
from collage.export.formats import FORMATS, VIDEO_MODES
from collage.export.mixture import TARGET, Mixture, plan_mixture
from collage.export.provenance import EpisodeProvenance, ProvenanceBuilder

if TYPE_CHECKING:
    from collage.data.episode import Dataset, Episode
    from collage.retrieval.matches import Match

log = logging.getLogger(__name__)

RECIPE_FILE = "collage_export.json"
EXPORT_VERSION = 1
DEFAULT_FPS = 20.0  # robosuite's control frequency, when neither fps= nor the target says

ROBOMIMIC_RECIPE = (
    "SequenceDataset(hdf5_path=mixture.hdf5, ..., pad_frame_stack=True, pad_seq_length=True, "
    "load_next_obs=False) has one sample per frame, demos in numeric order: sample i is "
    "frame i. Draw samples with torch.utils.data.WeightedRandomSampler(weights=concatenation "
    "of data/demo_<i>/sampling_weight over ds.demos, num_samples=..., replacement=True). "
    "Two-level equivalent: demo by its sampling_weight attr, then a frame uniformly in "
    "[anchor_start, anchor_end)."
)
LEROBOT_RECIPE = (
    "torch.utils.data.WeightedRandomSampler(weights=the data's sampling_weight column in "
    "dataset index order, num_samples=..., replacement=True) over LeRobotDataset(repo_id, "
    "root=OUT). Two-level equivalent: episode by meta/episodes sampling_weight, then a frame "
    "uniformly in [collage/anchor_start, collage/anchor_end) of the episode."
)


@dataclass(frozen=True)
class ExportSummary:
    """What `export_mixture` wrote."""

    out: Path
    format: str
    mixing: str
    files: tuple[Path, ...]  # the main files (the HDF5; or info.json, data, videos)
    n_episodes: int
    n_frames: int
    n_anchor_frames: int
    groups: tuple[dict[str, Any], ...]  # name, weight (normalised), datasets, n_anchors
    set_weights: dict[str, float]  # P(an anchor is drawn from each dataset's episodes)
    bytes: int
    seconds: float
    skipped_empty: int = 0
    episodes: tuple[EpisodeProvenance, ...] = field(default=(), repr=False)


def _fps_of(target: Dataset, fps: float | None) -> float:
    if fps is not None:
        return float(fps)
    meta = target.meta.get("fps")
    return float(meta) if isinstance(meta, int | float) and meta > 0 else DEFAULT_FPS


def _episodes(
    mixture: Mixture, progress: bool, frames_from: Mapping[str, Dataset]
) -> Iterator[tuple[int, Episode]]:
    from collage.progress import track
    from collage.retrieval.materialize import PriorFrames

    restore = {n: PriorFrames(p) for n, p in frames_from.items()}
    for i, e in track(
        list(enumerate(mixture.episodes)),
        desc="exporting",
        unit="ep",
        disable=not progress or len(mixture.episodes) < 50,
    ):
        ep = mixture.datasets[e.dataset][e.index]
        name = mixture.names[e.dataset]
        yield i, restore[name].restore(ep) if name in restore else _full(ep, name)


def _full(ep: Episode, name: str) -> Episode:
    from collage.retrieval.materialize import is_lean

    if is_lean(ep):
        raise UserError(
            f"retrieved set {name!r} stores only the camera frames its policies read "
            f"({ep.attrs.get('frames_cameras') or 'none'}); the export reads every camera "
            "from the prior it was retrieved from, and none was given for it (an "
            "outputs.json written before sets named their prior: rerun `collage run`)"
        )
    return ep


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _recipe(
    mixture: Mixture, fmt: str, summary: dict[str, Any], records: Sequence[EpisodeProvenance]
) -> dict[str, Any]:
    w = mixture.frame_weights()
    per_ep = [
        w[e.start : e.start + e.length][e.anchor_start : e.anchor_end] for e in mixture.episodes
    ]
    spread = max((float(x.max() - x.min()) for x in per_ep if x.size), default=0.0)
    return {
        "collage_export": EXPORT_VERSION,
        "format": fmt,
        "mixing": mixture.mixing,
        "datasets": [
            {"name": n, "path": d.path, "format": d.format, "episodes": len(d)}
            for n, d in zip(mixture.names, mixture.datasets, strict=True)
        ],
        "groups": [
            {
                "name": g.name,
                "weight": g.weight,
                "datasets": [mixture.names[s] for s in g.sources],
                "n_anchors": g.n_anchors,
            }
            for g in mixture.groups
        ],
        "n_episodes": len(mixture.episodes),
        "n_frames": mixture.n_frames,
        "skipped_empty": [{"dataset": mixture.names[d], "episode": j} for d, j in mixture.skipped],
        "exact": {
            "frame_probability": "p(t) = sum over groups g containing t of w_g / |anchors(g)|",
            "frame_weights_sum": float(w.sum(dtype=np.float64)),
            "uniform_within_episode": spread == 0.0,
            "max_spread_within_episode": spread,
            "frame_order": "the method's store order: exported frame i is global frame i",
        },
        "recipe": ROBOMIMIC_RECIPE if fmt == "robomimic" else LEROBOT_RECIPE,
        **summary,
        "episodes": [r.to_dict() for r in records],
    }


def export_mixture(
    target: Dataset,
    sets: Mapping[str, Dataset],
    mixing: str,
    weights: Mapping[str, float] | None,
    out: str | Path,
    fmt: Literal["robomimic", "lerobot"],
    *,
    prior: Dataset | None = None,
    matches: Mapping[str, Sequence[Match]] | None = None,
    fps: float | None = None,
    video: str = "lossless",
    cameras: Sequence[str] | None = None,
    frames_from: Mapping[str, Dataset] | None = None,
    progress: bool = True,
) -> ExportSummary:
    """Export `mixing` over `target` and `sets` (or `prior`) into the new folder `out`.

    sets: retrieved sets by modality name, in the order the weights file lists them.
    weights: per set name (the weighted mixing), optionally "target" for the D_target-alone
    group (COLLAGE+T); None or empty for the unweighted mixings. matches: per set, its
    match rows in the set's episode order (cost, rank, target segment into provenance).
    fps: LeRobot's frame rate (default: the target's, else 20). video (LeRobot):
    "lossless" | "h264" | "png". cameras (LeRobot): RGB cameras to export (default: every
    RGB camera of the first episode; each exported episode must have them). frames_from:
    per set name, the prior it was retrieved from, whose camera frames a lean set's
    windows are exported with (collage.retrieval.materialize: what a full set stores).

    `out` must not exist; it appears complete or not at all.
    """
    t0 = time.perf_counter()
    if fmt not in FORMATS:
        raise UserError(f"format {fmt!r}: unknown (choices: {', '.join(FORMATS)})")
    if fmt == "lerobot" and video not in VIDEO_MODES:
        raise UserError(f"video {video!r}: unknown (choices: {', '.join(VIDEO_MODES)})")
    out = Path(out)
    if out.exists() or out.is_symlink():
        raise UserError(f"{out}: already exists (export writes a new folder)")
    check_dir_location(out.parent, shown=out)
    mixture = plan_mixture(target, sets, mixing, weights, prior=prior)
    prov = ProvenanceBuilder(mixture, matches)
    rate = _fps_of(target, fps)
    extra: dict[str, Any] = {}
    with atomic_dir(out) as tmp:
        if fmt == "robomimic":
            from collage.export.robomimic import FILE_NAME, write_robomimic_mixture

            write_robomimic_mixture(
                tmp, mixture, prov, _episodes(mixture, progress, frames_from or {})
            )
            files = [out / FILE_NAME]
        else:
            from collage.export.lerobot import write_lerobot_mixture

            extra = write_lerobot_mixture(
                tmp,
                mixture,
                prov,
                _episodes(mixture, progress, frames_from or {}),
                fps=rate,
                mode=video,
                cameras=cameras,
            )
            files = [out / "meta" / "info.json"] + [
                out / p.relative_to(tmp) for p in sorted((tmp / "data").rglob("*.parquet"))
            ]
            if (tmp / "videos").exists():
                files += [
                    out / p.relative_to(tmp)
                    for p in sorted((tmp / "videos").rglob("*"))
                    if p.is_file()
                ]
        recipe = _recipe(mixture, fmt, extra, prov.records)
        (tmp / RECIPE_FILE).write_text(dumps_json(recipe, what=RECIPE_FILE, indent=1) + "\n")
        size = _size(tmp)
    per_set = {n: 0.0 for n in mixture.names}
    for e in mixture.episodes:
        per_set[mixture.names[e.dataset]] += e.weight
    summary = ExportSummary(
        out=out,
        format=fmt,
        mixing=mixing,
        files=tuple(files),
        n_episodes=len(mixture.episodes),
        n_frames=mixture.n_frames,
        n_anchor_frames=sum(e.n_anchors for e in mixture.episodes),
        groups=tuple(recipe["groups"]),
        set_weights=per_set,
        bytes=size,
        seconds=time.perf_counter() - t0,
        skipped_empty=len(mixture.skipped),
        episodes=tuple(prov.records),
    )
    log.info(
        "exported %d episodes (%d frames, %s) to %s in %.1f s",
        summary.n_episodes,
        summary.n_frames,
        fmt,
        out,
        summary.seconds,
    )
    return summary


@dataclass(frozen=True)
class ExportedWeights:
    """An export's weights read back: per frame (export order), per episode, provenance."""

    format: str
    frame_weights: np.ndarray
    episode_weights: np.ndarray
    episodes: list[dict[str, Any]]  # collage_export.json's per-episode records
    recipe: dict[str, Any]


def read_export(out: str | Path) -> ExportedWeights:
    """Read an export's weights from its data files (not the JSON) and its provenance."""
    out = Path(out)
    try:
        recipe = json.loads((out / RECIPE_FILE).read_text())
    except FileNotFoundError:
        raise UserError(f"{out}: no {RECIPE_FILE} (not a collage export)") from None
    fmt = recipe.get("format")
    if fmt == "robomimic":
        from collage.export.robomimic import FILE_NAME, WEIGHT_KEY, read_robomimic_weights

        frames, attrs = read_robomimic_weights(out / FILE_NAME)
        per_ep = np.asarray([a[WEIGHT_KEY] for a in attrs], np.float64)
    elif fmt == "lerobot":
        from collage.export.lerobot import WEIGHT_KEY as LW
        from collage.export.lerobot import read_lerobot_weights

        frames, rows = read_lerobot_weights(out)
        per_ep = np.asarray([r[LW] for r in rows], np.float64)
    else:
        raise UserError(f"{out / RECIPE_FILE}: unknown format {fmt!r}")
    return ExportedWeights(fmt, frames, per_ep, list(recipe["episodes"]), recipe)


__all__ = [
    "FORMATS",
    "TARGET",
    "ExportSummary",
    "ExportedWeights",
    "Mixture",
    "export_mixture",
    "plan_mixture",
    "read_export",
]
