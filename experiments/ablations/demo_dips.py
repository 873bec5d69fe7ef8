"""How far a model's p̂ falls below its running maximum along held-out demonstrations, per task.

VOC / VROC reward a p̂ that rises along a successful demonstration. A model can rise on the whole and still
lose both where it drops for a few frames and recovers. Per demonstration this takes the deepest drop of p̂
below its running maximum (0: p̂ never falls), where in the demonstration it happens (a fraction of its
length), and, when the training rollouts store the simulator state, whether the state at the drop looks
like where the training rollouts fail. That check takes the 20 nearest training frames by hand and
object position (``state[0:7]``) and reports the share of them that belong to failed rollouts, beside the
failure share of all training rollouts. With ``proprio`` stored, it also gives the largest hand step
between stored frames in the 5 frames before the drop (median over demos), beside the training rollouts'
99th percentile of hand steps: whether the demonstrator moves faster there than the training data ever does;
and, with the state, how many stored frames the drop comes after the object first moves (by > 1 mm from
where it started; median over demos): whether it is tied to the moment of contact. Beside it, the same
mean deepest drop on the training rollouts' successes: a drop the model also makes on its own training
successes is not the demonstrator's doing.

Demonstrations are the successful episodes of ``--demos`` (a failed one is skipped, as the benchmark does).
VOC / VROC per task at the benchmark's anchors (``--every``), with VOC again without the one anchor of the deepest
drop, and how many of the demos are distinct (on layouts that repeat a deterministic expert repeats itself).
Whether a demo's VOC follows where the training policy succeeds: per demo, the success share of the training
rollouts on its 5 nearest layouts (object and goal at the start, ``state[4:7]`` and ``state[36:39]``); the
demos where that share is 0 and their VOC beside the others', and the correlation of that share with VOC. A
p̂ learned from one policy's rollouts is that policy's success probability; a demonstrator that succeeds
where the policy never does runs against it.

Which input the drop comes from: the same mean deepest drop on the demos with one input replaced, at every
frame, by its mean over the task's training rollouts (one column per observation key the model reads), and
with single-frame windows (every frame of a window the anchor's own: a drop that stays is read from one
frame, not from motion). With ``proprio`` stored, the gripper opening (``proprio[:, 3]``, mean of each
episode's least) of the demos beside the training rollouts'.

``--gripper-noise σ`` (MetaWorld expert demos only) replays every demo with the same expert, seed and layout
but N(0, σ²) added to the gripper action (an independent stream per demo, nothing else changed), and reports
the mean deepest drop on the replayed demos, their least gripper opening and how many still succeed: whether
the drop comes from how the demonstrator holds its gripper. Each replay is first run without the noise and
must store exactly the demo's frames; a demo that does not replay is an error naming it.

    .venv/bin/python experiments/ablations/demo_dips.py --data runs/policy/data/seed0 \
        runs/policy/runs/seed0/td runs/policy/runs/seed0/mc

Nothing here is timed. Prints a table and writes runs/experiments/demo_dips.json.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import torch

from evta.config import opt, required
from evta.data.layouts import METAWORLD_GOAL, METAWORLD_OBJECT, METAWORLD_STATE_DIM
from evta.data.store import open_store
from evta.data.windows import eval_anchors
from evta.eval.evaluate import evaluate
from evta.eval.metrics import voc
from evta.models.factory import load_model
from evta.results import Column, parse_config, print_table, write_result

NEIGHBOURS = 20
LAYOUT_NEIGHBOURS = 5


@dataclasses.dataclass
class DemoDipsConfig:
    """The options of ``demo_dips.py``."""

    data: str = required("an `evta demo` seed's data directory (eval_demos, train_rollouts)")
    out: str = opt("runs/experiments/demo_dips.json", "JSON written here")
    demos: str = opt("eval_demos", "the split of --data whose successes are read as demonstrations (e.g. "
                                   "eval_cross_demos, the second demonstrator's)")
    every: int = opt(3, "VOC / VROC anchor spacing in stored frames (the benchmark's --every)")
    gripper_noise: float = opt(0.0, "replay the MetaWorld expert demos with N(0, σ²) on the gripper action "
                                    "(0: no replay)")
    runs: list[str] = opt([], "run directories holding model/ (an `evta demo` method's or `evta train --out`)",
                          positional=True, nargs="+")


def deepest_drop(p: np.ndarray) -> tuple[float, int]:
    """The largest ``max(p[:t+1]) − p[t]`` over ``t``, and the first ``t`` where it is reached."""
    drop = np.maximum.accumulate(p) - p
    t = int(drop.argmax())
    return float(drop[t]), t


def _hand_steps(ep) -> np.ndarray | None:
    proprio = ep.observations.get("proprio")
    return None if proprio is None else np.linalg.norm(np.diff(np.asarray(proprio[:, :3], np.float64), axis=0), axis=1)


def first_motion(positions: np.ndarray | None) -> int | None:
    """The first stored frame whose object position (``state[4:7]`` of :func:`_positions`) is more than 1 mm
    from its start."""
    if positions is None:
        return None
    moved = np.flatnonzero(np.linalg.norm(positions[:, 4:7] - positions[0, 4:7], axis=1) > 1e-3)
    return int(moved[0]) if len(moved) else None


def _positions(ep) -> np.ndarray | None:
    state = ep.observations.get("state")
    return None if state is None or state.shape[-1] < 7 else np.asarray(state[:, :7], np.float64)


def _mean_inputs(rollouts, keys: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """Per task, each observation key's mean frame over the training rollouts, in the key's dtype."""
    sums: dict[str, dict[str, np.ndarray]] = {}
    counts: dict[str, int] = {}
    for i, record in enumerate(rollouts.records):
        obs = rollouts[i].observations
        task = sums.setdefault(record["task"], {})
        for key in keys:
            task[key] = task.get(key, 0.0) + np.asarray(obs[key], np.float64).sum(axis=0)
        counts[record["task"]] = counts.get(record["task"], 0) + len(obs[keys[0]])
    dtypes = {key: rollouts[0].observations[key].dtype for key in keys}
    return {task: {key: (v / counts[task]).astype(dtypes[key]) for key, v in per.items()}
            for task, per in sums.items()}


def ablated_drops(model, episode, means: dict[str, np.ndarray]) -> dict[str, float]:
    """The deepest drop with each key of ``means`` replaced by its mean frame, and with single-frame windows."""
    out = {}
    for key, mean in means.items():
        observations = {**episode.observations, key: np.broadcast_to(mean, episode.observations[key].shape)}
        out[key] = deepest_drop(model.predict(dataclasses.replace(episode, observations=observations)))[0]
    still = np.repeat(np.arange(episode.num_frames)[:, None], model.window, axis=1)
    with torch.no_grad():
        p = model.score_windows(episode.task, episode.observations, still).float().cpu().numpy()
    out["single_frame"] = deepest_drop(p)[0]
    return out


class GripperNoise:
    """A policy's actions with N(0, σ²) added to the gripper action (the 4th), clipped to [-1, 1]."""

    def __init__(self, policy, sigma: float, seed: int):
        self.policy, self.sigma, self.rng = policy, float(sigma), np.random.default_rng(seed)
        self.name, self.task = f"{policy.name}+gripper-noise", policy.task

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action = np.array(self.policy.act(obs), dtype=np.float32)
        action[3] = np.clip(action[3] + self.sigma * self.rng.standard_normal(), -1.0, 1.0)
        return action

    def params(self) -> dict[str, float]:
        return {**self.policy.params(), "gripper_noise": self.sigma}


