"""The options every command that embeds takes to name its encoder and its store, one
declaration for `embed` and `retrieve`: --modality, --encoder, --cache, --embed-camera and
--set (the encoder's options, the keys of `[features.<modality>]`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from collage.modalities import MODALITIES
from collage.settings import SET_HELP


def encoder_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """Adds modality, encoder_name, cache, embed_cameras and sets to the command."""
    options = [
        click.option(
            "--modality",
            required=True,
            type=click.Choice(list(MODALITIES)),
            help="; ".join(f"{m.name}: {m.description}" for m in MODALITIES.values()),
        ),
        click.option(
            "--encoder",
            "encoder_name",
            default=None,
            help="Encoder name (default: the modality's offline default; see `collage encoders`).",
        ),
        click.option(
            "--cache",
            required=True,
            type=click.Path(file_okay=False),
            help="Embedding store folder.",
        ),
        click.option(
            "--embed-camera",
            "embed_cameras",
            multiple=True,
            metavar="NAME",
            help="Camera to embed (repeatable; default: every loaded camera with the "
            "streams the encoder needs); several are averaged per frame.",
        ),
        click.option(
            "--set",
            "sets",
            multiple=True,
            metavar="KEY=VALUE",
            help=SET_HELP.format(
                root="the encoder's options ([features.<modality>])", example="image_size=224"
            ),
        ),
    ]
    for option in reversed(options):
        f = option(f)
    return f
