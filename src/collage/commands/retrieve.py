"""`collage segment`, `collage retrieve` and `collage bench sdtw` (docs/retrieval.md)."""

from __future__ import annotations

import json
import logging
from typing import Any

import click

from collage.commands.encoder_options import encoder_options
from collage.commands.quiet import quiet_option
from collage.commands.reader_options import reader_options
from collage.commands.settings_options import field_option, settings_options

log = logging.getLogger(__name__)

# Choices come from the registries (collage.modalities, collage.retrieval.kinds), and
# defaults from the option dataclasses, so the command and the experiment agree.
from collage.modalities import MODALITIES  # noqa: E402
from collage.policy.config import ModelConfig  # noqa: E402
from collage.retrieval.kinds import RETRIEVAL_KINDS, RetrievalOptions, backend_for  # noqa: E402
from collage.retrieval.segment import SegmentParams  # noqa: E402

_segment_options = settings_options(SegmentParams, "segment")


def _segment_params(values: dict[str, Any]) -> SegmentParams:
    from collage.settings import validate

    return validate(SegmentParams, values, "segment: option")  # the [segment] checks


_WINDOW_HELP = "The retrieved set (--retrieved) is padded for a policy with this value."

# `bench sdtw` shares the retrieval option: pruning is exact, it only changes the time.
PRUNE_DIMS_OPTION = field_option(
    RetrievalOptions,
    "prune_dims",
    help_extra=("In the benchmark its build time counts in the engine's time."),
)


@click.command("segment")
@click.argument("target", type=click.Path())
@_segment_options
@click.option("--json", "as_json", is_flag=True, help="One JSON object: episode key → bounds.")
@quiet_option
@reader_options
def segment_command(target: str, segment: dict[str, Any], as_json: bool, reader: Any) -> None:
    """Split every demo of TARGET into sub-trajectories at end-effector pauses."""
    from collage.data import ee_pos_note, open_dataset
    from collage.retrieval.segment import segment_episodes

    ds = open_dataset(target, reader)
    if (note := ee_pos_note(ds)) is not None:
        log.warning("%s: %s", target, note)
    segs = segment_episodes([ep.ee_pos for ep in ds], _segment_params(segment))
    keys = [ds[i].key for i in range(len(ds))]
    by_key: dict[str, list[list[int]]] = {k: [] for k in keys}
    for s in segs:
        by_key[keys[s.episode]].append([s.start, s.end])
    if as_json:
        click.echo(json.dumps(by_key))
        return
    for key, bounds in by_key.items():
        click.echo(f"{key}: " + " ".join(f"{s}-{e}" for s, e in bounds))
    click.echo(f"{len(segs)} segments in {len(keys)} episodes")


def _encoder(
    modality: str,
    encoder_name: str | None,
    sets: tuple[str, ...],
    model: str | None,
    cache: str,
) -> Any:
    from collage.commands.embed import build_encoder
    from collage.errors import UserError
    from collage.features import load_encoder

    family = MODALITIES[modality].family
    if model:
        encoder = load_encoder(model)
        if encoder.family != family:
            raise UserError(f"--model {model}: a {encoder.family} encoder, not {family}")
    else:
        encoder = build_encoder(modality, encoder_name, sets)
    if getattr(encoder, "trainable", False) and not getattr(encoder, "ready", True):
        raise UserError(
            f"--encoder {encoder.name}: must be trained on the prior first; run `collage embed "
            f"PRIOR --modality {modality} --encoder {encoder.name} --cache {cache} --model "
            "FILE` and pass --model FILE"
        )
    return encoder


def _budget(budget: int | None, budget_from: str | None) -> int:
    from collage.errors import UserError
    from collage.retrieval.matches import read_matches

    if budget is not None and budget_from is not None:
        raise UserError("--budget and --budget-from: give one, not both")
    if budget is not None:
        return budget
    if budget_from is None:
        raise UserError(
            "--retrieval language: needs --budget N or --budget-from MATCHES "
            "(the visual modality's matches table)"
        )
    return sum(m.length for m in read_matches(budget_from))


