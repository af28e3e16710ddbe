"""EAR-Net training: pair pretraining (paper Eq. 8), then end-to-end through CARA (Eq. 10).

`train_and_evaluate(config, workdir)` runs the stages named in
`config.stages`, resuming from `workdir` where a previous run stopped, and
ends with a test-set summary: identity prediction, the pretrained model with
uniform-weight averaging, and the end-to-end model. The periodic and final
evaluations run on evaluate.py's engine (`evaluation.evaluate_sets`, sharded
like training) and print with its table writer (`tables.markdown_table`).

Stages:
  "pretrain"  encoder + PFA + rotation branch on image pairs, cross-entropy
              over Euler bins; the confidence branch gets no gradient.
  "e2e"       the whole model through CARA, gauge-aligned Frobenius loss;
              starts from the previous stage's variables.

Data parallel: one mesh axis 'data'; batches are split over it, the train
state is replicated, and the step is one `jax.jit` whose BatchNorm
statistics are those of the global batch.
"""

import json
import math
import pathlib
import signal
import time
from functools import partial
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from earnet_jax import checkpointing, inference, losses, model_selection, run_dir
from earnet_jax import sharding as sharding_lib
from earnet_jax.averaging.options import CaraOptions
from earnet_jax.data import augment as augment_lib
from earnet_jax.data import make_sets, prepare, sources
from earnet_jax.evaluation import classical_frames as frames
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation import tables
from earnet_jax.models import earnet as model_lib

PRETRAIN = "pretrain"
E2E = "e2e"
STAGES = (PRETRAIN, E2E)
# The eval_methods row each stage's models are evaluated with.
STAGE_EVAL_KIND = {PRETRAIN: "uniform", E2E: "model"}
# Test-table rows of each stage's last step, beside the validation-selected model.
LAST_STEP_ROWS = {PRETRAIN: "pretrained, last step (not selected)",
                  E2E: "end-to-end, last step (not selected)"}
# Validation summaries of sets with their images reversed (`data.val_reversed`), and
# test-table rows (`final_eval_reversed`).
VAL_REVERSED_SUFFIX = " reversed"
REVERSED_ROW_SUFFIX = ", images reversed"
# config.e2e.weighting -> the model's CARA (weighting, robust). "uniform" is the paper's
# "w/o confidence" and "l2" its EAR-Net-l2: one model (the tables give both the same
# numbers); "cauchy" / "gm" add IRLS weights of those losses (alpha = model.robust_alpha_deg).
E2E_WEIGHTINGS = {"confidence": ("confidence", None), "uniform": ("uniform", None),
                  "l2": ("uniform", "l2"), "cauchy": ("uniform", "cauchy"),
                  "gm": ("uniform", "gm")}


@flax.struct.dataclass
class TrainState:
    """Everything a stage needs to resume: saved whole in each checkpoint."""

    step: jax.Array  # int32 scalar, updates attempted in this stage
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array  # uint32 [2], raw PRNG key; step k's key is fold_in(rng, k)
    # Exponential moving average of {"params", "batch_stats"} (`ema_decay`), the model each
    # evaluation, selection and export uses; {} when the stage's ema_decay is 0.
    ema: Any
    nonfinite_total: jax.Array  # int32, skipped updates in this stage
    nonfinite_run: jax.Array  # int32, consecutive skipped updates up to now


