"""`collage serve`: openpi's websocket policy protocol in front of a trained policy.

One tiny policy (two low-dim keys and a camera, frame_stack 5, three training steps) is
trained per module; servers run on threads of this process (port 0) or as `collage serve`
subprocesses, and every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from collage.cli import main
from collage.data.episode import Dataset
from collage.policy.config import (
    OptimConfig,
    TrainConfig,
    TrainDataConfig,
    TrainRunConfig,
    model_profile,
)
from collage.policy.rollout import load_policy
from collage.policy.train import train_final
from collage.serve.client import ConnectionLost, PolicyClient, ServerError
from collage.serve.observation import BadObservation, ObservationSpec
from collage.serve.protocol import ProtocolError, packb, unpackb
from collage.serve.server import PolicyServer, RunningServer
from policy_synth import TEXT_DIM, hash_text_encoder, reach_episode

ROOT = Path(__file__).resolve().parents[1]
INSTRUCTIONS = ("reach the goal", "reach the other goal")
OPENPI_CLIENT = "openpi-client==0.1.2"
WAIT = 60.0  # seconds: the bound on every wait below


@pytest.fixture(scope="module")
def episodes() -> Dataset:
    return Dataset(
        [
            reach_episode(f"demo_{i}", 10 + i, t=9, camera=True, instruction=instr)
            for i, instr in enumerate(INSTRUCTIONS)
        ],
        path="synthetic",
    )


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory: pytest.TempPathFactory, episodes: Dataset) -> Path:
    model = model_profile(
        "cpu",
        text_dim=TEXT_DIM,
        embed_dim=32,
        num_layers=1,
        lowdim_hidden=32,
        resnet_width=16,
        cameras=("front",),
        obs_keys=("state", "ee_pos"),
        image_size=16,
    )
    run = TrainRunConfig(
        out=str(tmp_path_factory.mktemp("serve") / "run"),
        data=TrainDataConfig(mode="target", target="synthetic"),
        model=model,
        optim=OptimConfig(lr=1e-3, warmup_steps=0),
        train=TrainConfig(steps=3, batch_size=4, log_every=1, checkpoint_every=100),
    )
    # No text encoder named: an unseen prompt is an error, never a model download.
    return train_final(
        run, episodes, text_encoder=hash_text_encoder, text_encoder_name="", progress=False
    )


@pytest.fixture(scope="module")
def ref(policy_path: Path) -> Any:
    """The in-process policy the served one must agree with (its own instance)."""
    return load_policy(policy_path)


@pytest.fixture(scope="module")
def server(policy_path: Path) -> Any:
    with RunningServer(PolicyServer(load_policy(policy_path), port=0), timeout=WAIT) as running:
        yield running


def _obs(ep: Any, t: int) -> dict[str, np.ndarray]:
    return {
        "state": ep.low_dim["state"][t],
        "ee_pos": ep.ee_pos[t],
        "image/front": ep.cameras["front"].rgb[t],
    }


def _client(port: int) -> PolicyClient:
    return PolicyClient("127.0.0.1", port, timeout=WAIT, connect_timeout=WAIT)


# -- the wire format and the observation checks --------------------------------------------


def test_wire_format_round_trips_and_is_openpis_layout() -> None:
    msg = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": np.int64(7),
        "img": np.zeros((2, 2, 3), np.uint8),
        "f": np.asfortranarray(np.eye(2)),
        "s": "x",
    }
    back = unpackb(packb(msg))
    for k in ("a", "img", "f"):
        np.testing.assert_array_equal(back[k], msg[k])
        assert back[k].dtype == msg[k].dtype
    assert back["b"] == 7 and back["b"].dtype == np.int64 and back["s"] == "x"
    # openpi_client.msgpack_numpy's map, byte for byte in its keys.
    raw = msgpack.unpackb(packb(np.ones(2, "<f4")))
    assert raw == {
        b"__ndarray__": True,
        b"data": np.ones(2, "<f4").tobytes(),
        b"dtype": "<f4",
        b"shape": [2],
    }


@pytest.mark.parametrize(
    ("frame", "why"),
    [
        (b"\xc1", "not a msgpack message"),
        (
            msgpack.packb({b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4", b"shape": [2]}),
            "needs 8 bytes, the frame holds 3",
        ),
        (
            msgpack.packb(
                {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
            ),
            "not allowed",
        ),
        (
            msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}),
            "shape must be a list of sizes",
        ),
        (
            msgpack.packb(
                {b"__ndarray__": True, b"data": b"", b"dtype": "nonsense", b"shape": [0]}
            ),
            "unknown array dtype",
        ),
    ],
)
def test_malformed_frames_are_protocol_errors(frame: bytes, why: str) -> None:
    with pytest.raises(ProtocolError, match=why):
        unpackb(frame)
    with pytest.raises(TypeError, match="object"):
        packb(np.array([object()]))


def test_observation_spec_names_key_expected_and_got() -> None:
    interface = {
        "observation_keys": ["state", "ee_pos"],
        "observation": {
            "state": {"shape": [4], "dtype": "float32"},
            "ee_pos": {"shape": [3], "dtype": "float32"},
        },
        "cameras": {"front": {"shape": None, "dtype": "uint8"}},
    }
    spec = ObservationSpec(("state", "ee_pos"), 7, ("front",), interface)
    assert spec.widths == {"state": 4, "ee_pos": 3}
    good = {
        "state": np.zeros(4, np.float32),
        "ee_pos": [0.0, 0.0, 0.0],
        "image/front": np.zeros((8, 8, 3), np.uint8),
        "prompt": "x",
    }
    assert set(spec.check(good)) == {"state", "ee_pos", "image/front"}
    cases = [
        ({"state": np.zeros(4)}, "missing 'ee_pos', 'image/front'"),
        ({**good, "state": np.zeros(3)}, r"\['state'\]: expected shape \(4,\), got \(3,\)"),
        ({**good, "ee_pos": np.zeros((1, 3))}, r"\['ee_pos'\]: expected shape \(3,\)"),
        ({**good, "ee_pos": "abc"}, r"\['ee_pos'\]: expected numbers .*got dtype <U3"),
        ({**good, "state": np.full(4, np.nan)}, r"\['state'\]: holds NaN"),
        (
            {**good, "image/front": np.zeros((8, 8, 3), np.float32)},
            r"\['image/front'\]: expected a uint8 image \(H, W, 3\), got float32",
        ),
        ({**good, "image/front": np.zeros((8, 8), np.uint8)}, r"got \(8, 8\)"),
        ([1, 2], "must be a map of names to arrays, got list"),
    ]
    for obs, why in cases:
        with pytest.raises(BadObservation, match=why):
            spec.check(obs)
    # without per-key shapes (an old checkpoint) the widths are checked by their sum
    loose = ObservationSpec(("state", "ee_pos"), 7, ("front",), {**interface, "observation": {}})
    with pytest.raises(BadObservation, match=r"hold 6 numbers, the policy reads 7"):
        loose.check({**good, "ee_pos": np.zeros(2)})
    bigger = {**good, "image/front": np.zeros((9, 9, 3), np.uint8)}
    with pytest.raises(BadObservation, match=r"is 9x9x3, the earlier frames .* are 8x8x3"):
        spec.check(bigger, previous=spec.check(good))


# -- the collage client against the server -------------------------------------------------


def test_served_actions_metadata_history_and_reset_match_in_process(
    server: RunningServer, ref: Any, episodes: Dataset
) -> None:
    with _client(server.port) as client:
        meta = client.metadata
        json.dumps(meta)  # JSON-safe as sent
        assert meta["server"] == "collage" and meta["protocol"] == "openpi-websocket"
        assert meta["obs_keys"] == ["state", "ee_pos"] and meta["image_keys"] == ["image/front"]
        # the checkpoint's interface: per-key shapes and the camera's resolution
        assert meta["observation"] == {
            "state": {"shape": [4], "dtype": "float32"},
            "ee_pos": {"shape": [3], "dtype": "float32"},
        }
        assert meta["cameras"]["front"]["shape"] == [16, 16, 3]
        assert (meta["frame_stack"], meta["action_chunk"], meta["action_dim"]) == (5, 5, 2)
        assert meta["lowdim_dim"] == 7 and meta["instructions"] == sorted(INSTRUCTIONS)
        assert meta["collage_version"] and meta["max_request_bytes"] == 64 * 2**20

        ep = episodes[0]
        history: list[dict[str, np.ndarray]] = []
        history_mattered = False
        for t in range(len(ep)):  # 9 steps: past frame_stack, so the bound is exercised
            obs = _obs(ep, t)
            history.append(obs)
            reply = client.infer({**obs, "prompt": ep.instruction})
            want = ref(history, ep.instruction)
            assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (5, 2)
            np.testing.assert_array_equal(reply["actions"], want)
            assert reply["server_timing"]["infer_ms"] > 0
            history_mattered |= not np.array_equal(want, ref([obs], ep.instruction))
        assert history_mattered  # else this test could not tell histories apart

        # The prompt carries over within a connection; "instruction" is its alias.
        obs = _obs(ep, 0)
        history.append(obs)
        np.testing.assert_array_equal(client.infer(obs)["actions"], ref(history, ep.instruction))
        # A new episode: reset() alone, then as a flag in the request.
        client.reset()
        other = episodes[1]
        first = client.infer({**_obs(other, 0), "instruction": other.instruction})["actions"]
        np.testing.assert_array_equal(first, ref([_obs(other, 0)], other.instruction))
        client.infer({**_obs(other, 1), "prompt": other.instruction})
        again = client.infer({**_obs(ep, 2), "prompt": ep.instruction, "reset": True})
        np.testing.assert_array_equal(again["actions"], ref([_obs(ep, 2)], ep.instruction))


def test_two_clients_at_once_keep_their_own_histories(
    server: RunningServer, ref: Any, episodes: Dataset
) -> None:
    want = {
        i: [ref([_obs(ep, s) for s in range(t + 1)], ep.instruction) for t in range(len(ep))]
        for i, ep in enumerate(episodes)
    }
    barrier = threading.Barrier(2, timeout=WAIT)
    got: dict[int, list[np.ndarray]] = {}
    errors: list[BaseException] = []

    def drive(i: int) -> None:
        try:
            ep = episodes[i]
            with _client(server.port) as client:
                got[i] = []
                for t in range(len(ep)):
                    barrier.wait()  # both requests of a step are in flight together
                    got[i].append(
                        client.infer({**_obs(ep, t), "prompt": ep.instruction})["actions"]
                    )
        except BaseException as err:
            errors.append(err)
            barrier.abort()

    threads = [threading.Thread(target=drive, args=(i,)) for i in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(WAIT)
    assert not errors, errors
    for i in range(2):
        assert len(got[i]) == len(episodes[i])
        for g, w in zip(got[i], want[i], strict=True):
            np.testing.assert_array_equal(g, w)


def _raw(port: int) -> Any:
    ws = connect(f"ws://127.0.0.1:{port}", open_timeout=WAIT, max_size=None).__enter__()
    unpackb(ws.recv(timeout=WAIT))  # the metadata
    return ws


@pytest.mark.parametrize(
    ("frame", "why"),
    [
        (
            {"state": np.zeros(4, np.float32), "prompt": "reach the goal"},
            "bad observation: missing 'ee_pos', 'image/front'",
        ),
        ("shape", "['state']: expected shape (4,), got (3,)"),
        ("float-image", "['image/front']: expected a uint8 image (16, 16, 3), got float32"),
        ("unseen-prompt", "instruction 'stack the blocks' was not seen in training"),
        ("bad-reset", "'reset' must be true or false, got str"),
        ([1, 2, 3], "a request must be a map (an observation dict), got list"),
        (b"\xc1\xc1", "bad request: not a msgpack message"),
        ("text-frame", "expected a binary msgpack frame, got a text frame"),
        ({"prompt": "reach the goal"}, "the request holds no observation"),
    ],
)
def test_a_bad_request_names_the_problem_and_the_connection_goes_on(
    server: RunningServer, ref: Any, episodes: Dataset, frame: Any, why: str
) -> None:
    ep = episodes[0]
    good = {**_obs(ep, 0), "prompt": ep.instruction}
    variants = {
        "shape": {**good, "state": np.zeros(3, np.float32)},
        "float-image": {**good, "image/front": np.zeros((16, 16, 3), np.float32)},
        "unseen-prompt": {**good, "prompt": "stack the blocks"},
        "bad-reset": {**good, "reset": "yes"},
    }
    ws = _raw(server.port)
    try:
        ws.send(packb(good))  # one good frame first: the history it starts
        assert "actions" in unpackb(ws.recv(timeout=WAIT))
        if frame == "text-frame":
            ws.send("hello")
        elif isinstance(frame, bytes):
            ws.send(frame)
        else:
            ws.send(packb(variants.get(frame, frame) if isinstance(frame, str) else frame))
        answer = ws.recv(timeout=WAIT)
        assert isinstance(answer, str) and why in answer, answer
        # Same connection: the bad request changed nothing, the history is [good, next].
        nxt = {**_obs(ep, 1), "prompt": ep.instruction}
        ws.send(packb(nxt))
        reply = unpackb(ws.recv(timeout=WAIT))
        np.testing.assert_array_equal(
            reply["actions"], ref([_obs(ep, 0), _obs(ep, 1)], ep.instruction)
        )
    finally:
        ws.close()


def test_without_any_prompt_the_answer_lists_the_training_instructions(
    server: RunningServer, episodes: Dataset
) -> None:
    with _client(server.port) as client:
        with pytest.raises(ServerError, match=r"no 'prompt' in this request.*'reach the goal'"):
            client.infer(_obs(episodes[0], 0))
        ep = episodes[0]
        assert client.infer({**_obs(ep, 0), "prompt": ep.instruction})["actions"].shape == (5, 2)


def test_oversized_request_is_refused_and_others_are_served(
    policy_path: Path, ref: Any, episodes: Dataset
) -> None:
    ep = episodes[0]
    policy = load_policy(policy_path)
    with RunningServer(
        PolicyServer(policy, port=0, max_request_bytes=32 * 1024), timeout=WAIT
    ) as running:
        assert _client(running.port).metadata["max_request_bytes"] == 32 * 1024
        with _client(running.port) as bystander, _client(running.port) as big:
            huge = {
                **_obs(ep, 0),
                "image/front": np.zeros((128, 128, 3), np.uint8),
                "prompt": ep.instruction,
            }  # 48 KiB > 32 KiB
            with pytest.raises(ConnectionLost, match="code 1009"):
                big.infer(huge)
            reply = bystander.infer({**_obs(ep, 0), "prompt": ep.instruction})
            np.testing.assert_array_equal(reply["actions"], ref([_obs(ep, 0)], ep.instruction))
        with _client(running.port) as fresh:
            assert fresh.infer({**_obs(ep, 0), "prompt": ep.instruction})["actions"].shape == (5, 2)


class GatedPolicy:
    """The trained policy, but each call waits for `gate`: a call held in flight."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.spec = inner.spec
        self.cameras = inner.cameras
        self.interface = inner.interface
        self.gate = threading.Event()
        self.entered = threading.Event()

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, history: Any, instruction: str) -> np.ndarray:
        self.entered.set()
        assert self.gate.wait(WAIT), "the test never opened the gate"
        return self.inner(history, instruction)


