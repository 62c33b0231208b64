"""The training loop: seeds vmapped = seeds alone, determinism, resume, NaN errors, learning."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from autosafe_jax import load_policy
from autosafe_jax.config import TrainConfig, paper_config, smoke_config
from autosafe_jax.host import cpu_model, host_fingerprint
from autosafe_jax.runner import (
    ConfigMismatchError,
    DamagedFileError,
    InChunkProgress,
    SeedParallel,
    TrainingDivergedError,
    read_metrics,
    restore_checkpoint,
    run,
    seed_keys,
    with_empty,
    without_empty,
)
from autosafe_jax.sittings import read_sittings
from autosafe_jax.train import make_train


def tiny(method: str = "autosafe", **overrides) -> TrainConfig:
    return smoke_config("cartpole", method, **{"total_steps": 600, **overrides})


@pytest.fixture(scope="module")
def two_seed_chunk():
    """One chunk for two seeds through the sharded/vmapped path, and the trainer."""
    config = tiny(seeds=2)
    parallel = SeedParallel(make_train(config))
    state = parallel.initial_state()
    _, metrics = parallel.chunk(state)
    return parallel.trainer, jax.device_get(metrics)


def test_vmapped_seeds_equal_per_seed_runs(two_seed_chunk):
    """Seed i of a vmapped run is exactly what seed i gives when run with other seeds beside it
    (no leakage across the seed axis), and it agrees with an unbatched single-seed run up to
    float32 reassociation (XLA batches the matmuls differently, so sums round differently and
    the difference grows along a run; checked loosely here on the first chunk's counters)."""
    trainer, batched = two_seed_chunk
    for i in range(2):
        key = jax.random.PRNGKey(trainer.config.seed + i)
        pair = jax.numpy.stack([key, key])
        _, alone = jax.jit(jax.vmap(trainer.train_chunk))(jax.vmap(trainer.init)(pair))
        alone = jax.device_get(alone)
        for name, value in batched.items():
            np.testing.assert_array_equal(value[i], alone[name][0], err_msg=name)
        _, single = jax.jit(trainer.train_chunk)(trainer.init(key))
        assert int(single["step"]) == int(batched["step"][i])
        np.testing.assert_allclose(single["eval_return"], batched["eval_return"][i], rtol=0.05)
    assert batched["eval_return"][0] != batched["eval_return"][1]  # seeds really differ


def test_same_seed_gives_identical_numbers(two_seed_chunk):
    trainer, first = two_seed_chunk
    parallel = SeedParallel(trainer)
    _, again = parallel.chunk(parallel.initial_state())
    again = jax.device_get(again)
    for name, value in first.items():
        np.testing.assert_array_equal(value, again[name], err_msg=name)


def test_the_lightly_compiled_initial_state_is_the_default_compiles_bit_for_bit():
    """The fresh state's program is compiled with LLVM's lighter optimisation on the CPU
    (``runner.jit_once``, about half the compile time): the same bits as the default compile.
    The configuration is ``two_seed_chunk``'s, whose light compile the session cache holds."""
    parallel = SeedParallel(make_train(tiny(seeds=2)))
    keys = jax.device_put(seed_keys(parallel.trainer.config, 2), parallel.sharding)
    light = jax.device_get(parallel.init(keys))
    default = jax.device_get(jax.jit(parallel.sharded(parallel.trainer.init))(keys))
    for a, b in zip(jax.tree.leaves(light), jax.tree.leaves(default), strict=True):
        np.testing.assert_array_equal(a, b)


def test_segmented_chunk_equals_the_one_program_chunk():
    """The host loop runs a chunk as segments (for progress lines); the one-program chunk scans
    the same segments: the same state and metrics, bit for bit."""
    config = tiny(seeds=2, segment_target_steps=100)
    assert config.segment_steps == 100 and config.chunk_steps // config.segment_steps == 2
    parallel = SeedParallel(make_train(config))
    whole_state, whole = jax.device_get(parallel.chunk(parallel.initial_state()))
    program, _ = parallel.compile_segmented(parallel.initial_state())
    seen = []
    state, parts = program(parallel.initial_state(), lambda s: seen.append(int(s.step[0])))
    assert seen == [100]  # after every segment but the last
    parts, state = jax.device_get(parts), jax.device_get(state)
    for name, value in whole.items():
        np.testing.assert_array_equal(parts[name], value, err_msg=name)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(whole_state), strict=True):
        np.testing.assert_array_equal(a, b)