def make_optimizer(stage_config, num_steps):
    """Adam (paper) with optional warmup + cosine decay over `num_steps` and global-norm
    clipping."""
    lr = stage_config.learning_rate
    if stage_config.schedule == "cosine":
        if stage_config.warmup_steps >= max(num_steps, 2):
            raise ValueError(f"warmup_steps ({stage_config.warmup_steps}) must be below the "
                             f"stage's num_steps ({num_steps}) for the cosine schedule")
        lr = optax.warmup_cosine_decay_schedule(
            0.0, lr, max(stage_config.warmup_steps, 1), max(num_steps, 2),
            end_value=lr * stage_config.final_lr_fraction)
    elif stage_config.schedule != "constant":
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {stage_config.schedule!r}")
    parts = [optax.adam(lr)]
    if stage_config.encoder_lr_scale != 1.0:
        scaled = optax.scale(stage_config.encoder_lr_scale)
        parts.append(optax.multi_transform(
            {"encoder": scaled, "rest": optax.identity()},
            lambda params: {k: jax.tree.map(lambda _, k=k: "encoder" if k == "encoder" else
                                            "rest", v) for k, v in params.items()}))
    if stage_config.grad_clip_norm > 0:
        parts.insert(0, optax.clip_by_global_norm(stage_config.grad_clip_norm))
    return optax.chain(*parts)


def init_state(variables, tx, seed, ema_decay=0.0):
    """Fresh TrainState from model `variables` {"params", "batch_stats"}; with
    `ema_decay` > 0 its moving average starts at `variables`."""
    def zero():  # a new buffer each: the state is donated, leaves must not alias
        return jnp.zeros((), jnp.int32)

    model = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
    ema = jax.tree.map(lambda x: jnp.array(x, copy=True), model) if ema_decay > 0 else {}
    return TrainState(step=zero(), params=model["params"], batch_stats=model["batch_stats"],
                      opt_state=tx.init(variables["params"]),
                      rng=jax.random.PRNGKey(seed), ema=ema, nonfinite_total=zero(),
                      nonfinite_run=zero())


def state_model(state):
    """The `{"params", "batch_stats"}` a stage evaluates and exports: the moving average
    when the state keeps one, else the current variables."""
    return state.ema or {"params": state.params, "batch_stats": state.batch_stats}


def ema_decay_at(decay, step):
    """Decay of the update after `step` earlier ones: `min(decay, (1 + step) / (10 + step))`,
    so that the average forgets its starting point within the first few dozen steps
    (TensorFlow's ExponentialMovingAverage with num_updates)."""
    return jnp.minimum(decay, (1.0 + step) / (10.0 + step))


def stage_loss(model, stage, params, batch_stats, batch, rng):
    """Training loss of one global batch and the new BatchNorm statistics.

    batch: images `[B, N, H, W, 3]`, rotations `[B, N, 3, 3]` (N = 2 for pretraining), and
    with `model.match_intrinsics` their K `[B, N, 3, 3]` (`intrinsics`).
    """
    cameras = {"head_intrinsics": batch["intrinsics"]} if "intrinsics" in batch else {}
    out, updates = model.apply(
        {"params": params, "batch_stats": batch_stats}, batch["images"], train=True,
        use_averaging=stage == E2E, mutable=["batch_stats"], rngs={"dropout": rng}, **cameras)
    if stage == PRETRAIN:
        targets = losses.relative_targets(batch["rotations"])
        if out.base_rotations is not None:  # the bins hold R_ij base^T (`model.match_base`)
            targets = targets @ jnp.swapaxes(out.base_rotations, -1, -2)
        loss = jnp.mean(losses.euler_cross_entropy(out.euler_logits, targets))
    else:
        loss = losses.masked_mean(losses.alignment_loss(out.rotations, batch["rotations"]), out.ok)
    return loss, updates["batch_stats"]