def _in_thread(fn: Any) -> tuple[threading.Thread, list[Any]]:
    out: list[Any] = []

    def run() -> None:
        try:
            out.append(fn())
        except BaseException as err:
            out.append(err)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, out


def _healthz(port: int) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=WAIT) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()


def test_healthz_waits_for_warm_up_and_a_dropped_client_harms_no_other(
    policy_path: Path, ref: Any, episodes: Dataset
) -> None:
    ep = episodes[0]
    gated = GatedPolicy(load_policy(policy_path))
    server = PolicyServer(gated, port=0)
    starting, started = _in_thread(lambda: RunningServer(server, timeout=WAIT))
    assert gated.entered.wait(WAIT)  # listening, warm-up held at the gate
    assert _healthz(server.port or 0) == (503, "warming up\n")
    gated.gate.set()
    starting.join(WAIT)
    running = started[0]
    assert isinstance(running, RunningServer), running
    try:
        assert _healthz(running.port) == (200, "OK\n")
        with _client(running.port) as other:
            # A client sends a request and vanishes while it is being computed.
            gated.gate.clear()
            gated.entered.clear()
            leaver = _raw(running.port)
            leaver.send(packb({**_obs(ep, 3), "prompt": ep.instruction}))
            assert gated.entered.wait(WAIT)
            leaver.socket.shutdown(socket.SHUT_RDWR)
            leaver.socket.close()
            # And another opens a TCP connection, sends half a handshake, and drops it.
            with socket.create_connection(("127.0.0.1", running.port), timeout=WAIT) as s:
                s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
            gated.gate.set()
            reply = other.infer({**_obs(ep, 0), "prompt": ep.instruction})
            np.testing.assert_array_equal(reply["actions"], ref([_obs(ep, 0)], ep.instruction))
        assert _healthz(running.port) == (200, "OK\n")
    finally:
        gated.gate.set()
        running.stop(WAIT)