def test_segment_steps_divide_the_chunk_in_whole_blocks():
    assert paper_config("cartpole").segment_steps == 500
    three = smoke_config("cartpole", chunk_steps=300, total_steps=300)
    assert three.segment_steps == 300
    six = smoke_config("cartpole", chunk_steps=600, total_steps=600)
    assert six.segment_steps == 300  # 600 > 500: two segments of 6 blocks
    prime = smoke_config("cartpole", chunk_steps=550, total_steps=550)
    assert prime.segment_steps == 50  # 11 blocks: 550 > 500, so one block per segment


def test_progress_waits_for_each_segment_even_when_it_prints_nothing():
    """Every call reads the segment's step (a device sync), so the host cannot queue a whole
    chunk's segments at once and report only at the start."""
    read = []

    class Segment:
        violations = np.zeros(1, np.int32)

        def __init__(self, step):
            self._step = step

        @property
        def step(self):
            read.append(self._step)
            return np.array([self._step])

    lines: list[str] = []
    progress = InChunkProgress(tiny(), lines.append, every_s=3600.0)
    progress.start(0)
    for step in (100, 200, 300):
        progress(Segment(step))
    assert read == [100, 200, 300] and len(lines) == 1 and "step 100/600" in lines[0]


def test_in_chunk_rate_forgets_a_pause_once_it_leaves_the_window():
    """10 env steps/s for 100 s, a 1000-s pause, then 10 steps/s again: since the start the
    rate would be about half the real one; once the pause is older than the window, it is
    the real one."""
    samples = [(t, 10 * t) for t in range(0, 101, 10)]  # running
    samples += [(t, 1000 + 10 * (t - 1100)) for t in range(1100, 1901, 10)]  # after the pause

    def rate_at(end: int) -> float:
        progress = InChunkProgress(tiny(seeds=2), lambda _: None, window_s=300.0)
        progress.start(0, now=0.0)
        for now, step in samples:
            if now <= end:
                progress.observe(float(now), step)
        step = dict(samples)[end]
        return progress.rate(step, now=float(end))

    assert rate_at(1900) == pytest.approx(2 * 10.0)
    # While the window still reaches back past the pause, the pause counts: from the last
    # sample before it (t = 100 s, step 1000) to t = 1200 s, step 2000.
    assert rate_at(1200) == pytest.approx(2 * 1000 / 1100)


def test_progress_lines_inside_a_chunk_name_steps_rate_eta_and_violations(tmp_path):
    lines: list[str] = []
    config = tiny(total_steps=400, chunk_steps=400, segment_target_steps=100)
    run(config, tmp_path / "run", log=lines.append, later_seed_steps=4000)
    inside = [ln for ln in lines if "so far" in ln]
    assert inside, lines
    first = inside[0]
    assert first.startswith("[cartpole/autosafe] step 100/400 (25%)")
    assert "seed-steps/s" in first and "ETA " in first and ", sweep " in first
    assert first.endswith("train violations so far 0")
    end = [ln for ln in lines if "eval return" in ln]
    assert len(end) == 1 and ", sweep " in end[0]