def replay(store, index: int, sigma: float, envs: dict):
    """Demo ``index`` of ``store`` replayed by its expert with ``sigma`` on the gripper (see the module doc)."""
    from evta.envs.metaworld import MetaWorldEnv
    from evta.envs.policies import ExpertPolicy, rollout

    demo = store[index]
    meta, where = demo.meta, f"{store.root}: episode {store.records[index]['id']}"
    if meta.get("source") != "metaworld" or meta.get("policy") != "expert":
        raise ValueError(f"{where}: field 'meta': --gripper-noise replays MetaWorld expert demos; this one has "
                         f"source {meta.get('source')!r}, policy {meta.get('policy')!r}")
    cameras = [k for k, f in demo.schema.items() if f.kind == "image"]
    key = (meta["env_name"], meta["layout_seed"], meta["layouts"], meta["max_steps"], demo.frame_skip)
    if key not in envs:
        size = tuple(demo.observations[cameras[0]].shape[1:3]) if cameras else None
        envs[key] = MetaWorldEnv(meta["env_name"], cameras=cameras, size=size, max_steps=meta["max_steps"],
                                 seed=meta["layout_seed"], render_every=demo.frame_skip, layouts=meta["layouts"])
    env = envs[key]
    again = rollout(env, ExpertPolicy(meta["env_name"]), seed=meta["seed"], frame_skip=demo.frame_skip)
    if any(not np.array_equal(again.observations[k], v) for k, v in demo.observations.items() if k in again.observations):
        raise ValueError(f"{where}: field 'observations': the expert does not replay this demo exactly (another "
                         "camera setup or simulator version?)")
    return rollout(env, GripperNoise(ExpertPolicy(meta["env_name"]), sigma, seed=index), seed=meta["seed"],
                   frame_skip=demo.frame_skip)


