"""The mixture export: exact weights, both formats read back, robomimic / LeRobot readers.

Synthetic data: a prior of camera episodes, two retrieved sets materialised from it by
`window_episode` (padded windows, as retrieval writes them) and a target. The method's
own groups come from `collage.policy.train.assemble`.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from collage.data import open_dataset
from collage.data.episode import Dataset, Episode
from collage.errors import UserError
from collage.export import export_mixture, plan_mixture, read_export
from collage.policy.config import TrainDataConfig, TrainRunConfig, model_profile
from collage.policy.sampler import MixtureSampler
from collage.policy.train import assemble
from collage.policy.windows import build_store
from collage.retrieval.matches import Match
from collage.retrieval.materialize import window_episode
from policy_synth import reach_dataset

FS, CHUNK = 2, 3  # the windows' padding: frame_stack before, action_chunk after
WEIGHTS = {"a": 0.3, "b": 0.5, "target": 0.2}
TESTS = Path(__file__).resolve().parent
N_DRAWS = 100_000


def tolerance(p: np.ndarray, n: int, paired: bool = False) -> np.ndarray:
    """6 standard errors of a proportion p over n draws (x √2 for two independent samples),
    plus one count: a chance failure is below 1e-8 per category."""
    return 6 * np.sqrt(p * (1 - p) / n * (2 if paired else 1)) + 1 / n


@pytest.fixture(scope="module")
def data() -> dict:
    prior = reach_dataset(5, seed=9, t=30, camera=True, path="prior.hdf5")

    def retrieved(name: str, spans: list[tuple[int, int, int]]) -> tuple[Dataset, list[Match]]:
        rows = [
            Match(name, "demo_0", 0, 12, "prior.hdf5", f"demo_{e}", e, s, s + n, 0.1 * (r + 1), r)
            for r, (e, s, n) in enumerate(spans)
        ]
        eps = [window_episode(prior[m.episode_index], m, FS, CHUNK, "prior.hdf5") for m in rows]
        return Dataset(eps, path=f"{name}.hdf5"), rows

    a, ma = retrieved("a", [(0, 3, 5), (1, 0, 4), (2, 20, 10), (4, 25, 5)])
    b, mb = retrieved("b", [(3, 5, 7)])
    target = reach_dataset(3, seed=0, t=12, camera=True, path="target.hdf5")
    return {"prior": prior, "a": a, "b": b, "matches": {"a": ma, "b": mb}, "target": target}


def method_groups(d: dict, weights: dict[str, float]) -> tuple[list[np.ndarray], list[float]]:
    """The groups and weights the trainer samples with (`assemble`, as `collage train`)."""
    run = TrainRunConfig(
        out="x",
        model=model_profile("cpu", text_dim=16),
        data=TrainDataConfig(
            mode="weighted",
            target="t",
            retrieved=("a.hdf5", "b.hdf5"),
            weight_values=(weights["a"], weights["b"]),
            target_weight=weights.get("target", 0.0),
        ),
    )
    td = assemble(run, d["target"], [d["a"], d["b"]], None, progress=False)
    return td.groups, td.weights


def exact_probabilities(groups: list[np.ndarray], weights: list[float], n: int) -> np.ndarray:
    s = MixtureSampler(groups, weights, seed=0)
    p = np.zeros(n, np.float64)
    for g, w in zip(s.groups, s.weights, strict=True):
        np.add.at(p, g, w / len(g))
    return p


def export(d: dict, out: Path, fmt: str, **kw: object):
    return export_mixture(
        d["target"],
        {"a": d["a"], "b": d["b"]},
        "weighted",
        WEIGHTS,
        out,
        fmt,
        matches=d["matches"],
        progress=False,
        **kw,
    )  # type: ignore[arg-type]


def source_episodes(d: dict) -> list[Episode]:
    return [*d["target"], *d["a"], *d["b"]]


# --------------------------------------------------------------------------- weights


def test_weights_equal_the_samplers_exact_probabilities(data: dict, tmp_path: Path) -> None:
    groups, weights = method_groups(data, WEIGHTS)
    n = sum(len(e) for e in source_episodes(data))
    p = exact_probabilities(groups, weights, n)
    mix = plan_mixture(data["target"], {"a": data["a"], "b": data["b"]}, "weighted", WEIGHTS)
    np.testing.assert_allclose(mix.frame_weights(), p, rtol=1e-12, atol=0)
    assert [g.name for g in mix.groups] == ["a", "b", "target"]
    for mine, theirs in zip(mix.group_anchors(), groups, strict=True):
        np.testing.assert_array_equal(mine, theirs)
    # Padding frames of retrieved windows: kept, weight 0; target frames: exported once.
    assert (p[mix.frame_weights() == 0] == 0).all()
    assert mix.n_frames == n and (mix.frame_weights() == 0).sum() == 5 * (FS + CHUNK)
    summary = export(data, tmp_path / "rm", "robomimic")
    back = read_export(tmp_path / "rm")
    np.testing.assert_allclose(back.frame_weights, p, rtol=1e-12, atol=0)
    starts = np.cumsum([0] + [len(e) for e in source_episodes(data)])
    per_ep = np.add.reduceat(p, starts[:-1])
    np.testing.assert_allclose(back.episode_weights, per_ep, rtol=1e-12)
    assert math.isclose(sum(summary.set_weights.values()), 1.0, rel_tol=1e-12)
    # The group weights are per set; D_target's share sums over every group it is in.
    assert summary.set_weights["b"] == pytest.approx(0.5 * 7 / (36 + 7))
    assert back.recipe["exact"]["uniform_within_episode"] is True


def test_draws_match_the_methods_sampler(data: dict) -> None:
    """100k draws each: the method's sampler, the exported per-frame weights and the
    two-level recipe give the same per-episode and per-set frequencies."""
    groups, weights = method_groups(data, WEIGHTS)
    mix = plan_mixture(data["target"], {"a": data["a"], "b": data["b"]}, "weighted", WEIGHTS)
    w = mix.frame_weights()
    starts = np.asarray([e.start for e in mix.episodes])
    ep_of = np.searchsorted(starts, np.arange(mix.n_frames), side="right") - 1
    n_ep = len(mix.episodes)

    method = MixtureSampler(groups, weights, seed=1).sample(N_DRAWS)
    rng = np.random.default_rng(2)
    flat = rng.choice(mix.n_frames, size=N_DRAWS, p=w / w.sum())
    ep_w = mix.episode_weights()
    eps = rng.choice(n_ep, size=N_DRAWS, p=ep_w / ep_w.sum())
    lo = np.asarray([e.start + e.anchor_start for e in mix.episodes])[eps]
    hi = np.asarray([e.start + e.anchor_end for e in mix.episodes])[eps]
    two_level = lo + np.floor(rng.random(N_DRAWS) * (hi - lo)).astype(np.int64)
    assert (w[method] > 0).all() and (w[flat] > 0).all() and (w[two_level] > 0).all()

    exact = ep_w
    freq = {
        k: np.bincount(ep_of[x], minlength=n_ep) / N_DRAWS
        for k, x in (("method", method), ("flat", flat), ("two_level", two_level))
    }
    for k in ("flat", "two_level"):
        assert (np.abs(freq[k] - freq["method"]) <= tolerance(exact, N_DRAWS, True)).all(), k
    for k, f in freq.items():
        assert (np.abs(f - exact) <= tolerance(exact, N_DRAWS)).all(), k
    ds = np.asarray([e.dataset for e in mix.episodes])
    per_set = {k: np.bincount(ds, weights=f, minlength=3) for k, f in freq.items()}
    exact_set = np.bincount(ds, weights=exact, minlength=3)
    for k, f in per_set.items():
        assert (np.abs(f - exact_set) <= tolerance(exact_set, N_DRAWS)).all(), k
    # Within an episode, frames are uniform over its anchors (chi-square, 99.99% level).
    for name, x in (("method", method), ("flat", flat), ("two_level", two_level)):
        big = max(range(n_ep), key=lambda i: mix.episodes[i].n_anchors)
        e = mix.episodes[big]
        counts = np.bincount(x[ep_of[x] == big] - e.start, minlength=e.length)
        assert counts[: e.anchor_start].sum() == counts[e.anchor_end :].sum() == 0
        c = counts[e.anchor_start : e.anchor_end]
        chi2 = ((c - c.mean()) ** 2 / c.mean()).sum()
        assert chi2 < 2 * (e.n_anchors - 1) + 40, (name, chi2)


def test_unweighted_and_prior_mixings(data: dict, tmp_path: Path) -> None:
    sets = {"a": data["a"], "b": data["b"]}
    union = plan_mixture(data["target"], sets, "union")
    groups = [np.concatenate(union.group_anchors())]
    p = exact_probabilities(groups, [1.0], union.n_frames)
    np.testing.assert_allclose(union.frame_weights(), p, rtol=1e-12)
    s = export_mixture(
        data["target"],
        {},
        "prior",
        None,
        tmp_path / "mt",
        "robomimic",
        prior=data["prior"],
        progress=False,
    )
    assert s.n_frames == 3 * 12 + 5 * 30 and s.groups[0]["datasets"] == ["target", "prior"]
    back = read_export(tmp_path / "mt")
    np.testing.assert_allclose(back.frame_weights, 1 / s.n_frames, rtol=1e-12)
    assert [r["dataset"] for r in back.episodes] == ["target"] * 3 + ["prior"] * 5
    bc = plan_mixture(data["target"], sets, "target")
    assert bc.names == ("target",) and bc.n_frames == 36


# --------------------------------------------------------------------------- read back


def assert_episode_equal(got: Episode, src: Episode, *, pixels: bool = True) -> None:
    np.testing.assert_array_equal(got.actions, src.actions)
    np.testing.assert_array_equal(got.ee_pos, src.ee_pos)
    assert got.low_dim.keys() == src.low_dim.keys()
    for k, v in src.low_dim.items():
        np.testing.assert_array_equal(got.low_dim[k], v)
    assert got.instruction == src.instruction
    if pixels:
        np.testing.assert_array_equal(
            np.asarray(got.cameras["front"].rgb), np.asarray(src.cameras["front"].rgb)
        )


def check_provenance(records: list[dict], data: dict) -> None:
    assert [r["dataset"] for r in records] == ["target"] * 3 + ["a"] * 4 + ["b"]
    for r, m in zip(records[3:], [*data["matches"]["a"], *data["matches"]["b"]], strict=True):
        assert (r["source_episode"], r["span_start"], r["span_end"]) == (
            m.episode_key,
            m.start,
            m.end,
        )
        assert (r["modality"], r["cost"], r["rank"]) == (m.modality, m.cost, m.rank)
        assert (r["anchor_start"], r["anchor_end"]) == (FS, r["length"] - CHUNK)
    for r, ep in zip(records[:3], data["target"], strict=True):
        assert r["modality"] == "target" and r["cost"] is None and r["rank"] is None
        assert (r["source_episode"], r["span_start"], r["span_end"]) == (ep.key, 0, len(ep))


def test_robomimic_export_reads_back_exactly(data: dict, tmp_path: Path) -> None:
    s = export(data, tmp_path / "rm", "robomimic")
    ds = open_dataset(tmp_path / "rm" / "mixture.hdf5")
    src = source_episodes(data)
    assert len(ds) == len(src) == s.n_episodes
    for got, want in zip(ds, src, strict=True):
        assert_episode_equal(got, want)
    for got, m in zip(list(ds)[3:], [*data["matches"]["a"], *data["matches"]["b"]], strict=True):
        a = got.attrs
        assert (a["export_source_episode"], a["export_span_start"], a["export_span_end"]) == (
            m.episode_key,
            m.start,
            m.end,
        )
        assert (a["export_cost"], a["export_rank"], a["export_modality"]) == (
            m.cost,
            m.rank,
            m.modality,
        )
        assert got.provenance is not None and got.provenance.episode_key == m.episode_key
    back = read_export(tmp_path / "rm")
    assert [a.attrs["sampling_weight"] for a in ds] == pytest.approx(
        back.episode_weights, rel=1e-15
    )
    check_provenance(back.episodes, data)


@pytest.mark.parametrize("video", ["lossless", "png"])
def test_lerobot_export_reads_back_exactly(data: dict, tmp_path: Path, video: str) -> None:
    out = tmp_path / "le"
    s = export(data, out, "lerobot", video=video, fps=10)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    if video == "lossless":
        assert (out / "videos/observation.images.front/chunk-000/file-000.mp4").is_file()
    ds = open_dataset(out)
    assert ds.format == "lerobot-v3.0" and len(ds) == s.n_episodes
    for got, want in zip(ds, source_episodes(data), strict=True):
        assert_episode_equal(got, want)
    back = read_export(out)
    mix = plan_mixture(data["target"], {"a": data["a"], "b": data["b"]}, "weighted", WEIGHTS)
    np.testing.assert_array_equal(back.frame_weights, mix.frame_weights())
    np.testing.assert_array_equal(back.episode_weights, mix.episode_weights())
    check_provenance(back.episodes, data)
    import pyarrow.parquet as pq

    stats = json.loads((out / "meta" / "stats.json").read_text())
    rgb = np.concatenate([np.asarray(e.cameras["front"].rgb) for e in source_episodes(data)])
    cam = stats["observation.images.front"]
    np.testing.assert_allclose(np.ravel(cam["mean"]), rgb.reshape(-1, 3).mean(0) / 255, rtol=1e-9)
    np.testing.assert_allclose(np.ravel(cam["std"]), rgb.reshape(-1, 3).std(0) / 255, rtol=1e-9)
    assert cam["count"] == [mix.n_frames] and np.shape(cam["max"]) == (3, 1, 1)
    act = np.concatenate([e.actions for e in source_episodes(data)]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], act.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(stats["action"]["std"], act.std(0), rtol=1e-9)
    np.testing.assert_array_equal(stats["action"]["min"], act.min(0))
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    check_provenance([{k.removeprefix("collage/"): v for k, v in r.items()} for r in rows], data)


def test_lerobot_h264_is_within_the_codecs_loss(data: dict, tmp_path: Path) -> None:
    """yuv420p H.264 at crf 18 is lossy; these synthetic frames (one white pixel on black,
    the worst case for chroma subsampling) stay within a mean error of 8 levels."""
    export(data, tmp_path / "h", "lerobot", video="h264", fps=10)
    for got, want in zip(open_dataset(tmp_path / "h"), source_episodes(data), strict=True):
        assert_episode_equal(got, want, pixels=False)
        err = np.abs(
            np.asarray(got.cameras["front"].rgb, np.int16)
            - np.asarray(want.cameras["front"].rgb, np.int16)
        )
        assert err.mean() < 8, err.mean()


# --------------------------------------------------------------------------- mistakes


def test_existing_out_and_unknown_format_are_one_line_errors(data: dict, tmp_path: Path) -> None:
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(UserError, match="already exists") as err:
        export(data, out, "robomimic")
    assert "\n" not in str(err.value) and (out / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    with pytest.raises(UserError, match=r"format 'zarr': unknown \(choices: robomimic, lerobot"):
        export(data, tmp_path / "z", "zarr")
    with pytest.raises(UserError, match="mixing 'fancy': unknown"):
        export_mixture(data["target"], {}, "fancy", None, tmp_path / "f", "robomimic")
    with pytest.raises(UserError, match="needs a weight per retrieved set; none for b"):
        export_mixture(
            data["target"],
            {"a": data["a"], "b": data["b"]},
            "weighted",
            {"a": 1.0},
            tmp_path / "w",
            "robomimic",
        )
    with pytest.raises(UserError, match="no retrieved set named c"):
        export_mixture(
            data["target"],
            {"a": data["a"]},
            "weighted",
            {"a": 1.0, "c": 1.0},
            tmp_path / "w",
            "robomimic",
        )
    with pytest.raises(UserError, match="pass the prior"):
        export_mixture(data["target"], {}, "prior", None, tmp_path / "p", "lerobot")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def test_a_failure_midway_leaves_nothing(data: dict, tmp_path: Path) -> None:
    """The last set's episode lacks the camera the first one has: the LeRobot writer stops
    there, and neither OUT nor a temporary is left."""
    bare = [
        Episode(
            key=e.key,
            instruction=e.instruction,
            actions=e.actions,
            ee_pos=e.ee_pos,
            low_dim=e.low_dim,
            attrs=e.attrs,
            provenance=e.provenance,
        )
        for e in data["b"]
    ]
    with pytest.raises(UserError, match="has no RGB camera 'front'"):
        export_mixture(
            data["target"],
            {"a": data["a"], "b": Dataset(bare)},
            "weighted",
            WEIGHTS,
            tmp_path / "out",
            "lerobot",
            progress=False,
        )
    assert list(tmp_path.iterdir()) == []


def test_match_table_of_another_set_is_refused(data: dict, tmp_path: Path) -> None:
    wrong = {"a": list(reversed(data["matches"]["a"])), "b": data["matches"]["b"]}
    with pytest.raises(UserError, match="match table's row for it says"):
        export_mixture(
            data["target"],
            {"a": data["a"], "b": data["b"]},
            "weighted",
            WEIGHTS,
            tmp_path / "o",
            "robomimic",
            matches=wrong,
            progress=False,
        )
    with pytest.raises(UserError, match="1 rows for a set of 4 episodes"):
        export_mixture(
            data["target"],
            {"a": data["a"], "b": data["b"]},
            "weighted",
            WEIGHTS,
            tmp_path / "o",
            "robomimic",
            matches={"a": data["matches"]["b"]},
            progress=False,
        )
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- interop


def interop_path(env: str, default: Path) -> Path:
    return Path(os.environ.get(env) or default)


INTEROP = Path(sys.prefix) / "interop"  # `make interop` (the Makefile says why each is apart)


def _built(stamp: str, env: str) -> bool:
    return bool(os.environ.get(env)) or (INTEROP / stamp).exists()


def _why_not(name: str) -> str:
    log = INTEROP / f"{name}.log"
    last = log.read_text().strip().splitlines()[-1:] if log.is_file() else []
    return f"{name} not installed ({last[0] if last else 'run `make interop`'}; {log})"


ROBOMIMIC = interop_path("COLLAGE_ROBOMIMIC_PATH", INTEROP / "robomimic-0.3.0")
ROBOMIMIC_OK = _built(".robomimic-0.3.0", "COLLAGE_ROBOMIMIC_PATH")
LEROBOT_PYTHON = interop_path("COLLAGE_LEROBOT_PYTHON", INTEROP / "lerobot" / "bin" / "python")
LEROBOT_OK = _built(".lerobot-dataset-0.4.4", "COLLAGE_LEROBOT_PYTHON")


def run_check(cmd: list[str], stdin: object, env: dict[str, str] | None = None) -> dict:
    proc = subprocess.run(
        cmd, input=json.dumps(stdin), capture_output=True, text=True, timeout=300, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def method_windows(data: dict, anchors: list[int]) -> dict[int, dict[str, np.ndarray]]:
    """The windows the method reads at these anchors (raw, unnormalised)."""
    st = build_store(
        [data["target"], data["a"], data["b"]], ["ee_pos", "state"], ["front"], 0, progress=False
    )
    out = {}
    for t in anchors:
        ep = st.frame_episode[t]
        obs = np.maximum(t + np.arange(-FS + 1, 1), st.ep_start[ep])
        act = np.minimum(t + np.arange(CHUNK), st.ep_end[ep] - 1)
        out[t] = {
            "low_dim": st.low_dim[obs],
            "actions": st.actions[act],
            "front": st.images["front"][obs],
        }
    return out


@pytest.mark.skipif(not ROBOMIMIC_OK, reason=_why_not("robomimic"))
def test_robomimic_sequence_dataset_reads_the_export(data: dict, tmp_path: Path) -> None:
    export(data, tmp_path / "rm", "robomimic")
    mix = plan_mixture(data["target"], {"a": data["a"], "b": data["b"]}, "weighted", WEIGHTS)
    anchors = [0, 11, 36, 37, 38 + FS, mix.n_frames - 1 - CHUNK]
    env = {**os.environ, "PYTHONPATH": str(ROBOMIMIC)}
    got = run_check(
        [
            sys.executable,
            str(TESTS / "export_robomimic_check.py"),
            str(tmp_path / "rm" / "mixture.hdf5"),
            str(FS),
            str(CHUNK),
            str(N_DRAWS),
            "3",
        ],
        anchors,
        env,
    )
    assert got["len"] == got["n_weights"] == mix.n_frames
    assert got["demos"] == [f"demo_{i}" for i in range(len(mix.episodes))]
    # Sample i of SequenceDataset is the method's window at global frame i.
    for t, want in method_windows(data, anchors).items():
        item = got["items"][str(t)]
        seq_actions = np.asarray(item["actions"], np.float32)
        np.testing.assert_array_equal(seq_actions[FS - 1 : FS - 1 + CHUNK], want["actions"])
        low = np.concatenate([item["ee_pos"], item["state"]], axis=1)[:FS]
        np.testing.assert_array_equal(low.astype(np.float32), want["low_dim"])
        np.testing.assert_array_equal(np.asarray(item["front_image"])[:FS], want["front"])
    exact = mix.episode_weights()
    freq = np.asarray(got["demo_counts"]) / N_DRAWS
    assert got["padding_drawn"] == 0
    assert (np.abs(freq - exact) <= tolerance(exact, N_DRAWS)).all(), (freq, exact)


@pytest.mark.skipif(not LEROBOT_OK, reason=_why_not("lerobot"))
@pytest.mark.parametrize("video", ["png", "lossless"])
def test_lerobot_dataset_reads_the_export(data: dict, tmp_path: Path, video: str) -> None:
    export(data, tmp_path / "le", "lerobot", video=video, fps=10)
    mix = plan_mixture(data["target"], {"a": data["a"], "b": data["b"]}, "weighted", WEIGHTS)
    picks = [0, 37, mix.n_frames - 1]
    got = run_check(
        [
            str(LEROBOT_PYTHON),
            str(TESTS / "export_lerobot_check.py"),
            str(tmp_path / "le"),
            str(N_DRAWS),
            "4",
        ],
        picks,
    )
    assert got["codebase_version"] == "v3.0" and got["fps"] == 10
    assert got["len"] == mix.n_frames and got["num_episodes"] == len(mix.episodes)
    assert got["camera_keys"] == ["observation.images.front"]
    assert got["video_keys"] == ([] if video == "png" else ["observation.images.front"])
    assert got["tasks"] == ["reach the goal"]
    assert {"action", "observation.state", "sampling_weight", "observation.images.front"} <= set(
        got["stats_keys"]
    )
    assert got["weights_dtype"] == "torch.float64"
    np.testing.assert_array_equal(got["weights"], mix.frame_weights())
    np.testing.assert_array_equal(got["episode_weights"], mix.episode_weights())
    frames = np.concatenate([np.asarray(e.actions) for e in source_episodes(data)])
    rgb = np.concatenate([np.asarray(e.cameras["front"].rgb) for e in source_episodes(data)])
    for t in picks:
        item = got["items"][str(t)]
        np.testing.assert_array_equal(np.asarray(item["action"], np.float32), frames[t])
        if video == "png" or got["getitem_error"] is None:
            img = np.asarray(item["observation.images.front"])  # [3, H, W] in [0, 1]
            np.testing.assert_array_equal(
                np.rint(img * 255).astype(np.uint8).transpose(1, 2, 0), rgb[t]
            )
    if video == "png":
        assert got["getitem_error"] is None
    elif got["getitem_error"] is not None:
        # torchvision >= 0.24 has no VideoReader and torchcodec needs a system FFmpeg:
        # LeRobot cannot decode any video in such an environment (the data above it read).
        assert "VideoReader" in got["getitem_error"] or "torchcodec" in got["getitem_error"]
    exact = mix.episode_weights()
    freq = np.asarray(got["episode_counts"]) / N_DRAWS
    assert got["padding_drawn"] == 0
    assert (np.abs(freq - exact) <= tolerance(exact, N_DRAWS)).all(), (freq, exact)


def _lean(d: dict, size: int) -> dict:
    """The fixture's sets as an experiment's retrieve stage stores them for a policy that
    reads no cameras (size 0) or one camera at `size` pixels."""
    from collage.retrieval.materialize import Frames

    cams = tuple(sorted(d["prior"][0].cameras)) if size else ()
    frames = Frames(cams, size)
    out = dict(d)
    for name in ("a", "b"):
        eps = [
            window_episode(d["prior"][m.episode_index], m, FS, CHUNK, "prior.hdf5", frames)
            for m in d["matches"][name]
        ]
        out[name] = Dataset(eps, path=f"{name}.hdf5")
    return out


@pytest.mark.parametrize("size", [0, 8])
def test_lean_sets_export_what_full_sets_export(data: dict, tmp_path: Path, size: int) -> None:
    lean = _lean(data, size)
    assert all(
        not ep.cameras or ep.cameras[c].rgb.shape[1:3] == (size, size)
        for ep in lean["a"]
        for c in ep.cameras
    )
    export(data, tmp_path / "full", "robomimic")
    frames_from = {"a": data["prior"], "b": data["prior"]}
    export(lean, tmp_path / "lean", "robomimic", frames_from=frames_from)
    full_bytes = (tmp_path / "full" / "mixture.hdf5").read_bytes()
    assert (tmp_path / "lean" / "mixture.hdf5").read_bytes() == full_bytes
    export(data, tmp_path / "lr-full", "lerobot", video="png")
    export(lean, tmp_path / "lr-lean", "lerobot", video="png", frames_from=frames_from)
    for p in sorted((tmp_path / "lr-full" / "data").rglob("*.parquet")):
        q = tmp_path / "lr-lean" / p.relative_to(tmp_path / "lr-full")
        assert q.read_bytes() == p.read_bytes()


def test_a_lean_set_without_its_prior_is_a_one_line_error(data: dict, tmp_path: Path) -> None:
    with pytest.raises(UserError, match="stores only the camera frames its policies read"):
        export(_lean(data, 0), tmp_path / "x", "robomimic")
    assert not (tmp_path / "x").exists()
