"""Model selection on validation data: each training stage exports its best evaluated model.

A stage with validation sources (`config.data.val_sources`) is evaluated on them at
its first step, every `eval_every_steps` and at its last step; the criterion is the
mean over validation sources of their median rotation error (degrees, lower is
better; a non-finite median counts as infinitely bad). The best variables so far are
saved in `run_dir.best_model_dir` and the evaluation history in
`run_dir.selection_file`, both as they happen, so that a resumed stage keeps its
best. Evaluating the first step makes the starting model a candidate: the
end-to-end stage can never export a model that is worse on validation than the one
it started from (the pretrained model, whose constant confidences make its CARA the
uniform one when `model.confidence_init` is "zero").
"""

import json
import math
import pathlib

import jax
import numpy as np

from earnet_jax import checkpointing, run_dir


def criterion(summaries):
    """Mean of the per-source median errors of `{source: summary}`; inf if any is not
    finite."""
    medians = [float(s["median"]) for s in summaries.values()]
    value = float(np.mean(medians)) if medians else math.inf
    return value if math.isfinite(value) else math.inf


class Selection:
    """Evaluation history and best model of one stage in `workdir` (read back on resume).

    history: `[(step, value, {source: median})]` in evaluation order.
    """

    def __init__(self, workdir, stage):
        self.stage = stage
        self._file = run_dir.selection_file(workdir, stage)
        self._best_dir = run_dir.best_model_dir(workdir, stage)
        self.history = []
        if self._file.is_file():
            self.history = [tuple(h) for h in json.loads(self._file.read_text())["history"]]

    def evaluated(self, step):
        """Whether `step` is already in the history (a resumed stage re-reaching it)."""
        return any(s == step for s, _, _ in self.history)

    @property
    def best(self):
        """`(step, value)` of the first lowest value, or None before any evaluation."""
        if not self.history:
            return None
        step, value, _ = min(self.history, key=lambda h: h[1])
        return step, value

    def record(self, step, summaries, variables, config):
        """Adds the evaluation of `step` (`{source: summary}`); saves `variables` (host
        `{"params", "batch_stats"}`) as the best model when they beat every earlier step.
        Returns the criterion value. Runs on every process (the save is collective)."""
        value = criterion(summaries)
        previous = self.best
        self.history.append((step, value, {k: float(s["median"]) for k, s in summaries.items()}))
        if previous is None or value < previous[1]:
            checkpointing.export_variables(self._best_dir, variables, config, step,
                                           max_to_keep=1)
        self._write()
        return value

    def best_variables(self):
        """The saved best model's variables."""
        return checkpointing.load_variables(self._best_dir)

    def report(self):
        """`dict(selected_step, selected_value, last_step, last_value, history)`."""
        step, value = self.best
        last_step, last_value, _ = self.history[-1]
        return dict(selected_step=step, selected_value=value, last_step=last_step,
                    last_value=last_value, history=self.history)

    def _write(self):
        if jax.process_index() != 0:
            return
        # Written whole to a temporary file and renamed: a crash leaves the old record.
        self._file.parent.mkdir(parents=True, exist_ok=True)
        tmp = pathlib.Path(f"{self._file}.tmp")
        tmp.write_text(json.dumps(dict(stage=self.stage, history=self.history), indent=1))
        tmp.replace(self._file)
