"""Training loop of the torch models: Adam, minibatches, early stopping, checkpoints, resume.

Determinism: the initial weights come from ``torch.manual_seed(seed)``
(:meth:`~softsense.learn.models_torch._TorchModel._build_net`); each epoch's minibatch order is
``rng.permutation(N)`` of one ``numpy.random.default_rng(seed)`` carried across epochs; no other
randomness is used (no dropout). With a fixed torch thread count the result is bit-identical
run to run.

Checkpoints: after every epoch ``checkpoint.safetensors`` is written atomically in
``checkpoint_dir`` with tensors ``model/<name>`` (current weights and buffers), ``best/<name>``
(best-so-far weights), ``optim/<param index>/<state name>`` (Adam moments and step counts) and
``torch_rng`` (torch CPU generator state), and with the JSON state (epoch, history, best epoch
and loss, epochs without improvement, numpy generator state, optimizer hyper-parameters, data
fingerprint) in its metadata entry ``state``. The same JSON is written beside it as
``checkpoint.json`` for people and tools; the safetensors file alone is authoritative, so a
crash between the two writes cannot pair weights with the wrong state. No pickles anywhere.

Resume (``resume=True``) restores all of that and continues with the next epoch, so an
interrupted run ends with exactly the weights of an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from softsense._io import atomic_open, atomic_path
from softsense.errors import ConfigError, FormatError
from softsense.learn.models import FitProgress

__all__ = ["TrainResult", "train_net", "CHECKPOINT_FILE", "CHECKPOINT_JSON", "read_checkpoint_state"]

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "checkpoint.safetensors"
CHECKPOINT_JSON = "checkpoint.json"
_CKPT_FORMAT = "softsense-checkpoint"
_EVAL_BATCH = 8192


class TrainResult(NamedTuple):
    """Outcome of :func:`train_net`.

    Attributes
    ----------
    history : one dict per epoch: ``epoch``, ``train_loss``, ``val_loss`` (NaN -> None in JSON)
    best_epoch : epoch whose weights were kept (1-based; the last epoch without validation)
    best_val_loss : its validation loss (NaN without validation)
    epochs_run : epochs trained in total (including those before a resume)
    stopped_early : True when patience ran out before ``max_epochs``
    resumed_from_epoch : epoch of the checkpoint training resumed from (0: fresh start)
    """

    history: list[dict]
    best_epoch: int
    best_val_loss: float
    epochs_run: int
    stopped_early: bool
    resumed_from_epoch: int


def _loss(out: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return ((out - y) ** 2 * w).mean()


def _eval_loss(net, X: torch.Tensor, Y: torch.Tensor, w: torch.Tensor) -> float:
    total = 0.0
    with torch.no_grad():
        for a in range(0, X.shape[0], _EVAL_BATCH):
            out = net.forward_normalised(X[a:a + _EVAL_BATCH])
            total += float(((out - Y[a:a + _EVAL_BATCH]) ** 2 * w).sum())
    return total / (X.shape[0] * Y.shape[1])


def _clone_state(net) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def _nan_to_none(v: float):
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


def _none_to_nan(v) -> float:
    return math.nan if v is None else float(v)


def _write_checkpoint(directory: Path, net, best_state, opt, rng: np.random.Generator, state: dict) -> None:
    from safetensors.torch import save_file

    tensors: dict[str, torch.Tensor] = {}
    for k, v in net.state_dict().items():
        tensors[f"model/{k}"] = v.detach().contiguous()
    for k, v in best_state.items():
        tensors[f"best/{k}"] = v.contiguous()
    osd = opt.state_dict()
    for pid, st in osd["state"].items():
        for name, val in st.items():
            if not torch.is_tensor(val):
                val = torch.tensor(val)
            tensors[f"optim/{pid}/{name}"] = val.detach().clone().contiguous()
    tensors["torch_rng"] = torch.get_rng_state()
    state = dict(state)
    state["format"] = _CKPT_FORMAT
    state["numpy_rng"] = rng.bit_generator.state
    state["param_groups"] = osd["param_groups"]
    text = json.dumps(state, sort_keys=True)
    directory.mkdir(parents=True, exist_ok=True)
    with atomic_path(directory / CHECKPOINT_FILE) as tmp:
        save_file(tensors, str(tmp), metadata={"state": text})
    with atomic_open(directory / CHECKPOINT_JSON, "w") as fh:
        fh.write(text)


def read_checkpoint_state(directory: str | Path) -> dict | None:
    """The JSON state of the checkpoint in ``directory`` (None when there is none)."""
    from safetensors import safe_open

    path = Path(directory) / CHECKPOINT_FILE
    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
        state = json.loads(meta["state"])
    except Exception as exc:  # noqa: BLE001 - any failure means an unreadable checkpoint
        raise FormatError(path, f"not a readable softsense checkpoint ({exc})") from None
    if state.get("format") != _CKPT_FORMAT:
        raise FormatError(path, "not a softsense checkpoint", expected=f"format {_CKPT_FORMAT!r}")
    return state


def _load_checkpoint(directory: Path, net, opt, rng: np.random.Generator, fingerprint: str):
    from safetensors.torch import load_file

    state = read_checkpoint_state(directory)
    if state is None:
        return None
    if state.get("fingerprint") != fingerprint:
        raise ConfigError(f"the checkpoint in {directory} comes from other training data or hyper-parameters: "
                          "cannot resume (delete it or choose another checkpoint folder)")
    tensors = load_file(str(directory / CHECKPOINT_FILE))
    model = {k[len("model/"):]: v for k, v in tensors.items() if k.startswith("model/")}
    best = {k[len("best/"):]: v for k, v in tensors.items() if k.startswith("best/")}
    net.load_state_dict(model, strict=True)
    opt_state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim/"):
            _, pid, name = k.split("/", 2)
            opt_state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": opt_state, "param_groups": state["param_groups"]})
    torch.set_rng_state(tensors["torch_rng"])
    rng.bit_generator.state = state["numpy_rng"]
    return state, best


def train_net(net, Xn: torch.Tensor, Yn: torch.Tensor, loss_weights: torch.Tensor,
              val: tuple[torch.Tensor, torch.Tensor] | None, *, lr: float, batch_size: int, max_epochs: int,
              patience: int, min_delta: float, weight_decay: float, seed: int, progress=None,
              checkpoint_dir: str | Path | None = None, resume: bool = False,
              fingerprint: str = "") -> TrainResult:
    """Train ``net`` in place (its ``forward_normalised`` on normalised data) and load the best weights.

    Parameters
    ----------
    net : an ``LSTMNet``/``FNNNet`` (initialised)
    Xn : (N, W, C) float32 standardised windows;  Yn : (N, D) float32 normalised targets
    loss_weights : (D,) float32 per-output weights of the squared error
    val : (Xn_val, Yn_val) or None (no early stopping: the last epoch is kept)
    lr, batch_size, max_epochs, patience, min_delta, weight_decay, seed : see ``LSTMModel``
    progress : callable(FitProgress) after each epoch's checkpoint
    checkpoint_dir, resume : see ``LSTMModel.fit``
    fingerprint : identifies data + hyper-parameters; a checkpoint must match it to resume
    """
    if batch_size < 1 or max_epochs < 1 or patience < 1:
        raise ConfigError(f"batch_size, max_epochs and patience must be >= 1 "
                          f"(got {batch_size}, {max_epochs}, {patience})")
    if resume and checkpoint_dir is None:
        raise ConfigError("resume=True needs a checkpoint_dir")
    ckpt = None if checkpoint_dir is None else Path(checkpoint_dir)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    rng = np.random.default_rng(seed)
    N = Xn.shape[0]
    history: list[dict] = []
    best_val = math.nan
    best_epoch = 0
    since_best = 0
    start_epoch = 0
    best_state = _clone_state(net)
    stopped = False
    finished = False
    if resume:
        loaded = _load_checkpoint(ckpt, net, opt, rng, fingerprint)
        if loaded is None:
            log.info("no checkpoint in %s: training from the start", ckpt)
        else:
            state, best_state = loaded
            start_epoch = int(state["epoch"])
            history = state["history"]
            best_val = _none_to_nan(state["best_val_loss"])
            best_epoch = int(state["best_epoch"])
            since_best = int(state["since_best"])
            stopped = bool(state["stopped_early"])
            finished = bool(state["finished"])
            log.info("resuming from the checkpoint of epoch %d in %s", start_epoch, ckpt)
    resumed_from = start_epoch
    epoch = start_epoch
    while not finished and epoch < max_epochs:
        epoch += 1
        net.train()
        perm = torch.from_numpy(rng.permutation(N))
        total = 0.0
        for a in range(0, N, batch_size):
            idx = perm[a:a + batch_size]
            xb, yb = Xn[idx], Yn[idx]
            opt.zero_grad(set_to_none=True)
            loss = _loss(net.forward_normalised(xb), yb, loss_weights)
            loss.backward()
            opt.step()
            total += loss.item() * idx.shape[0]
        train_loss = total / N
        net.eval()
        if val is not None:
            val_loss = _eval_loss(net, val[0], val[1], loss_weights)
            if math.isnan(best_val) or val_loss < best_val - min_delta:
                best_val, best_epoch, since_best = val_loss, epoch, 0
                best_state = _clone_state(net)
            else:
                since_best += 1
            if since_best >= patience:
                stopped = True
        else:
            val_loss = math.nan
            best_epoch = epoch
            best_state = _clone_state(net)
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": _nan_to_none(val_loss)})
        finished = stopped or epoch >= max_epochs
        log.debug("epoch %d: train %.5g val %.5g", epoch, train_loss, val_loss)
        if ckpt is not None:
            _write_checkpoint(ckpt, net, best_state, opt, rng, {
                "epoch": epoch, "history": history, "best_val_loss": _nan_to_none(best_val),
                "best_epoch": best_epoch, "since_best": since_best, "stopped_early": stopped,
                "finished": finished, "fingerprint": fingerprint, "max_epochs": max_epochs,
            })
        if progress is not None:
            progress(FitProgress("epoch", epoch, max_epochs, train_loss, val_loss, best_val, best_epoch))
    net.load_state_dict(best_state, strict=True)
    return TrainResult(history, best_epoch, best_val, epoch, stopped, resumed_from)