def _least_opening(store, task: str) -> float | None:
    values = [float(store[i].observations["proprio"][:, 3].min()) for i, r in enumerate(store.records)
              if r["task"] == task and "proprio" in store[i].observations]
    return float(np.mean(values)) if values else None


def voc_without_deepest_drop(model, episode, every: int) -> tuple[float, float]:
    """VOC at the benchmark's anchors, and again with the one anchor of the deepest drop left out: how much of
    the VOC one short drop costs."""
    p = model.predict(episode, eval_anchors(episode.num_frames, every))
    depth, t = deepest_drop(p)
    return voc(p), (voc(np.delete(p, t)) if depth > 0 else voc(p))


class Successes:
    """The successful episodes of a store, indexed from 0 (``records``, ``[i]``, ``root``): the demonstrations,
    as the benchmark's VOC / VROC read them (a failed one is skipped)."""

    def __init__(self, store):
        self.store, self.root = store, store.root
        self._index = [i for i, r in enumerate(store.records) if r["success"]]
        self.records = [store.records[i] for i in self._index]

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int):
        return self.store[self._index[i]]


def _layout(ep) -> np.ndarray | None:
    """An episode's layout: the object's and the goal's position at the start (:mod:`evta.data.layouts`)."""
    state = ep.observations.get("state")
    if state is None or state.shape[-1] != METAWORLD_STATE_DIM:
        return None
    return np.concatenate([state[0, METAWORLD_OBJECT], state[0, METAWORLD_GOAL]])


def layout_success(rollouts, demos, task: str) -> np.ndarray | None:
    """Per demo of ``task``, the success share of the training rollouts on the 5 nearest layouts: how often the
    policy that produced the training data succeeds where the demo is. ``None`` without the simulator state."""
    train = [(_layout(rollouts[i]), r["success"]) for i, r in enumerate(rollouts.records) if r["task"] == task]
    if not train or train[0][0] is None:
        return None
    where = np.array([w for w, _ in train])
    success = np.array([ok for _, ok in train], np.float64)
    shares = []
    for i, record in enumerate(demos.records):
        if record["task"] == task:
            nearest = np.argsort(np.linalg.norm(where - _layout(demos[i]), axis=1))[:LAYOUT_NEIGHBOURS]
            shares.append(success[nearest].mean())
    return np.array(shares)


def _layout_row(shares: np.ndarray | None, vocs: list[float]) -> dict[str, float | int | None]:
    if shares is None:
        return {}
    vocs_ = np.asarray(vocs, np.float64)
    hopeless = shares == 0
    spread = shares.std() > 0 and vocs_.std() > 0
    return {"hopeless_demos": int(hopeless.sum()),
            "voc_hopeless": float(vocs_[hopeless].mean()) if hopeless.any() else None,
            "voc_elsewhere": float(vocs_[~hopeless].mean()) if (~hopeless).any() else None,
            "layout_voc_corr": float(np.corrcoef(shares, vocs_)[0, 1]) if spread else None}


def _distinct(store, indices: list[int]) -> int:
    """How many of the episodes hold different observations (a deterministic demonstrator on a layout that
    repeats stores the same episode again)."""
    return len({hashlib.sha1(b"".join(np.ascontiguousarray(v).tobytes() for _, v in sorted(store[i].observations.items())))
                .hexdigest() for i in indices})


