"""`collage embed`: embed a dataset with one feature modality into the store;
`collage encoders`: list the registered encoders."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import click

from collage.commands.encoder_options import encoder_options
from collage.commands.quiet import quiet_option
from collage.commands.reader_options import reader_options
from collage.modalities import MODALITIES


def build_encoder(modality: str, encoder_name: str | None, sets: tuple[str, ...]) -> Any:
    """A modality's encoder (default: the registry's) with `--set` options, which are keys
    of the config's [features.<modality>] table, checked by the encoder's Config."""
    from collage.errors import UserError
    from collage.features.registry import encoder_class
    from collage.settings import apply_overrides

    m = MODALITIES[modality]
    name = encoder_name or m.encoder
    try:
        cls = encoder_class(m.family, name)
    except UserError as err:
        raise UserError(f"--encoder: {err}") from None
    options = apply_overrides({}, sets)
    try:
        return cls(cls.config_from_options(where="--set", **options))
    except UserError as err:
        raise UserError(str(err).replace("--set.", "--set ", 1)) from None


def check_embeddable(
    dataset: Any, modality: str, encoder: Any, cameras: list[str] | None, path: str
) -> None:
    """The first episode against the cameras asked for and what the modality needs
    (collage.modalities.NEEDS), before any fitting or embedding: a shape embedding of
    data without depth is one line up front, not a failure after a fit's progress."""
    from collage.errors import UserError
    from collage.modalities import NEEDS, camera_streams

    if not len(dataset):
        return
    ep = dataset[0]
    for n in cameras or []:
        if n not in ep.cameras:
            raise UserError(
                f"--embed-camera {n}: {path}: episode {ep.key} has no such camera "
                f"(has: {', '.join(sorted(ep.cameras)) or 'none'})"
            )
    options = dataclasses.asdict(encoder.config)
    for need in MODALITIES[modality].needs:
        if not NEEDS[need].check(ep, cameras or sorted(ep.cameras), options):
            raise UserError(
                f"--modality {modality}: needs {NEEDS[need].text}; {path}: episode {ep.key} "
                f"has none (cameras: {camera_streams(ep)})"
            )


def _trained(
    encoder: Any,
    prior_path: str,
    model: str | None,
    cache: Path,
    cameras: Any,
    batch_size: int,
    epochs: int | None,
    progress: bool,
    reader: Any,
) -> Any:
    """Load the trained model from --model or the cache, else fit on the prior and save."""
    from collage.data import open_dataset
    from collage.devices import device_type, is_cuda
    from collage.features import load_encoder
    from collage.hashing import stable_hash

    device = encoder.device
    if model and Path(model).is_file():
        loaded = load_encoder(model, device=device)
        if loaded.name != encoder.name:
            from collage.errors import UserError

            raise UserError(f"--model {model}: holds a {loaded.name}, not a {encoder.name}")
        return loaded
    prior = open_dataset(prior_path, reader)
    ident = {
        "config": dataclasses.asdict(encoder.config),
        "cameras": cameras,
        "epochs": epochs,
        "batch_size": batch_size,
    }
    if is_cuda(device):  # a GPU fit gives other weights; CPU-fitted names stay as they were
        ident["device"] = device_type(device)
    key = stable_hash(ident)
    fp = prior.fingerprint_of(encoder.reads(), cameras)
    cached = cache / "models" / f"{encoder.name}-{fp[:12]}-{key[:12]}.pt"
    if cached.is_file():
        enc = load_encoder(cached, device=device)
    else:
        encoder.fit(prior, cameras=cameras, batch_size=batch_size, epochs=epochs, progress=progress)
        encoder.save(cached, overwrite=True)
        enc = encoder
    if model:
        enc.save(model)
    return enc


@click.command("embed")
@click.argument("path", type=click.Path())
@encoder_options
@click.option(
    "--prior",
    default=None,
    type=click.Path(),
    help="Trainable encoders: the dataset to fit on (default: PATH itself).",
)
@click.option(
    "--model",
    default=None,
    type=click.Path(dir_okay=False),
    help="Trainable encoders: load this saved model, or save the fitted one here.",
)
@click.option(
    "--epochs",
    default=None,
    type=click.IntRange(min=1),
    help="Trainable encoders: training epochs (default: the encoder's).",
)
@click.option("--batch-size", default=64, show_default=True, type=click.IntRange(min=1))
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="Where the encoder embeds and fits: cpu or cuda[:N].",
)
@quiet_option
@reader_options
def embed_command(
    path: str,
    modality: str,
    encoder_name: str | None,
    cache: str,
    embed_cameras: tuple[str, ...],
    sets: tuple[str, ...],
    prior: str | None,
    model: str | None,
    epochs: int | None,
    batch_size: int,
    device: str,
    quiet: bool,
    reader: Any,
) -> None:
    """Embed every frame (language: every episode) of the dataset at PATH."""
    from collage.atomic import check_dir_location, check_output
    from collage.data import open_dataset
    from collage.devices import require_device
    from collage.features import embed_dataset, store_dir

    require_device(device, "--device")
    check_dir_location(cache)
    if model and not Path(model).is_file():
        check_output(model)  # the fitted model is saved there: fail before fitting
    encoder = build_encoder(modality, encoder_name, sets).to(device)
    cams = list(embed_cameras) or None
    dataset = open_dataset(path, reader)
    check_embeddable(dataset, modality, encoder, cams, path)
    if prior is not None and encoder.trainable and not encoder.ready:
        check_embeddable(open_dataset(prior, reader), modality, encoder, cams, prior)
    if encoder.trainable and not encoder.ready:
        encoder = _trained(
            encoder, prior or path, model, Path(cache), cams, batch_size, epochs, not quiet, reader
        )
    emb = embed_dataset(
        dataset, encoder, cache, batch_size=batch_size, cameras=cams, progress=not quiet
    )
    click.echo(f"{store_dir(cache, dataset, encoder, cams)}")
    click.echo(f"  {len(emb)} episodes, {emb.vectors.shape[0]} vectors x {emb.dim} ({encoder.id})")


@click.command("encoders")
def encoders_command() -> None:
    """List the feature encoders (* marks each modality's offline default)."""
    from collage.features import list_encoders

    for e in list_encoders():
        flags = ("trained on the prior; " if e.trainable else "") + (
            "per episode; " if e.per_episode else ""
        )
        click.echo(f"{'*' if e.default else ' '} {e.family:9} {e.name:20} {flags}{e.summary}")


commands: list[click.Command] = [embed_command, encoders_command]