def test_resume_equals_uninterrupted_and_skips_finished(tmp_path):
    from experiments.publish import main as publish_main
    from experiments.publish import publish_task, summarise

    config = tiny(seeds=2)
    whole = run(config, tmp_path / "whole", log=lambda _: None)
    lines: list[str] = []
    split = tmp_path / "runs" / "cartpole" / "autosafe"
    part = run(config, split, log=lines.append, max_chunks=1)
    assert len(part) == 2 and not (split / "done.json").exists()
    docs = tmp_path / "docs"
    assert publish_task("cartpole", tmp_path / "runs", docs) == {"autosafe": False}
    rest = run(config, split, log=lines.append)
    assert any("resuming after chunk 0" in line for line in lines)
    assert rest == whole
    assert read_metrics(split) == whole
    done = json.loads((split / "done.json").read_text())
    assert done["host"] == host_fingerprint() and done["cpu"] == cpu_model() != ""
    assert done["median_seed_steps_per_s"] > 0 and done["seed_steps_per_s"] > 0
    # done.json covers both sittings, not only the last one.
    last = config.num_chunks - 1
    assert [s["chunks"] for s in done["sittings"]] == [[0, 0], [1, last]]
    timed = [t for s in read_sittings(split) for t in s["chunk_s"].values()]
    assert done["chunks_timed"] == config.num_chunks == len(timed)
    assert done["mean_chunk_s"] == pytest.approx(np.mean(timed))
    alone = json.loads((tmp_path / "whole" / "done.json").read_text())
    assert [s["chunks"] for s in alone["sittings"]] == [[0, last]]
    assert run(config, split, log=lines.append) == whole
    assert "already finished" in lines[-1]
    stored = json.loads((split / "config.json").read_text())
    assert TrainConfig.from_dict(stored) == config

    # Publishing copies the small files (not the checkpoints) and draws the figure from them.
    args = ["--task", "cartpole", "--runs", str(tmp_path / "runs"), "--to", str(docs)]
    assert publish_main([*args, "--images", str(tmp_path / "img")]) == 0
    published = docs / "cartpole" / "autosafe"
    assert read_metrics(published) == whole and (published / "done.json").exists()
    assert not (published / "checkpoints").exists()
    assert (tmp_path / "img" / "figure4_cartpole.png").stat().st_size > 10_000
    last = [r for r in whole if r["chunk"] == max(row["chunk"] for row in whole)]
    headline = summarise(published)
    assert headline["violations"] == sum(r["train_violations"] for r in last)
    assert headline["final_return"] == pytest.approx(np.mean([r["eval_return"] for r in last]))

    policy = load_policy(split, seed_index=1)
    state = policy.env.reset(jax.random.PRNGKey(3))
    action, extras = policy(state.obs, state.safety_state, jax.random.PRNGKey(4))
    assert action.shape == (1,) and set(extras) >= {"lam", "T", "risk", "a_theta", "a_safe"}
    assert 0.0 <= float(extras["lam"]) <= 1.0

    with pytest.raises(ConfigMismatchError, match=r"gamma: stored 0.99 vs requested 0.9"):
        run(tiny(seeds=2, gamma=0.9), split)


