"""The device side of continual learning: the exported policy at the control rate, no JAX.

Each control step: take the newest state message from the plant (older ones are dropped), refuse
it if it is older than one control period (the plant stalled or the actor fell behind: no
action on stale state, the stall is logged), act (the exploring policy by default, as in
training), send the action tagged with the state's tick, and stream the transition that state
completes to the learner. Between control steps only, take weight messages: each is checked
(``wire.check_weights``: whole, digest, a policy file, a newer version) before it replaces the
policy, and kept in the ``WeightStore`` so a restarted actor starts on the newest verified
weights. JSONL rows: ``step_summary`` every second, ``episode`` per episode, and events
(``weights``, ``weights_rejected``, ``stall``, ``stall_end``, ``deadline_missed``).

    python -m autosafe_jax.continual.actor --policy deployed/policy.npz --store weights/ \\
        --plant 5601,5602 --learner 5603,5604 --log actor.jsonl
"""

from __future__ import annotations

import argparse
import importlib
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from autosafe_jax.continual import wire
from autosafe_jax.continual.logs import Log
from autosafe_jax.continual.store import WeightStore
from autosafe_jax.deploy import NumpyPolicy


class Weights:
    """The policy in use with the header of its weight message (version, publish time)."""

    def __init__(self, header: dict[str, Any], payload: bytes) -> None:
        self.header, self.policy = header, NumpyPolicy(payload)
        self.version = int(header["version"])


def initial_weights(store: WeightStore, policy_path: str | None, log: Log) -> Weights:
    """The newest verified weights in ``store``, else the exported ``policy_path`` as version 0."""
    newest = store.newest()
    if newest is not None:
        header, payload, problems = newest
        for problem in problems:
            log("weights_rejected", reason=f"stored {problem}")
        log("weights", version=int(header["version"]), source="store")
        return Weights(header, payload)
    if policy_path is None:
        raise FileNotFoundError(f"no verified weights in {store.directory} and no --policy given")
    payload = Path(policy_path).read_bytes()
    header, _ = wire.check_weights(wire.weights_message(0, payload))
    store.save(header, payload)
    log("weights", version=0, source=str(policy_path))
    return Weights(header, payload)


def take_weights(sock: zmq.Socket, current: Weights, store: WeightStore, log: Log) -> Weights:
    """Every waiting weight message checked; the newest valid newer version wins."""
    while sock.poll(0):
        frames = sock.recv_multipart()
        try:
            header, payload = wire.check_weights(frames)
            if int(header["version"]) <= current.version:
                raise wire.WeightsRejected(
                    f"weights v{header['version']}: not newer than v{current.version}"
                )
            candidate = Weights(header, payload)
        except (wire.WeightsRejected, KeyError, ValueError) as error:
            log("weights_rejected", reason=str(error), keeping=current.version)
            continue
        store.save(header, payload)
        log(
            "weights",
            version=candidate.version,
            source="learner",
            age_s=time.time() - float(header["time"]),
        )
        current = candidate
    return current


def newest_state(sock: zmq.Socket, timeout_s: float) -> tuple[dict[str, Any] | None, int]:
    """The newest state message within ``timeout_s`` (None if none came) and how many older
    ones were dropped behind it."""
    if not sock.poll(int(timeout_s * 1000)):
        return None, 0
    dropped, header = -1, None
    while sock.poll(0):
        kind, message = wire.decode(sock.recv_multipart())
        if kind == "state":
            header, dropped = message, dropped + 1
    return header, max(dropped, 0)


class Tally:
    """What the actor counts between ``step_summary`` rows, and the step it has to complete."""

    def __init__(self, delay: int = 0, predict: Callable | None = None) -> None:
        self.previous: tuple[int, list, list, list] | None = None  # tick, obs, e, action
        self.sent: deque = deque(maxlen=delay)  # the last actions sent, still pending
        self.predict = predict if delay > 0 else None
        self.rng: np.random.Generator | None = None
        self.reset()
        self.stall_since: float | None = None
        self.transitions_dropped = 0
        self.stale_in_a_row = 0

    def reset(self) -> None:
        """Zero the per-summary sums."""
        self.steps = self.missed = self.stale = self.dropped_states = 0
        self.lam, self.T, self.compute_ms = [], [], []