def _voc_vroc(model, episodes: list, every: int) -> tuple[float, float]:
    task = next(iter(evaluate(model, episodes, [], every=every)["tasks"].values()))
    return task["voc"], task["vroc"]


def _replayed_row(model, episodes: list | None, every: int) -> dict[str, float]:
    if not episodes:
        return {}
    voc, vroc = _voc_vroc(model, episodes, every)
    return {"replayed_voc": voc, "replayed_vroc": vroc, "replayed_drop": float(np.mean([deepest_drop(model.predict(ep))[0] for ep in episodes])),
            "replayed_opening": float(np.mean([ep.observations["proprio"][:, 3].min() for ep in episodes]))
            if "proprio" in episodes[0].observations else None,
            "replayed_success": float(np.mean([ep.success for ep in episodes]))}


def main(argv: list[str] | None = None) -> None:
    args = parse_config(DemoDipsConfig, __doc__, argv)
    demos = Successes(open_store(Path(args.data) / args.demos))
    rollouts = open_store(Path(args.data) / "train_rollouts")
    frames: dict[str, list[np.ndarray]] = {}
    failed: dict[str, list[np.ndarray]] = {}
    steps: dict[str, list[np.ndarray]] = {}
    for i, record in enumerate(rollouts.records):
        hand = _hand_steps(rollouts[i])
        if hand is not None and len(hand):
            steps.setdefault(record["task"], []).append(hand)
        positions = _positions(rollouts[i])
        if positions is not None:
            frames.setdefault(record["task"], []).append(positions)
            failed.setdefault(record["task"], []).append(np.full(len(positions), not record["success"]))
    pooled = {task: (np.concatenate(frames[task]), np.concatenate(failed[task])) for task in frames}
    step_p99 = {task: float(np.quantile(np.concatenate(v), 0.99)) for task, v in steps.items()}
    fail_rate = {task: float(np.mean([not r["success"] for r in rollouts.records if r["task"] == task]))
                 for task in {r["task"] for r in rollouts.records}}
    replayed: dict[str, list] = {}
    if args.gripper_noise > 0:
        envs: dict = {}
        for i, record in enumerate(demos.records):
            replayed.setdefault(record["task"], []).append(replay(demos, i, args.gripper_noise, envs))
        for env in envs.values():
            env.close()
    tasks = dict.fromkeys(r["task"] for r in demos.records)
    indices = {task: [i for i, r in enumerate(demos.records) if r["task"] == task] for task in tasks}
    data_rows = {task: {"distinct": _distinct(demos, indices[task]), "demo_opening": _least_opening(demos, task),
                        "train_opening": _least_opening(rollouts, task)} for task in tasks}
    shares = {task: layout_success(rollouts, demos, task) for task in tasks}
    mean_inputs: dict[tuple[str, ...], dict[str, dict[str, np.ndarray]]] = {}
    rows = []
    ablated_keys: list[str] = []
    for run in args.runs:
        model = load_model(Path(run) / "model").eval()
        keys = [key for key in model.observation_keys if key in rollouts[0].observations]
        ablated_keys += [key for key in keys if key not in ablated_keys]
        if tuple(keys) not in mean_inputs:
            mean_inputs[tuple(keys)] = _mean_inputs(rollouts, keys)
        means = mean_inputs[tuple(keys)]
        per_task: dict[str, list[tuple[float, float, float, float, float]]] = {}
        ablations: dict[str, list[dict[str, float]]] = {}
        voc_cut: dict[str, list[float]] = {}
        for i, record in enumerate(demos.records):
            ep = demos[i]
            p = model.predict(ep)
            depth, t = deepest_drop(p)
            near = np.nan
            positions = _positions(ep)
            if positions is not None and record["task"] in pooled:
                where, fails = pooled[record["task"]]
                nearest = np.argsort(np.linalg.norm(where - positions[t], axis=1))[:NEIGHBOURS]
                near = float(fails[nearest].mean())
            hand = _hand_steps(ep)
            before = hand[max(0, t - 5):t] if hand is not None else None
            fast = float(before.max()) if before is not None and len(before) else np.nan
            contact = first_motion(positions)
            after = float(t - contact) if contact is not None else np.nan
            per_task.setdefault(record["task"], []).append((depth, t / max(len(p) - 1, 1), near, fast, after))
            voc_cut.setdefault(record["task"], []).append(voc_without_deepest_drop(model, ep, args.every))
            if record["task"] in means:
                ablations.setdefault(record["task"], []).append(ablated_drops(model, ep, means[record["task"]]))
        own: dict[str, list[float]] = {}
        for i, record in enumerate(rollouts.records):
            if record["success"]:
                own.setdefault(record["task"], []).append(deepest_drop(model.predict(rollouts[i]))[0])
        for task, values in per_task.items():
            depth, at, near, fast, after = np.array(values, np.float64).T
            voc_all, vroc = _voc_vroc(model, [demos[i] for i in indices[task]], args.every)
            rows.append({"run": run, "task": task, "demos": len(values), "distinct": data_rows[task]["distinct"],
                         "voc": voc_all, "voc_without_drop": float(np.mean([c for _, c in voc_cut[task]])),
                         "vroc": vroc, **_layout_row(shares[task], [v for v, _ in voc_cut[task]]),
                         "drop": float(depth.mean()),
                         "drop_max": float(depth.max()), "at": float(np.median(at)),
                         "near_failures": float(np.nanmean(near)) if np.isfinite(near).any() else None,
                         "failure_rate": fail_rate.get(task),
                         "hand_step": float(np.nanmedian(fast)) if np.isfinite(fast).any() else None,
                         "hand_step_p99": step_p99.get(task),
                         "after_contact": float(np.nanmedian(after)) if np.isfinite(after).any() else None,
                         "train_success_drop": float(np.mean(own[task])) if own.get(task) else None,
                         **{f"without_{key}": float(np.mean([a[key] for a in ablations[task]]))
                            for key in (ablations[task][0] if ablations.get(task) else {})},
                         "demo_opening": data_rows[task]["demo_opening"],
                         "train_opening": data_rows[task]["train_opening"],
                         **_replayed_row(model, replayed.get(task), args.every)})
    columns = [Column("run"), Column("task"), Column("demos"), Column("distinct", "distinct demos"),
               Column("voc", "VOC", ".2f"), Column("voc_without_drop", "VOC without the drop's anchor", ".2f"),
               Column("hopeless_demos", f"demos whose {LAYOUT_NEIGHBOURS} nearest training layouts all failed"),
               Column("voc_hopeless", "their VOC", ".2f"), Column("voc_elsewhere", "the others' VOC", ".2f"),
               Column("layout_voc_corr", "corr(training success near the layout, VOC)", ".2f"),
               Column("vroc", "VROC", ".2f"), Column("drop", "mean deepest drop", ".2f"),
               Column("drop_max", "largest", ".2f"), Column("at", "where (median fraction)", ".2f"),
               Column("near_failures", f"{NEIGHBOURS} nearest training frames: failed share", ".2f"),
               Column("failure_rate", "training failure rate", ".2f"),
               Column("hand_step", "hand step before the drop", ".4f"),
               Column("hand_step_p99", "training hand steps, 99th pct", ".4f"),
               Column("after_contact", "frames after the object first moves", ".0f"),
               Column("train_success_drop", "same on training successes", ".2f"),
               *[Column(f"without_{key}", f"drop, {key} replaced by its mean", ".2f") for key in ablated_keys],
               Column("without_single_frame", "drop, single-frame windows", ".2f"),
               Column("demo_opening", "demos' least gripper opening", ".2f"),
               Column("train_opening", "training rollouts' least gripper opening", ".2f"),
               *([Column("replayed_voc", "VOC, replayed", ".2f"), Column("replayed_vroc", "VROC, replayed", ".2f"),
                  Column("replayed_drop", f"drop, replayed with gripper noise {args.gripper_noise:g}", ".2f"),
                  Column("replayed_opening", "their least gripper opening", ".2f"),
                  Column("replayed_success", "their success", ".2f")] if replayed else [])]
    print_table(rows, columns, title="")
    write_result(args.out, "demo_dips", kind="experiment", config=args, rows=rows, columns=columns,
                 headline="; ".join(f"{Path(r['run']).name} {r['task']}: {r['drop']:.2f}" for r in rows))


if __name__ == "__main__":
    main()
