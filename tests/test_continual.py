"""Continual learning with real processes on localhost (autosafe_jax.continual, experiments.plant):
the weight messages' checks, and each fault of the deployment: damaged or truncated weight
messages, an actor restart, a stalled plant, a stale state, a killed learner. Every wait is
bounded; every process is killed at the end."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from autosafe_jax.config import smoke_config
from autosafe_jax.continual import wire
from autosafe_jax.continual.store import WeightStore
from autosafe_jax.deploy import export_run
from autosafe_jax.runner import run
from experiments.deploy_demo import read_rows, summarise


def free_ports(count: int) -> list[int]:
    """``count`` localhost TCP ports free right now."""
    sockets = [socket.socket() for _ in range(count)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


def wait_for(predicate, timeout: float, what: str) -> None:
    """Poll ``predicate`` every 50 ms; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def events(path: Path, name: str) -> list[dict]:
    """The rows of a JSONL log with ``event == name``."""
    return [r for r in read_rows(path) if r.get("event") == name]


class Processes:
    """Started subprocesses, all killed by ``close``."""

    def __init__(self) -> None:
        self.started: dict[str, subprocess.Popen] = {}

    def start(self, name: str, module: str, *args: str) -> subprocess.Popen:
        cmd = [sys.executable, "-m", module, *args]
        self.started[name] = subprocess.Popen(cmd, stderr=subprocess.PIPE)
        return self.started[name]

    def close(self) -> None:
        for proc in self.started.values():
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)  # a stopped process cannot die of SIGKILL late
                proc.kill()
            proc.wait(timeout=10)


@pytest.fixture()
def procs():
    started = Processes()
    yield started
    started.close()


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory) -> Path:
    """A tiny AutoSafe cart-pole run and its export (``deployed/policy.npz``)."""
    root = tmp_path_factory.mktemp("continual")
    config = smoke_config("cartpole", "autosafe", eval_episodes=1, robust_envelope=True)
    run(config, root / "pretrain", log=lambda _: None)
    export_run(root / "pretrain", root / "deployed", formats=("npz",))
    return root


def actor_args(root: Path, ports: list[int], log: Path, *extra: str) -> list[str]:
    """The actor's command line against plant ports 0, 1 and learner ports 2, 3."""
    return [
        "--policy", str(root / "deployed/policy.npz"), "--store", str(log.parent / "weights"),
        "--plant", f"{ports[0]},{ports[1]}", "--learner", f"{ports[2]},{ports[3]}",
        "--log", str(log), "--seconds", "60", *extra,
    ]  # fmt: skip


def plant_args(ports: list[int], log: Path) -> list[str]:
    return ["--state-port", str(ports[0]), "--action-port", str(ports[1]), "--log", str(log)]


