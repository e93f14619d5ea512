"""Sim-to-real fine-tuning of a pre-trained torch model (LSTM, FNN).

A model pre-trained on synthetic captures is adapted to a few "real" captures of a robot that
differs from the simulated one. Three strategies:

``full``
    every weight is trained, at a small learning rate (default 1e-4, a tenth of the
    pre-training default), starting from the pre-trained weights.
``heads``
    only the output layer (``head``: the linear map from the hidden state to the D outputs)
    is retrained; the recurrent / hidden layer stays frozen (default lr 1e-3).
``adapter``
    a per-channel input adapter ``xn' = exp(log_gain_c) * xn + offset_c`` on the standardised
    inputs, initialised to the identity (log_gain = 0, offset = 0), trained with the whole
    network frozen (default lr 1e-2). A gain and an offset per sensor are what differs most
    between two builds of the same robot (LED intensity, LDR sensitivity, placement).
    After training the adapter is folded into the input normalisation,
    ``std'_c = std_c / gain_c`` and ``mean'_c = mean_c - offset_c * std_c / gain_c``, so the
    adapted model is an ordinary model directory that the runtime and the numpy predictor
    read unchanged; the gains, offsets and the pre-trained statistics are recorded in
    ``training_info_["finetune"]``.

In every strategy the pre-trained model's normalisation statistics (input per channel,
output per target) and layout (channels, window, targets) are kept: they are not recomputed
from the small real data set. The loss is the pre-training loss (weighted MSE on normalised
targets); training uses :func:`softsense.learn.training.train_net` (Adam, seeded minibatches,
early stopping on validation data when given, best epoch kept).
"""

from __future__ import annotations

import copy
import logging
import math
from typing import Any, NamedTuple

import numpy as np

from softsense.errors import ConfigError, LayoutMismatchError

__all__ = ["STRATEGIES", "DEFAULT_LR", "FinetuneSummary", "finetune", "fraction_indices"]

log = logging.getLogger(__name__)

STRATEGIES = ("full", "heads", "adapter")
DEFAULT_LR = {"full": 1e-4, "heads": 1e-3, "adapter": 1e-2}


class FinetuneSummary(NamedTuple):
    """What :func:`finetune` did.

    strategy : full | heads | adapter; lr : learning rate; epochs : epochs run; best_epoch :
    epoch kept; n_train, n_val : frames used; n_trainable : trained parameters;
    gain, offset : (C,) float64 adapter gain and offset (standardised units), None unless
    ``adapter``; history : per-epoch losses
    """

    strategy: str
    lr: float
    epochs: int
    best_epoch: int
    n_train: int
    n_val: int
    n_trainable: int
    gain: np.ndarray | None
    offset: np.ndarray | None
    history: list[dict]


def fraction_indices(episode: np.ndarray, fraction: float) -> np.ndarray:
    """Indices of the first ``fraction`` of each episode's frames (contiguous prefixes).

    ``episode`` : (N,) episode label of each frame (frames of an episode in time order).
    At least one frame per episode is kept. A prefix, not a random draw: a fraction of the
    recording time, so that the kept frames are not interleaved with unseen neighbours.
    """
    if not 0.0 < float(fraction) <= 1.0:
        raise ConfigError(f"fraction must be in (0, 1], got {fraction}")
    episode = np.asarray(episode)
    out = []
    for lab in dict.fromkeys(episode.tolist()):
        idx = np.flatnonzero(episode == lab)
        k = max(1, int(round(fraction * idx.size)))
        out.append(idx[:k])
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def _adapter_module(inner, n_channels: int):
    import torch
    from torch import nn

    class InputAdapter(nn.Module):
        """Per-channel gain/offset on standardised inputs in front of a frozen net."""

        def __init__(self):
            super().__init__()
            self.inner = inner
            self.log_gain = nn.Parameter(torch.zeros(n_channels))
            self.offset = nn.Parameter(torch.zeros(n_channels))

        def forward_normalised(self, xn):
            return self.inner.forward_normalised(xn * torch.exp(self.log_gain) + self.offset)

    return InputAdapter()