def test_stop_finishes_the_call_in_flight_then_closes(
    policy_path: Path, ref: Any, episodes: Dataset
) -> None:
    ep = episodes[1]
    gated = GatedPolicy(load_policy(policy_path))
    gated.gate.set()
    running = RunningServer(PolicyServer(gated, port=0), timeout=WAIT)
    idle = _client(running.port)
    busy = _client(running.port)
    gated.gate.clear()
    gated.entered.clear()
    call, answer = _in_thread(lambda: busy.infer({**_obs(ep, 0), "prompt": ep.instruction}))
    assert gated.entered.wait(WAIT)
    stopping, stopped = _in_thread(lambda: running.stop(WAIT))
    # The idle connection is closed at once, "going away"; the busy one waits for its answer.
    with pytest.raises(ConnectionLost, match="code 1001"):
        idle.infer({**_obs(ep, 0), "prompt": ep.instruction})
    time.sleep(0.2)
    assert call.is_alive() and stopping.is_alive()
    gated.gate.set()
    call.join(WAIT)
    stopping.join(WAIT)
    assert not stopping.is_alive() and stopped == [None], stopped
    assert isinstance(answer[0], dict), answer
    np.testing.assert_array_equal(answer[0]["actions"], ref([_obs(ep, 0)], ep.instruction))
    with pytest.raises(ConnectionLost):
        busy.infer({**_obs(ep, 1), "prompt": ep.instruction})


