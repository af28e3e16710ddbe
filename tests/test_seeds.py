"""benchmarks/seeds.py on the tiny config: k runs per variant, spread of each row."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_seed_spread_of_two_tiny_runs(tmp_path, subprocess_env):
    cmd = [sys.executable, "benchmarks/seeds.py", "--config", "configs/tiny_test.py",
           "--seeds", "2", "--workdir", str(tmp_path), "--override", "stages=e2e",
           "--override", "e2e.num_steps=2", "--variant", "lr:e2e.learning_rate=0.01"]
    subprocess.run(cmd, cwd=REPO, env=subprocess_env, check=True, capture_output=True, timeout=900)
    rows = json.loads((tmp_path / "seeds.json").read_text())["rows"]
    assert {r["variant"] for r in rows} == {"base", "lr"}
    for r in rows:  # each row's spread, recomputed from the runs' own summaries
        medians = [json.loads((tmp_path / r["variant"] / f"seed{s}" / "summary.json").read_text())
                   [r["source"]][r["row"]]["median"] for s in range(2)]
        assert r["values"] == medians
        assert r["mean"] == pytest.approx(np.mean(medians))
        assert r["std"] == pytest.approx(np.std(medians, ddof=1))
    # A finished run is read back, not trained again.
    again = subprocess.run(cmd, cwd=REPO, env=subprocess_env, check=True, capture_output=True,
                           text=True, timeout=300)
    assert "train.py" not in again.stdout
