"""MetaWorld tasks by difficulty, and the task presets the CLI and the demo use.

The paper groups MetaWorld into Easy / Medium / Hard / Very-Hard (following pi-RL, which follows the
split of Seo et al. 2022, "Masked World Models for Visual Control", itself from Seo et al. 2022,
"Reinforcement Learning with Action-Free Pre-Training from Videos"). DIFFICULTY is that split for all
50 v3 tasks: 28 easy, 11 medium, 6 hard, 5 very hard.

The presets use tasks whose scripted expert succeeds reliably and quickly, so that collection is
cheap. Measured here (state-only, 12 layouts each, first-success step; see the module docstring of
``evta.envs.calibrate`` to re-measure): every preset task's expert succeeded 12/12 within 117 steps.
"""

from __future__ import annotations

DIFFICULTY: dict[str, list[str]] = {
    "easy": [
        "button-press-v3", "button-press-topdown-v3", "button-press-topdown-wall-v3", "button-press-wall-v3",
        "coffee-button-v3", "dial-turn-v3", "door-close-v3", "door-lock-v3", "door-open-v3", "door-unlock-v3",
        "drawer-close-v3", "drawer-open-v3", "faucet-close-v3", "faucet-open-v3", "handle-press-v3",
        "handle-press-side-v3", "handle-pull-v3", "handle-pull-side-v3", "lever-pull-v3", "peg-unplug-side-v3",
        "plate-slide-v3", "plate-slide-back-v3", "plate-slide-back-side-v3", "plate-slide-side-v3",
        "reach-v3", "reach-wall-v3", "window-close-v3", "window-open-v3",
    ],
    "medium": [
        "basketball-v3", "bin-picking-v3", "box-close-v3", "coffee-pull-v3", "coffee-push-v3", "hammer-v3",
        "peg-insert-side-v3", "push-wall-v3", "soccer-v3", "sweep-v3", "sweep-into-v3",
    ],
    "hard": ["assembly-v3", "hand-insert-v3", "pick-out-of-hole-v3", "pick-place-v3", "push-v3", "push-back-v3"],
    "very_hard": ["shelf-place-v3", "disassemble-v3", "stick-pull-v3", "stick-push-v3", "pick-place-wall-v3"],
}

# Expert first-success steps (median / max over 12 layouts) measured for the preset tasks:
# drawer-close 78/79, button-press 60/61, reach 40/54, coffee-push 55/58, hammer 67/77, push-wall 83/86,
# push 58/61, pick-place 50/54, hand-insert 59/66, stick-push 71/79, pick-place-wall 91/117.
PRESET_TASKS: dict[str, list[str]] = {
    "smoke": ["drawer-close-v3"],
    "demo": ["drawer-close-v3", "button-press-v3", "coffee-push-v3", "hammer-v3", "push-v3", "stick-push-v3"],
    "full": [
        "drawer-close-v3", "button-press-v3", "reach-v3",
        "coffee-push-v3", "hammer-v3", "push-wall-v3",
        "push-v3", "pick-place-v3", "hand-insert-v3",
        "stick-push-v3", "pick-place-wall-v3",
    ],
}


def difficulty_of(task: str) -> str:
    """``"easy" | "medium" | "hard" | "very_hard"`` for a MetaWorld env name."""
    for level, tasks in DIFFICULTY.items():
        if task in tasks:
            return level
    raise ValueError(f"unknown MetaWorld task {task!r}: it is in no difficulty level")


def resolve_tasks(names: list[str]) -> list[str]:
    """Expand preset names (``smoke``, ``demo``, ``full``) and difficulty levels; keep order, drop repeats."""
    out: list[str] = []
    for name in names:
        expanded = PRESET_TASKS.get(name) or DIFFICULTY.get(name) or [name]
        for task in expanded:
            difficulty_of(task)  # validates the name
            if task not in out:
                out.append(task)
    if not out:
        raise ValueError("no tasks given")
    return out
