"""Everything `collage run` can check before its first stage: task names, output places,
devices, and the user's datasets against one another and against what every method,
encoder and the policy read. Each problem is one line (a `UserError`), or a warning
where the run can still mean something.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

from collage.atomic import check_dir_location
from collage.data.checks import actions_digest
from collage.data.episode import Dataset, Episode
from collage.data.options import format_ranges
from collage.data.summary import ee_pos_note, missing_advice, missing_text
from collage.errors import UserError
from collage.experiment.context import LiberoTarget, RunContext, RunPart, Source
from collage.experiment.fitted import fit_to_data
from collage.experiment.methods import FUSE
from collage.experiment.stages.common import first_episodes
from collage.modalities import MODALITIES, NEEDS, camera_streams

log = logging.getLogger(__name__)


class DataChecks(RunPart):
    """The checks of one run (`validate()`); the datasets they open stay in `ctx.opened`
    for the planner, the LIBERO tasks they match in `ctx.libero`."""

    def __init__(self, ctx: RunContext, run_dir: Path, store_root: Path) -> None:
        super().__init__(ctx)
        self.run_dir = run_dir
        self.store_root = store_root

    def validate(self) -> None:
        """Check what the config alone cannot: task names, the data against what every
        method needs, output locations, the CUDA devices the config names."""
        where = self.cfg.path
        self._check_devices()
        if self.cfg.data.metaworld is not None:
            from collage.envs.metaworld.tasks import canonical_task

            mw = self.cfg.data.metaworld
            for key, names in (("prior_tasks", mw.prior_tasks), ("target_tasks", mw.target_tasks)):
                for name in names:
                    try:
                        canonical_task(name)
                    except UserError as err:
                        raise UserError(f"{where}: [data].{key}: {err}") from None
        check_dir_location(self.run_dir)
        check_dir_location(self.store_root)
        from collage.policy.config import warmup_note

        if note := warmup_note(
            self.cfg.policy.optim, self.cfg.policy.train.steps, "[policy.train].steps"
        ):
            log.warning("%s: [policy.optim]: %s", where, note)
        self._check_demo_count()
        if self.cfg.data.files is not None:
            self._validate_files()

    def _check_demo_count(self) -> None:
        """Leave-one-out needs demos to leave out: offline folds at least 2 target demos,
        the D_target candidate (COLLAGE+T) 2 of its own — 3 when it also runs in folds."""
        n = self.cfg.target_demos
        offline = self.cfg.eval.offline_on
        loo = [m.name for m in self.methods if m.target_candidate]
        need, why = (2, "offline evaluation's leave-one-out folds") if offline else (0, "")
        if loo:  # a fold holds n - 1 demos, and the candidate leaves one of those out
            need = 3 if offline else 2
            why = f"{', '.join(loo)} (D_target scored leave-one-out" + (
                ", inside each offline fold)" if offline else ")"
            )
        if n < need:
            raise UserError(
                f"{self.cfg.path}: [data].target_demos: {n}; {why} need(s) at least {need}"
            )

    def _check_devices(self) -> None:
        """A CUDA device the run would use that is not here: one line now, not a failure
        after the first stages. Ray runs are checked against the cluster's GPUs when
        their stages are placed (the driver may have none)."""
        from collage.devices import require_device

        if self.cfg.run.executor == "ray":
            return
        used = self.modalities()
        if self.cfg.policy.model.visual_features and "visual" not in used:
            used.append("visual")
        require_device(self.cfg.run.device, f"{self.cfg.path}: [run].device")
        for name in used:
            device = self.cfg.features[name].device
            if device != self.cfg.run.device:
                require_device(device, f"{self.cfg.path}: [features.{name}].device")

    def _validate_files(self) -> None:
        """Open the user's datasets as their entries select them (corrupt or unreadable
        files, an unknown task, episode or camera fail here, before the run folder is
        made) and check that they have what the methods and the policy read."""
        from collage.data import open_dataset

        where = self.cfg.path
        for src in (*self.ctx.prior, *self.ctx.targets):
            try:
                self._opened[src.where] = open_dataset(src.path, **src.reader)
            except UserError as err:
                raise UserError(f"{where}: {src.where}: {err}") from None
        fit_to_data(self.ctx)  # unset fuse, methods, obs_keys: what every dataset serves
        files = self.cfg.data.files
        assert files is not None
        priors = self.ctx.prior
        for t in self.ctx.targets:
            target = t.path
            # a prior entry that selects its episodes may share the target's file: the
            # copy check below refuses any target demonstration it still holds
            inside = [
                q.path
                for q in priors
                if not q.selects
                and (
                    target == q.path
                    or q.path in target.parents
                    or (q.path.is_file() and os.path.samefile(q.path, target))
                )
            ]
            if inside:
                raise UserError(
                    f"{where}: {t.where}: {t.entry.path} is inside the prior ({inside[0]}); "
                    "its demonstrations would be retrieved for themselves. Keep targets out "
                    "of the prior's folders, list the prior's files without it, or select "
                    "the prior's other episodes (exclude_tasks or episodes on the prior's "
                    "entry)"
                )
            n = len(self._opened[t.where])
            if n < files.target_demos:
                raise UserError(
                    f"{where}: [data].target_demos: {t.entry.path} has {n} "
                    f"episodes{_as_selected(t)}, the config asks for "
                    f"{files.target_demos}"
                )
        uses_prior = any(not m.mix.target_only for m in self.methods)
        for src in (*priors, *self.ctx.targets):
            ds, path = self._opened[src.where], str(src.path)
            if not len(ds):
                raise UserError(f"{where}: {src.where}: {path} has no episodes")
            if src.key == "targets" or uses_prior:
                self._check_policy_inputs(ds[0], path)
            self._check_needs(ds[0], path)
            if note := ee_pos_note(ds):
                log.warning("%s: %s", path, note)
        self._check_copies()
        self._check_lengths()
        self._check_cameras()
        self._check_prior_matches_targets()
        if self.cfg.eval.env == "libero":
            self._match_libero_tasks()

    def _match_libero_tasks(self) -> None:
        """Each target dataset's LIBERO task (by file name, else instruction) and the frame
        size its policy sees; one line when LIBERO is missing or a target matches none."""
        from collage.envs.libero import match_task, require

        suite = self.cfg.eval.suite
        assert suite is not None
        require()
        model = self.cfg.policy.model
        for src, task in zip(self.ctx.targets, self.cfg.target_tasks, strict=True):
            ep = self._opened[src.where][0]
            try:
                lt = match_task(suite, file=src.entry.path, instruction=ep.instruction)
            except UserError as err:
                raise UserError(f"{self.cfg.path}: {src.where}: {err}") from None
            cams = [c for c in (*model.cameras, *model.visual_cameras) if c in ep.cameras]
            cams = cams or sorted(c for c, cam in ep.cameras.items() if cam.rgb is not None)
            size = int(ep.cameras[cams[0]].rgb.shape[1]) if cams else 128
            self._libero[task] = LiberoTarget(lt.name, ep.instruction, size)

    def _check_copies(self) -> None:
        """A copy of a target demonstration in the prior would be retrieved for itself at
        cost 0: refuse it (the same actions, bit for bit, are the same demonstration),
        naming the key of the prior's entry that leaves it out."""
        files = self.cfg.data.files
        assert files is not None
        wanted: dict[str, str] = {}
        for t in self.ctx.targets:
            ds = self._opened[t.where]
            for i in range(min(len(ds), files.target_demos)):
                wanted[actions_digest(ds[i])] = f"{t.entry.path} episode {ds[i].key!r}"
        for q in self.ctx.prior:
            ds = self._opened[q.where]
            copies = [
                (i, wanted[d]) for i, ep in enumerate(ds) if (d := actions_digest(ep)) in wanted
            ]
            if copies:
                i, twin = copies[0]
                more = f" ({len(copies)} copies in all)" if len(copies) > 1 else ""
                raise UserError(
                    f"{self.cfg.path}: {q.where}: {q.path} episode {ds[i].key!r} is a copy "
                    f"of the target demonstration {twin}{more}; it would be retrieved for "
                    f"itself. {_copy_fix(q, ds, [c for c, _ in copies])}"
                )

    def _targets(self) -> list[tuple[Source, Dataset]]:
        """Each target entry with the demos D_target takes."""
        files = self.cfg.data.files
        assert files is not None
        return [
            (t, first_episodes(self._opened[t.where], files.target_demos)) for t in self.ctx.targets
        ]

    def _check_lengths(self) -> None:
        """Episode lengths against [segment].min_length and the policy's frame_stack: a
        prior no target segment can match (S-DTW, "strap": a match spans at least the
        query's frames) is refused; target demos too short for the history are warned of."""
        where, cfg = self.cfg.path, self.cfg
        stack = cfg.policy.model.frame_stack
        shortest_query = cfg.segment.min_length
        for t, ds in self._targets():
            lengths = ds.lengths()
            shortest_query = min(shortest_query, int(lengths.min()))
            short = [i for i, n in enumerate(lengths) if n < max(2, stack)]
            if short:
                log.warning(
                    "%s: %s: %s: %d of %d demos have fewer than %d frames "
                    "(episode %r: %d); [policy.model].frame_stack = %d repeats a demo's first "
                    "frame to fill the history, and so short a demo has little motion to "
                    "retrieve by",
                    where,
                    t.where,
                    t.entry.path,
                    len(short),
                    len(lengths),
                    max(2, stack),
                    ds[short[0]].key,
                    int(lengths[short[0]]),
                    stack,
                )
        sdtw = [s.name for s in self.sets if MODALITIES[s.modality].retrieval == "sdtw"]
        if not sdtw or cfg.retrieval.pattern != "strap":
            return
        lengths = [(self._opened[q.where].lengths(), q) for q in self.ctx.prior]
        n, q = max(((int(ls.max()), q) for ls, q in lengths), key=lambda nq: nq[0])
        if n >= shortest_query:
            short = sum(int((ls < shortest_query).sum()) for ls, _ in lengths)
            note = (
                f"[data].prior: {short} of {sum(len(ls) for ls, _ in lengths)} episodes "
                f"are shorter than every target segment ({shortest_query} frames or more: "
                f"[segment].min_length = {cfg.segment.min_length}, capped by the shortest "
                f"target demo); S-DTW retrieval ({', '.join(sdtw)}) leaves them out"
            )
            if short and note not in self.ctx.notes:
                self.ctx.notes.append(note)
            return
        raise UserError(
            f"{where}: {q.where}: {q.path}: its longest episode has {n} frame(s), fewer "
            f"than every target segment ({shortest_query} or more: [segment].min_length = "
            f"{cfg.segment.min_length}), so S-DTW retrieval ({', '.join(sdtw)}) can match "
            "nothing; use a prior of longer episodes, a smaller min_length, or "
            '[retrieval].pattern = "symmetric"'
        )

    def _check_cameras(self) -> None:
        """The cameras each image modality averages, prior against targets: a camera the
        config names must be in every dataset; different default sets are warned of."""
        where = self.cfg.path
        for name in self.modalities():
            need = next((n for n in MODALITIES[name].needs if n in ("rgb", "depth")), None)
            if need is None:
                continue
            chosen = self.cfg.features[name].cameras
            options = self._encoding(name)["options"]
            seen: dict[str, tuple[str, list[str]]] = {}
            for src in [*self.ctx.prior, *(t for t, _ in self._targets())]:
                ep = self._opened[src.where][0]
                has = sorted(c for c in ep.cameras if NEEDS[need].check(ep, [c], options))
                if missing := [c for c in chosen if c not in has]:
                    raise UserError(
                        f"{where}: [features.{name}].cameras: {src.path} (in {src.where}): "
                        f"episode {ep.key!r} has no camera {missing[0]!r} with "
                        f"{NEEDS[need].text} (has: {', '.join(has) or 'none'}"
                        f"{_mapped(src)})"
                    )
                seen[src.where] = (src.path.name, list(chosen) or has)
            if len({tuple(c) for _, c in seen.values()}) > 1:
                sets = "; ".join(f"{n}: {', '.join(c)}" for n, c in seen.values())
                log.warning(
                    "%s: the %s modality averages different cameras in the prior and the "
                    "targets (%s); their embeddings compare different views. Set "
                    "[features.%s].cameras to the cameras to compare (an entry's camera_map "
                    "gives a dataset's camera the run's name)",
                    where,
                    name,
                    sets,
                    name,
                )

    def _check_prior_matches_targets(self) -> None:
        """Absent files first (LeRobot), then every prior dataset against every target:
        action dimension, the policy's low-dim keys and cameras, fps where recorded. A
        mismatch the methods cannot train through is one line naming both; otherwise (no
        method trains on or embeds prior actions, frames resized by image_size, another
        fps) a warning."""
        model = self.cfg.policy.model
        for src in (*self.ctx.prior, *self.ctx.targets):  # a stage would fail on them
            if absent := missing_text(self._opened[src.where]):
                advice = missing_advice(
                    self._opened[src.where],
                    skip="skip_missing = true on the entry",
                    cameras="[data].cameras (or the entry's cameras)",
                )
                raise UserError(f"{self.cfg.path}: {src.where}: {src.path}: {absent}; {advice}")
        strict = any(not m.mix.target_only for m in self.methods) or "br" in self.modalities()
        for t in self.ctx.targets:
            tds = self._opened[t.where]
            for q in self.ctx.prior:
                qds = self._opened[q.where]
                hard, soft = _mismatches(qds, tds, model.obs_keys, model.cameras, model.image_size)
                both = f"{q.where} {q.entry.path} and {t.where} {t.entry.path}"
                if hard and strict:
                    raise UserError(
                        f"{self.cfg.path}: {both} do not match: {'; '.join(hard)} (prior vs target)"
                    )
                for text in (hard if not strict else []) + soft:
                    log.warning("%s: %s: %s (prior vs target)", self.cfg.path, both, text)

    def _check_needs(self, ep: Episode, path: str) -> None:
        """Each modality a method uses against what the data carries; one line that names
        the fix when it does not."""
        for name in self.modalities():
            need = self.ctx.unmet(name, ep)
            if need is not None:
                self._check_chosen_cameras(name, ep, path)  # a named camera not there
                users = [m for m in self.methods if name in m.modalities(self.cfg.run.fuse)]
                names = ", ".join(m.name for m in users)
                fix = f"drop {names} from [run].methods"
                if any(m.sets == FUSE for m in users):
                    fix = (
                        f"set [run].fuse to the modalities the data has (now "
                        f"{list(self.cfg.run.fuse)}), or {fix}"
                    )
                raise UserError(
                    f"{self.cfg.path}: [run].methods: {names} use(s) the {name} modality, "
                    f"which needs {need.text}; {path} has none (cameras: "
                    f"{camera_streams(ep)}); {fix}"
                )

    def _check_chosen_cameras(self, name: str, ep: Episode, path: str) -> None:
        """`[features.<name>].cameras` naming a camera the episode lacks is that key's
        mistake, not the methods' (the data may well have the frames, elsewhere)."""
        if missing := [c for c in self.cfg.features[name].cameras if c not in ep.cameras]:
            raise UserError(
                f"{self.cfg.path}: [features.{name}].cameras: {path}: episode {ep.key!r} has "
                f"no camera {missing[0]!r} (has: {', '.join(sorted(ep.cameras)) or 'none'})"
            )

    def _check_policy_inputs(self, ep: Episode, path: str) -> None:
        from collage.policy.windows import episode_lowdim

        model = self.cfg.policy.model
        where = self.cfg.path
        try:
            episode_lowdim(ep, model.obs_keys, path)
        except UserError as err:
            raise UserError(f"{where}: [policy.model].obs_keys: {err}") from None
        for key, cams in (("cameras", model.cameras), ("visual_cameras", model.visual_cameras)):
            for cam in cams:
                if cam not in ep.cameras:
                    raise UserError(
                        f"{where}: [policy.model].{key}: {path}: episode {ep.key!r} has no "
                        f"camera {cam!r} (has: {', '.join(sorted(ep.cameras)) or 'none'})"
                    )


