"""The evaluation stage: rollouts of a trained policy in a simulator."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from collage.experiment.graph import Stage, stage
from collage.experiment.stages.common import EVAL, POLICY_DIR, write_json

ENVS = ("metaworld",)


@stage("evaluate", cost=3.0)
class Evaluate(Stage):
    """`episodes` rollouts from fixed start states (the same for every method); success
    as the simulator reports it. `workers` simulator processes (the stage's threads)."""

    env: str
    task: str
    episodes: int
    seed: int
    max_steps: int
    workers: int
    device: str
    image_size: int

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.envs.metaworld import evaluate as rollouts
        from collage.policy.rollout import load_policy

        policy = load_policy(inputs["policy"] / POLICY_DIR / "policy.pt", device=self.device)
        res = rollouts(
            policy,
            self.task,
            episodes=self.episodes,
            seed=self.seed,
            workers=self.workers,
            max_steps=self.max_steps,
            image_size=self.image_size,
        )
        write_json(work / EVAL, res.to_dict())