def _all_finite(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def train_step(model, tx, stage, state, batch, ema_decay=0.0):
    """One Adam update; a non-finite loss or gradient leaves the state unchanged but counted.
    With `ema_decay` > 0 the update also moves `state.ema` towards the new variables
    (`ema_decay_at`).

    batch: images `[B, N, H, W, 3]` in [0, 255] (uint8 from the pipeline), rotations
    `[B, N, 3, 3]`, and optionally jitter `[B, 3]`: colour-jitter factors applied here.
    Returns `(new_state, metrics)` with scalar loss, grad_norm, finite and the
    new state's nonfinite_total / nonfinite_run (so the loop need not fetch the state).
    """
    # A key derived from the step, not a split carried in the state: XLA drops it when no
    # layer draws from it (the model has no dropout), and CPU's threefry, a rolled loop,
    # cost 2-7 ms per step at the synthetic config's shapes (profile and A/B, Intel Xeon).
    step_rng = jax.random.fold_in(state.rng, state.step)
    if "jitter" in batch:
        batch = dict(batch, images=augment_lib.apply_colour_jitter(batch["images"],
                                                                   batch["jitter"]))
    grad_fn = jax.value_and_grad(partial(stage_loss, model, stage), has_aux=True)
    (loss, batch_stats), grads = grad_fn(state.params, state.batch_stats, batch, step_rng)
    finite = jnp.isfinite(loss) & _all_finite(grads)

    def update():
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema
        if ema_decay > 0:
            d = ema_decay_at(ema_decay, state.step)
            ema = jax.tree.map(lambda e, v: (d * e + (1 - d) * v).astype(e.dtype), ema,
                               {"params": params, "batch_stats": batch_stats})
        return params, batch_stats, opt_state, ema

    # One branch, not a select per leaf of params, statistics and Adam moments: 1.13-1.17x
    # per pretraining step at the synthetic config's shapes (Intel Xeon), neutral at the
    # paper's.
    params, batch_stats, opt_state, ema = jax.lax.cond(
        finite, update, lambda: (state.params, state.batch_stats, state.opt_state, state.ema))
    skipped = (~finite).astype(jnp.int32)
    new_state = state.replace(
        step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state,
        ema=ema,
        nonfinite_total=state.nonfinite_total + skipped,
        nonfinite_run=jnp.where(finite, 0, state.nonfinite_run + 1))
    return new_state, dict(loss=loss, grad_norm=optax.tree.norm(grads), finite=finite,
                           nonfinite_total=new_state.nonfinite_total,
                           nonfinite_run=new_state.nonfinite_run)


def make_train_step(model, tx, stage, mesh, ema_decay=0.0):
    """Jitted `train_step` for `mesh`: state replicated and donated, batch split on 'data'."""
    replicated = sharding_lib.replicated_sharding(mesh)
    return jax.jit(partial(train_step, model, tx, stage, ema_decay=ema_decay), donate_argnums=0,
                   in_shardings=(replicated, sharding_lib.batch_sharding(mesh)),
                   out_shardings=(replicated, replicated))


def eval_methods(model_config):
    """The rows training evaluates (`evaluation.Method`), by kind: "identity"; "uniform":
    the model's relative rotations averaged by CARA with all weights 1 and no robust loss
    (the pretrained model has no trained confidences); "model": the model's own CARA
    (EAR-Net, or the ablation it was trained with)."""
    return dict(identity=evaluation.IDENTITY,
                uniform=evaluation.Method(CaraOptions.from_model_config(
                    model_config, weighting="uniform", robust=None)),
                model=evaluation.Method(CaraOptions.from_model_config(model_config)))


class MetricWriter:
    """JSON lines in `run_dir.metrics_file(workdir)`, plus TensorBoard events in
    `run_dir.tensorboard_dir(workdir)` if tensorboardX imports."""

    def __init__(self, workdir):
        self._active = jax.process_index() == 0
        self._file = None
        self._tb = None
        if not self._active:
            return
        self._file = open(run_dir.metrics_file(workdir), "a")  # noqa: SIM115
        try:
            import tensorboardX
        except ImportError:
            return
        self._tb = tensorboardX.SummaryWriter(str(run_dir.tensorboard_dir(workdir)))

    def write(self, stage, step, values):
        """Logs scalars (and one level of nested dicts, flattened with '/')."""
        if not self._active:
            return
        record = dict(stage=stage, step=int(step), time=time.time(), **values)
        self._file.write(json.dumps(record, default=float) + "\n")
        self._file.flush()
        if self._tb is not None:
            for key, value in _flatten(values).items():
                self._tb.add_scalar(f"{stage}/{key}", value, int(step))

    def close(self):
        if self._file is not None:
            self._file.close()
        if self._tb is not None:
            self._tb.close()


def _flatten(values, prefix=""):
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}/"))
        elif isinstance(value, int | float | np.number):
            flat[prefix + key] = float(value)
    return flat


