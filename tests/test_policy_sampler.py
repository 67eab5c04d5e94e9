"""The mixture sampler: modality frequencies follow w, windows are uniform within a set."""

from __future__ import annotations

import numpy as np

from collage.policy.config import TrainDataConfig, TrainRunConfig, model_profile
from collage.policy.sampler import MixtureSampler
from collage.policy.train import assemble
from policy_synth import reach_dataset


def test_empirical_group_frequencies_match_weights() -> None:
    groups = [np.arange(0, 10), np.arange(10, 110), np.arange(110, 113)]
    w = [0.5, 0.3, 0.2]
    s = MixtureSampler(groups, w, seed=0)
    anchors, which = s.sample_with_groups(40_000)
    freq = np.bincount(which, minlength=3) / len(which)
    # 4 standard errors of a binomial proportion at n = 40k is about 0.01.
    np.testing.assert_allclose(freq, w, atol=0.01)
    for f, g in enumerate(groups):
        mine = anchors[which == f]
        assert np.isin(mine, g).all()
        counts = np.bincount(mine - g[0], minlength=len(g)) / len(mine)
        np.testing.assert_allclose(counts, 1 / len(g), atol=0.35 / len(g) + 0.004)


def test_sampler_state_round_trip_repeats_draws() -> None:
    s = MixtureSampler([np.arange(5), np.arange(5, 9)], [1, 3], seed=4)
    s.sample(7)
    state = s.state_dict()
    a = s.sample(50)
    s.load_state_dict(state)
    np.testing.assert_array_equal(s.sample(50), a)


def test_collage_groups_are_retrieved_union_target() -> None:
    target = reach_dataset(2, seed=0, t=5)
    r1 = reach_dataset(3, seed=1, t=4)
    r2 = reach_dataset(1, seed=2, t=7)
    model = model_profile("cpu", text_dim=16)
    run = TrainRunConfig(
        out="x",
        model=model,
        data=TrainDataConfig(
            mode="weighted", target="t", retrieved=("a.hdf5", "b.hdf5"), weight_values=(0.25, 0.75)
        ),
    )
    data = assemble(run, target, [r1, r2], None, progress=False)
    assert data.group_names == ["a", "b"] and data.weights == [0.25, 0.75]
    # Target frames 0..9, r1 frames 10..21, r2 frames 22..28.
    np.testing.assert_array_equal(data.groups[0], np.r_[0:10, 10:22])
    np.testing.assert_array_equal(data.groups[1], np.r_[0:10, 22:29])
    na = TrainRunConfig(
        out="x", model=model, data=TrainDataConfig(mode="union", target="t", retrieved=("a", "b"))
    )
    (union,) = assemble(na, target, [r1, r2], None, progress=False).groups
    np.testing.assert_array_equal(union, np.arange(29))
    mt = TrainRunConfig(
        out="x", model=model, data=TrainDataConfig(mode="prior", target="t", prior="p")
    )
    (both,) = assemble(mt, target, [], r1, progress=False).groups
    np.testing.assert_array_equal(both, np.arange(22))
    bc = TrainRunConfig(out="x", model=model, data=TrainDataConfig(mode="target", target="t"))
    np.testing.assert_array_equal(
        assemble(bc, target, [], None, progress=False).groups[0], np.arange(10)
    )
