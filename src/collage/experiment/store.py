"""The content-addressed stage store: `<root>/<kind>/<key>/` holds a finished stage.

A folder named by its key is always complete: a stage builds into an attempt folder of
its own (`.<key>.<host>-<pid>-<nonce>.work`), writes its record (`_stage.json`: what it
was, what it cost, a size and hash for every file) and renames the folder to `<key>` in
one step. Two executors that race on one stage — two runs sharing a cache, or a Ray
task retried on another machine — each build in their own attempt folder; the first
rename wins and the loser, whose rename finds the key taken, deletes its attempt and
uses the winner's folder. Nothing is locked, so this holds on storage shared by many
machines as long as rename is atomic there (POSIX file systems, NFS).

Its files are listed with sizes, mtimes and hashes in `checksums.json` (collage.integrity,
the format the embedding store uses too). Every lookup checks the sizes and re-hashes the
small files and any file whose mtime changed (`check_on_open`): an entry edited in place
is set aside and rebuilt, never served; `collage cache verify` re-hashes everything.

An attempt folder is also where an interrupted stage resumes from (generated task files,
committed embedding shards, training checkpoints): a new attempt adopts, by an atomic
rename, a folder whose owner is provably dead (a process on this host that no longer
exists). An attempt whose owner is alive (on this host, or with a heartbeat younger than
`LEASE_S` from another host) is waited for instead of duplicated; one from another host
whose heartbeat stopped is left alone and the stage starts afresh.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import secrets
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from collage.integrity import MANIFEST, check_hashes, check_on_open, write_manifest

log = logging.getLogger(__name__)

RECORD = "_stage.json"
OWNER = ".owner.json"
HEARTBEAT = ".heartbeat"
HEARTBEAT_S = 5.0
LEASE_S = 60.0  # a heartbeat older than this means the attempt's owner is gone
POLL_S = 0.5


@dataclass(frozen=True)
class StageOutput:
    """A finished stage: where its files are and what it cost when it was computed."""

    kind: str
    key: str
    path: Path
    seconds: float
    cpu_seconds: float
    cached: bool
    record: Mapping[str, Any] = field(default_factory=dict)

    def file(self, name: str) -> Path:
        return self.path / name


class DamagedEntry(RuntimeError):
    """A folder named by its key whose record is missing or unreadable."""


def _host_id() -> str:
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()[:8]
    except OSError:
        boot = "0"
    return f"{socket.gethostname()}:{boot}"


def _start_time(pid: int) -> str:
    """The process's start time (field 22 of /proc/<pid>/stat): tells a reused pid apart."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[1].split()[19]


def _alive(pid: int, started: str) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not started or _start_time(pid) in ("", started)


@dataclass(frozen=True)
class Attempt:
    """One attempt folder and who owns it."""

    path: Path
    host: str
    pid: int
    started: str
    heartbeat: float  # mtime of the heartbeat file (0: none)

    def state(self, now: float) -> str:
        """'live', 'dead' (adoptable: its owner provably gone) or 'stale' (another host's,
        silent for longer than the lease: not ours to take over, not worth waiting for)."""
        if self.host == _host_id():
            # This process builds one stage at a time: an attempt it owns that it is not
            # building now was left by an earlier failure in it.
            mine = self.pid == os.getpid()
            return "live" if not mine and _alive(self.pid, self.started) else "dead"
        return "live" if now - self.heartbeat < LEASE_S else "stale"