def _format_duration(seconds):
    seconds = int(max(seconds, 0))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


class Progress:
    """One stderr line per log interval: stage, step, loss, steps/s, ETA."""

    def __init__(self, stage, first_step, num_steps):
        self._stage, self._num_steps = stage, num_steps
        self._mark_step, self._mark_time = first_step, None

    def rate(self, step):
        """Steps/s since the last call; the first call (after compile) only sets the mark."""
        now = time.perf_counter()
        rate = None
        if self._mark_time is not None and step > self._mark_step:
            rate = (step - self._mark_step) / (now - self._mark_time)
        self._mark_step, self._mark_time = step, now
        return rate

    def line(self, step, loss, rate, skipped):
        eta = _format_duration((self._num_steps - step) / rate) if rate else "?"
        speed = f"{rate:.2f} steps/s" if rate else "compiling"
        extra = f" skipped {skipped}" if skipped else ""
        _log(f"[{self._stage}] step {step}/{self._num_steps} loss {loss:.4f} "
             f"{speed} ETA {eta}{extra}")


_log = sources.log


def _stage_log(stage, message):
    _log(f"[{stage}] {message}")


class StopRequested:
    """Turns SIGTERM/SIGINT into a flag the loop polls, so it can checkpoint before exiting.

    A second signal gets the default behaviour (immediate exit).
    """

    def __init__(self):
        self.signum = None
        self._previous = {}

    def _handle(self, signum, _frame):
        self.signum = signum
        signal.signal(signum, self._previous[signum])

    def __enter__(self):
        for signum in (signal.SIGTERM, signal.SIGINT):
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def _log_interval(stage, step, fetched, progress, writer):
    """Logs the host-fetched `[(step, metrics)]` since the last log: each skipped update,
    then one progress line and record (mean loss of the finite steps)."""
    finite_losses = []
    for s, m in fetched:
        if m["finite"]:
            finite_losses.append(float(m["loss"]))
        else:
            _log(f"[{stage}] step {s}: non-finite loss or gradient, update skipped "
                 f"({m['nonfinite_total']} skipped so far)")
            writer.write(stage, s, dict(nonfinite=1, nonfinite_total=int(m["nonfinite_total"])))
    last = fetched[-1][1]
    rate = progress.rate(step)
    loss = float(np.mean(finite_losses)) if finite_losses else float("nan")
    progress.line(step, loss, rate, int(last["nonfinite_total"]))
    writer.write(stage, step, dict(loss=loss, steps_per_s=rate or 0.0,
                                   grad_norm=float(last["grad_norm"]),
                                   nonfinite_total=int(last["nonfinite_total"])))


def _abort_nonfinite(stage, step, count):
    raise FloatingPointError(
        f"[{stage}] step {step}: loss or gradient non-finite for {count} consecutive steps "
        f"(config.max_consecutive_nonfinite); the updates were skipped and training stopped. "
        f"Lower the learning rate, enable grad_clip_norm, or check the input data.")


def stage_steps(config, workdir, stage):
    """Number of updates of a stage: `num_steps`, or `num_epochs` passes over the train sets."""
    stage_config = config[stage]
    if stage_config.num_epochs <= 0:
        return stage_config.num_steps
    num_sets = sum(sources.num_sets(config, workdir, "train", name)
                   for name, _ in sources.data_sources(config, workdir, "train"))
    return math.ceil(stage_config.num_epochs * num_sets / stage_config.batch_size)