def _mismatches(
    prior: Dataset,
    target: Dataset,
    obs_keys: Sequence[str],
    cameras: Sequence[str],
    image_size: int,
) -> tuple[list[str], list[str]]:
    """(what training on both cannot bridge, what it can) between two datasets' first
    episodes: shapes only, no pixels are read."""
    p, t = prior[0], target[0]
    hard, soft = [], []
    pa, ta = p.actions.shape[1:], t.actions.shape[1:]
    if pa != ta:
        hard.append(f"actions are {_dims(pa)} vs {_dims(ta)}")
    for key in obs_keys:
        shapes = [
            ep.ee_pos.shape[1:]
            if key == "ee_pos"
            else (ep.low_dim[key].shape[1:] if key in ep.low_dim else None)
            for ep in (p, t)
        ]
        if shapes[0] != shapes[1]:
            hard.append(
                f"obs key {key!r} is "
                + " vs ".join("absent" if s is None else _dims(s) for s in shapes)
            )
    for cam in cameras:
        sizes = [
            tuple(ep.cameras[cam].rgb.shape[1:3])
            if cam in ep.cameras and ep.cameras[cam].rgb is not None
            else None
            for ep in (p, t)
        ]
        if sizes[0] == sizes[1]:
            continue
        text = f"camera {cam!r} is " + " vs ".join(
            "absent" if s is None else "x".join(map(str, s)) for s in sizes
        )
        (soft if image_size and None not in sizes else hard).append(
            text + (f" (both resized to {image_size}x{image_size})" if image_size else "")
        )
    pf, tf = prior.meta.get("fps"), target.meta.get("fps")
    if pf and tf and abs(float(pf) - float(tf)) > 1e-6:
        soft.append(
            f"recorded at {float(pf):g} vs {float(tf):g} fps (an action chunk or a "
            "retrieved segment spans different times)"
        )
    return hard, soft


