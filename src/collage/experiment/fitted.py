"""Defaults fitted to the data: what a run on user files takes for the keys of
`collage.experiment.config.FITTED` that its config leaves unset.

The shipped defaults are the paper's (four fused modalities, a policy reading `state`),
and most real datasets lack part of it: Bridge has no depth, a robomimic file no `state`
key. Unset, these keys take what every dataset of the run serves, and each choice is one
note (`RunContext.notes`) that the dry run and the run's summary print, naming what was
left out and why. A key the config sets is never changed: the checks hold it to the data
as written, and a value the data cannot serve stays an error.

- `[run].fuse`: the default's modalities whose needs (`collage.modalities.NEEDS`) the
  first episode of every dataset meets;
- `[run].methods`: the default's methods whose modalities are all served (NA-Fusion and
  COLLAGE while one fused modality is);
- `[policy.model].obs_keys`: `state` where every dataset has it alike (today's default,
  so such a run's stage keys do not move), else the low-dimensional keys every dataset
  shares with the same shape, `ee_pos` first where no dataset derives it from a state.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from collage.data.episode import Episode
from collage.experiment.context import RunContext, Source
from collage.experiment.methods import FUSE, METHODS


def fit_to_data(ctx: RunContext) -> None:
    """Replace `ctx.cfg` by the config with its unset data-dependent keys fitted to the
    opened datasets (`ctx.opened`), and add a note per fitted key."""
    cfg = ctx.cfg
    if cfg.data.files is None or not cfg.unset:
        return
    firsts = [
        (src, ctx.opened[src.where][0])
        for src in (*ctx.prior, *ctx.targets)
        if len(ctx.opened[src.where])
    ]
    if not firsts:  # the checks say which dataset is empty
        return
    run, model = cfg.run, cfg.policy.model
    fuse, methods, obs_keys = run.fuse, run.methods, model.obs_keys
    if "run.fuse" in cfg.unset:
        fuse, missed = _served(ctx, run.fuse, firsts)
        fuse_note = _note("[run].fuse", fuse, missed)
        fuse = fuse or run.fuse  # none served: explicit methods meet the checks' line
    if "run.methods" in cfg.unset:
        methods, missed = _methods(ctx, run.methods, fuse, firsts)
        ctx.notes.append(_note("[run].methods", methods, missed))
    if "run.fuse" in cfg.unset and any(METHODS[m].sets == FUSE for m in methods):
        ctx.notes.insert(0, fuse_note)  # (said only where a method fuses)
    if "policy.model.obs_keys" in cfg.unset:
        shared, why = _obs_keys(ctx, model.obs_keys, firsts)
        if shared:
            obs_keys = shared
            ctx.notes.append(f"[policy.model].obs_keys (unset): {', '.join(shared)} ({why})")
    ctx.refit(
        dataclasses.replace(
            cfg,
            unset=frozenset(),  # fitted: a second validate() changes and says nothing
            run=dataclasses.replace(run, fuse=fuse, methods=methods),
            policy=dataclasses.replace(
                cfg.policy, model=dataclasses.replace(model, obs_keys=obs_keys)
            ),
        )
    )


def _note(key: str, kept: Sequence[str], missed: Sequence[str]) -> str:
    text = f"{key} (unset): {', '.join(kept) or 'none'}"
    return text + (f"; left out {'; '.join(missed)}" if missed else "")


def _unserved(ctx: RunContext, modality: str, firsts: Sequence[tuple[Source, Episode]]) -> str:
    """Why the data does not serve `modality` ("" when every dataset does)."""
    for src, ep in firsts:
        if (need := ctx.unmet(modality, ep)) is not None:
            return f"{modality} (needs {need.text}; {src.path} has none)"
    return ""


def _served(
    ctx: RunContext, modalities: Sequence[str], firsts: Sequence[tuple[Source, Episode]]
) -> tuple[tuple[str, ...], list[str]]:
    """(the modalities every dataset serves, why each other one is left out)."""
    why = {m: _unserved(ctx, m, firsts) for m in modalities}
    return tuple(m for m in modalities if not why[m]), [w for w in why.values() if w]


def _methods(
    ctx: RunContext,
    names: Sequence[str],
    fuse: Sequence[str],
    firsts: Sequence[tuple[Source, Episode]],
) -> tuple[tuple[str, ...], list[str]]:
    """(the methods whose modalities the data serves, why each other one is left out)."""
    kept, missed = [], []
    served_fuse = _served(ctx, fuse, firsts)[0]
    for name in names:
        method = METHODS[name]
        if method.sets == FUSE and not served_fuse:
            missed.append(f"{name} (the data serves no fused modality)")
            continue
        why = next((w for m in method.modalities(fuse) if (w := _unserved(ctx, m, firsts))), "")
        if why:
            missed.append(f"{name} (its modality {why})")
        else:
            kept.append(name)
    return tuple(kept), missed


def _obs_keys(
    ctx: RunContext, default: Sequence[str], firsts: Sequence[tuple[Source, Episode]]
) -> tuple[tuple[str, ...], str]:
    """(the policy's low-dimensional keys, why) — () when the datasets share none."""
    shapes = [_lowdim_shapes(ctx, src, ep) for src, ep in firsts]
    shared = [k for k in shapes[0] if all(s.get(k) == shapes[0][k] for s in shapes[1:])]
    if all(k in shared for k in default):
        return tuple(default), "the default; every dataset has it"
    if not shared:  # a state-derived ee_pos repeats nothing when the state is not shared
        shapes = [_lowdim_shapes(ctx, src, ep, derived=True) for src, ep in firsts]
        shared = [k for k in shapes[0] if all(s.get(k) == shapes[0][k] for s in shapes[1:])]
    absent = [
        f"{src.path} has no {k!r}"
        for (src, _), own in zip(firsts, shapes, strict=True)
        for k in default
        if k not in own
    ]
    lacking = absent[0] if absent else f"{', '.join(default)} differs in shape between datasets"
    return tuple(shared), f"the low-dimensional keys every dataset shares; {lacking}"


def _lowdim_shapes(
    ctx: RunContext, src: Source, ep: Episode, *, derived: bool = False
) -> dict[str, tuple[int, ...]]:
    """Each low-dimensional key of `ep` with its per-frame shape, `ee_pos` first unless
    the dataset derives it from a state (then it would repeat that state's entries) and
    `derived` is not asked for."""
    out: dict[str, tuple[int, ...]] = {}
    if derived or not (ctx.opened[src.where].meta.get("ee_pos") or {}).get("from_state"):
        out["ee_pos"] = tuple(ep.ee_pos.shape[1:])
    out |= {k: tuple(v.shape[1:]) for k, v in sorted(ep.low_dim.items())}
    return out