def train_stage(config, workdir, stage, model, variables, mesh, writer, eval_fn, validate=None):
    """Trains one stage from `variables` (or resumes it) and exports the result.

    Evaluations run every `eval_every_steps` (the stage's, else the config's).
    eval_fn: `(variables) -> summary dict` on test data, for progress only; used
        when there is no `validate`.
    validate: `(variables) -> {source: summary}` on the validation sources, run
        at the first and last steps too; the stage then exports its best
        evaluated model (`model_selection`), not its last.
    Returns the exported `{"params", "batch_stats"}`.
    """
    stage_config = config[stage]
    every = stage_config.eval_every_steps or config.eval_every_steps
    selection = model_selection.Selection(workdir, stage) if validate is not None else None

    def run_validation(step, state):
        host = jax.device_get(state_model(state))
        summaries = validate(host)
        value = selection.record(step, summaries, host, config)
        medians = ", ".join(f"{k} {s['median']:.2f}" for k, s in summaries.items())
        _log(f"[{stage}] step {step} validation median: {medians} (criterion {value:.3f}, "
             f"best so far step {selection.best[0]})")
        writer.write(stage, step, dict(val=summaries, val_criterion=value))

    ckpt_dir, model_dir = run_dir.checkpoint_dir(workdir, stage), run_dir.model_dir(workdir, stage)
    num_steps = stage_steps(config, workdir, stage)
    tx = make_optimizer(stage_config, num_steps)
    # From host copies: the state is donated to the step, the caller keeps `variables`.
    state = sharding_lib.replicate(init_state(
        jax.device_get(variables), tx, config.seed + STAGES.index(stage),
        stage_config.ema_decay), mesh)
    batch_size = sharding_lib.per_process_batch_size(stage_config.batch_size, mesh)
    data_iter = iter(sources.train_dataset(
        config, workdir, batch_size, seed=config.seed + STAGES.index(stage),
        images_per_example=2 if stage == PRETRAIN else None))
    manager = checkpointing.train_manager(ckpt_dir, config.checkpoint_every_steps)
    restored, start = checkpointing.restore_train_state(
        manager, checkpointing.abstract_like(state), data_iter, log=partial(_stage_log, stage))
    if restored is not None:
        state = restored
        _log(f"[{stage}] resumed from {ckpt_dir} at step {start}")
    start = start or 0
    if selection is not None and start == 0 and not selection.evaluated(0):
        run_validation(0, state)  # the starting model is a candidate
    step_fn = make_train_step(model, tx, stage, mesh, stage_config.ema_decay)
    progress = Progress(stage, start, num_steps)
    # Step metrics stay on device until the next log line: fetching them every step would
    # wait for each step to finish and stop the host preparing the next batch meanwhile.
    # So a run of non-finite steps is acted on up to one log interval late.
    pending = []
    step = start
    with StopRequested() as stop:
        while step < num_steps:
            batch = sharding_lib.global_batch(
                {k: v for k, v in next(data_iter).items() if k != "outlier"}, mesh)
            state, step_metrics = step_fn(state, batch)
            step += 1
            pending.append((step, step_metrics))
            checkpointing.save_train_state(manager, step, state, data_iter)
            if (step == start + 1 or step % config.log_every_steps == 0 or step == num_steps
                    or stop.signum is not None):
                fetched, pending = jax.device_get(pending), []
                _log_interval(stage, step, fetched, progress, writer)
                run_over = [(s, m) for s, m in fetched
                            if m["nonfinite_run"] >= config.max_consecutive_nonfinite]
                if run_over:
                    checkpointing.save_train_state(manager, step, state, data_iter, force=True)
                    manager.wait_until_finished()
                    _abort_nonfinite(stage, run_over[0][0], int(run_over[0][1]["nonfinite_run"]))
            if every and step % every == 0 and step < num_steps:  # the last: after the loop
                if selection is not None:
                    if not selection.evaluated(step):
                        run_validation(step, state)
                else:
                    summary = eval_fn(state_model(state))
                    _log(f"[{stage}] step {step} eval: {tables.format_summary(summary)}")
                    writer.write(stage, step, dict(eval=summary))
                progress.rate(step)  # evaluation time is not training speed
            if stop.signum is not None:
                manager.wait_until_finished()  # a save in flight when the signal came
                checkpointing.save_train_state(manager, step, state, data_iter, force=True)
                manager.wait_until_finished()
                _log(f"[{stage}] received signal {stop.signum}: checkpoint saved at step {step} "
                     f"in {ckpt_dir}; rerun the same command to resume")
                raise SystemExit(128 + stop.signum)
    checkpointing.save_train_state(manager, step, state, data_iter, force=True)
    manager.wait_until_finished()
    manager.close()
    final = jax.device_get(state_model(state))
    chosen = step
    if selection is not None:
        if not selection.evaluated(step):
            run_validation(step, state)
        chosen, value = selection.best
        _log(f"[{stage}] selected step {chosen} on validation (criterion {value:.3f}; last "
             f"step {step}: {selection.history[-1][1]:.3f})")
        if chosen != step:
            final = selection.best_variables()
    checkpointing.export_variables(model_dir, final, config, chosen)
    _log(f"[{stage}] done: {step} steps, model of step {chosen} exported to {model_dir}")
    return final