@click.command("retrieve")
@click.option("--prior", required=True, type=click.Path(), help="Prior dataset.")
@click.option("--target", required=True, type=click.Path(), help="Target demonstrations.")
@encoder_options
@click.option(
    "--model",
    default=None,
    type=click.Path(dir_okay=False),
    help="A trained encoder saved by `collage embed --model` (BR/FR, flow-ae).",
)
@click.option(
    "--retrieval",
    "kind",
    default=None,
    type=click.Choice(list(RETRIEVAL_KINDS)),
    help="Retrieval kind (default: the modality's): "
    + "; ".join(f"{k.name}: {k.description}" for k in RETRIEVAL_KINDS.values())
    + ".",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(dir_okay=False),
    help="Matches table to write (parquet).",
)
@click.option(
    "--retrieved",
    default=None,
    type=click.Path(dir_okay=False),
    help="Also write the retrieved set here (robomimic HDF5, padded windows).",
)
@_segment_options
@click.option(
    "--budget", default=None, type=click.IntRange(min=1), help="Language: frames to retrieve."
)
@click.option(
    "--budget-from",
    default=None,
    type=click.Path(dir_okay=False),
    help="Language: take the budget from this matches table (its total frames).",
)
@field_option(ModelConfig, "frame_stack", help_extra=_WINDOW_HELP)
@field_option(ModelConfig, "action_chunk", help_extra=_WINDOW_HELP)
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="S-DTW device: cpu (numba) or a torch device (cuda, cuda:1, ...).",
)
@settings_options(RetrievalOptions, "options")
@click.option("--batch-size", default=64, show_default=True, type=click.IntRange(min=1))
@click.option("--overwrite", is_flag=True, help="Replace existing output files.")
@quiet_option
@reader_options
def retrieve_command(
    prior: str,
    target: str,
    modality: str,
    encoder_name: str | None,
    model: str | None,
    sets: tuple[str, ...],
    embed_cameras: tuple[str, ...],
    kind: str | None,
    cache: str,
    out: str,
    retrieved: str | None,
    segment: dict[str, Any],
    budget: int | None,
    budget_from: str | None,
    frame_stack: int,
    action_chunk: int,
    device: str,
    options: dict[str, Any],
    batch_size: int,
    overwrite: bool,
    quiet: bool,
    reader: Any,
) -> None:
    """Retrieve prior data for the TARGET demos with one feature modality.
    \f
    (Long only by its signature: one parameter per command-line option.)"""
    from collage.atomic import check_dir_location, check_output
    from collage.data import open_dataset
    from collage.devices import require_device
    from collage.errors import UserError
    from collage.features import embed_dataset
    from collage.retrieval.kinds import RetrievalInputs, retrieve
    from collage.settings import validate

    require_device(device, "--device")  # before anything is read
    for path in (out, retrieved):
        if path:
            check_output(path, overwrite=overwrite)
    check_dir_location(cache)
    progress = not quiet
    cams = list(embed_cameras) or None
    kind = kind or MODALITIES[modality].retrieval
    spec = RETRIEVAL_KINDS[kind]
    # Every option checked by the one config checker, before the (possibly long) embedding.
    checked = validate(RetrievalOptions, options, "retrieve: option")
    # the windows of the retrieved set: the policy's bounds ([policy.model])
    validate(ModelConfig, {"frame_stack": frame_stack, "action_chunk": action_chunk}, "retrieve")
    seg_params = _segment_params(segment)
    n_frames = _budget(budget, budget_from) if spec.needs_budget else 0
    prior_ds = open_dataset(prior, reader)
    target_ds = open_dataset(target, reader)
    encoder = _encoder(modality, encoder_name, sets, model, cache)
    if bool(encoder.per_episode) != spec.per_episode:
        raise UserError(
            f"--retrieval {kind}: {encoder.name} embeds "
            f"{'instructions' if encoder.per_episode else 'frames'}; choose a "
            f"{'frame' if encoder.per_episode else 'language'} retrieval or "
            "another encoder"
        )
    from collage.commands.embed import check_embeddable

    for ds, where in ((prior_ds, prior), (target_ds, target)):  # before either is embedded
        check_embeddable(ds, modality, encoder, cams, where)
    prior_emb, target_emb = (
        embed_dataset(ds, encoder, cache, batch_size=batch_size, cameras=cams, progress=progress)
        for ds in (prior_ds, target_ds)
    )
    segments = (
        _target_segments(target_ds, target_emb, seg_params, target, cache)
        if spec.needs_segments
        else []
    )
    notes: list[str] = []
    matches = retrieve(
        kind,
        RetrievalInputs(
            target=target_emb,
            prior=prior_emb,
            prior_lengths=[int(n) for n in prior_ds.lengths()],
            segments=segments,
            budget=n_frames,
            modality=modality,
            prior_dataset=prior_ds.path,  # absolute: the table says which prior it indexes
            backend=backend_for(device),
            device=device,
            progress=progress,
        ),
        checked,
        notes,
    )
    _write_outputs(matches, prior_ds, out, retrieved, frame_stack, action_chunk, overwrite)
    click.echo(
        f"{out}: {len(matches)} matches ({kind}, {modality}, "
        f"{sum(m.length for m in matches)} frames)"
    )
    if retrieved:
        click.echo(f"{retrieved}: retrieved set, {len(matches)} windows")
    for note in notes:  # the fallbacks the retrieval took
        click.echo(f"note: {note}")


