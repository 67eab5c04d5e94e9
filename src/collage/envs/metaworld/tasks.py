"""Meta-World task names, the ML45 / MT50 splits, one instruction per task, seed ranges.

Task names are Meta-World's environment names without the version suffix
("bin-picking" for "bin-picking-v3"); both spellings are accepted everywhere.
"""

from __future__ import annotations

from collage.errors import UserError

ENV_VERSION = "v3"

# LIBERO-style imperative instructions, one per MT50 task (the language every demo of a
# task carries, and what a policy is given at evaluation).
INSTRUCTIONS: dict[str, str] = {
    "assembly": "put the ring on the peg",
    "basketball": "put the ball in the basket",
    "bin-picking": "move the cube from the red bin to the blue bin",
    "box-close": "put the lid on the box",
    "button-press-topdown": "press the button from the top",
    "button-press-topdown-wall": "press the button from the top behind the wall",
    "button-press": "press the button",
    "button-press-wall": "press the button behind the wall",
    "coffee-button": "press the button on the coffee machine",
    "coffee-pull": "pull the mug away from the coffee machine",
    "coffee-push": "push the mug under the coffee machine",
    "dial-turn": "turn the dial",
    "disassemble": "take the ring off the peg",
    "door-close": "close the door",
    "door-lock": "lock the door",
    "door-open": "open the door",
    "door-unlock": "unlock the door",
    "hand-insert": "put the block in the hole",
    "drawer-close": "close the drawer",
    "drawer-open": "open the drawer",
    "faucet-open": "turn on the faucet",
    "faucet-close": "turn off the faucet",
    "hammer": "hammer the nail into the wall",
    "handle-press-side": "press the handle down from the side",
    "handle-press": "press the handle down",
    "handle-pull-side": "pull the handle up from the side",
    "handle-pull": "pull the handle up",
    "lever-pull": "pull the lever up",
    "pick-place-wall": "pick up the puck and put it at the goal behind the wall",
    "pick-out-of-hole": "pick the peg out of the hole",
    "pick-place": "pick up the puck and put it at the goal",
    "plate-slide": "slide the plate into the cabinet",
    "plate-slide-side": "slide the plate into the cabinet from the side",
    "plate-slide-back": "slide the plate out of the cabinet",
    "plate-slide-back-side": "slide the plate out of the cabinet to the side",
    "peg-insert-side": "insert the peg into the hole from the side",
    "peg-unplug-side": "unplug the peg from the side",
    "soccer": "kick the ball into the goal",
    "stick-push": "push the thermos with the stick",
    "stick-pull": "pull the thermos with the stick",
    "push": "push the puck to the goal",
    "push-wall": "push the puck around the wall to the goal",
    "push-back": "pull the puck back to the goal",
    "reach": "move the gripper to the goal",
    "reach-wall": "move the gripper over the wall to the goal",
    "shelf-place": "put the block on the shelf",
    "sweep-into": "sweep the puck into the hole",
    "sweep": "sweep the puck off the table",
    "window-open": "open the window",
    "window-close": "close the window",
}

ML45_TEST: tuple[str, ...] = ("bin-picking", "box-close", "hand-insert", "door-lock", "door-unlock")
MT50: tuple[str, ...] = tuple(INSTRUCTIONS)
ML45_TRAIN: tuple[str, ...] = tuple(t for t in MT50 if t not in ML45_TEST)

SPLITS: dict[str, tuple[str, ...]] = {
    "ml45-train": ML45_TRAIN,
    "ml45-test": ML45_TEST,
    "mt50": MT50,
}

# Seed ranges. Demonstration attempt k of a run with seed S uses S * SEED_STRIDE + k;
# evaluation episode e uses EVAL_SEED_BASE + S * SEED_STRIDE + e. With S < MAX_USER_SEED
# every demo seed is below EVAL_SEED_BASE, so no evaluation start state is ever a
# demonstration's (whatever seeds either side was run with).
SEED_STRIDE = 100_000
MAX_USER_SEED = 10_000
EVAL_SEED_BASE = SEED_STRIDE * MAX_USER_SEED  # 1e9; all seeds stay below 2**31


def canonical_task(name: str) -> str:
    """ "bin-picking" for "bin-picking", "bin-picking-v3" or " Bin-Picking "."""
    task = name.strip().lower()
    if task.endswith(f"-{ENV_VERSION}"):
        task = task[: -len(ENV_VERSION) - 1]
    if task not in INSTRUCTIONS:
        raise UserError(f"task {name!r}: not a Meta-World MT50 task (known: {', '.join(MT50)})")
    return task


def env_name(task: str) -> str:
    """Meta-World's environment name, e.g. "bin-picking-v3"."""
    return f"{canonical_task(task)}-{ENV_VERSION}"


def resolve_tasks(split: str | None = None, tasks: str | None = None) -> tuple[str, ...]:
    """Tasks named by a split ("ml45-train", "ml45-test", "mt50") or a comma list."""
    if (split is None) == (tasks is None):
        raise UserError("--split / --tasks: give exactly one of them")
    if split is not None:
        key = split.strip().lower()
        if key not in SPLITS:
            raise UserError(f"--split: {split!r} is not one of {', '.join(SPLITS)}")
        return SPLITS[key]
    assert tasks is not None
    names = [t for t in (s.strip() for s in tasks.split(",")) if t]
    if not names:
        raise UserError("--tasks: no task names given")
    out: list[str] = []
    for name in names:
        task = canonical_task(name)
        if task not in out:
            out.append(task)
    return tuple(out)


def _check_user_seed(seed: int, what: str) -> None:
    if not 0 <= seed < MAX_USER_SEED:
        raise UserError(f"{what}: seed must be in [0, {MAX_USER_SEED}), got {seed}")


def demo_seed(seed: int, attempt: int) -> int:
    """The simulator seed of demonstration attempt `attempt` in a run with seed `seed`."""
    _check_user_seed(seed, "demo generation")
    if not 0 <= attempt < SEED_STRIDE:
        raise UserError(f"demo generation: more than {SEED_STRIDE} attempts for one task")
    return seed * SEED_STRIDE + attempt


def eval_seed(seed: int, episode: int) -> int:
    """The simulator seed of evaluation episode `episode` for seed `seed`."""
    _check_user_seed(seed, "evaluate")
    if not 0 <= episode < SEED_STRIDE:
        raise UserError(f"evaluate: at most {SEED_STRIDE} episodes per call")
    return EVAL_SEED_BASE + seed * SEED_STRIDE + episode
