"""The example notebook runs end to end on a tiny checkpoint the test makes itself."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

from autosafe_jax.config import paper_config
from autosafe_jax.runner import run

NOTEBOOK = Path(__file__).parent.parent / "experiments" / "notebooks" / "policy_demo.ipynb"


def test_policy_notebook_executes(tmp_path, monkeypatch):
    config = paper_config(
        "cartpole",
        "autosafe",
        seeds=1,
        total_steps=200,
        chunk_steps=200,
        eval_every=200,
        buffer_size=1000,
        hidden=(16, 16),
        batch_size=16,
        warmup_steps=50,
        eval_episodes=1,
        episode_length=100,
    )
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
    assert "task cartpole, method autosafe" in outputs and "return" in outputs
    assert os.environ["RUN_DIR"] == str(run_dir)