def finetune(estimator: Any, X: np.ndarray, Y: np.ndarray, *, strategy: str = "adapter",
             epochs: int = 30, lr: float | None = None, batch_size: int = 256, patience: int = 8,
             seed: int = 0, X_val: np.ndarray | None = None, Y_val: np.ndarray | None = None,
             min_steps: int = 0, progress=None) -> tuple[Any, FinetuneSummary]:
    """Adapt a fitted torch estimator to new data; the input estimator is not modified.

    Parameters
    ----------
    estimator : a fitted ``LSTMModel`` / ``FNNModel`` (pre-trained)
    X : (N, W, C) float32 raw sensor windows of the new robot, the model's channel order
    Y : (N, D) float64 captured targets, SI
    strategy : ``full``, ``heads`` or ``adapter`` (see the module doc)
    epochs : at most this many epochs
    lr : learning rate (default :data:`DEFAULT_LR` of the strategy)
    batch_size, patience, seed : minibatch size, early-stopping patience (with validation
        data), seed of the minibatch order
    X_val, Y_val : optional validation data (early stopping, best epoch)
    min_steps : at least this many optimiser steps: with few samples (one minibatch per
        epoch) ``epochs`` is raised to ``ceil(min_steps / batches per epoch)``
    progress : callable(FitProgress) after each epoch

    Returns
    -------
    (adapted estimator, FinetuneSummary)

    Raises
    ------
    ConfigError : not a fitted torch model, unknown strategy, no data
    LayoutMismatchError : windows or targets of another shape than the model's
    """
    import torch

    from softsense.learn.training import train_net

    if strategy not in STRATEGIES:
        raise ConfigError(f"unknown fine-tuning strategy {strategy!r} (expected one of {', '.join(STRATEGIES)})")
    if not hasattr(estimator, "net_"):
        kind = getattr(estimator, "model_type", type(estimator).__name__)
        raise ConfigError(f"fine-tuning needs a fitted torch model (lstm or fnn), got {kind!r}")
    if int(epochs) < 1:
        raise ConfigError("epochs must be >= 1")
    est = copy.deepcopy(estimator)
    spec = est.spec_
    X = est._check_X(X)
    Y = np.asarray(Y, dtype=np.float64)
    if Y.ndim != 2 or Y.shape != (X.shape[0], spec.dim):
        raise LayoutMismatchError(f"targets must be (N, {spec.dim}) for this model, got {Y.shape}")
    if X.shape[0] == 0:
        raise ConfigError("no fine-tuning samples")
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise ConfigError("fine-tuning data contain NaN or inf")
    val = None
    if X_val is not None and Y_val is not None and len(X_val):
        Xv = est._check_X(X_val)
        Yv = np.asarray(Y_val, dtype=np.float64)
        if Yv.shape != (Xv.shape[0], spec.dim):
            raise LayoutMismatchError(f"validation targets must be (N, {spec.dim}), got {Yv.shape}")
        val = (torch.from_numpy(est._normalise_x(Xv)), torch.from_numpy(est._normalise_y(Yv).astype(np.float32)))
    lr = float(DEFAULT_LR[strategy] if lr is None else lr)
    epochs = max(int(epochs), math.ceil(int(min_steps) / math.ceil(X.shape[0] / int(batch_size))))
    info = dict(getattr(est, "training_info_", {}) or {})
    w = np.asarray(info.get("loss_weights") or np.ones(spec.dim), dtype=np.float32)
    if w.shape != (spec.dim,):
        w = np.ones(spec.dim, np.float32)
    net = est.net_
    for p in net.parameters():
        p.requires_grad_(strategy == "full")
    if strategy == "heads":
        for p in net.head.parameters():
            p.requires_grad_(True)
    module = _adapter_module(net, est.n_channels_) if strategy == "adapter" else net
    n_trainable = int(sum(p.numel() for p in module.parameters() if p.requires_grad))
    Xn = torch.from_numpy(est._normalise_x(X))
    Yn = torch.from_numpy(est._normalise_y(Y).astype(np.float32))
    threads = getattr(est, "num_threads", None)
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        res = train_net(module, Xn, Yn, torch.from_numpy(w), val, lr=lr, batch_size=int(batch_size),
                        max_epochs=int(epochs), patience=int(patience), min_delta=0.0, weight_decay=0.0,
                        seed=int(seed), progress=progress)
    finally:
        if threads:
            torch.set_num_threads(old)
    for p in net.parameters():
        p.requires_grad_(True)
    gain = offset = None
    ft: dict[str, Any] = {"strategy": strategy, "lr": lr, "epochs": res.epochs_run, "best_epoch": res.best_epoch,
                          "n_train": int(X.shape[0]), "n_val": int(0 if val is None else val[0].shape[0]),
                          "n_trainable": n_trainable, "seed": int(seed), "history": res.history,
                          "pretrained": {k: info.get(k) for k in ("seed", "n_train", "epochs", "best_epoch")}}
    if strategy == "adapter":
        gain = np.exp(module.log_gain.detach().double().numpy())
        offset = module.offset.detach().double().numpy()
        mean0, std0 = np.asarray(est.input_mean_, np.float64), np.asarray(est.input_std_, np.float64)
        est.input_std_ = std0 / gain
        est.input_mean_ = mean0 - offset * std0 / gain
        est._set_net_normalisation(net)
        ft.update(gain=gain.tolist(), offset=offset.tolist(),
                  pretrained_input_norm={"mean": mean0.tolist(), "std": std0.tolist()})
    net.eval()
    info["finetune"] = ft
    est.training_info_ = info
    summary = FinetuneSummary(strategy, lr, res.epochs_run, res.best_epoch, int(X.shape[0]), ft["n_val"],
                              n_trainable, gain, offset, res.history)
    return est, summary
