"""The inline backend: one stage at a time in this process (debugging; `pdb` works)."""

from __future__ import annotations

from collections.abc import Mapping

from collage.errors import UserError
from collage.experiment.executors.driver import Backend, Completion
from collage.experiment.executors.task import Task, execute
from collage.experiment.graph import Node, Resources


class InlineBackend(Backend):
    """One stage at a time, in this process."""

    def __init__(self) -> None:
        self._done: list[Completion] = []

    def fits(self, res: Resources, running: Mapping[str, Node]) -> bool:
        return not running

    def start(self, node: Node, task: Task) -> None:
        try:
            out = execute(task, lambda rep: self.on_progress(task.key, rep))
            self._done.append(Completion(task.key, output=out))
        except UserError as err:
            self._done.append(Completion(task.key, user_error=str(err)))

    def wait(self) -> list[Completion]:
        out, self._done = self._done, []
        return out