def test_resume_on_another_device_count_keeps_every_seeds_state(tmp_path):
    """A checkpoint from 2 devices (3 seeds padded to 4) resumes here on 1 device (3 seeds)."""
    import os
    import subprocess
    import sys

    config = tiny(seeds=3)
    split = tmp_path / "split"
    saved = str(tmp_path / "saved.npz")
    first_chunk = (
        "import json, sys\n"
        "from autosafe_jax.config import TrainConfig\n"
        "from autosafe_jax.runner import run\n"
        "config = TrainConfig.from_dict(json.loads(sys.argv[1]))\n"
        "run(config, sys.argv[2], log=lambda _: None, max_chunks=1)\n"
        "import jax, numpy as np, orbax.checkpoint as ocp\n"
        "from autosafe_jax.runner import SeedParallel, restore_checkpoint\n"
        "from autosafe_jax.train import make_train\n"
        "manager = ocp.CheckpointManager(sys.argv[2] + '/checkpoints')\n"
        "state, _ = restore_checkpoint(manager, 0, SeedParallel(make_train(config)))\n"
        "np.savez(sys.argv[3], *[np.asarray(x) for x in jax.tree.leaves(state)])\n"
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    subprocess.run(
        [sys.executable, "-c", first_chunk, json.dumps(config.to_dict()), str(split), saved],
        check=True,
        env=env,
        timeout=300,
    )
    assert len(jax.local_devices()) == 1
    written = read_metrics(split)
    with np.load(saved) as npz:
        stored = [npz[f"arr_{i}"] for i in range(len(npz.files))]
    parallel = SeedParallel(make_train(config))
    manager = ocp.CheckpointManager((split / "checkpoints").absolute())
    state, meta = restore_checkpoint(manager, 0, parallel)
    manager.close()
    assert meta["padded_seeds"] == 4 and parallel.padded == 3
    # The real seeds come back unchanged, whatever the layout they were written in.
    for got, want in zip(jax.tree.leaves(state), stored, strict=True):
        assert want.shape[0] == 4 and np.array_equal(np.asarray(got), want[:3])

    lines: list[str] = []
    rest = run(config, split, log=lines.append)
    assert any("re-laid out as 3 on 1 device" in line for line in lines), lines
    assert rest[: len(written)] == written and len(rest) == 3 * config.num_chunks
    assert all(np.isfinite(row["eval_return"]) for row in rest)


def test_zero_size_leaves_survive_a_checkpoint(tmp_path):
    """MJX data carries zero-size arrays (``act`` of a robot without activations), which orbax
    cannot write: they are left out on save and rebuilt from the abstract state on restore."""
    state = {"act": jnp.zeros((3, 0)), "qpos": jnp.arange(6.0).reshape(3, 2)}
    manager = ocp.CheckpointManager(tmp_path, options=ocp.CheckpointManagerOptions(create=True))
    manager.save(0, args=ocp.args.Composite(state=ocp.args.StandardSave(without_empty(state))))
    manager.wait_until_finished()
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state
    )
    restored = manager.restore(
        0, args=ocp.args.Composite(state=ocp.args.StandardRestore(without_empty(abstract)))
    )["state"]
    manager.close()
    assert restored["act"] is None
    back = with_empty(abstract, restored)
    assert back["act"].shape == (3, 0) and np.array_equal(back["qpos"], state["qpos"])


def test_nan_stops_the_run_naming_seed_step_and_quantity(tmp_path):
    # A NaN critic rate poisons the critic in the first update (step 50, after warm-up); the
    # actor loss of that same update already reads the poisoned critic.
    config = tiny(seeds=1, critic_lr=float("nan"), total_steps=200)
    with pytest.raises(
        TrainingDivergedError, match=r"seed 0\).*non-finite actor_loss at env step 50;"
    ):
        run(config, tmp_path / "nan", log=lambda _: None)
    assert not list((tmp_path / "nan").glob("checkpoints/*"))  # nothing bad was saved


def test_config_errors_name_the_bad_value():
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        paper_config("nope")
    with pytest.raises(ValueError, match=r"unknown config field\(s\) \['bogus'\]"):
        paper_config("cartpole", bogus=1)
    with pytest.raises(ValueError, match="must be a multiple of chunk_steps"):
        tiny(total_steps=650)


def test_short_cartpole_run_learns_and_autosafe_stays_safe():
    """A few thousand steps beat the untrained policy on average, with zero training violations."""
    config = paper_config(
        "cartpole",
        "autosafe",
        seeds=2,
        total_steps=6000,
        chunk_steps=3000,
        buffer_size=6000,
        hidden=(64, 64),
        batch_size=64,
        warmup_steps=500,
        eval_episodes=4,
        episode_length=200,
        actor_lr=1e-3,
        critic_lr=1e-3,
    )
    parallel = SeedParallel(make_train(config))
    state = parallel.initial_state()
    trainer = parallel.trainer
    untrained = [
        float(
            trainer.evaluate(
                jax.tree.map(lambda x, i=i: x[i], state.agent.actor_params), jax.random.PRNGKey(9)
            )["eval_return"]
        )
        for i in range(2)
    ]
    for _ in range(config.num_chunks):
        state, metrics = parallel.chunk(state)
    metrics = jax.device_get(metrics)
    trained = metrics["eval_return"][:2]
    # On average over the seeds: one seed's policy can start lucky (seen: 74 untrained, 73
    # after 6000 steps, beside 7 -> 103 for the other seed on an AVX2-only EPYC).
    assert trained.mean() > np.mean(untrained) + 10.0, (untrained, trained)
    assert np.all(metrics["train_violations"][:2] == 0)
    assert np.all(metrics["nan_step"][:2] == -1)


