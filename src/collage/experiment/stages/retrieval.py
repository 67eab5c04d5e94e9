"""Retrieval stages: segment the target demonstrations, retrieve one set per modality."""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from collage.errors import UserError
from collage.experiment.graph import Stage, keyed_unless_default, stage
from collage.experiment.stages.common import (
    MATCHES,
    RETRIEVED,
    SEGMENTS,
    SUMMARY,
    open_data,
    read_json,
    write_json,
)
from collage.experiment.stages.features import load_embedded
from collage.policy.config import ModelConfig
from collage.retrieval.kinds import RetrievalOptions
from collage.retrieval.materialize import Frames
from collage.retrieval.segment import SegmentParams


@stage("segment", cost=0.1)
class Segment(Stage, SegmentParams):
    """Target demonstrations cut into sub-trajectories at end-effector pauses; its fields
    are `[segment]`'s (SegmentParams), so a new segmentation option is one field there."""

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.retrieval import segment_bounds

        segs = []
        for i, ep in enumerate(open_data(inputs["target"])):
            for s, e in segment_bounds(np.asarray(ep.ee_pos), self):
                segs.append({"episode": i, "key": ep.key, "start": int(s), "end": int(e)})
        write_json(work / SEGMENTS, segs)


def load_segments(stage_dir: Path) -> list[dict[str, Any]]:
    return list(read_json(stage_dir / SEGMENTS))


PROJECTION_DIR = "projection"


@stage("project", cost=0.5)
class ProjectPrior(Stage):
    """The PCA projection of one prior store that S-DTW's exact pruning bounds episodes
    with (collage.retrieval.prune), built once and read by every retrieve stage of that
    store ([retrieval].prune_dims > 0) rather than rebuilt by each."""

    dims: int

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.retrieval.prune import build_projection, save_projection

        emb = load_embedded(inputs["prior_emb"])
        save_projection(
            build_projection(emb.vectors, emb.offsets, self.dims), work / PROJECTION_DIR
        )


def frames_read_by(model: ModelConfig) -> Frames:
    """The camera frames the policies of `model` load from a retrieved set (every reader of
    an experiment's sets, reference policies and final policies, has the run's model).

    The ResNet's cameras' RGB at model.image_size. Frozen visual features read vectors
    from the embedding store, but check each episode's cameras and record their size for
    the rollout, so their cameras stay at the prior's resolution, and with no
    visual_cameras (the store's, unknown before it is built) every camera does.
    """
    if not model.visual_features:
        return Frames(tuple(model.cameras), model.image_size)
    if not model.visual_cameras:
        return Frames()
    return Frames(tuple(dict.fromkeys((*model.cameras, *model.visual_cameras))), 0)


@stage("retrieve", version=2, cost=1.0)
class Retrieve(Stage):
    """One retrieved set: its matches, the set itself (robomimic HDF5, padded windows, with
    the camera frames `frames` names), its make-up by source task and the fallbacks its
    retrieval took (summary.json "notes"; absent from summaries written before they were
    recorded).

    Inputs: prior, prior_emb, target_emb, segments, for kinds with a frame budget the
    retrieved set whose size it takes ("budget"), and for S-DTW with [retrieval].
    prune_dims > 0 the prior store's projection ("projection").
    """

    name: str  # the retrieved set's name (a modality, or e.g. visual-k400)
    modality: str
    retrieval: str  # a retrieval kind of collage.retrieval.kinds
    options: RetrievalOptions
    frame_stack: int
    action_chunk: int
    # sdtw: the torch backend on a GPU, the numba kernel on "cpu" ([run].device); in the
    # key unless "cpu" (keys as before)
    device: str = keyed_unless_default("cpu")
    # the retrieval kind's code revision (RetrievalKind.revision); in the key unless 0
    revision: int = keyed_unless_default(0)
    # the camera frames retrieved.hdf5 stores (frames_read_by); in the key unless every
    # camera (keys as before), so a policy reading cameras never gets a set without them
    frames: Frames = keyed_unless_default(Frames())

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.retrieval import TargetSegment, write_matches
        from collage.retrieval.kinds import RetrievalInputs, backend_for, retrieve
        from collage.retrieval.materialize import write_retrieved_set

        prior = open_data(inputs["prior"])
        segments = [
            TargetSegment(int(s["episode"]), int(s["start"]), int(s["end"]))
            for s in load_segments(inputs["segments"])
        ]
        budget = int(read_json(inputs["budget"] / SUMMARY)["frames"]) if "budget" in inputs else 0
        projection = None
        if "projection" in inputs:
            from collage.retrieval.prune import load_projection

            projection = load_projection(inputs["projection"] / PROJECTION_DIR)
        notes: list[str] = []
        with _naming_the_store(inputs):
            matches = retrieve(
                self.retrieval,
                RetrievalInputs(
                    target=load_embedded(inputs["target_emb"]),
                    prior=load_embedded(inputs["prior_emb"]),
                    prior_lengths=[int(n) for n in prior.lengths()],
                    segments=segments,
                    budget=budget,
                    modality=self.name,
                    prior_dataset=prior.path,
                    backend=backend_for(self.device),
                    device=self.device,
                    progress=True,  # reported on the stage's line (collage.progress)
                    projection=projection,
                ),
                self.options,
                notes,
            )
        write_matches(work / MATCHES, matches, overwrite=True)
        write_retrieved_set(
            work / RETRIEVED,
            matches,
            prior,
            frame_stack=self.frame_stack,
            action_chunk=self.action_chunk,
            overwrite=True,
            frames=self.frames,
        )
        tasks = [ep.task for ep in prior]
        counts = Counter(tasks[m.episode_index] for m in matches)
        write_json(
            work / SUMMARY,
            {
                "matches": len(matches),
                "frames": int(sum(m.end - m.start for m in matches)),
                "by_task": dict(sorted(counts.items())),
                "notes": notes,
                **({} if self.frames.full else {"camera_frames": self.frames.describe()}),
            },
        )


@contextlib.contextmanager
def _naming_the_store(inputs: Mapping[str, Path]) -> Iterator[None]:
    """NaN in cached embeddings names their stage folder and the check that finds damage
    a lookup does not (a same-size edit of a large file that kept its mtime): the engine
    only knows "episode 17"."""
    from collage.retrieval.engine import NonFiniteVectors

    try:
        yield
    except NonFiniteVectors as err:
        store = inputs["prior_emb" if err.role == "prior" else "target_emb"]
        raise UserError(
            f"{store}: {err}; if the data has none, this cached entry changed after it was "
            f"written: `collage cache verify {store}` re-hashes it (a damaged entry is set "
            "aside and rebuilt by the next run)"
        ) from None