def _target_segments(
    target_ds: Any, target_emb: Any, seg_params: Any, target: str, cache: str
) -> list[Any]:
    """The target demos' sub-trajectories (by end-effector pauses), in embedding order."""
    from collage.data import ee_pos_note
    from collage.errors import UserError
    from collage.retrieval.segment import segment_episodes

    episodes = list(target_ds)
    if tuple(ep.key for ep in episodes) != tuple(target_emb.episode_keys):
        raise UserError(f"{cache}: target embeddings do not list the target's episodes in order")
    if (note := ee_pos_note(target_ds)) is not None:
        log.warning("%s: %s", target, note)
    return segment_episodes([ep.ee_pos for ep in episodes], seg_params)


def _write_outputs(
    matches: list[Any],
    prior_ds: Any,
    out: str,
    retrieved: str | None,
    frame_stack: int,
    action_chunk: int,
    overwrite: bool,
) -> None:
    """The matches table and the retrieved set belong together: both are written under
    temporary names and renamed only when both are complete, the table last."""
    from collage.atomic import atomic_files
    from collage.retrieval.matches import write_matches
    from collage.retrieval.materialize import write_retrieved_set

    outputs = [retrieved, out] if retrieved else [out]
    with atomic_files(outputs, overwrite=overwrite) as tmps:
        if retrieved:
            write_retrieved_set(
                tmps[0],
                matches,
                prior_ds,
                frame_stack=frame_stack,
                action_chunk=action_chunk,
                overwrite=True,
                env_meta=prior_ds.meta.get("env_args"),
            )
        write_matches(tmps[-1], matches, overwrite=True)


@click.group("bench")
def bench_group() -> None:
    """Speed benchmarks."""


