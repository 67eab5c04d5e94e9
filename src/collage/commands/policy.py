"""`collage weigh` (reference policies → modality weights) and `collage train` (final policy)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import click

from collage.commands.quiet import quiet_option
from collage.commands.reader_options import reader_options
from collage.commands.settings_options import settings_options
from collage.errors import UserError
from collage.policy.config import PROFILES, ReferenceConfig, TrainConfig, unified_document
from collage.policy.mixing import MIXINGS
from collage.settings import SET_HELP, apply_overrides

PROFILE_HELP = (
    "Model size: paper (the paper's transformer) or cpu (a smaller one for CPU runs); "
    "overrides the config's profile.  [default: paper]"
)

log = logging.getLogger(__name__)


def _read_toml(path: str) -> dict[str, Any]:
    import tomllib

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: no such config file")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML ({err})") from err


def _resolve(base: Path, value: str) -> str:
    """A path from a config file, relative to that file's folder."""
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else base / p)


def _check_new_output(path: Path, what: str) -> None:
    from collage.atomic import check_output

    if path.exists() and not path.is_dir():
        raise UserError(f"{path}: already exists (refusing to overwrite the {what})")
    check_output(path)


@click.command("weigh")
@click.option(
    "--retrieved",
    "retrieved",
    multiple=True,
    required=True,
    type=click.Path(),
    help="A retrieved set (one per modality); repeatable, or "
    "followed by more paths: --retrieved A B C.",
)
@click.argument("more_retrieved", nargs=-1, type=click.Path())
@click.option("--target", required=True, type=click.Path(), help="The target demonstrations.")
@click.option("--out", required=True, type=click.Path(), help="Weights JSON to write.")
@click.option(
    "--config",
    "config_path",
    type=click.Path(),
    help="TOML with [policy] (profile, [policy.model], [policy.optim]) and [weighting], "
    "as in an experiment config; [model], [optim] and profile at the top also work.",
)
@click.option(
    "--name",
    "names",
    multiple=True,
    help="Modality name for each retrieved set, in order (default: file stems).",
)
@click.option("--profile", type=click.Choice(list(PROFILES)), default=None, help=PROFILE_HELP)
@settings_options(ReferenceConfig, "weighting", override=True, exclude=("score_epochs",))
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="TABLE.KEY=VALUE",
    help=SET_HELP.format(root="the --config file", example="model.embed_dim=64"),
)
@click.option(
    "--text-encoder",
    default="language",
    show_default=True,
    help="collage.features encoder for instructions.",
)
@reader_options
@click.option(
    "--target-features",
    type=click.Path(),
    default=None,
    help="Embedding-store folder of the target (model.visual_features).",
)
@click.option(
    "--prior-features",
    type=click.Path(),
    default=None,
    help="Embedding-store folder of the prior the sets were retrieved from.",
)
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="Where the reference policies train: cpu or cuda[:N].",
)
@quiet_option
def weigh(
    retrieved: tuple[str, ...],
    more_retrieved: tuple[str, ...],
    target: str,
    out: str,
    config_path: str | None,
    names: tuple[str, ...],
    profile: str | None,
    weighting: dict[str, Any],
    sets: tuple[str, ...],
    text_encoder: str,
    reader: Any,
    target_features: str | None,
    prior_features: str | None,
    device: str,
) -> None:
    """Weigh retrieved sets by how well a reference policy on each explains the target."""
    from collage.data import open_dataset
    from collage.devices import require_device
    from collage.policy.config import reference_setup_from_mapping
    from collage.policy.frozen import FrozenFeatures
    from collage.policy.text import resolve_text_encoder
    from collage.policy.train import modality_names
    from collage.weighting import estimate_weights, write_weights

    paths = [*retrieved, *more_retrieved]
    require_device(device, "--device")
    _check_new_output(Path(out), "weights file")
    where = config_path or "weigh"
    doc = unified_document(_read_toml(config_path), where) if config_path else {}
    if profile is not None:
        doc["profile"] = profile
    ref = doc.setdefault("weighting", {})
    if not isinstance(ref, dict):
        raise UserError(f"{where}: [weighting] must be a table")
    ref.update(weighting)
    apply_overrides(doc, sets)
    model, optim, reference = reference_setup_from_mapping(doc, where)
    if names and len(names) != len(paths):
        raise UserError(f"--name: got {len(names)} names for {len(paths)} retrieved sets")
    mods = modality_names(paths, names)
    features = None
    if target_features or prior_features:
        if not model.visual_features:
            raise UserError(
                "--target-features/--prior-features: set only with model.visual_features"
            )
        features = FrozenFeatures(target=target_features or "", prior=prior_features or "")
        features.open(model)  # a wrong folder fails before any data loads
    datasets = {n: open_dataset(p, reader) for n, p in zip(mods, paths, strict=True)}
    target_ds = open_dataset(target, reader)
    encoder = resolve_text_encoder(text_encoder)
    result = estimate_weights(
        datasets, target_ds, model, reference, encoder, optim, features=features, device=device
    )
    write_weights(result, out)
    for n, w, r in zip(result.modalities, result.weights, result.references, strict=True):
        click.echo(f"{n}: w = {w:.3f}  S = {r.score:.4f}")
    click.echo(f"wrote {out}")


