"""The example notebook runs end to end on a tiny checkpoint the test makes itself."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

from autosafe_jax.config import smoke_config
from autosafe_jax.runner import run

NOTEBOOK = Path(__file__).parent.parent / "experiments" / "notebooks" / "policy_demo.ipynb"


def test_policy_notebook_executes(tmp_path, monkeypatch):
    config = smoke_config("cartpole", "autosafe", eval_episodes=1)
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
