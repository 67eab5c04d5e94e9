"""The reader flags every command that opens a dataset takes, with one meaning per name.

`@reader_options` adds `--camera` (cameras to load), `--image-orientation`,
`--ee-pos-key`, `--state-key`, `--action-key`, `--instruction-key`, `--split`, the
episode selection `--episodes`, `--tasks`, `--skip-missing`, `--no-cameras` and the
LeRobot path templates `--data-path-template`, `--video-path-template`, and hands the
command one `reader: ReaderOptions` argument built by
`options_from_flags`. The config file's `[data]` table takes the same keys
(`collage.data.options.reader_options_for`), and each of its `prior` and `targets`
entries the selection (`collage.experiment.config.DataEntry`). Cameras to embed and
average are another thing, `--embed-camera` on `embed` and `retrieve`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import click

ORIENTATION_CHOICES = ("as-stored", "rotate-180", "flip-vertical")
FLAGS = (
    "cameras",
    "image_orientation",
    "ee_pos_keys",
    "state_keys",
    "action_keys",
    "instruction_keys",
    "split",
    "episodes",
    "tasks",
    "skip_missing",
    "no_cameras",
    "exclude_tasks",
    "data_path_template",
    "video_path_template",
)


def options_from_flags(
    *,
    cameras: Sequence[str] = (),
    image_orientation: str = "as-stored",
    ee_pos_keys: Sequence[str] = (),
    state_keys: Sequence[str] = (),
    action_keys: Sequence[str] = (),
    instruction_keys: Sequence[str] = (),
    split: str | None = None,
    episodes: str | None = None,
    tasks: Sequence[str] = (),
    skip_missing: bool = False,
    no_cameras: bool = False,
    exclude_tasks: Sequence[str] = (),
    data_path_template: str | None = None,
    video_path_template: str | None = None,
) -> Any:
    """The `ReaderOptions` for the flags' values (an empty flag keeps the default)."""
    from collage.data import ReaderOptions

    return ReaderOptions.from_settings(
        cameras=cameras,
        image_orientation=image_orientation,
        ee_pos_keys=ee_pos_keys,
        state_keys=state_keys,
        action_keys=action_keys,
        instruction_keys=instruction_keys,
        split=split,
        episodes=episodes,
        tasks=tasks,
        skip_missing=skip_missing,
        no_cameras=no_cameras,
        exclude_tasks=exclude_tasks,
        data_path_template=data_path_template,
        video_path_template=video_path_template,
    )


def reader_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Decorate a click command: add the reader flags, pass `reader=ReaderOptions(...)`."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        flags = {name: kwargs.pop(name) for name in FLAGS}
        return func(*args, reader=options_from_flags(**flags), **kwargs)

    decorators = [
        click.option(
            "--camera",
            "cameras",
            multiple=True,
            metavar="NAME",
            help="Load only this camera (repeatable; default: all). A name the data "
            "lacks is an error listing the cameras it has.",
        ),
        click.option(
            "--image-orientation",
            type=click.Choice(ORIENTATION_CHOICES),
            default="as-stored",
            show_default=True,
            help="Turn frames on read; LIBERO stores them upside down (rotate-180).",
        ),
        click.option(
            "--ee-pos-key",
            "ee_pos_keys",
            multiple=True,
            metavar="KEY",
            help="End-effector position key (repeatable, first present wins). "
            "Default: ee_pos, robot0_eef_pos, eef_pos, else the first 3 entries "
            "of a state (--state-key); naming a key turns that fallback off.",
        ),
        click.option(
            "--state-key",
            "state_keys",
            multiple=True,
            metavar="KEY",
            help="State whose first 3 entries are the end-effector xyz, used when no "
            "end-effector key exists (repeatable; default: state, "
            "cartesian_position).",
        ),
        click.option(
            "--action-key",
            "action_keys",
            multiple=True,
            metavar="KEY",
            help="Action key (repeatable, first present wins; default: actions, action).",
        ),
        click.option(
            "--instruction-key",
            "instruction_keys",
            multiple=True,
            metavar="KEY",
            help="RLDS: the feature holding the instruction (repeatable; default: "
            "language_instruction, natural_language_instruction, instruction, "
            "task).",
        ),
        click.option(
            "--split",
            default=None,
            metavar="NAME",
            help="RLDS/TFDS: read only this split's shards (default: the only split, "
            "else train); robomimic HDF5: only the demos of this filter key "
            "(mask/NAME), as robomimic does.",
        ),
        click.option(
            "--episodes",
            default=None,
            metavar="LIST",
            help="Keep only these episodes: indices and ranges, e.g. 0-9,12 "
            "(positions as `collage info` counts them; LeRobot: "
            "episode_index).",
        ),
        click.option(
            "--tasks",
            "tasks",
            multiple=True,
            metavar="TEXT",
            help="Keep only episodes with this instruction or task (repeatable).",
        ),
        click.option(
            "--exclude-tasks",
            "exclude_tasks",
            multiple=True,
            metavar="TEXT",
            help="Leave out episodes with this instruction or task (repeatable).",
        ),
        click.option(
            "--skip-missing",
            is_flag=True,
            help="Leave out episodes whose files are absent (listing them) instead of failing.",
        ),
        click.option(
            "--no-cameras", is_flag=True, help="Load no camera: low-dimensional data only."
        ),
        click.option(
            "--data-path-template",
            default=None,
            metavar="TEMPLATE",
            help="LeRobot: use this instead of meta/info.json's data_path (same fields), "
            "for a dataset whose template misses its files.",
        ),
        click.option(
            "--video-path-template",
            default=None,
            metavar="TEMPLATE",
            help="LeRobot: use this instead of meta/info.json's video_path (same fields).",
        ),
    ]
    for deco in reversed(decorators):
        wrapper = deco(wrapper)
    return wrapper
