"""The LIBERO install step: status, the one-line error, the config file, idempotence."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from collage.envs.libero import install
from collage.errors import UserError

INSTALLED = install.status().ok


def test_missing_pieces_stop_with_one_line_saying_how(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(install, "PACKAGES", {**install.PACKAGES, "no-such-dist-x": "1.0"})
    ok, reason = install.available()
    assert not ok and "no-such-dist-x==1.0" in reason
    with pytest.raises(UserError) as err:
        install.require()
    message = str(err.value)
    assert "make libero" in message and "\n" not in message


@pytest.mark.skipif(not INSTALLED, reason="LIBERO not installed (`make libero`)")
def test_config_lives_in_the_environment_and_nothing_prompts(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != install.CONFIG_ENV}
    env["HOME"] = str(tmp_path / "home")  # LIBERO's default is ~/.libero: never touched
    code = (
        "from collage.envs.libero.install import configure; p = configure(); "
        "import libero.libero as L; print(p); print(L.config_file)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        stdin=subprocess.DEVNULL,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    ours, libero_reads = out.split()
    assert ours == libero_reads == str(Path(sys.prefix) / "share/collage/libero/config.yaml")
    text = Path(ours).read_text()
    assert f"assets: {install.libero_root() / 'assets'}" in text
    assert not (tmp_path / "home").exists()


@pytest.mark.skipif(not INSTALLED, reason="LIBERO not installed (`make libero`)")
def test_a_users_config_folder_is_respected(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    mine = tmp_path / "cfg"
    mine.mkdir()
    (mine / "config.yaml").write_text("benchmark_root: /mine\n")
    monkeypatch.setenv(install.CONFIG_ENV, str(mine))
    assert install.configure() == mine / "config.yaml"
    assert (mine / "config.yaml").read_text() == "benchmark_root: /mine\n"
    other = tmp_path / "empty"
    monkeypatch.setenv(install.CONFIG_ENV, str(other))
    assert "bddl_files:" in install.configure().read_text()  # written where asked


@pytest.mark.skipif(not INSTALLED, reason="LIBERO not installed (`make libero`)")
def test_rerun_finds_everything_installed() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "collage.envs.libero"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "already installed" in done.stdout
    assert install.libero_root() is not None
    assets = install.libero_root() / "assets"
    assert install.assets_complete(assets)
