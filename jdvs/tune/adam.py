"""Adam on the training loss: the gradient through the rollout, a fixed learning
rate schedule (``[tune] method = "adam"``).

optax adam with a cosine schedule after global-norm clipping; early stopping
on validation members (new seeds of the training cases); a checkpoint of
parameters and optimiser state every few steps, from which ``--resume``
continues exactly. Its step sizes are fixed in advance: over N steps a
parameter moves by at most the sum of the learning rates (in log units),
which Levenberg-Marquardt's trust region does not impose.
"""

from __future__ import annotations

import json
import os
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import config as cfgmod
from jdvs import metrics as met
from jdvs.files import write_json
from jdvs.tune.objective import Problem, evaluate, value_and_gradient
from jdvs.tune.params import as_theta, natural
from jdvs.errors import InputError


def _optimizer(t: cfgmod.TuneConfig):
    import optax

    lr = (optax.cosine_decay_schedule(t.learning_rate, t.iterations, alpha=0.1)
          if t.schedule == "cosine" else t.learning_rate)
    return optax.chain(optax.clip_by_global_norm(t.clip_norm), optax.adam(lr))


def _tree_to_lists(tree) -> list:
    return [np.asarray(x).tolist() for x in jax.tree.leaves(tree)]


def _tree_from_lists(template, leaves: list):
    ref = jax.tree.leaves(template)
    if len(ref) != len(leaves):
        raise InputError("checkpoint: optimiser state does not match this config; remove it")
    new = [jnp.asarray(v, dtype=r.dtype).reshape(r.shape) for v, r in zip(leaves, ref)]
    return jax.tree.unflatten(jax.tree.structure(template), new)


def optimise(train: Problem, valid: Problem, theta0: dict, t: cfgmod.TuneConfig, *, devices: int,
             n_periods: int, mode: str, checkpoint_path: Optional[str] = None, resume: bool = False,
             config_echo: Optional[dict] = None, progress: bool = True,
             on_iteration: Optional[Callable[[int], None]] = None,
             max_iterations: Optional[int] = None) -> dict:
    """Adam on J over ``train``; the best validation point is the result.

    Writes ``checkpoint_path`` every ``checkpoint_every`` steps, on stopping
    and on KeyboardInterrupt; with ``resume`` continues from it (same config
    required). ``on_iteration(k)`` is called after step k (tests interrupt here).
    ``max_iterations`` (the budget's share) caps ``[tune] iterations``.
    Returns the history, the best theta and the rollout count.
    """
    import optax

    opt = _optimizer(t)
    theta = as_theta(theta0)
    opt_state = opt.init(theta)
    state = dict(iteration=0, history=[], best=None, since_best=0, stopped="iterations")
    if resume and checkpoint_path and os.path.exists(checkpoint_path):
        with open(checkpoint_path, encoding="utf-8") as fh:
            saved = json.load(fh)
        if config_echo is not None and not same_config(saved.get("config"), config_echo):
            raise InputError(f"--resume: {checkpoint_path} was written for another config; "
                             "use the same config or remove the checkpoint")
        theta = as_theta(saved["theta"])
        opt_state = _tree_from_lists(opt_state, saved["opt_state"])
        state = {k: saved[k] for k in state}

    def save():
        if checkpoint_path:
            write_json(checkpoint_path, dict(
                config=config_echo, theta={k: np.asarray(v).tolist() for k, v in theta.items()},
                opt_state=_tree_to_lists(opt_state), **state))

    last = t.iterations if max_iterations is None else max(1, min(t.iterations, max_iterations))
    bar = _progress_bar(progress, last, state["iteration"])
    try:
        while state["iteration"] < last and state["stopped"] == "iterations":
            k = state["iteration"]
            loss, g, m = value_and_gradient(train, theta, t, devices, n_periods, mode)
            row = dict(iteration=k, loss=loss, mean_px_error=float(np.mean(m.mean_px_error)),
                       grad_norm=float(optax.tree.norm(g)), params=natural(theta),
                       failed=int(np.sum(met.failed(m.status))))
            if (k % t.validate_every == 0) or k == last - 1:
                row["validation_loss"] = evaluate(valid, theta, t, devices, n_periods)[0]
                best = state["best"]
                if best is None or row["validation_loss"] < best["validation_loss"]:
                    state["best"] = dict(iteration=k, validation_loss=row["validation_loss"],
                                         theta={n: np.asarray(v).tolist() for n, v in theta.items()})
                    state["since_best"] = 0
                else:
                    state["since_best"] += 1
                    if state["since_best"] >= t.patience:
                        state["stopped"] = "early_stopping"
            updates, opt_state = opt.update(g, opt_state, theta)
            theta = as_theta(optax.apply_updates(theta, updates))
            state["history"].append(row)
            state["iteration"] = k + 1
            if bar is not None:
                bar.set_postfix(loss=f"{loss:.4g}", refresh=False)
                bar.update(1)
            if (k + 1) % t.checkpoint_every == 0:
                save()
            if on_iteration is not None:
                on_iteration(k)
    except KeyboardInterrupt:
        save()
        raise
    finally:
        if bar is not None:
            bar.close()
    save()
    return state


def _progress_bar(progress: bool, total: int, done: int):
    """The tqdm bar of the other jobs (stderr), or None."""
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, desc="tune (adam)", unit="step", leave=False)


def same_config(saved_echo, echo: dict) -> bool:
    """Whether a checkpoint's config echo (after its JSON round trip, where inf
    is the string "inf") is the config ``echo`` (a ``to_dict``)."""
    try:
        return cfgmod.from_echo(saved_echo) == cfgmod.from_echo(echo)
    except (cfgmod.ConfigError, AttributeError, TypeError):  # not a config echo at all
        return False