# -- `collage serve`, the command ----------------------------------------------------------


def _serve(*args: str) -> tuple[subprocess.Popen[str], queue.Queue[str]]:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            [str(ROOT / "src"), *filter(None, [os.environ.get("PYTHONPATH")])]
        ),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "collage.cli", "serve", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return proc, lines


def _wait_for(lines: queue.Queue[str], word: str, seen: list[str]) -> str:
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
        except queue.Empty:
            break
        seen.append(line)
        if word in line:
            return line
    raise AssertionError(f"no {word!r} line within {WAIT:.0f} s: {seen}")


def test_collage_serve_subprocess_serves_and_exits_0_on_sigterm(
    policy_path: Path, ref: Any, episodes: Dataset
) -> None:
    proc, lines = _serve(str(policy_path), "--port", "0")
    seen: list[str] = []
    try:
        start = _wait_for(lines, "ws://127.0.0.1:", seen)
        assert "loopback only" in start
        port = int(_wait_for(lines, "ready on port", seen).split("ready on port ")[1].split()[0])
        ep = episodes[0]
        with _client(port) as client:
            reply = client.infer({**_obs(ep, 0), "prompt": ep.instruction})
            # Another process, torch's default thread count: equal up to float rounding.
            np.testing.assert_allclose(
                reply["actions"], ref([_obs(ep, 0)], ep.instruction), rtol=1e-5, atol=1e-6
            )
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=WAIT) == 0, seen
            with pytest.raises(ConnectionLost):
                client.infer({**_obs(ep, 1), "prompt": ep.instruction})
        _wait_for(lines, "collage serve: stopped", seen)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(WAIT)


