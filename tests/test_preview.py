"""The preview stage: a figure's data per target segment, and why a segment shows no match.

A 60-frame target demonstration cut into an 8-frame and a 52-frame segment, a prior of
10-frame episodes: S-DTW (strap pattern) finds matches for the first segment and, by
construction, none for the second; the preview records both, and the note names the
lengths that decide it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from collage.data import open_dataset, write_robomimic
from collage.data.episode import Camera, Episode
from collage.errors import UserError
from collage.experiment.results import load_previews
from collage.experiment.stages.common import (
    MATCHES,
    PREVIEW,
    SEGMENTS,
    SUMMARY,
    DatasetSpec,
    write_dataset,
    write_json,
)
from collage.experiment.stages.preview import MakePreview
from collage.retrieval.engine import search
from collage.retrieval.matches import Match, write_matches
from collage.retrieval.unmatched import why_unmatched

SEGS = [(0, 8), (8, 60)]


def _episode(key: str, t: int, seed: int) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        key=key,
        instruction="open the door",
        actions=rng.normal(size=(t, 2)).astype(np.float32),
        ee_pos=rng.normal(size=(t, 3)).astype(np.float32),
        cameras={"front": Camera(rgb=rng.integers(0, 255, (t, 16, 16, 3), dtype=np.uint8))},
    )


def _data(folder: Path, name: str, episodes: list[Episode]) -> Path:
    folder.mkdir(parents=True)
    write_robomimic(folder / f"{name}.hdf5", episodes)
    write_dataset(folder, DatasetSpec((f"{name}.hdf5",), name))
    return folder


@pytest.fixture
def inputs(tmp_path: Path) -> dict[str, Path]:
    target = _data(tmp_path / "target", "target", [_episode("demo_0", 60, 0)])
    prior_eps = [_episode(f"demo_{i}", 10, i + 1) for i in range(4)]
    prior = _data(tmp_path / "prior", "prior", prior_eps)
    segments = tmp_path / "segments"
    segments.mkdir()
    write_json(
        segments / SEGMENTS,
        [{"episode": 0, "key": "demo_0", "start": s, "end": e} for s, e in SEGS],
    )
    # the retrieval's own answer on these lengths (embeddings: the ee positions)
    tv = np.asarray(open_dataset(target / "target.hdf5")[0].ee_pos, np.float32)
    pv = np.concatenate([np.asarray(ep.ee_pos, np.float32) for ep in prior_eps])
    offsets = np.arange(0, 41, 10)
    hits = search([tv[s:e] for s, e in SEGS], pv, offsets, 2)
    assert len(hits[0]) == 2 and hits[1] == []  # the premise: the 52-frame one matches nothing
    rows = [
        Match(
            "visual",
            "demo_0",
            s,
            e,
            "prior",
            f"demo_{h.episode}",
            h.episode,
            h.start,
            h.end,
            h.cost,
            r,
        )
        for (s, e), seg_hits in zip(SEGS, hits, strict=True)
        for r, h in enumerate(seg_hits)
    ]
    set_dir = tmp_path / "set"
    set_dir.mkdir()
    write_matches(set_dir / MATCHES, rows)
    write_json(set_dir / SUMMARY, {"matches": len(rows), "notes": []})
    return {"target": target, "prior": prior, "segments": segments, "set:visual": set_dir}


def _run(inputs: dict[str, Path], tmp_path: Path, segment: int | None = None) -> Path:
    work = tmp_path / f"work-{segment}"
    work.mkdir()
    MakePreview("door", ("visual",), ("sdtw",), "strap", segment).run(inputs, work)
    return work / PREVIEW


def test_a_preview_per_segment_and_the_unmatched_ones_reason(
    inputs: dict[str, Path], tmp_path: Path
) -> None:
    matched, unmatched = load_previews(_run(inputs, tmp_path))
    assert (matched.segment, matched.start, matched.end) == (0, 0, 8)
    assert [m.rank for m in matched.matches] == [0, 1] and matched.notes == {}
    assert (unmatched.segment, unmatched.start, unmatched.end) == (1, 8, 60)
    assert unmatched.matches == () and unmatched.frames == ()
    note = unmatched.notes["visual"]
    assert note.startswith("52-frame segment; the longest of the prior's 4 episodes has 10 frames")
    assert "strap step pattern" in note


def test_the_report_draws_a_figure_per_segment(inputs: dict[str, Path], tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from collage.experiment.report.figures import preview_figures

    path = _run(inputs, tmp_path)
    figs = preview_figures(path.parent, path.name)
    assert [caption for _, caption in figs] == [
        "door: target segment 0 (demo_0[0:8]) and its top matches",
        "door: target segment 1 (demo_0[8:60]) and its top matches",
    ]
    assert all(png.startswith(b"\x89PNG") for png, _ in figs)


def test_one_segment_by_option(inputs: dict[str, Path], tmp_path: Path) -> None:
    (only,) = load_previews(_run(inputs, tmp_path, segment=1))
    assert only.segment == 1 and "visual" in only.notes
    with pytest.raises(UserError, match=r"\[segment\].preview = 2: the target of door has 2"):
        _run(inputs, tmp_path, segment=2)


def test_reasons_follow_the_facts() -> None:
    common = {"kind": "sdtw", "per_episode": False, "episode_key": "demo_0"}
    # an episode as long as the segment can hold a strap match: not the length's fault
    line = why_unmatched(52, [10, 52], pattern="strap", notes=["k=1 ..."], **common)
    assert line == "sdtw retrieval returned no match for this segment (retrieval notes: k=1 ...)"
    # the symmetric pattern matches any episode length
    assert "52-frame" not in why_unmatched(52, [10], pattern="symmetric", **common)
    assert why_unmatched(5, [0, 0], pattern="strap", **common) == (
        "the prior has no episode with frames"
    )
    lang = why_unmatched(
        5, [10], kind="language", pattern="strap", per_episode=True, episode_key="demo_3"
    )
    assert "whole demonstrations" in lang and "demo_3" in lang


def test_a_preview_file_of_an_older_run_still_loads(tmp_path: Path) -> None:
    import json

    frames = np.zeros((2, 4, 4, 3), np.uint8)
    meta = {"task": "door", "episode_key": "demo_0", "start": 0, "end": 8, "matches": []}
    np.savez_compressed(tmp_path / "old.npz", target=frames, meta=np.array(json.dumps(meta)))
    (p,) = load_previews(tmp_path / "old.npz")
    assert (p.segment, p.notes, p.matches) == (0, {}, ()) and p.target.shape == (2, 4, 4, 3)