def initial_variables(config, model, workdir):
    """Variables the first stage starts from: `config.init_from` (an exported model dir),
    else random init, with the encoder from `config.init_encoder` if set."""
    variables = model_lib.init_variables(
        model, jax.random.PRNGKey(config.seed), config.data.set_size,
        prepare.image_hw(config.data.image_size))
    if config.init_from:
        return checkpointing.load_variables(config.init_from, variables)
    if config.init_encoder:
        from earnet_jax.torch import (
            modules as torch_model,  # needs torch: only imported when asked for
        )

        variables = torch_model.load_pretrained_encoder(
            config.init_encoder, variables, config.model.encoder)
        _log(f"encoder ({config.model.encoder}) initialised from {config.init_encoder}")
    return variables


def classical_summary(config, workdir, source, name, max_sets):
    """SIFT + 5-point + IRLS baseline on the first `max_sets` sets of a test source, at
    the original resolution (`evaluation.evaluate_classical`)."""
    index = make_sets.load_index(run_dir.sets_file(workdir, "test", name))
    lookup = frames.FrameLookup.from_split(source["dataset"], source["root"],
                                           source["split"], source["frame_range"])
    table, _, _ = evaluation.evaluate_classical(index, lookup, max_sets=max_sets,
                                                num_features=2000)
    return table.summary()


def _leaves(tree, prefix=""):
    """Dotted leaf names -> values of nested dicts (lists and tuples compare equal)."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = list(value) if isinstance(value, tuple) else value
    return out


def check_resumable(workdir, config):
    """Raises ValueError naming the keys when `workdir` holds a run whose model config
    differs from `config.model` (its checkpoints would not fit the new model). A key
    the run's config lacks (written before the key existed) counts as its default."""
    path = run_dir.config_file(workdir)
    if not path.is_file():
        return
    old = _leaves(json.loads(run_dir.model_config_from(json.loads(path.read_text())).to_json()))
    new = _leaves(json.loads(config.model.to_json()))
    changed = sorted(k for k in old.keys() | new.keys()
                     if old.get(k) != new.get(k) and k not in model_lib.RUNTIME_KEYS)
    if changed:
        details = "\n  ".join(f"model.{k}: {old.get(k, '(absent)')!r} -> "
                               f"{new.get(k, '(absent)')!r}" for k in changed)
        raise ValueError(f"{workdir} holds a run with another model config; its checkpoints "
                         f"would not fit. Differing keys:\n  {details}\nUse a new --workdir, "
                         f"or the old values to resume.")


def validation_methods(model_config):
    """`eval_methods` of validation, which ranks the trained network: its pairs without
    `model.pair_fit`, so averaged as trained (not with `pair_fit_robust`)."""
    return eval_methods(_without_pair_fit(model_config))