def test_weight_messages_are_checked_whole_by_digest_and_as_a_policy_file(pretrained):
    payload = (pretrained / "deployed/policy.npz").read_bytes()
    header, same = wire.check_weights(wire.weights_message(3, payload))
    assert header["version"] == 3 and same == payload
    damaged = bytearray(payload)
    damaged[len(damaged) // 2] ^= 0xFF
    frames = wire.weights_message(3, payload)
    cases = {
        "digest mismatch": frames[:2] + [bytes(damaged)],
        "the header says": frames[:2] + [payload[:-100]],
        "truncated weight message": frames[:2],
        "unreadable weight header": [b"weights", b"{not json", payload],
        "not a policy file": wire.weights_message(4, b"x" * 64),
    }
    for reason, message in cases.items():
        with pytest.raises(wire.WeightsRejected, match=reason):
            wire.check_weights(message)


def test_the_actor_rejects_bad_weights_keeps_acting_and_restarts_on_the_newest_verified(
    pretrained, tmp_path, procs
):
    ports, log = free_ports(4), tmp_path / "actor.jsonl"
    procs.start("plant", "experiments.plant", *plant_args(ports, tmp_path / "plant.jsonl"))
    context = zmq.Context.instance()
    transitions, weights = context.socket(zmq.PULL), context.socket(zmq.PUB)
    transitions.bind(f"tcp://127.0.0.1:{ports[2]}")
    weights.bind(f"tcp://127.0.0.1:{ports[3]}")
    procs.start("actor", "autosafe_jax.continual.actor", *actor_args(pretrained, ports, log))
    wait_for(lambda: transitions.poll(100), 30, "the actor's first transition")
    kind, row = wire.decode(transitions.recv_multipart())
    assert kind == "transition" and len(row["obs"]) == 9 and len(row["next_safety_state"]) == 4
    assert row["discount"] == 1.0 - row["cost"]
    good = (pretrained / "deployed/policy.npz").read_bytes()
    damaged = bytearray(good)
    damaged[-200] ^= 0x01
    for message in (  # damaged payload, truncated message, a valid v1, an older v1 again
        wire.weights_message(1, good)[:2] + [bytes(damaged)],
        wire.weights_message(1, good)[:2],
        wire.weights_message(1, good),
        wire.weights_message(1, good),
    ):
        weights.send_multipart(message)
        time.sleep(0.3)
    wait_for(lambda: len(events(log, "weights")) >= 2, 10, "the actor to take v1")
    reasons = [r["reason"] for r in events(log, "weights_rejected")]
    assert "digest mismatch" in reasons[0] and "truncated" in reasons[1]
    assert "not newer" in reasons[2] and len(reasons) == 3
    assert [r["version"] for r in events(log, "weights")] == [0, 1]
    assert all(r["keeping"] == 0 for r in events(log, "weights_rejected")[:2])
    # Restart: a newer stored v2 whose payload was damaged on disk is refused, v1 is loaded.
    procs.started["actor"].kill()
    procs.started["actor"].wait(timeout=10)
    header, _ = wire.check_weights(wire.weights_message(2, good))
    WeightStore(tmp_path / "weights").save(header, bytes(damaged))
    procs.start("actor", "autosafe_jax.continual.actor", *actor_args(pretrained, ports, log))
    wait_for(lambda: len(events(log, "weights")) >= 3, 30, "the restarted actor's weights")
    restarted = events(log, "weights")[2]
    assert restarted["version"] == 1 and restarted["source"] == "store"
    assert "v00000002.json" in events(log, "weights_rejected")[-1]["reason"]
    wait_for(lambda: events(log, "step_summary")[-1:] and events(log, "step_summary")[-1]["steps"]
             > 10, 10, "the restarted actor to act")  # fmt: skip


def test_a_stalled_plant_is_reported_and_stale_states_get_no_action(pretrained, tmp_path, procs):
    ports, log = free_ports(4), tmp_path / "actor.jsonl"
    plant = procs.start("plant", "experiments.plant", *plant_args(ports, tmp_path / "plant.jsonl"))
    procs.start("actor", "autosafe_jax.continual.actor", *actor_args(pretrained, ports, log))
    wait_for(lambda: events(log, "step_summary"), 30, "the actor to act")
    os.kill(plant.pid, signal.SIGSTOP)  # the plant stalls for 0.8 s
    time.sleep(0.8)
    os.kill(plant.pid, signal.SIGCONT)
    wait_for(lambda: events(log, "stall_end"), 10, "the actor to see the plant again")
    (stall,), (end,) = events(log, "stall"), events(log, "stall_end")
    assert 0.6 < end["seconds"] < 2.0 and end["tick"] > stall["last_tick"]
    # A loaded machine may also make the plant miss a tick now and then (a short resync);
    # the stall is the one long one.
    resync = events(tmp_path / "plant.jsonl", "clock_resync")
    (long_resync,) = [r for r in resync if r["behind_s"] > 0.6]
    assert long_resync["tick"] >= stall["last_tick"]
    # A state older than one control period is never acted on: a stand-in plant sends one.
    procs.started["plant"].kill()
    procs.started["plant"].wait(timeout=10)
    context = zmq.Context.instance()
    states, actions = context.socket(zmq.PUB), context.socket(zmq.PULL)
    states.bind(f"tcp://127.0.0.1:{ports[0]}")
    actions.bind(f"tcp://127.0.0.1:{ports[1]}")
    state = {"obs": [0.0] * 9, "safety_state": [0.0] * 4, "reward": 0.0, "violated": False}
    state.update(truncated=False, final_obs=[0.0] * 9, final_safety_state=[0.0] * 4)

    def answered(tick: int, age: float) -> bool:
        states.send_multipart(
            wire.encode("state", {**state, "tick": tick, "time": time.time() - age})
        )
        while actions.poll(300):
            if wire.decode(actions.recv_multipart())[1]["tick"] == tick:
                return True
        return False

    wait_for(lambda: answered(10_000, 0.0), 10, "an answer to a fresh state")
    assert not answered(10_001, 0.5) and not answered(10_002, 0.05)
    assert answered(10_003, 0.0)
    stale_sent = time.time()
    wait_for(lambda: events(log, "step_summary")[-1]["time"] > stale_sent + 0.1, 5, "a summary")
    assert sum(r["stale_states"] for r in events(log, "step_summary")) >= 2  # both counted


def test_the_learner_killed_the_actor_acts_on_its_last_weights_and_takes_the_next(
    pretrained, tmp_path, procs
):
    ports, log = free_ports(4), tmp_path / "actor.jsonl"
    learner_log, plant_log = tmp_path / "learner.jsonl", tmp_path / "plant.jsonl"
    learner = ["--run", str(pretrained / "pretrain"), "--ports", f"{ports[2]},{ports[3]}"]
    learner += ["--state", str(tmp_path / "learner"), "--log", str(learner_log)]
    learner += ["--publish-every", "1"]
    procs.start("plant", "experiments.plant", *plant_args(ports, plant_log))
    procs.start("learner", "autosafe_jax.continual.learner", *learner)
    procs.start("actor", "autosafe_jax.continual.actor", *actor_args(pretrained, ports, log))
    taken = lambda: [r["version"] for r in events(log, "weights") if r["source"] == "learner"]  # noqa: E731
    wait_for(lambda: len(taken()) >= 2, 90, "two weight versions from the learner")
    procs.started["learner"].kill()
    procs.started["learner"].wait(timeout=10)
    last, killed_at = taken()[-1], time.time()
    time.sleep(3.0)
    during = [r for r in events(log, "step_summary") if r["time"] > killed_at + 1.0]
    assert during and all(r["version"] == last for r in during)
    # Still acting at the control rate (half of it at least: the test suite loads both cores).
    assert sum(r["steps"] for r in during) >= 0.5 * 50 * len(during)
    procs.start("learner", "autosafe_jax.continual.learner", *learner)
    wait_for(lambda: taken()[-1] > last, 90, "a newer version from the restarted learner")
    resumed = events(learner_log, "start")[-1]
    assert resumed["source"] == "resumed" and resumed["version"] >= last - 1
    assert taken() == sorted(set(taken()))  # versions only ever increased
    episodes = events(plant_log, "episode")
    assert not any(r["violated"] for r in episodes)
    figures = summarise(read_rows(plant_log), read_rows(log), read_rows(learner_log))
    assert figures["last_version"] == taken()[-1] and figures["violations"] == 0


@pytest.mark.slow  # three processes for 20 s of real time; the tests above cover each part
def test_the_demo_runs_end_to_end_and_writes_its_figures(tmp_path):
    from experiments import deploy_demo

    port = free_ports(1)[0]
    while not all(p < 65_000 for p in (port, port + 3)):
        port = free_ports(1)[0]
    args = ["--out", str(tmp_path), "--minutes", "0.3", "--smoke", "--port", str(port)]
    args += ["--publish-every", "3", "--warmup", "100"]
    assert deploy_demo.main(args) == 0
    figures = json.loads((tmp_path / "summary.json").read_text())
    assert (tmp_path / "deploy_demo.png").stat().st_size > 10_000
    assert 15 < figures["seconds"] < 25 and figures["episodes"] >= 1
    assert figures["actor_steps"] > 0.5 * 50 * figures["seconds"]
    assert figures["last_version"] >= 1 and figures["learner_updates"] > 0
    ticks = events(tmp_path / "plant.jsonl", "stop")[0]["ticks"]
    # The plant kept real time (a clock resynchronisation under load may skip some ticks).
    assert 0.8 * 50 * figures["seconds"] <= ticks <= 50 * figures["seconds"] + 2


def test_the_plant_delays_actions_by_its_gap_and_the_predictor_compensates_it():
    from experiments.plant import Plant, PlantGap, cartpole_predictor

    nominal = PlantGap(0.0, 0.0, 0.94, 0.23, sensor_noise=0.0, delay=1)
    plant = Plant(nominal, seed=3, write=lambda row: None)
    rng, sent = np.random.default_rng(0), [[0.0]]  # the plant starts with a zero pending
    for _ in range(40):
        header = plant.header()
        predicted_obs, predicted_e = cartpole_predictor(
            header["obs"], header["safety_state"], sent[-1:]
        )
        action = [float(rng.uniform(-5, 5))]
        plant.advance(action)
        if plant.last["violated"] or plant.last["truncated"]:
            break
        # The action sent one tick ago acted in this step; the predictor foresaw this state.
        assert plant.last["applied"] == sent[-1]
        np.testing.assert_allclose(plant.header()["safety_state"], predicted_e, atol=1e-5)
        np.testing.assert_allclose(plant.header()["obs"], predicted_obs, atol=1e-5)
        sent.append(action)
    assert len(sent) > 10
