"""A simulated cart-pole plant in real time, for the deployment demo (``experiments.deploy_demo``).

The plant ticks on its own clock at ``rate_hz``: at each tick it publishes the sensed state
(``wire`` ``state`` message) and waits for the action that answers it until the next tick
(the deadline); an action that has not arrived by then is a missed deadline and the last
action is held. The sim-to-real gap, none of which the policy was trained on (each a flag):
viscous cart and pole friction, other cart and pole masses, Gaussian sensor noise on the
observation and the safety state, and ``delay`` control periods of actuation delay (the
action answering tick k acts from tick k + delay). Episodes end on a violation of the true
state or after ``episode_length`` ticks and restart from the task's start distribution.
Rows (one per episode, one per event) go to a JSONL log. numpy and pyzmq only.

    python -m experiments.plant --state-port 5601 --action-port 5602 --log plant.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import zmq

from autosafe_jax.continual import wire
from autosafe_jax.continual.logs import Log
from experiments.cartpole_np import NumpyCartPole, NumpyCartPoleParams, observation, rk4_hold


@dataclasses.dataclass(frozen=True)
class PlantGap:
    """What the real plant does that the trained-on model does not (defaults: the demo's)."""

    cart_friction: float = 10.0  # N s/m (the model: 0)
    pole_friction: float = 0.003  # N m s (the model: 0)
    cart_mass: float = 1.1  # kg (the model: 0.94)
    pole_mass: float = 0.27  # kg (the model: 0.23)
    sensor_noise: float = 0.001  # std of the noise on every sensed coordinate
    delay: int = 1  # control periods between an action and its effect


def plant_params(gap: PlantGap) -> NumpyCartPoleParams:
    """The numpy cart-pole's parameters with the gap's friction and masses."""
    return NumpyCartPoleParams(
        cart_friction=gap.cart_friction,
        pole_friction=gap.pole_friction,
        cart_mass=gap.cart_mass,
        pole_mass=gap.pole_mass,
    )


def sensed(env: NumpyCartPole, noise: float, rng: np.random.Generator) -> tuple[list, list]:
    """The observation (9,) and safety state (4,) the sensors report for ``env.state``."""
    s = env.state + rng.normal(scale=noise, size=4) if noise > 0 else env.state
    return observation(s).tolist(), np.asarray(s, np.float32).tolist()


def cartpole_predictor(obs: np.ndarray, e: np.ndarray, pending: list) -> tuple:
    """The actor's delay compensation for this plant (``--predictor
    experiments.plant:cartpole_predictor``): the sensed state advanced through the ``pending``
    actions with the *nominal* model (the one the controller knows: no friction, the model's
    masses); the observation (9,) and safety state (4,) there. Cart-pole's s* is 0, so s = e."""
    s = np.asarray(e, np.float64)
    nominal = NumpyCartPoleParams()
    for action in pending:
        force = float(np.clip(np.asarray(action).reshape(-1)[0], -30.0, 30.0))
        s = rk4_hold(nominal, s, force)
    return observation(s), s.astype(np.float32)


def wait_for_action(sock: zmq.Socket, tick: int, deadline: float) -> list | None:
    """The action answering ``tick`` if it arrives before ``deadline`` (older ones dropped)."""
    while (left := deadline - time.time()) > 0:
        if not sock.poll(max(1, int(left * 1000))):
            return None
        kind, header = wire.decode(sock.recv_multipart())
        if kind == "action" and int(header["tick"]) == tick:
            return header["action"]
    return None


class Plant:
    """The simulated plant's state between ticks (``advance`` is one control period)."""

    def __init__(self, gap: PlantGap, seed: int, write: Callable[[dict], None]) -> None:
        self.gap, self.write = gap, write
        self.env = NumpyCartPole(plant_params(gap), seed=seed)
        self.rng = np.random.default_rng(seed + 1)
        self.env.reset()
        self.pending = deque([[0.0]] * gap.delay)  # actions sent, not yet acting
        self.held, self.tick, self.missed, self.episode, self.episode_return = [0.0], 0, 0, 0, 0.0
        self.obs, self.e = sensed(self.env, gap.sensor_noise, self.rng)
        self.last = {"reward": 0.0, "violated": False, "truncated": False, "applied": [0.0]}
        self.last.update(final_obs=self.obs, final_safety_state=self.e)

    def header(self) -> dict[str, Any]:
        """The ``state`` message for the current tick."""
        header = {"tick": self.tick, "time": time.time(), "obs": self.obs, "safety_state": self.e}
        return {**header, **self.last, "episode": self.episode, "missed": self.missed}

    def advance(self, action: list | None) -> None:
        """One control period with ``action`` (None: the deadline was missed, hold the last),
        acting after the gap's delay; an episode that ends is logged and restarted."""
        if action is None:
            self.missed += 1
            self.write({"event": "missed_deadline", "tick": self.tick})
        self.held = self.held if action is None else action
        self.pending.append(self.held)
        applied = self.pending.popleft()
        _, reward, violated, truncated, _ = self.env.step(np.asarray(applied))
        self.episode_return += reward
        final_obs, final_e = sensed(self.env, self.gap.sensor_noise, self.rng)
        self.obs, self.e = final_obs, final_e
        if violated or truncated:
            row = {"event": "episode", "episode": self.episode, "return": self.episode_return}
            self.write({**row, "violated": bool(violated), "ticks": self.env.steps})
            self.episode, self.episode_return = self.episode + 1, 0.0
            self.env.reset()
            self.obs, self.e = sensed(self.env, self.gap.sensor_noise, self.rng)
        self.last = {"reward": reward, "violated": bool(violated), "truncated": bool(truncated)}
        self.last["applied"] = applied
        self.last.update(final_obs=final_obs, final_safety_state=final_e)
        self.tick += 1


def run_plant(args: argparse.Namespace) -> None:
    """Tick until ``args.seconds`` have passed since the first action (forever if 0): the
    plant holds still, re-sending its first state, until an actor answers one."""
    gap = PlantGap(**{f.name: getattr(args, f.name) for f in dataclasses.fields(PlantGap)})
    context = zmq.Context()
    states, actions = context.socket(zmq.PUB), context.socket(zmq.PULL)
    states.bind(f"tcp://127.0.0.1:{args.state_port}")
    actions.bind(f"tcp://127.0.0.1:{args.action_port}")
    log = Log(args.log)
    write = lambda row: log(**row)  # noqa: E731  (rows carry their "event")
    write({"event": "start", "gap": dataclasses.asdict(gap), "rate_hz": args.rate_hz})
    plant, period = Plant(gap, args.seed, write), 1.0 / args.rate_hz
    start = next_tick = None
    while start is None or not args.seconds or time.time() - start < args.seconds:
        now = time.time()
        next_tick = now if next_tick is None else next_tick
        states.send_multipart(wire.encode("state", plant.header()))
        action = wait_for_action(actions, plant.tick, next_tick + period)
        next_tick += period
        if start is None and action is None:
            continue  # no actor yet: the plant has not started
        if start is None:
            start = now
            write({"event": "actor_connected", "tick": plant.tick})
        plant.advance(action)
        if time.time() > next_tick + period:  # stalled (e.g. stopped): resynchronise the clock
            write(
                {"event": "clock_resync", "tick": plant.tick, "behind_s": time.time() - next_tick}
            )
            next_tick = time.time()
        time.sleep(max(0.0, next_tick - time.time()))
    write({"event": "stop", "ticks": plant.tick, "missed": plant.missed})


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The plant's flags: ports, log, rate, duration, seed and the gap (``PlantGap``)."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments.plant",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--state-port", type=int, required=True)
    parser.add_argument("--action-port", type=int, required=True)
    parser.add_argument("--log", required=True, help="JSONL file for episodes and events")
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--seconds", type=float, default=0.0, help="0: until killed")
    parser.add_argument("--seed", type=int, default=0)
    for field in dataclasses.fields(PlantGap):
        parser.add_argument(
            f"--{field.name.replace('_', '-')}",
            type=field.type == "int" and int or float,
            default=field.default,
        )
    args = parser.parse_args(argv)
    if args.delay < 0 or args.rate_hz <= 0:
        parser.error(f"--delay must be >= 0 and --rate-hz > 0, got {args.delay}, {args.rate_hz}")
    return args


if __name__ == "__main__":
    run_plant(parse_args())