def test_compile_cache_stores_and_reuses_the_chunk(tmp_path):
    """A second process compiling the same chunk loads it from the persistent cache."""
    import subprocess
    import sys

    code = f"""
import jax
from jax._src import monitoring
from autosafe_jax.config import smoke_config
from autosafe_jax.runner import SeedParallel, enable_compile_cache
from autosafe_jax.train import make_train
hits = []
monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
enable_compile_cache({str(tmp_path / "cache")!r})
config = smoke_config("cartpole", "sac")
parallel = SeedParallel(make_train(config))
parallel.compile(parallel.initial_state())
print("HITS", len(hits))
"""
    runs = [
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        for _ in range(2)
    ]
    hits = [int(r.stdout.split("HITS")[-1]) for r in runs]

    assert any((tmp_path / "cache" / host_fingerprint()).iterdir())
    assert hits[0] == 0 and hits[1] >= 1
    assert "prefer-no-" not in runs[1].stderr  # XLA's harmless load notes: native_noise


def test_a_fresh_state_has_the_layout_a_restored_one_gets():
    """On one device as on two, alone and in a grid, every leaf of a fresh state carries the
    sharding a checkpoint is restored under (``abstract_state``), so a resumed run lowers to
    the same program as a fresh one and loads it from the compile cache (on one device jit
    hands back an unsharded spec, which made a resumed run compile its chunk again)."""
    from autosafe_jax.grid import GridParallel

    config = tiny("sac", seeds=2)
    for devices in (jax.local_devices()[:1], jax.local_devices()[:2]):
        parallel = SeedParallel(make_train(config), devices=devices)
        fresh = jax.tree.leaves(parallel.initial_state())
        restored = jax.tree.leaves(parallel.abstract_state())
        assert [x.sharding for x in fresh] == [x.sharding for x in restored], len(devices)
    for devices in (jax.local_devices()[:1], jax.local_devices()[:2]):
        parallel = GridParallel([config, tiny("autosafe", seeds=2)], devices=devices)
        fresh = jax.tree.leaves(parallel.initial_state())
        restored = jax.tree.leaves(parallel.abstract_state())
        assert [x.sharding for x in fresh] == [x.sharding for x in restored], len(devices)


ZERO_SIZE_LEAF = """
from types import SimpleNamespace
from typing import NamedTuple
import jax, jax.numpy as jnp, numpy as np
from autosafe_jax.runner import SeedParallel

class State(NamedTuple):
    step: jax.Array
    empty: jax.Array

def advance(ts, sums):
    return ts._replace(step=ts.step + 1), {"n": sums["n"] + 1.0}

trainer = SimpleNamespace(
    config=SimpleNamespace(seed=0, seeds=2, chunk_steps=2, segment_steps=1),
    init=lambda key: State(step=jnp.int32(0), empty=jnp.zeros((0,))),
    zero_sums=lambda: {"n": jnp.float32(0.0)},
    train_segment=advance,
    finish_chunk=lambda ts, sums: (ts, sums),
    train_chunk=lambda ts: advance(*advance(ts, {"n": jnp.float32(0.0)})),
)
parallel = SeedParallel(trainer)
assert parallel.num_devices == 2, jax.devices()
program, _ = parallel.compile_segmented(parallel.initial_state())
state = parallel.initial_state()
for _ in range(2):
    state, sums = program(state)
chunk, _ = parallel.compile(parallel.initial_state())
again, _ = chunk(chunk(parallel.initial_state())[0])
assert np.all(np.asarray(state.step) == 4) and np.all(np.asarray(again.step) == 4)
assert np.all(np.asarray(sums["n"]) == 2.0)
assert state.empty.sharding == parallel.sharding == again.empty.sharding
print("OK")
"""


