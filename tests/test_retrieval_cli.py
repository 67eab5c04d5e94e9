"""`collage segment`, `collage retrieve` and `collage bench sdtw` end to end on tiny files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from collage.cli import main
from collage.data import open_dataset, write_robomimic
from collage.data.episode import Camera, Episode, Provenance
from collage.retrieval import read_matches


def _episode(key: str, t: int, seed: int, instruction: str) -> Episode:
    rng = np.random.default_rng(seed)
    # two motions separated by a pause at frame 24 (velocity 0 between 24 and 25)
    steps = np.full((t - 1, 3), 0.01, np.float32)
    steps[24] = 0.0
    ee = np.concatenate([np.zeros((1, 3), np.float32), np.cumsum(steps, axis=0)])
    rgb = rng.integers(0, 255, (t, 16, 16, 3), dtype=np.uint8)
    return Episode(
        key=key,
        instruction=instruction,
        actions=rng.normal(size=(t, 4)).astype(np.float32),
        ee_pos=ee,
        low_dim={"state": rng.normal(size=(t, 5)).astype(np.float32)},
        cameras={"front": Camera(rgb=rgb)},
        provenance=Provenance(source="mem", episode_key=key, task=instruction),
    )


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("retrieve")
    prior = [
        _episode(
            f"p{i}",
            50 + 5 * i,
            i,
            ["open the door", "stack the red blocks", "water the plants"][i % 3],
        )
        for i in range(6)
    ]
    target = [_episode("t0", 50, 100, "open the door")]
    paths = {"prior": root / "prior.hdf5", "target": root / "target.hdf5", "root": root}
    write_robomimic(paths["prior"], prior)
    write_robomimic(paths["target"], target)
    return paths


def test_segment_command(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["segment", str(files["target"]), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"t0": [[0, 25], [25, 50]]}
    assert main(["segment", str(files["target"]), "--min-length", "30"]) == 0
    assert "t0: 0-50" in capsys.readouterr().out


def test_retrieve_visual_and_language(files: dict[str, Path]) -> None:
    root = files["root"]
    cache = root / "cache"
    common = [
        "--prior",
        str(files["prior"]),
        "--target",
        str(files["target"]),
        "--cache",
        str(cache),
        "--quiet",
    ]
    out = root / "visual.parquet"
    rset = root / "visual.hdf5"
    assert (
        main(
            [
                "retrieve",
                *common,
                "--modality",
                "visual",
                "--set",
                "image_size=32",
                "--k",
                "4",
                "--out",
                str(out),
                "--retrieved",
                str(rset),
                "--frame-stack",
                "2",
                "--action-chunk",
                "3",
            ]
        )
        == 0
    )
    matches = read_matches(out)
    assert len(matches) == 4  # 2 segments x (4 // 2)
    assert {(m.seg_start, m.seg_end) for m in matches} == {(0, 25), (25, 50)}
    got = open_dataset(rset)
    assert len(got) == 4
    assert len(got[0]) == matches[0].length + 5
    assert got[0].provenance is not None
    assert got[0].provenance.episode_key == matches[0].episode_key
    # an existing output is refused
    assert (
        main(
            [
                "retrieve",
                *common,
                "--modality",
                "visual",
                "--set",
                "image_size=32",
                "--out",
                str(out),
            ]
        )
        == 2
    )
    lang = root / "lang.parquet"
    assert (
        main(
            [
                "retrieve",
                *common,
                "--modality",
                "language",
                "--budget-from",
                str(out),
                "--out",
                str(lang),
            ]
        )
        == 0
    )
    lm = read_matches(lang)
    assert {m.episode_key for m in lm} == {"p0", "p3"}  # the "open the door" demos
    # the budget is the visual set's frames, capped by what the two demos hold (50 + 65)
    assert sum(m.length for m in lm) == min(sum(m.length for m in matches), 115)
    assert (
        main(["retrieve", *common, "--modality", "language", "--out", str(root / "x.parquet")]) == 2
    )  # no budget


SHARDS3 = ["--json", "--shards", "3"]


def test_bench_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(["bench", "sdtw", "--episodes", "30", "--dim", "16", "--queries", "2", *SHARDS3]) == 0
    )
    r = json.loads(capsys.readouterr().out)
    assert set(r) >= {"engine_s_per_query", "reference_s_per_query", "speedup", "topk_equal"}
    assert r["topk_equal"] is True
    assert r["shards"] == 3 and r["shards_equal"] is True and r["prior_dtype"] == "float32"


def test_retrieve_option_mistakes_fail_before_any_work(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cache = tmp_path / "cache"
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    common = [
        "retrieve",
        "--prior",
        str(files["prior"]),
        "--target",
        str(files["target"]),
        "--cache",
        str(cache),
        "--quiet",
    ]
    out = ["--out", str(tmp_path / "m.parquet")]
    cases = [
        (["--modality", "language", *out], "needs --budget"),
        (
            ["--modality", "language", "--budget", "10", "--language-threshold", "5", *out],
            "language_threshold: must be <= 1.0, got 5.0",
        ),
        (
            ["--modality", "visual", "--state-fraction", "0", *out],
            "state_fraction: must be > 0.0, got 0.0",
        ),
        (
            ["--modality", "language", "--budget-from", str(blocker), *out],
            "not a parquet matches table",
        ),
        (["--modality", "visual", "--out", str(blocker / "m.parquet")], "afile is a file"),
        (["--modality", "visual", *out, "--retrieved", str(blocker / "r.hdf5")], "afile is a file"),
        (
            ["--modality", "visual", *out, "--embed-camera", "nope"],
            f"--embed-camera nope: {files['prior']}: episode",  # was blamed on --camera
        ),
        (
            ["--modality", "visual", *out, "--device", "tpu"],
            "--device: must be 'cpu' or 'cuda[:N]', got 'tpu'",
        ),
    ]
    if not __import__("torch").cuda.is_available():
        cases.append(
            (
                ["--modality", "visual", *out, "--device", "cuda"],
                "--device: 'cuda' but no CUDA device is visible here",
            )
        )
    for extra, message in cases:
        assert main([*common, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    # nothing was embedded or written: the mistakes were found before the encoders ran
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_bench_tiny_prior_and_missing_workdir(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    small = [
        "bench",
        "sdtw",
        "--episodes",
        "2",
        "--mean-len",
        "40",
        "--query-len",
        "5",
        "--dim",
        "4",
        "--queries",
        "1",
        "--quiet",
    ]
    assert main([*small, "--json"]) == 0  # under 500 prior frames: the warm-up fits the prior
    assert json.loads(capsys.readouterr().out)["topk_equal"] is True
    assert main([*small, "--workdir", str(tmp_path / "nope")]) == 2
    assert "--workdir" in capsys.readouterr().err and not (tmp_path / "nope").exists()


def test_bench_on_a_real_embedding_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from collage.features import embed_dataset, get_encoder, store_dir
    from features_helpers import make_dataset

    ds = make_dataset(6, t=12)
    enc = get_encoder("visual", image_size=32)
    fe = embed_dataset(ds, enc, tmp_path / "cache", progress=False)
    store = str(store_dir(tmp_path / "cache", ds, enc))
    base = [
        "bench",
        "sdtw",
        "--prior",
        store,
        "--query-len",
        "5",
        "--queries",
        "3",
        "--k",
        "2",
        "--quiet",
    ]
    assert main([*base, "--query-store", store, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["topk_equal"] is True
    assert (r["episodes"], r["frames"], r["dim"]) == (6, len(fe.vectors), fe.vectors.shape[1])
    cases = [
        (
            ["bench", "sdtw", "--prior", str(tmp_path / "nope"), "--quiet"],
            "not a completed embedding store",
        ),
        ([*base, "--iid"], "--iid: the synthetic prior's option"),
        ([*base, "--query-len", "40"], "no episode of the query store has 48 frames"),
        (["bench", "sdtw", "--query-store", store], "--query-store: only with --prior"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err


def test_retrieve_random_windows(files: dict[str, Path]) -> None:
    root = files["root"]
    common = [
        "retrieve",
        "--prior",
        str(files["prior"]),
        "--target",
        str(files["target"]),
        "--cache",
        str(root / "cache"),
        "--quiet",
        "--modality",
        "random",
        "--k",
        "6",
    ]
    out, again = root / "random.parquet", root / "random-again.parquet"
    assert main([*common, "--out", str(out), "--retrieved", str(root / "random.hdf5")]) == 0
    assert main([*common, "--out", str(again)]) == 0
    matches = read_matches(out)
    assert matches == read_matches(again)  # seeded by the inputs
    by_segment: dict[tuple[int, int], list] = {}
    for m in matches:
        by_segment.setdefault((m.seg_start, m.seg_end), []).append(m)
    assert set(by_segment) == {(0, 25), (25, 50)}  # the target's two segments, 6 // 2 each
    for (a, b), ms in by_segment.items():
        assert len(ms) == 3 and len({m.episode_key for m in ms}) == 3
        assert all(m.length == b - a for m in ms)  # every prior episode is longer
    assert len(open_dataset(root / "random.hdf5")) == 6