@bench_group.command("sdtw")
@click.option("--episodes", default=4500, show_default=True, type=click.IntRange(min=1))
@click.option("--mean-len", default=200, show_default=True, type=click.IntRange(min=4))
@click.option("--dim", default=768, show_default=True, type=click.IntRange(min=1))
@click.option("--queries", default=20, show_default=True, type=click.IntRange(min=1))
@click.option("--query-len", default=50, show_default=True, type=click.IntRange(min=2))
@click.option(
    "--reference-queries",
    default=2,
    show_default=True,
    type=click.IntRange(min=1),
    help="Queries the slow per-pair reference runs on (its time is per query).",
)
@click.option("--k", "k", default=5, show_default=True, type=click.IntRange(min=1))
@click.option(
    "--pattern", default="strap", show_default=True, type=click.Choice(["strap", "symmetric"])
)
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="cpu (numba) or a torch device for the engine.",
)
@PRUNE_DIMS_OPTION
@click.option(
    "--workdir",
    default=None,
    type=click.Path(file_okay=False),
    help="Where the temporary memory-mapped prior goes (default: the temp dir).",
)
@click.option(
    "--tasks",
    default=90,
    show_default=True,
    type=click.IntRange(min=1),
    help="Tasks of the clustered prior (each a smooth path in embedding space).",
)
@click.option("--iid", is_flag=True, help="I.i.d. Gaussian frames instead of task paths.")
@click.option(
    "--prior",
    "prior_store",
    default=None,
    type=click.Path(file_okay=False),
    help="A real embedding store (an embed stage's folder) as the prior instead of the "
    "synthetic one (--episodes, --mean-len, --dim, --tasks and --iid then do not apply).",
)
@click.option(
    "--query-store",
    default=None,
    type=click.Path(file_okay=False),
    help="With --prior: the store the queries are cut from, e.g. the target demos' "
    "(default: the prior itself).",
)
@click.option(
    "--shards",
    default=1,
    show_default=True,
    type=click.IntRange(min=1),
    help="Also search the prior cut into this many stores (episode ranges), merge their "
    "top-K and compare with the single store's.",
)
@click.option(
    "--keep-prior",
    default=None,
    type=click.Path(file_okay=False),
    help="Write the synthetic prior's store here and keep it; a later run with the same "
    "prior options reuses it instead of writing it again.",
)
@click.option("--json", "as_json", is_flag=True, help="One JSON object.")
@quiet_option
def bench_sdtw_command(
    episodes: int,
    mean_len: int,
    dim: int,
    queries: int,
    query_len: int,
    reference_queries: int,
    k: int,
    pattern: str,
    device: str,
    prune_dims: int | None,
    workdir: str | None,
    tasks: int,
    iid: bool,
    prior_store: str | None,
    query_store: str | None,
    shards: int,
    keep_prior: str | None,
    as_json: bool,
    quiet: bool,
) -> None:
    """Engine vs the per-pair float64 reference on a memory-mapped prior: a synthetic one,
    or a real embedding store (--prior)."""
    from collage.errors import UserError
    from collage.retrieval.bench import BenchConfig, as_dict, run_bench

    if prior_store is None and mean_len * 4 // 5 < query_len * 6 // 5:
        raise UserError("--query-len: queries must be shorter than 2/3 of --mean-len")
    if prior_store is None and query_store is not None:
        raise UserError("--query-store: only with --prior (a real store)")
    if prior_store is not None and iid:
        raise UserError("--iid: the synthetic prior's option; --prior reads a real store")
    if prior_store is not None and keep_prior is not None:
        raise UserError("--keep-prior: the synthetic prior's option; --prior reads a real store")
    cfg = BenchConfig(
        episodes=episodes,
        mean_len=mean_len,
        dim=dim,
        queries=queries,
        query_len=query_len,
        reference_queries=reference_queries,
        k=k,
        pattern=pattern,
        backend=backend_for(device),
        device=device,
        prune_dims=prune_dims,
        tasks=tasks,
        iid=iid,
        prior=prior_store,
        query_store=query_store,
        shards=shards,
        keep_prior=keep_prior,
    )
    r = run_bench(cfg, workdir, progress=not quiet and not as_json)
    if as_json:
        click.echo(json.dumps(as_dict(r)))
        return
    click.echo(
        f"prior: {r.episodes} episodes, {r.frames} frames x {r.dim} {r.prior_dtype} "
        f"({r.prior_bytes / 2**30:.2f} GiB memmap); top-{r.k}"
    )
    click.echo(
        f"engine:    {r.engine_s_per_query:.3f} s per query ({r.queries} queries; "
        f"{r.engine_cpu_s_per_query:.3f} CPU-s per query over all threads)"
    )
    click.echo(
        f"reference: {r.reference_s_per_query:.3f} s per query "
        f"(per-pair float64 over every episode, on the first {r.reference_queries} "
        "queries only)"
    )
    click.echo(f"speedup:   {r.speedup:.1f}x; top-k equal on those queries: {r.topk_equal}")
    click.echo(
        f"floor:     {r.floor_s_per_query:.3f} s per query (full-prior float32 GEMM at "
        f"{r.gemm_gflops:.0f} GFLOP/s, measured here); engine / floor = {r.floor_ratio:.2f}"
    )
    if r.projection_s:
        click.echo(
            f"pruning projection: built once in {r.projection_s:.2f} s (not in the engine's "
            f"time); counted in: engine / floor = {r.floor_ratio_with_projection:.2f}"
        )
    if r.shards > 1:
        click.echo(
            f"shards:    {r.shards} stores, {r.shards_s_per_query:.3f} s per query; "
            f"merged top-k equal to the single store's: {r.shards_equal}"
        )
    if r.peak_rss_bytes:
        click.echo(f"peak RSS:  {r.peak_rss_bytes / 2**30:.2f} GiB (the engine's search)")


commands: list[click.Command] = [segment_command, retrieve_command, bench_group]