def _dims(shape: Sequence[int]) -> str:
    return "x".join(map(str, shape)) + "-d" if shape else "scalar"


def _as_selected(src: Source) -> str:
    return f" as {src.where} selects them" if src.selects else ""


def _mapped(src: Source) -> str:
    names = src.entry.camera_map
    return "; camera_map: " + ", ".join(f"{k} = {v!r}" for k, v in names.items()) if names else ""


def _copy_fix(q: Source, ds: Dataset, copies: Sequence[int]) -> str:
    """The key of the prior's entry that removes the copies: their task where they share
    one, else (an entry that selects nothing yet) the episodes to keep."""
    fixes = []
    tasks = {ds[i].task for i in copies}
    if len(tasks) == 1 and (task := tasks.pop()):
        fixes.append(f'exclude_tasks = ["{task}"] (every episode of that task)')
    if not q.selects and ds.format != "lerobot":  # positions are what `episodes` counts
        others = [i for i in range(len(ds)) if i not in set(copies)]
        if others:
            fixes.append(f'episodes = "{format_ranges(others).replace(" ", "")}" (the others)')
    if not fixes:
        fixes.append("episodes or exclude_tasks leaving them out")
    return (
        f"Remove the target's demonstrations from the prior: set "
        f'{" or ".join(fixes)} on {q.where}, written {{ path = "{q.entry.path}", ... }}'
    )
