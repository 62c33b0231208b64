"""The workstation side of continual learning: the project's SAC on the streamed transitions.

It starts from a run trained in simulation (its newest verified checkpoint: actor, critics,
targets, optimiser states, alpha, the method's state), keeps the transitions the actor streams
in a replay ring of its own, runs the same ``agent.update`` as ``make sweep`` (``utd`` updates
per transition once the ring holds a batch) and every ``publish_every`` seconds publishes the
actor's weights as an exported ``policy.npz`` (``wire.weights_message``: version, digest). Its
own state (agent, ring, counters, version) is saved after each publish, so a learner that was
killed resumes where it published last, and its versions keep increasing.

    python -m autosafe_jax.continual.learner --run runs/cartpole/autosafe --ports 5603,5604 \\
        --state learner/ --log learner.jsonl
"""

from __future__ import annotations

import argparse
import io
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import zmq

from autosafe_jax.config import TrainConfig
from autosafe_jax.continual import wire
from autosafe_jax.continual.logs import Log
from autosafe_jax.deploy import export_arrays
from autosafe_jax.inference import newest_verified_step
from autosafe_jax.runner import SeedParallel, restore_checkpoint
from autosafe_jax.sac import Transition
from autosafe_jax.storage import atomic_write
from autosafe_jax.train import make_train

FIELDS = Transition._fields


class LearnerState(NamedTuple):
    """What a learner resumes from: the agent, the ring of streamed transitions, counters."""

    agent: Any
    ring: dict[str, np.ndarray]  # field -> (capacity, ...) float32
    size: int  # transitions held (the ring is full at capacity)
    position: int  # the slot the next transition goes to
    received: int  # transitions streamed from the actor in total
    updates: int
    version: int  # of the last weights published


def pretrained(run_dir: str | Path) -> tuple[TrainConfig, Any, Any]:
    """The config, seed 0's AgentState and its replay ring (``buffer.BufferState``, numpy) of
    the newest verified checkpoint in ``run_dir``."""
    run_dir = Path(run_dir)
    config = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    parallel = SeedParallel(make_train(config), devices=jax.local_devices()[:1])
    manager = ocp.CheckpointManager((run_dir / "checkpoints").absolute())
    try:
        state, _ = restore_checkpoint(manager, newest_verified_step(manager), parallel)
    finally:
        manager.close()
    seed0 = lambda tree: jax.tree.map(lambda x: np.asarray(x[0]), tree)  # noqa: E731
    return config, seed0(state.agent), seed0(state.buffer)


def empty_ring(capacity: int, obs_size: int, e_size: int, action_size: int) -> dict:
    """A ring of ``capacity`` transitions, all zeros."""
    shapes = {"obs": obs_size, "safety_state": e_size, "action": action_size}
    shapes.update(next_obs=obs_size, next_safety_state=e_size)
    return {f: np.zeros((capacity, shapes.get(f, 1)), np.float32) for f in FIELDS}


def with_simulated(state: LearnerState, buffer: Any) -> LearnerState:
    """``state`` with its ring holding the pre-trained run's transitions (``buffer``: its
    BufferState, numpy; the newest ones if the ring is smaller)."""
    capacity, held = len(state.ring["obs"]), int(buffer.size)
    order = (np.arange(held) + int(buffer.position) - held) % len(buffer.data.obs)
    keep = order[-capacity:]
    for field in FIELDS:
        column = np.asarray(getattr(buffer.data, field), np.float32)[keep]
        state.ring[field][: len(keep)] = column.reshape(len(keep), -1)
    return state._replace(size=len(keep), position=len(keep) % capacity)


def add(state: LearnerState, row: dict[str, Any]) -> LearnerState:
    """``state`` with one streamed transition written into its ring (over the oldest)."""
    capacity = len(state.ring["obs"])
    for field in FIELDS:
        state.ring[field][state.position] = np.asarray(row[field], np.float32).reshape(-1)
    return state._replace(
        size=min(state.size + 1, capacity),
        position=(state.position + 1) % capacity,
        received=state.received + 1,
    )


def sample(state: LearnerState, rng: np.random.Generator, batch: int) -> Transition:
    """A uniform batch of ``batch`` transitions from the ring (scalars as (batch,))."""
    index = rng.integers(0, state.size, batch)
    picked = {f: state.ring[f][index] for f in FIELDS}
    return Transition(
        **{f: v[:, 0] if v.shape[1] == 1 and f in SCALARS else v for f, v in picked.items()}
    )


SCALARS = ("reward", "discount", "cost")