class StageStore:
    """Stage outputs under `root/<kind>/<key>/`."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def final_dir(self, kind: str, key: str) -> Path:
        return self.root / kind / key

    def lookup(self, kind: str, key: str) -> StageOutput | None:
        """The finished stage, or None (a damaged one is set aside, so it is rebuilt). Each
        time: the record parses, every file it lists has its size, and small or touched
        files their hash (`check_on_open`); `verify` checks every hash."""
        final = self.final_dir(kind, key)
        if not final.exists():
            return None
        try:
            record = json.loads((final / RECORD).read_text())
            # The record names its kind and key: a folder renamed or swapped with another
            # (its files and checksums consistent, only in the wrong place) is damage too,
            # never another stage's output served under this key.
            problems = _record_problems(record, kind, key) or (
                check_on_open(final) if (final / MANIFEST).is_file() else [f"{MANIFEST} is missing"]
            )
            if problems:
                raise DamagedEntry("; ".join(problems))
        except (OSError, ValueError, DamagedEntry) as err:
            self._set_aside(final, err)
            return None
        return StageOutput(
            kind,
            key,
            final,
            float(record.get("seconds", 0.0)),
            float(record.get("cpu_seconds", 0.0)),
            cached=True,
            record=record,
        )

    def verify(self, kind: str, key: str) -> list[str]:
        """Problems with a finished stage's files (hash mismatches included); [] if sound."""
        return check_stage_entry(self.final_dir(kind, key)) + check_hashes(
            self.final_dir(kind, key)
        )

    def _set_aside(self, final: Path, err: BaseException) -> None:
        """A damaged entry is renamed out of the way (kept for inspection) and rebuilt."""
        # A nonce: two entries set aside within a second must not collide (a failed
        # rename would leave the damage in place and the build loop would spin).
        aside = final.with_name(f".{final.name}.damaged-{int(time.time())}-{secrets.token_hex(3)}")
        log.warning(
            "%s: damaged stage output (%s); set aside as %s, recomputing", final, err, aside.name
        )
        with contextlib.suppress(OSError):
            os.rename(final, aside)

    # -- building -------------------------------------------------------------------------

    def attempts(self, kind: str, key: str) -> list[Attempt]:
        out = []
        for p in sorted((self.root / kind).glob(f".{key}.*.work")):
            try:
                owner = json.loads((p / OWNER).read_text())
                beat = (p / HEARTBEAT).stat().st_mtime if (p / HEARTBEAT).exists() else 0.0
                out.append(
                    Attempt(p, owner["host"], int(owner["pid"]), owner.get("started", ""), beat)
                )
            except (OSError, ValueError, KeyError):
                # Being created or adopted right now, or left half-made by a crash: an
                # owner file always comes first, so without one it is only ours to skip.
                continue
        return out

    def build(
        self,
        kind: str,
        key: str,
        build: Callable[[Path], None],
        record: Mapping[str, Any],
        *,
        cpu_clock: Callable[[], float],
    ) -> StageOutput:
        """Return the finished stage, building it with `build(work)` if needed."""
        while True:
            found = self.lookup(kind, key)
            if found is not None:
                return found
            now = time.time()
            attempts = self.attempts(kind, key)
            if any(a.state(now) == "live" for a in attempts):
                time.sleep(POLL_S)  # someone is building it: wait for their result
                continue
            dead = [a for a in attempts if a.state(now) == "dead"]
            claimed = self._claim(kind, key, dead[0] if dead else None)
            if claimed is None:
                continue  # another process adopted that attempt first: look again
            work, resumed = claimed
            try:
                return self._build_in(work, kind, key, build, record, resumed, cpu_clock)
            except FileExistsError:
                continue  # lost the race at commit time: the winner's folder is there

    def _claim(self, kind: str, key: str, dead: Attempt | None) -> tuple[Path, bool] | None:
        """A new attempt folder of ours: the dead attempt adopted (None if another process
        took it first), else a fresh one. Returns (folder, resumed)."""
        parent = self.root / kind
        parent.mkdir(parents=True, exist_ok=True)
        mine = parent / f".{key}.{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}.work"
        if dead is not None:
            try:
                # Our owner file first, so from now on the folder looks live to everyone
                # else; then the atomic rename, which only one adopter wins.
                _write_owner(dead.path)
                os.rename(dead.path, mine)
            except OSError:
                return None
            _write_owner(mine)
            log.info("%s %s: resuming from %s", kind, key[:8], dead.path.name)
            return mine, True
        # The owner file is written before the folder gets its attempt name, so every
        # folder the attempts() glob sees has one.
        staging = parent / f".{mine.name}.new"
        staging.mkdir()
        _write_owner(staging)
        os.rename(staging, mine)
        return mine, False

    def _build_in(
        self,
        work: Path,
        kind: str,
        key: str,
        build: Callable[[Path], None],
        record: Mapping[str, Any],
        resumed: bool,
        cpu_clock: Callable[[], float],
    ) -> StageOutput:
        t0, c0 = time.perf_counter(), cpu_clock()
        with _heartbeat(work):
            build(work)
        seconds, cpu = time.perf_counter() - t0, cpu_clock() - c0
        for name in (OWNER, HEARTBEAT):
            (work / name).unlink(missing_ok=True)
        full = {
            **record,
            "key": key,
            "seconds": seconds,
            "cpu_seconds": cpu,
            "resumed": resumed,
            "host": socket.gethostname(),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        text = json.dumps(full, indent=1, sort_keys=True)
        outputs = [p.relative_to(work).as_posix() for p in sorted(work.rglob("*")) if p.is_file()]
        write_manifest(work, outputs, pending={RECORD: text.encode()})
        tmp = work / f".{RECORD}.partial"
        tmp.write_text(text)
        os.replace(tmp, work / RECORD)
        final = self.final_dir(kind, key)
        try:
            os.rename(work, final)
        except OSError as err:
            if err.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            log.info("%s %s: finished elsewhere first; using that result", kind, key[:8])
            shutil.rmtree(work, ignore_errors=True)
            raise FileExistsError(final) from None
        return StageOutput(kind, key, final, seconds, cpu, cached=False, record=full)


def is_stage_entry(folder: Path) -> bool:
    return (folder / RECORD).is_file()


def check_stage_entry(folder: Path) -> list[str]:
    """Cheap checks of a finished stage: its record parses and names its kind and key."""
    try:
        record = json.loads((folder / RECORD).read_text())
    except (OSError, ValueError) as err:
        return [f"{RECORD} is not readable JSON ({err})"]
    # Only the key: a folder checked on its own may have been copied out of `<kind>/`.
    return _record_problems(record, None, folder.name)


def _record_problems(record: object, kind: str | None, key: str) -> list[str]:
    """Whether a parsed record describes the stage `<kind>/<key>` (what every lookup and
    `cache verify` check: a stage folder moved to another key's name is not that stage)."""
    if not isinstance(record, dict):
        return [f"{RECORD} is not a JSON object"]
    if record.get("key") != key:
        return [
            f"{RECORD} describes key {str(record.get('key'))[:12]}, not this folder's {key[:12]}"
        ]
    if kind is not None and record.get("stage", kind) != kind:
        return [f"{RECORD} describes a {record.get('stage')} stage, not {kind}"]
    return []


def _write_owner(folder: Path) -> None:
    pid = os.getpid()
    owner = {
        "host": _host_id(),
        "pid": pid,
        "started": _start_time(pid),
        "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    tmp = folder / f"{OWNER}.partial"
    tmp.write_text(json.dumps(owner))
    os.replace(tmp, folder / OWNER)
    (folder / HEARTBEAT).touch()


@contextlib.contextmanager
def _heartbeat(folder: Path) -> Iterator[None]:
    """Touch the attempt's heartbeat file every few seconds while the stage runs, so other
    machines can tell a live attempt from an abandoned one."""
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(HEARTBEAT_S):
            with contextlib.suppress(OSError):
                os.utime(folder / HEARTBEAT)

    thread = threading.Thread(target=beat, name="stage-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
