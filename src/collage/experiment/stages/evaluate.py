"""Evaluation stages: rollouts of a trained policy in a simulator; scores on held-out
target demonstrations (offline evaluation)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from collage.experiment.graph import Stage, stage
from collage.experiment.stages.common import EVAL, OFFLINE, POLICY_DIR, open_data, write_json

VIDEO = "episode0.mp4"


@stage("evaluate", cost=3.0)
class Evaluate(Stage):
    """`episodes` rollouts from fixed start states (the same for every method); success
    as the simulator reports it. `workers` simulator processes (the stage's threads).

    metaworld: `task` is a Meta-World task, start states from `seed`. libero: `task` is
    a task of `suite`; episode i starts from its official init state i, the policy sees
    frames of `image_size` in `image_orientation` (as the reader gave the training data)
    and the training data's `instruction`."""

    env: str
    task: str
    episodes: int
    seed: int
    max_steps: int
    workers: int
    device: str
    image_size: int
    suite: str = ""
    image_orientation: str = "as-stored"
    instruction: str = ""
    settle_steps: int = 0
    video: bool = False
    step: int = 0  # a snapshot of the training (`[eval].at_steps`); 0: the final policy

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.policy.rollout import load_policy
        from collage.policy.train import snapshot_path

        folder = inputs["policy"] / POLICY_DIR
        path = snapshot_path(folder, self.step) if self.step else folder
        policy = load_policy(path, device=self.device)
        video = work / VIDEO if self.video else None
        if self.env == "libero":
            from collage.envs.libero import evaluate as libero_rollouts

            res = libero_rollouts(
                policy,
                self.task,
                suite=self.suite,
                episodes=self.episodes,
                seed=self.seed,
                workers=self.workers,
                max_steps=self.max_steps,
                video_path=video,
                image_size=self.image_size,
                image_orientation=self.image_orientation,
                instruction=self.instruction or None,
                settle_steps=self.settle_steps,
            )
        else:
            from collage.envs.metaworld import evaluate as metaworld_rollouts

            res = metaworld_rollouts(
                policy,
                self.task,
                episodes=self.episodes,
                seed=self.seed,
                workers=self.workers,
                max_steps=self.max_steps,
                image_size=self.image_size or None,
                video_path=video,
            )
        doc = res.to_dict()
        if doc.get("video_path"):  # the stage folder moves when it is committed
            doc["video_path"] = VIDEO
        write_json(work / EVAL, doc)


@stage("score", cost=0.5)
class Score(Stage):
    """The held-out demonstration of a fold scored by that fold's policy
    (collage.policy.offline): action log-likelihood and error in raw action units.

    Inputs: policy (the fold's train stage), held_out (the fold's held-out data stage);
    features:target and features:prior when the policy reads frozen visual features (the
    held-out demonstration's own embed stage and the prior's)."""

    device: str

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        from collage.experiment.stages.policy import frozen_features
        from collage.policy.offline import score_held_out

        score = score_held_out(
            inputs["policy"] / POLICY_DIR,
            open_data(inputs["held_out"]),
            features=frozen_features(inputs),
            device=self.device,
        )
        write_json(work / OFFLINE, score.to_dict())