def save_state(path: Path, state: LearnerState) -> None:
    """The learner's state to ``path`` (one ``.npz``, written atomically)."""
    leaves = jax.tree.leaves(state.agent)
    arrays = {f"agent_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)}
    arrays.update({f"ring_{f}": v for f, v in state.ring.items()})
    counters = [state.size, state.position, state.received, state.updates, state.version]
    counters = np.array(counters, np.int64)
    atomic_write(path, lambda f: np.savez(f, counters=counters, **arrays))


def load_state(path: Path, template: LearnerState) -> LearnerState:
    """A saved learner state, shaped like ``template``; errors name a file that does not fit."""
    with np.load(path, allow_pickle=False) as data:
        leaves, treedef = jax.tree.flatten(template.agent)
        restored = [data[f"agent_{i}"] for i in range(len(leaves))]
        if [x.shape for x in restored] != [np.shape(x) for x in leaves]:
            raise ValueError(f"{path} holds another network's learner state")
        size, position, received, updates, version = (int(x) for x in data["counters"])
        ring = {f: np.array(data[f"ring_{f}"]) for f in FIELDS}
    agent = jax.tree.unflatten(treedef, restored)
    return LearnerState(agent, ring, size, position, received, updates, version)


def weights_payload(config: TrainConfig, agent: Any) -> bytes:
    """The actor's current weights as ``policy.npz`` bytes."""
    arrays = export_arrays(config, agent.actor_params, agent.method_state)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def bind(ports: tuple[int, int]) -> tuple[zmq.Socket, zmq.Socket]:
    """(PULL for transitions, PUB for weights) bound on localhost."""
    context = zmq.Context.instance()
    pull, pub = context.socket(zmq.PULL), context.socket(zmq.PUB)
    pull.setsockopt(zmq.RCVHWM, 100_000)
    for sock, port in ((pull, ports[0]), (pub, ports[1])):
        sock.setsockopt(zmq.LINGER, 0)
        sock.bind(f"tcp://127.0.0.1:{port}")
    return pull, pub


def start_state(args: argparse.Namespace) -> tuple[TrainConfig, Any, LearnerState, str]:
    """The config, the agent's update function, and the state to learn from: the learner's
    own saved state if there is one, else the pre-trained run's agent with an empty ring (or,
    with ``--keep-simulated``, the run's own replay ring)."""
    config, agent, buffer = pretrained(args.run)
    trainer = make_train(config)
    sizes = (trainer.env.observation_size, trainer.constants.P.shape[0], trainer.env.action_size)
    ring = empty_ring(args.capacity, *(int(n) for n in sizes))
    fresh = LearnerState(agent, ring, 0, 0, 0, 0, 0)
    if args.keep_simulated:
        fresh = with_simulated(fresh, buffer)
    path = Path(args.state) / "learner.npz"
    if not path.exists():
        return config, trainer.agent.update, fresh, "pretrained"
    return config, trainer.agent.update, load_state(path, fresh), "resumed"


def publish(sock: zmq.Socket, config: TrainConfig, state: LearnerState, args, log) -> LearnerState:
    """Publish the next version of the weights and save the learner's state."""
    version = state.version + 1
    sock.send_multipart(
        wire.weights_message(
            version,
            weights_payload(config, state.agent),
            updates=state.updates,
            received=state.received,
        )
    )
    state = state._replace(version=version)
    save_state(Path(args.state) / "learner.npz", state)
    log("published", version=version, updates=state.updates, received=state.received)
    return state


def owed(state: LearnerState, config: TrainConfig, args: argparse.Namespace) -> bool:
    """Whether an update is due: ``utd`` per streamed transition after the first ``warmup``,
    once the ring holds a batch."""
    learned_on = state.received - args.warmup
    return state.size >= config.batch_size and state.updates < args.utd * learned_on


def run_learner(args: argparse.Namespace) -> None:
    """Learn and publish until ``args.seconds`` have passed (forever if 0)."""
    Path(args.state).mkdir(parents=True, exist_ok=True)
    log = Log(args.log)
    config, agent_update, state, source = start_state(args)
    update = jax.jit(lambda agent, batch, key: agent_update(agent, batch, key, 1.0))
    pull, pub = bind(args.ports)
    rng, key = np.random.default_rng(args.seed), jax.random.PRNGKey(args.seed)
    log("start", source=source, version=state.version, received=state.received)
    start = last_publish = time.time()
    published_at = state.updates
    while not args.seconds or time.time() - start < args.seconds:
        while pull.poll(0 if owed(state, config, args) else 10):
            kind, row = wire.decode(pull.recv_multipart())
            if kind == "transition":
                state = add(state, row)
        if owed(state, config, args):
            batch = jax.tree.map(jnp.asarray, sample(state, rng, config.batch_size))
            agent, info = update(state.agent, batch, jax.random.fold_in(key, state.updates))
            state = state._replace(agent=agent, updates=state.updates + 1)
            if state.updates % 500 == 0:
                log(
                    "update",
                    updates=state.updates,
                    critic_loss=float(info.critic_loss),
                    actor_loss=float(info.actor_loss),
                    alpha=float(info.alpha),
                )
        if time.time() - last_publish >= args.publish_every and state.updates > published_at:
            state, last_publish, published_at = (
                publish(pub, config, state, args, log),
                time.time(),
                state.updates,
            )
    log("stop", version=state.version, updates=state.updates)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The learner's flags."""
    parser = argparse.ArgumentParser(
        prog="python -m autosafe_jax.continual.learner",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ports = lambda text: tuple(int(p) for p in text.split(","))  # noqa: E731
    parser.add_argument("--run", required=True, help="the pre-trained run directory")
    parser.add_argument("--ports", type=ports, required=True, help="TRANSITION_PORT,WEIGHT_PORT")
    parser.add_argument("--state", required=True, help="directory for the learner's own state")
    parser.add_argument("--log", required=True, help="JSONL file for events")
    parser.add_argument("--publish-every", type=float, default=10.0, help="seconds")
    parser.add_argument("--utd", type=float, default=1.0, help="updates per transition")
    parser.add_argument("--capacity", type=int, default=100_000, help="ring size")
    parser.add_argument(
        "--warmup", type=int, default=1_000, help="streamed transitions before the first update"
    )
    parser.add_argument(
        "--keep-simulated",
        action="store_true",
        help="start the ring with the pre-trained run's own (simulated) transitions",
    )
    parser.add_argument("--seconds", type=float, default=0.0, help="0: until killed")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if len(args.ports) != 2 or args.utd <= 0 or args.publish_every <= 0 or args.warmup < 0:
        parser.error(
            f"need two ports, --utd > 0, --publish-every > 0, --warmup >= 0; got {vars(args)}"
        )
    return args


if __name__ == "__main__":
    run_learner(parse_args())