def test_a_zero_size_leaf_keeps_the_run_axis_layout_from_call_to_call():
    """A state leaf of zero size (MJX's ``eq_active`` of a robot without equality constraints,
    shape (seeds, 0)) comes back from every program under the run axis's spec, so on two
    devices the compiled segment and chunk take their own output again. XLA handed it back
    replicated, and the quadruped's second segment on two devices failed with "compiled for
    input shardings that disagree" (a process of its own: this one has one device)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    done = subprocess.run(
        [sys.executable, "-c", ZERO_SIZE_LEAF], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0 and done.stdout.strip() == "OK", done.stderr[-3000:]


def test_warmup_actions_uniform_or_the_fresh_actors_own():
    """During warm-up the stored actions are uniform in the box, or the fresh actor's samples
    (which concentrate around the box centre), and the choice is validated."""
    spreads = {}
    for mode in ("uniform", "policy"):
        config = tiny("sac", seeds=1, warmup_steps=400, chunk_steps=200, warmup_actions=mode)
        trainer = make_train(config)
        state, _ = jax.jit(trainer.train_chunk)(trainer.init(jax.random.PRNGKey(0)))
        actions = np.asarray(state.buffer.data.action[: int(state.buffer.size)])
        low, high = np.asarray(trainer.constants.low), np.asarray(trainer.constants.high)
        assert np.all((actions >= low) & (actions <= high))
        spreads[mode] = float(actions.std() / (high - low)[0])
    assert abs(spreads["uniform"] - 12**-0.5) < 0.05  # the std of a uniform over the box
    assert spreads["policy"] < 0.8 * spreads["uniform"]  # 0.65 measured; ~1 if ignored
    assert paper_config("quadrotor").warmup_actions == "policy"
    with pytest.raises(ValueError, match="warmup_actions must be one of"):
        tiny(warmup_actions="random")


def test_damaged_run_files_are_named_and_a_finished_history_is_rebuilt(tmp_path):
    """A cut ``metrics.jsonl`` of a finished run: reading it names the file and the line, and
    starting the run again rebuilds it from the checkpoint (nothing finished is lost). A damaged
    ``config.json`` is refused with its path and what to do, never a bare JSON error."""
    config = tiny(total_steps=200)
    run_dir = tmp_path / "run"
    whole = run(config, run_dir, log=lambda _: None)
    metrics = run_dir / "metrics.jsonl"
    text = metrics.read_text()
    metrics.write_text(text[: len(text) // 2])  # cut inside a line
    with pytest.raises(DamagedFileError, match=rf"{metrics} line \d+ is damaged"):
        read_metrics(run_dir)
    lines: list[str] = []
    assert run(config, run_dir, log=lines.append) == whole
    assert read_metrics(run_dir) == whole
    assert any("rebuilt it from checkpoint 0" in line for line in lines)

    other = dataclasses.replace(config, task="glucose", episode_length=100)
    (run_dir / "config.json").write_text(json.dumps(other.to_dict()))
    with pytest.raises(ValueError, match=r"describes a glucose/autosafe run, but checkpoint 0 "):
        load_policy(run_dir)
    (run_dir / "config.json").write_text('{"task": "cartpole", "seeds": ')
    with pytest.raises(DamagedFileError, match=r"config.json is damaged .*delete it to continue"):
        run(config, run_dir, log=lambda _: None)
    with pytest.raises(ValueError, match=r"config.json is damaged"):
        load_policy(run_dir)


def test_a_sweep_with_an_env_setting_trains_in_its_own_directory(tmp_path):
    command = [sys.executable, "-m", "experiments.sweep", "--task", "glucose", "--methods", "sac"]
    command += ["--seeds", "1", "--steps", "200", "--warmup-steps", "100", "--no-plot"]
    command += ["--env", "meal_size=2.5", "--out", str(tmp_path)]
    subprocess.run(command, capture_output=True, text=True, check=True, timeout=900)
    run = tmp_path / "glucose" / "sac@meal_size=2.5"
    assert (run / "done.json").exists() and not (tmp_path / "glucose" / "sac").exists()
    assert json.loads((run / "config.json").read_text())["env_overrides"] == [["meal_size", 2.5]]
