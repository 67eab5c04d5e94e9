"""Run by tests/test_serve.py with the python of a venv holding openpi-client from PyPI
(numpy<2, so never the main venv): openpi's own `WebsocketClientPolicy` against our server.

Usage: python openpi_client_check.py PORT IN.npz OUT.npz
IN.npz holds, per step i, the arrays obs_<i>_<key> ("image/front" written as image__front)
and the prompt under "prompt". OUT.npz gets the actions per step, the server's metadata as
JSON text, and the error text of a deliberately bad observation.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from openpi_client import websocket_client_policy


def main() -> int:
    port, src, dst = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    data = np.load(src)
    prompt = str(data["prompt"])
    steps = sorted({int(k.split("_")[1]) for k in data.files if k.startswith("obs_")})
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    out = {"metadata": np.array(json.dumps(client.get_server_metadata()))}
    for i in steps:
        prefix = f"obs_{i}_"
        obs = {
            k[len(prefix) :].replace("__", "/"): data[k] for k in data.files if k.startswith(prefix)
        }
        obs["prompt"] = prompt
        obs["reset"] = i == 0  # openpi's client has no reset message: the flag starts an episode
        out[f"actions_{i}"] = np.asarray(client.infer(obs)["actions"])
        if i == 0:
            # A bad observation raises on the client; the same connection goes on.
            try:
                client.infer({"prompt": prompt, "state": np.zeros(2, np.float32)})
            except RuntimeError as err:
                out["error"] = np.array(str(err))
    np.savez(dst, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