def transition(previous: tuple, header: dict[str, Any]) -> dict[str, Any]:
    """The ``sac.Transition`` fields of the step from ``previous`` to the state in ``header``.

    The action stored is the one the plant reports it applied in that step (``applied``) where
    it reports one: with actuation delay it is an earlier action than the one sent for
    ``previous``, and only the applied one makes the transition a step of the plant's dynamics
    (what the critic's regression assumes)."""
    _, obs, e, action = previous
    violated = float(header["violated"])
    return {
        "obs": obs,
        "safety_state": e,
        "action": header.get("applied", action),
        "reward": header["reward"],
        "discount": 1.0 - violated,
        "next_obs": header["final_obs"],
        "next_safety_state": header["final_safety_state"],
        "cost": violated,
    }


def act(weights: Weights, header: dict[str, Any], tally: Tally) -> tuple:
    """(action list, lam, T) of the policy at the state in ``header`` (exploring with
    ``tally.rng``), or with a predictor at the state it predicts for when the action will act
    (after the actions still pending in the actuator)."""
    obs = np.asarray(header["obs"], np.float32)
    e = np.asarray(header["safety_state"], np.float32)
    if tally.predict is not None and len(tally.sent) == tally.sent.maxlen:
        obs, e = tally.predict(obs, e, list(tally.sent))
        obs, e = np.asarray(obs, np.float32), np.asarray(e, np.float32)
    rng = tally.rng
    m = weights.policy.arrays["mean_bias"].shape[-1]
    noise = None if rng is None else rng.standard_normal(m)
    action, extras = weights.policy(obs, e, noise)
    return action.astype(np.float32).tolist(), float(extras["lam"]), float(extras["T"])


def control_step(sockets: dict, weights: Weights, header: dict, tally: Tally, args, log) -> None:
    """Act on one fresh state: the action to the plant, the completed transition to the
    learner, the tallies."""
    period = 1.0 / args.rate_hz
    started = time.time()
    action, lam, T = act(weights, header, tally)
    sockets["action"].send_multipart(
        wire.encode("action", {"tick": header["tick"], "action": action})
    )
    tally.sent.append(action)
    done = time.time()
    if done > float(header["time"]) + period:
        tally.missed += 1
        log("deadline_missed", tick=header["tick"], late_s=done - float(header["time"]) - period)
    previous = tally.previous
    if previous is not None and previous[0] == header["tick"] - 1:
        try:
            message = wire.encode("transition", transition(previous, header))
            sockets["transitions"].send_multipart(message, zmq.NOBLOCK)
        except zmq.Again:  # no learner connected, or it is far behind: counted, not queued
            tally.transitions_dropped += 1
    tally.previous = (header["tick"], header["obs"], header["safety_state"], action)
    tally.steps += 1
    tally.lam.append(lam)
    tally.T.append(T)
    tally.compute_ms.append(1e3 * (done - started))


def summary(tally: Tally, weights: Weights) -> dict[str, Any]:
    """The ``step_summary`` row of the last second."""
    mean = lambda xs: float(np.mean(xs)) if xs else None  # noqa: E731
    return {
        "steps": tally.steps,
        "deadline_missed": tally.missed,
        "stale_states": tally.stale,
        "dropped_states": tally.dropped_states,
        "transitions_dropped": tally.transitions_dropped,
        "mean_lam": mean(tally.lam),
        "mean_T": mean(tally.T),
        "max_compute_ms": max(tally.compute_ms, default=None),
        "version": weights.version,
        "staleness_s": time.time() - float(weights.header["time"]),
    }


def load_predictor(spec: str | None) -> Callable | None:
    """``MODULE:FUNCTION`` -> the function ``predict(obs, e, pending) -> (obs, e)`` (None: none)."""
    if spec is None:
        return None
    module, _, name = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"--predictor {spec!r}: {error}; expected MODULE:FUNCTION") from None