def _without_pair_fit(model_config):
    model_config = model_config.copy_and_resolve_references()
    model_config.pair_fit = None
    return model_config


def record_model_settings(config):
    """Writes into the model config, which exports carry, the data's input size (so that
    predictors resize camera images the way training saw them) and the averaging
    `e2e.weighting` trains through (so that the model predicts with it)."""
    config.model.image_size = prepare.image_hw(config.data.image_size)
    config.model.keep_aspect_ratio = bool(config.data.keep_aspect_ratio)
    if config.e2e.weighting not in E2E_WEIGHTINGS:
        raise ValueError(f"e2e.weighting must be one of {sorted(E2E_WEIGHTINGS)}, "
                         f"got {config.e2e.weighting!r}")
    config.model.weighting, config.model.robust = E2E_WEIGHTINGS[config.e2e.weighting]


def image_orders(with_reversed):
    """The `reverse` flags an evaluation runs: index order, and reversed if asked."""
    return (False, True) if with_reversed else (False,)


def train_and_evaluate(config, workdir):
    """Runs (or resumes) every stage of `config.stages` in `workdir`, then prints and writes
    (`run_dir.summary_file(workdir)`, `{test source: {row: summary}}`) one test table per test
    source; with validation sources the tables also test each stage's last step
    (`LAST_STEP_ROWS`), and with `final_eval_reversed` every model row again on the sets
    with their images reversed (`REVERSED_ROW_SUFFIX`). Returns
    `{test source: [(row, summary)]}`."""
    sharding_lib.initialize_distributed(config.distributed, config.coordinator_address,
                                        config.num_processes, config.process_id)
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    record_model_settings(config)
    check_resumable(workdir, config)
    checkpointing.write_config(workdir, config)
    stages = [s.strip() for s in config.stages.split(",") if s.strip()]
    unknown = set(stages) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}; valid: {STAGES}")
    mesh = sharding_lib.make_mesh()
    _log(f"devices: {jax.device_count()} ({jax.devices()[0].platform}), "
         f"processes: {jax.process_count()}")
    sources.prepare_data(config, workdir)
    model = model_lib.build_model(config.model, mesh.devices.flat)
    eval_batch = sharding_lib.per_process_batch_size(config.eval_batch_size, mesh)

    # Compiled once, reused by every test evaluation; its batches hold the images at the
    # fit's own size where the model has one (`model.fit_image_size`).
    fit_size = inference.fit_input_size(config.model)
    predictor = evaluation.Predictor(model, mesh, inference.fit_head_input(config.model))
    # Validation ranks the trained network: without `model.pair_fit`, which changes no
    # parameter (and would cost each validation the fit of every pair).
    val_predictor = predictor if not config.model.get("pair_fit") else evaluation.Predictor(
        model_lib.build_model(_without_pair_fit(config.model), mesh.devices.flat), mesh)
    methods = {"test": eval_methods(config.model), "val": validation_methods(config.model)}

    def run_eval(kind, variables, source=None, max_batches=None, split="test", reverse=False):
        """Summary of row kind `kind` (`eval_methods`) on a source of `split` (default: its
        first), each set's images reversed with `reverse`; validation without the pair
        fit."""
        if variables is not None:
            variables = sharding_lib.replicate(variables, mesh)
        accumulators, _ = evaluation.evaluate_sets(
            val_predictor if split == "val" else predictor, variables,
            sources.eval_dataset(config, workdir, eval_batch, source, split, reverse,
                                 None if split == "val" else fit_size),
            {kind: methods["val" if split == "val" else "test"][kind]}, batch_size=eval_batch,
            max_batches=max_batches)
        return accumulators[kind].summary()

    val_names = [name for name, _ in sources.data_sources(config, workdir, "val")]
    val_orders = image_orders(config.data.val_reversed)

    def validate(kind, variables):
        """`{source: summary}`, and `{source reversed: summary}` with `data.val_reversed`."""
        return {f"{name}{VAL_REVERSED_SUFFIX if reverse else ''}":
                run_eval(kind, variables, name, split="val", reverse=reverse)
                for name in val_names for reverse in val_orders}

    writer = MetricWriter(workdir)
    variables = None  # made only when needed: initialising traces the whole model
    trained = {}
    for stage in stages:
        model_dir = run_dir.model_dir(workdir, stage)
        if checkpointing.is_exported(model_dir):
            _log(f"[{stage}] already trained: loading {model_dir}")
            variables = checkpointing.load_variables(model_dir)
        else:
            if variables is None:
                variables = initial_variables(config, model, workdir)
            eval_kind = STAGE_EVAL_KIND[stage]
            variables = train_stage(
                config, workdir, stage, model, variables, mesh, writer,
                partial(run_eval, eval_kind, max_batches=config.eval_num_batches),
                partial(validate, eval_kind) if val_names else None)
        trained[stage] = variables

    if not config.final_eval:
        writer.close()
        return {}
    pretrained = trained.get(PRETRAIN)
    if pretrained is None and config.init_from:
        pretrained = checkpointing.load_variables(config.init_from)
    # With validation, each stage's last step (its latest training checkpoint) is tested
    # beside the selected model.
    last_steps = {}
    for stage in stages if val_names else ():
        checkpoints = run_dir.checkpoint_dir(workdir, stage)
        if stage in trained and checkpoints.is_dir() and run_dir.has_steps(checkpoints):
            last_steps[stage] = run_dir.load_model(checkpoints)[1]
    models = []  # (row, eval kind, variables) of the test tables
    if pretrained is not None:
        models.append(("pretrained, uniform averaging", "uniform", pretrained))
    if E2E in trained:
        weighting = config.e2e.weighting
        row = f"end-to-end ({'EAR-Net' if weighting == 'confidence' else weighting})"
        models.append((row, "model", trained[E2E]))
    for stage, last in last_steps.items():  # what validation selection changed
        models.append((LAST_STEP_ROWS[stage], STAGE_EVAL_KIND[stage], last))
    orders = image_orders(config.final_eval_reversed)
    test_tables = {}
    for name, source in sources.data_sources(config, workdir, "test"):
        rows = [("identity", run_eval("identity", None, name))]
        for reverse in orders:  # reversed: what the model's rows owe to the frames' order
            rows += [(f"{row}{REVERSED_ROW_SUFFIX if reverse else ''}",
                      run_eval(kind, variables, name, reverse=reverse))
                     for row, kind, variables in models]
        if config.final_eval_classical_sets and jax.process_index() == 0:
            rows.append(("SIFT+5pt+IRLS (classical)", classical_summary(
                config, workdir, source, name, config.final_eval_classical_sets)))
        test_tables[name] = rows
        frame_range = source["frame_range"]
        frame_text = f", frames {frame_range[0]}-{frame_range[1]}" if frame_range else ""
        _log(f"\ntest source '{name}' ({source['dataset']} {source['split']}{frame_text}):\n"
             + tables.markdown_table(rows, tables.ACCURACY_COLUMNS))
        writer.write("test", 0, {f"{name}/{row}": s for row, s in rows})
    if val_names:
        selections = [(stage, model_selection.Selection(workdir, stage)) for stage in stages]
        reports = [(stage, sel.report()) for stage, sel in selections if sel.history]
        order_text = ", in index and reversed order" if config.data.val_reversed else ""
        _log(f"\nmodel selection on validation ({', '.join(val_names)}{order_text}; criterion: "
             f"mean of the median errors):\n" + tables.markdown_table(
                 reports, ("selected_step", "selected_value", "last_step", "last_value")))
    writer.close()
    if jax.process_index() == 0:
        run_dir.summary_file(workdir).write_text(json.dumps(
            {name: dict(rows) for name, rows in test_tables.items()}, indent=2, default=float))
    return test_tables
