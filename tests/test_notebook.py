"""The example notebook runs end to end on a tiny checkpoint the test makes itself, and the
episode it reports is the one the checkpoint's policy actually produces."""

from __future__ import annotations

import re
from pathlib import Path

import jax
import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from autosafe_jax import load_policy
from autosafe_jax.config import smoke_config
from autosafe_jax.runner import run

NOTEBOOK = Path(__file__).parent.parent / "experiments" / "notebooks" / "policy_demo.ipynb"
SUMMARY = re.compile(
    r"return (?P<ret>[-+0-9.eE]+|nan), steps (?P<steps>\d+), violations (?P<violations>\d+), "
    r"mean_lam (?P<lam>[-+0-9.eE]+|nan)"
)


def reference_episode(run_dir: Path) -> dict[str, float]:
    """The notebook's episode recomputed here, step by step in Python (no scan, no masks): the
    deterministic policy from ``load_policy`` on ``env.reset(PRNGKey(0))`` until ``done``."""
    policy = load_policy(run_dir, seed_index=0)
    env, key = policy.env, jax.random.PRNGKey(0)
    step = jax.jit(env.step)
    state = env.reset(key)
    total, lams, violations = 0.0, [], 0
    for _ in range(env.episode_length):
        action, extras = policy(state.obs, state.safety_state, key, True)
        state = step(state, action)
        total += float(state.reward)
        lams.append(float(extras["lam"]))
        if float(state.done) > 0.5:
            violations = int(float(state.violation) > 0.5)
            break
    return {"ret": total, "steps": len(lams), "violations": violations, "lam": float(np.mean(lams))}


# autosafe runs its episode to the time limit; the tiny SAC policy (at this writing) leaves the
# track after about 30 steps, so its episode ends early with a violation.
@pytest.mark.parametrize("method", ["autosafe", "sac"])
def test_policy_notebook_reports_the_checkpoints_episode(tmp_path, monkeypatch, method):
    # The notebook executes, saves its figure, and the return, episode length, violation count
    # and mean lam it prints equal those of the same checkpoint's episode recomputed here.
    config = smoke_config("cartpole", method, eval_episodes=1)
    run_dir = tmp_path / "run"
    run(config, run_dir, log=lambda _: None)
    figure = tmp_path / "lam.png"
    monkeypatch.setenv("RUN_DIR", str(run_dir))
    monkeypatch.setenv("NOTEBOOK_FIGURE", str(figure))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(
        notebook,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    ).execute()
    assert figure.exists() and figure.stat().st_size > 1000
    outputs = "".join(
        o.get("text", "") for c in notebook.cells if c.cell_type == "code" for o in c.outputs
    )
    assert f"task cartpole, method {method}" in outputs
    printed = [m.groupdict() for m in SUMMARY.finditer(outputs)]
    assert len(printed) == 1, outputs
    got = printed[0]

    want = reference_episode(run_dir)
    assert int(got["steps"]) == want["steps"]
    assert int(got["violations"]) == want["violations"]
    np.testing.assert_allclose(float(got["ret"]), want["ret"], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(float(got["lam"]), want["lam"], rtol=1e-3, atol=1e-5)