@click.command("train")
@click.option(
    "--config",
    "config_path",
    required=True,
    type=click.Path(),
    help="TOML with [data], [model], [optim], [train] (and out, profile); an experiment "
    "config's [policy] tables work too.",
)
@click.option("--out", type=click.Path(), default=None, help="Output folder of the run.")
@click.option("--profile", type=click.Choice(list(PROFILES)), default=None, help=PROFILE_HELP)
@click.option(
    "--mode",
    type=click.Choice(list(MIXINGS)),
    default=None,
    help="How batches are drawn: "
    + "; ".join(f"{m.name}: {m.description}" for m in MIXINGS.values())
    + ".",
)
@click.option(
    "--weights",
    type=click.Path(),
    default=None,
    help="Weights JSON from `collage weigh` (mode weighted).",
)
@settings_options(
    TrainConfig, "train_flags", override=True, aliases={"num_threads": ("--threads",)}
)
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="TABLE.KEY=VALUE",
    help=SET_HELP.format(root="the --config file", example="optim.lr=3e-4"),
)
@click.option(
    "--resume/--no-resume",
    default=True,
    show_default=True,
    help="Continue from the latest checkpoint in --out.",
)
@quiet_option
@reader_options
def train(
    config_path: str,
    out: str | None,
    profile: str | None,
    mode: str | None,
    weights: str | None,
    train_flags: dict[str, Any],
    sets: tuple[str, ...],
    resume: bool,
    reader: Any,
) -> None:
    """Train the final policy (weighted sampling over the retrieved sets)."""
    from collage.data import open_dataset
    from collage.policy.config import run_config_from_mapping
    from collage.policy.train import train_final

    doc = unified_document(_read_toml(config_path), config_path)
    base = Path(config_path).resolve().parent
    data = doc.get("data")
    if isinstance(data, dict):  # paths in the file are relative to the file
        for key in ("target", "prior", "weights", "target_features", "prior_features"):
            if isinstance(data.get(key), str) and data[key]:
                data[key] = _resolve(base, data[key])
        if isinstance(data.get("retrieved"), list):
            data["retrieved"] = [
                _resolve(base, p) if isinstance(p, str) else p for p in data["retrieved"]
            ]
    if isinstance(doc.get("out"), str) and doc["out"]:
        doc["out"] = _resolve(base, doc["out"])
    if out is not None:
        doc["out"] = out
    if profile is not None:
        doc["profile"] = profile
    d = doc.setdefault("data", {})
    if mode is not None:
        d["mode"] = mode
    if weights is not None:
        d["weights"] = weights
        d.pop("weight_values", None)
    t = doc.setdefault("train", {})
    if not isinstance(t, dict):
        raise UserError(f"{config_path}: [train] must be a table")
    t.update(train_flags)
    apply_overrides(doc, sets)
    run = run_config_from_mapping(doc, config_path)
    if run.data.weights and not Path(run.data.weights).is_file():
        raise UserError(f"data.weights: {run.data.weights}: no such file")
    target = open_dataset(run.data.target, reader)
    mixing = MIXINGS[run.data.mode]
    retrieved = [open_dataset(p, reader) for p in run.data.retrieved] if mixing.uses_sets else []
    prior = open_dataset(run.data.prior, reader) if mixing.uses_prior else None
    path = train_final(run, target, retrieved, prior, resume=resume)
    click.echo(f"wrote {path}")


commands: list[click.Command] = [weigh, train]
