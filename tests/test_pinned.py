"""Refactors must not move the numbers: one short cart-pole chunk per method, pinned.

The pinned file holds every metric of the chunk (exact float32 values) and a SHA-256 of the
whole final TrainState, taken from the code before a refactor; the test recomputes them. A
change that is meant to change the numbers rewrites the file on purpose, with the reason in
its commit: ``python -m tests.test_pinned --write``. XLA's CPU code depends on the instruction
set, so the bits hold on the kind of CPU that wrote the file (its ``host_fingerprint``); on
another the metrics are compared to 1e-3 and the state digest is not.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from autosafe_jax.config import smoke_config
from autosafe_jax.runner import host_fingerprint
from autosafe_jax.train import make_train

PINNED = Path(__file__).parent / "data" / "pinned_cartpole.json"
# The blend with its temperature head; a cost critic with a learned multiplier (method state).
METHODS = ("autosafe", "lagrangian")


def chunk_fingerprint(method: str) -> dict:
    """Metrics (exact float32 values as hex) and the final state's digest of the first
    200-step cart-pole chunk (150 updates) of ``method`` at the smoke sizes, seed 0."""
    config = smoke_config("cartpole", method, total_steps=600)
    trainer = make_train(config)
    state, metrics = jax.jit(trainer.train_chunk)(trainer.init(jax.random.PRNGKey(0)))
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(state)):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    values = {
        name: [float(v).hex() for v in np.asarray(value, np.float64).ravel()]
        for name, value in sorted(jax.device_get(metrics).items())
    }
    return {"metrics": values, "state_sha256": digest.hexdigest()}


@pytest.mark.parametrize("method", METHODS)
def test_a_short_run_gives_the_pinned_numbers(method):
    saved = json.loads(PINNED.read_text())
    pinned, exact = saved["methods"][method], saved["host"] == host_fingerprint()
    now = chunk_fingerprint(method)
    assert now["metrics"].keys() == pinned["metrics"].keys()
    for name, values in pinned["metrics"].items():
        got = now["metrics"][name]
        if exact:
            assert got == values, f"{method} {name}: {got} != pinned {values}"
        else:
            as_float = [float.fromhex(v) for v in got], [float.fromhex(v) for v in values]
            np.testing.assert_allclose(*as_float, rtol=1e-3, atol=1e-6, err_msg=name)
    if exact:
        assert now["state_sha256"] == pinned["state_sha256"], f"{method}: the final state moved"


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    methods = {m: chunk_fingerprint(m) for m in METHODS}
    PINNED.write_text(json.dumps({"host": host_fingerprint(), "methods": methods}, indent=1))
    print(f"wrote {PINNED}")
