"""`collage serve`: a trained policy behind openpi's websocket policy protocol."""

from __future__ import annotations

import asyncio
from typing import Any

import click

from collage.errors import UserError


def _load(source: str, device: str, selection: dict[str, Any]) -> Any:
    from collage.policy.rollout import load_policy

    return load_policy(source, device=device, **selection)


@click.command("serve")
@click.argument("source", type=click.Path())
@click.option("--task", default=None, help="In an experiment folder: the task whose run to serve.")
@click.option("--method", default=None, help="In an experiment folder: the method's run.")
@click.option("--seed", type=int, default=None, help="In an experiment folder: the run's seed.")
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to listen on; one other machines can reach needs --allow-remote.",
)
@click.option(
    "--port",
    type=int,
    default=8000,
    show_default=True,
    help="Port to listen on; 0 picks a free one (printed).",
)
@click.option(
    "--allow-remote",
    is_flag=True,
    help="Allow a --host other machines can reach (there is no authentication).",
)
@click.option("--device", default="cpu", show_default=True, help="cpu or cuda[:N].")
@click.option(
    "--max-request-mb",
    type=float,
    default=64.0,
    show_default=True,
    help="Refuse (close) a request frame larger than this many MiB.",
)
@click.option(
    "--default-prompt",
    default=None,
    help="Instruction for requests without a 'prompt' (default: the policy's only "
    "training instruction, if it has one).",
)
def serve_command(
    source: str,
    task: str | None,
    method: str | None,
    seed: int | None,
    host: str,
    port: int,
    allow_remote: bool,
    device: str,
    max_request_mb: float,
    default_prompt: str | None,
) -> None:
    """Serve the policy at SOURCE to robots over openpi's websocket protocol.

    Works with openpi-client's WebsocketClientPolicy and collage.serve.client.PolicyClient;
    see docs/deploy.md. SIGTERM or Ctrl-C finish the calls in flight and exit 0.
    """
    from collage.devices import require_device
    from collage.serve.server import PolicyServer, Ready, check_host

    if max_request_mb <= 0:
        raise UserError(f"--max-request-mb: must be positive, got {max_request_mb:g}")
    require_device(device, "--device")
    check_host(host, allow_remote)  # before the (slow) load: a refused host fails at once
    policy = _load(source, device, {"task": task, "method": method, "seed": seed})
    server = PolicyServer(
        policy,
        host,
        port,
        allow_remote=allow_remote,
        max_request_bytes=int(max_request_mb * 2**20),
        default_prompt=default_prompt,
    )

    def listening(s: PolicyServer) -> None:
        reach = (
            "loopback only" if s.loopback else "REACHABLE FROM OTHER MACHINES, no authentication"
        )
        click.echo(
            f"collage serve: {source} on ws://{s.host}:{s.port} ({reach}); warming up", nl=True
        )

    def ready(r: Ready) -> None:
        click.echo(
            f"collage serve: ready on port {r.port} (warm-up {r.warmup_ms:.0f} ms, "
            f"{r.instructions} training instructions cached; health: "
            f"http://{r.host}:{r.port}/healthz)"
        )

    asyncio.run(server.run(on_listening=listening, on_ready=ready, handle_signals=True))
    click.echo("collage serve: stopped")


commands = [serve_command]