def connect(args: argparse.Namespace) -> dict[str, zmq.Socket]:
    """The actor's four sockets, all connecting (plant and learner bind theirs)."""
    context = zmq.Context.instance()
    state_port, action_port = args.plant
    transition_port, weights_port = args.learner
    sockets = {
        "state": context.socket(zmq.SUB),
        "action": context.socket(zmq.PUSH),
        "transitions": context.socket(zmq.PUSH),
        "weights": context.socket(zmq.SUB),
    }
    sockets["transitions"].setsockopt(zmq.SNDHWM, 10_000)
    sockets["action"].setsockopt(zmq.SNDHWM, 4)
    for name, port in zip(
        sockets, (state_port, action_port, transition_port, weights_port), strict=True
    ):
        sockets[name].setsockopt(zmq.LINGER, 0)
        sockets[name].connect(f"tcp://127.0.0.1:{port}")
    sockets["state"].setsockopt(zmq.SUBSCRIBE, b"state")
    sockets["weights"].setsockopt(zmq.SUBSCRIBE, b"weights")
    return sockets


def on_state(header: dict | None, tally: Tally, args: argparse.Namespace, log: Log) -> bool:
    """Whether ``header`` is fresh enough to act on; logs a stall's start and end."""
    now, period = time.time(), 1.0 / args.rate_hz
    fresh = header is not None and now - float(header["time"]) <= period
    if header is not None and not fresh:
        tally.stale += 1
        tally.stale_in_a_row += 1
    started = tally.previous is not None  # before the first state there is no stall to see
    if (
        not fresh
        and started
        and tally.stall_since is None
        and (header is None or tally.stale_in_a_row > 2)
    ):
        tally.stall_since = now
        log("stall", last_tick=None if tally.previous is None else tally.previous[0])
    if fresh and tally.stall_since is not None:
        log("stall_end", seconds=now - tally.stall_since, tick=header["tick"])
        tally.stall_since = None
    if fresh:
        tally.stale_in_a_row = 0
    return fresh


def run_actor(args: argparse.Namespace) -> None:
    """The control loop, until ``args.seconds`` have passed (forever if 0)."""
    log, store = Log(args.log), WeightStore(args.store)
    weights = initial_weights(store, args.policy, log)
    sockets, tally = connect(args), Tally(args.delay, load_predictor(args.predictor))
    tally.rng = None if args.deterministic else np.random.default_rng(args.seed)
    period, start = 1.0 / args.rate_hz, time.time()
    next_summary = start + 1.0
    while not args.seconds or time.time() - start < args.seconds:
        header, dropped = newest_state(sockets["state"], 3 * period)
        tally.dropped_states += dropped
        if on_state(header, tally, args, log):
            control_step(sockets, weights, header, tally, args, log)
        weights = take_weights(sockets["weights"], weights, store, log)  # between steps only
        if time.time() >= next_summary:
            log("step_summary", **summary(tally, weights))
            tally.reset()
            next_summary += 1.0
    log("stop", version=weights.version)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The actor's flags."""
    parser = argparse.ArgumentParser(
        prog="python -m autosafe_jax.continual.actor",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ports = lambda text: tuple(int(p) for p in text.split(","))  # noqa: E731
    parser.add_argument("--policy", help="exported policy.npz to start from (version 0)")
    parser.add_argument("--store", required=True, help="directory of verified weights")
    parser.add_argument("--plant", type=ports, required=True, help="STATE_PORT,ACTION_PORT")
    parser.add_argument("--learner", type=ports, required=True, help="TRANSITION_PORT,WEIGHT_PORT")
    parser.add_argument("--log", required=True, help="JSONL file for summaries and events")
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--seconds", type=float, default=0.0, help="0: until killed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--deterministic", action="store_true", help="act without exploring")
    parser.add_argument(
        "--delay", type=int, default=0, help="control periods of actuation delay to compensate"
    )
    parser.add_argument(
        "--predictor",
        help="MODULE:FUNCTION predict(obs, e, pending) -> (obs, e): where the plant will be when "
        "the action acts, after the DELAY pending actions (delay compensation)",
    )
    args = parser.parse_args(argv)
    if args.delay < 0 or (args.delay > 0) != (args.predictor is not None):
        parser.error(f"--delay {args.delay} needs --predictor (and --predictor a --delay > 0)")
    for name in ("plant", "learner"):
        if len(getattr(args, name)) != 2:
            parser.error(f"--{name} takes two ports A,B, got {getattr(args, name)}")
    return args


if __name__ == "__main__":
    run_actor(parse_args())