def test_user_mistakes_are_one_line_and_exit_2(
    policy_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", str(policy_path), "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--allow-remote" in err and "Traceback" not in err
    assert main(["serve", str(policy_path.parent / "nowhere")]) == 2
    assert "no such" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["serve", str(policy_path), "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"port {port} on 127.0.0.1 is in use" in err
    assert main(["serve", str(policy_path), "--host", "no-such-host.invalid"]) == 2
    assert "cannot listen there" in capsys.readouterr().err
    assert main(["serve", str(policy_path), "--task", "lift"]) == 2
    assert "--task" in capsys.readouterr().err


def test_non_loopback_subprocess_without_flag_is_refused(policy_path: Path) -> None:
    proc, lines = _serve(str(policy_path), "--host", "0.0.0.0")
    assert proc.wait(timeout=WAIT) == 2
    time.sleep(0.1)
    out = []
    while not lines.empty():
        out.append(lines.get_nowait())
    assert len(out) == 1 and "--allow-remote" in out[0], out


# -- openpi's own client, from PyPI ---------------------------------------------------------


def _openpi_python() -> Path:
    """The python of a venv with openpi-client (numpy<2: never the main venv). `make test`
    builds .venv/interop/openpi; run directly, pytest builds one under the cache folder, or
    skips (with the reason) when pip cannot install it."""
    if os.environ.get("COLLAGE_OPENPI_PYTHON"):
        return Path(os.environ["COLLAGE_OPENPI_PYTHON"])
    made = ROOT / ".venv" / "interop"
    if (made / ".openpi-client-0.1.2").exists():
        return made / "openpi" / "bin" / "python"
    venv = (
        Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        / "collage"
        / "venv-openpi-client-0.1.2"
    )
    if (venv / ".installed").exists():
        return venv / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "venv", "--clear", str(venv)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    # The wheel forgets typing_extensions, which its websocket client imports.
    pip = subprocess.run(
        [venv / "bin" / "python", "-m", "pip", "install", "-q", OPENPI_CLIENT, "typing_extensions"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if pip.returncode != 0:
        last = (pip.stderr.strip().splitlines() or ["no output"])[-1]
        pytest.skip(
            f"could not install {OPENPI_CLIENT} into {venv} ({last}); `make interop` builds it"
        )
    (venv / ".installed").touch()
    return venv / "bin" / "python"


def test_openpi_websocket_client_policy_gets_the_in_process_actions(
    server: RunningServer, ref: Any, episodes: Dataset, tmp_path: Path
) -> None:
    python = _openpi_python()
    ep = episodes[1]
    steps = 7
    arrays = {
        f"obs_{t}_{k.replace('/', '__')}": v for t in range(steps) for k, v in _obs(ep, t).items()
    }
    np.savez(tmp_path / "in.npz", prompt=np.array(ep.instruction), **arrays)
    run = subprocess.run(
        [
            python,
            ROOT / "tests" / "openpi_client_check.py",
            str(server.port),
            tmp_path / "in.npz",
            tmp_path / "out.npz",
        ],
        capture_output=True,
        text=True,
        timeout=WAIT * 2,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    meta = json.loads(str(out["metadata"]))
    assert meta["frame_stack"] == 5 and meta["obs_keys"] == ["state", "ee_pos"]
    assert "bad observation: missing 'ee_pos', 'image/front'" in str(out["error"])
    for t in range(steps):
        want = ref([_obs(ep, s) for s in range(t + 1)], ep.instruction)
        np.testing.assert_array_equal(out[f"actions_{t}"], want)
