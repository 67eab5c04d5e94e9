"""`collage policy show|upgrade`: what a checkpoint expects, and the one-time conversion of
a legacy pickle checkpoint."""

from __future__ import annotations

import json

import click


@click.group("policy")
def policy_group() -> None:
    """Trained policies: inspect a checkpoint, convert an old one."""


@policy_group.command("show")
@click.argument("source", type=click.Path())
@click.option("--task", default=None, help="In an experiment run folder: the target task.")
@click.option("--method", default=None, help="In an experiment run folder: the method.")
@click.option(
    "--seed", type=int, default=None, help="In an experiment run folder: the training seed."
)
@click.option("--json", "as_json", is_flag=True, help="The interface as JSON.")
def show_command(
    source: str, task: str | None, method: str | None, seed: int | None, as_json: bool
) -> None:
    """What the policy at SOURCE reads and writes (its checkpoint's interface).

    SOURCE: an experiment run folder (choose with --task/--method/--seed), a
    policies/<task>/<method>-seed<k> folder, a `collage train --out` folder or a
    checkpoint's policy.json."""
    from collage.policy.catalog import resolve_policy
    from collage.policy.checkpoint import load_checkpoint

    folder = resolve_policy(source, task=task, method=method, seed=seed)
    ckpt = load_checkpoint(folder)
    iface = ckpt.interface
    if as_json:
        click.echo(json.dumps({"checkpoint": str(folder), "step": ckpt.step, **iface}, indent=1))
        return
    click.echo(f"checkpoint   {folder} (step {ckpt.step})")
    for key, spec in (iface.get("observation") or {}).items():
        click.echo(f"observation  {key}: {spec['dtype']} {tuple(spec['shape'])}")
    for cam, spec in (iface.get("cameras") or {}).items():
        shape = tuple(spec["shape"]) if spec.get("shape") else "(H, W, 3)"
        click.echo(
            f"camera       image/{cam}: uint8 {shape}, {spec.get('orientation', 'as-stored')}"
        )
    action = iface.get("action") or {}
    click.echo(
        f"action       [{iface.get('action_chunk')}, {action.get('dim')}] float32"
        + (f" (dataset key {action['key']!r})" if action.get("key") else "")
    )
    fps = iface.get("fps")
    click.echo(f"fps          {fps:g}" if fps else "fps          not recorded by the data")
    click.echo(f"frame stack  {iface.get('frame_stack')}")
    for text in iface.get("instructions") or ():
        click.echo(f"instruction  {text!r}")


@policy_group.command("upgrade")
@click.argument("old", type=click.Path())
@click.argument("new", type=click.Path())
def upgrade_command(old: str, new: str) -> None:
    """Convert a legacy policy.pt (a torch pickle) into a checkpoint folder NEW.

    Reading the old file unpickles it, which can run code it carries: convert only
    checkpoints you trust. collage reads nothing else of that kind."""
    from collage.policy.checkpoint import upgrade_legacy

    folder = upgrade_legacy(old, new)
    click.echo(
        f"wrote {folder} (model.safetensors, policy.json); the old file's per-key "
        "observation shapes were not recorded, only their total width"
    )


commands = [policy_group]
