"""Numpy inference of every model type from a model directory's weight arrays (no torch, no sklearn).

Both ``softsense.learn`` and ``softsense.runtime`` use this module (it imports only numpy); the
math below is the complete definition of every model type. The arrays come from
:func:`softsense.modelfile.read_model`, which has already checked their names, dtypes, shapes
and finiteness against ``model.json``.

Common to all models
--------------------
Input ``X`` : (B, W, C) raw sensor windows (counts, oldest sample first), or one window (W, C).
``input_mean``, ``input_std`` : (C,) per-channel statistics of the training windows.
``output_mean``, ``output_std`` : (D,) per-output statistics of the training targets (for
torch models the rotation entries have mean 0, std 1: they are not standardised).

0. When model.json holds an ``input_calibration`` record, ``X`` is first calibrated elementwise
   (:mod:`softsense.modelfile.calibration`; :func:`softsense.modelfile.make_backend` applies it
   in front of this module's predictors, which see only the weight arrays).
1. ``Xn = (X - input_mean) / input_std`` (broadcast over the channel axis).
2. ``x = Xn.reshape(B, W * C)``: row-major flattening, feature index ``w * C + c``.
3. a model-specific map gives ``z`` (B, D) in normalised target units.
4. ``Y = z * output_std + output_mean``  (B, D) float64, SI target units (metres, rotation entries).

Sklearn-type models (``weights.npz``; ``np.load(path, allow_pickle=False)``)
--------------------------------------------------------------------------
Every ``weights.npz`` holds ``format`` = "softsense-npz-model", ``model_type`` (0-d str),
``window`` (0-d int W) and the four normalisation arrays above, plus:

``mvlr``        ``coef`` (D, F), ``intercept`` (D,):       ``z = x @ coef.T + intercept``
``svr``         ``support_vectors`` (S, F) (standardised, flattened windows; the union over the
                D per-output regressors), ``dual_coef`` (D, S) (zero where an output's regressor
                does not use that vector), ``intercept`` (D,), ``gamma`` (0-d):
                ``K[b, s] = exp(-gamma |x_b - sv_s|^2)``, ``z = K @ dual_coef.T + intercept``
``svr-nystroem`` ``components`` (K, F), ``normalization`` (K, K), ``gamma``, ``coef`` (D, K),
                ``intercept`` (D,): ``phi = exp(-gamma |x - comp_k|^2) @ normalization.T``,
                ``z = phi @ coef.T + intercept``

Torch models (``weights.safetensors``; read with ``safetensors.numpy.load_file``)
--------------------------------------------------------------------------------
Tensors (float32): ``input_mean``, ``input_std`` (C,), ``output_mean``, ``output_std`` (D,),
``tanh_mask`` (D,) bool (True for the 9 rotation entries of a rigid target), ``head.weight``
(D, H), ``head.bias`` (D,) and

``fnn``   ``hidden.weight`` (H, W*C), ``hidden.bias`` (H,):
          ``h = sigmoid(x @ hidden.weight.T + hidden.bias)``
``lstm``  ``lstm.weight_ih_l0`` (4H, C), ``lstm.weight_hh_l0`` (4H, H), ``lstm.bias_ih_l0``,
          ``lstm.bias_hh_l0`` (4H,) in PyTorch's gate order (i, f, g, o). With h_0 = c_0 = 0,
          for t = 0..W-1 on ``Xn[:, t]``: ``a = Xn_t @ W_ih.T + h @ W_hh.T + b_ih + b_hh``;
          ``i, f, o = sigmoid(a_i), sigmoid(a_f), sigmoid(a_o)``; ``g = tanh(a_g)``;
          ``c = f * c + i * g``; ``h = o * tanh(c)``. The last ``h`` feeds the head.

Head: ``z = h @ head.weight.T + head.bias``, then ``z = tanh(z)`` where ``tanh_mask``.

The prepared predictors (:class:`FNNForward`, :class:`LSTMForward`) fold the normalisation and
``sigmoid(a) = 0.5 tanh(a / 2) + 0.5`` into the weights once, so one call costs a few small
numpy operations (single-window latency: ``bench/learn_speed.py``).

:func:`make_predictor` gives one callable for any model type.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "NPZ_FORMAT",
    "predict_npz",
    "FNNForward",
    "LSTMForward",
    "numpy_forward",
    "make_numpy_forward",
    "make_predictor",
    "rbf_kernel",
]

NPZ_FORMAT = "softsense-npz-model"


def _scalar_str(a) -> str:
    return str(np.asarray(a).item()) if not isinstance(a, str) else a


def _as_batch(X, window: int | None = None, n_channels: int | None = None) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 2:
        X = X[None]
    if X.ndim != 3:
        raise ValueError(f"X must be (B, W, C) or (W, C), got shape {X.shape}")
    if (window is not None and X.shape[1] != window) or (n_channels is not None and X.shape[2] != n_channels):
        raise ValueError(f"model expects windows of {window} samples x {n_channels} channels, "
                         f"got {X.shape[1]} x {X.shape[2]}")
    return X


def rbf_kernel(x: np.ndarray, centres: np.ndarray, gamma: float) -> np.ndarray:
    """exp(-gamma |x_b - centre_s|^2): (B, F), (S, F) -> (B, S) float64."""
    d2 = (x * x).sum(1)[:, None] + (centres * centres).sum(1)[None, :] - 2.0 * (x @ centres.T)
    np.maximum(d2, 0.0, out=d2)
    return np.exp(-gamma * d2)


_rbf = rbf_kernel  # the name softsense.learn.models_sklearn imports


def predict_npz(arrays: Mapping[str, np.ndarray], X: np.ndarray, *, chunk: int = 4096) -> np.ndarray:
    """Predict with a sklearn-type model (mvlr, svr, svr-nystroem) from its ``weights.npz`` arrays.

    Parameters
    ----------
    arrays : the arrays of ``weights.npz`` (``dict(np.load(path, allow_pickle=False))`` or the
        NpzFile itself)
    X : (B, W, C) or (W, C) raw sensor windows, counts (any float/int dtype)
    chunk : rows per block for the kernel models (bounds memory at chunk x S floats)

    Returns
    -------
    (B, D) float64 predicted targets, SI units (metres; rotation entries dimensionless).
    """
    model_type = _scalar_str(arrays["model_type"])
    in_mean = np.asarray(arrays["input_mean"], np.float64)
    in_std = np.asarray(arrays["input_std"], np.float64)
    out_mean = np.asarray(arrays["output_mean"], np.float64)
    out_std = np.asarray(arrays["output_std"], np.float64)
    window = int(np.asarray(arrays["window"]).item())
    X = _as_batch(X, window, in_mean.shape[0])
    x = ((X - in_mean) / in_std).reshape(X.shape[0], -1)
    if model_type == "mvlr":
        z = x @ np.asarray(arrays["coef"], np.float64).T + np.asarray(arrays["intercept"], np.float64)
    elif model_type in ("svr", "svr-nystroem"):
        gamma = float(np.asarray(arrays["gamma"]).item())
        intercept = np.asarray(arrays["intercept"], np.float64)
        if model_type == "svr":
            centres = np.asarray(arrays["support_vectors"], np.float64)
            coef = np.asarray(arrays["dual_coef"], np.float64)
            norm = None
        else:
            centres = np.asarray(arrays["components"], np.float64)
            norm = np.asarray(arrays["normalization"], np.float64)
            coef = np.asarray(arrays["coef"], np.float64)
        z = np.empty((x.shape[0], intercept.shape[0]))
        for s in range(0, x.shape[0], chunk):
            k = rbf_kernel(x[s:s + chunk], centres, gamma)
            if norm is not None:
                k = k @ norm.T
            z[s:s + chunk] = k @ coef.T + intercept
    else:
        raise ValueError(f"predict_npz handles mvlr, svr, svr-nystroem; got model_type {model_type!r}")
    return z * out_std + out_mean


def _np(arrays: Mapping[str, np.ndarray], key: str) -> np.ndarray:
    return np.asarray(arrays[key], dtype=np.float64)


class _Head:
    def __init__(self, arrays: Mapping[str, np.ndarray]):
        self.w_t = np.ascontiguousarray(_np(arrays, "head.weight").T)  # (H, D)
        self.b = _np(arrays, "head.bias")
        self.out_mean = _np(arrays, "output_mean")
        self.out_std = _np(arrays, "output_std")
        mask = np.asarray(arrays["tanh_mask"]).astype(bool)
        idx = np.flatnonzero(mask)
        # a contiguous run (the rigid case, 0:9) indexes as a slice: cheaper than fancy indexing
        if idx.size and np.all(np.diff(idx) == 1):
            self.tanh_idx = slice(int(idx[0]), int(idx[-1]) + 1)
        else:
            self.tanh_idx = idx if idx.size else None

    def __call__(self, h: np.ndarray) -> np.ndarray:
        z = h @ self.w_t
        z += self.b
        if self.tanh_idx is not None:
            z[:, self.tanh_idx] = np.tanh(z[:, self.tanh_idx])
        z *= self.out_std
        z += self.out_mean
        return z


class FNNForward:
    """Prepared numpy forward pass of an ``fnn`` model.

    ``FNNForward(arrays)(X)``: X (B, W, C) or (W, C) raw counts -> (B, D) float64 SI targets.
    ``arrays`` are the tensors of ``weights.safetensors`` as numpy arrays (see module docstring).
    The input normalisation is folded into the hidden layer: ``x_raw @ W'.T + b'`` with
    ``W' = W / std`` and ``b' = b - W' @ mean`` (both tiled over the W samples of the window).
    """

    def __init__(self, arrays: Mapping[str, np.ndarray]):
        w = _np(arrays, "hidden.weight")  # (H, W*C)
        b = _np(arrays, "hidden.bias")
        mean, std = _np(arrays, "input_mean"), _np(arrays, "input_std")
        c = mean.shape[0]
        self.window = w.shape[1] // c
        self.n_channels = c
        mean_f, std_f = np.tile(mean, self.window), np.tile(std, self.window)
        w_s = w / std_f
        # sigmoid(a) = 0.5 tanh(a/2) + 0.5: scale by 0.5 here, the affine part goes into the head
        self.w_t = np.ascontiguousarray(0.5 * w_s.T)  # (W*C, H)
        self.b = 0.5 * (b - w_s @ mean_f)
        self.head = _Head(arrays)
        # head(0.5 t + 0.5) = head.w (0.5 t) + (head.b + 0.5 head.w 1)
        self.head.b = self.head.b + 0.5 * self.head.w_t.sum(0)
        self.head.w_t = 0.5 * self.head.w_t

    def __call__(self, X: np.ndarray) -> np.ndarray:
        X = _as_batch(X, self.window, self.n_channels)
        a = X.reshape(X.shape[0], -1) @ self.w_t
        a += self.b
        np.tanh(a, out=a)
        return self.head(a)


class LSTMForward:
    """Prepared numpy forward pass of an ``lstm`` model (one layer, PyTorch gate semantics).

    ``LSTMForward(arrays)(X)``: X (B, W, C) or (W, C) raw counts -> (B, D) float64 SI targets.

    Preparation: gate rows are reordered to (g, f, i, o); the sigmoid gates are pre-scaled by 0.5
    (``sigmoid(a) = (1 + tanh(a/2)) / 2``) so one tanh covers all 4H gate values; the hidden
    state is carried as ``2 h`` (the 1/2 folded into ``W_hh`` and the head); the input
    normalisation is folded into ``W_ih`` and the bias. A single window (B = 1) runs on
    preallocated 1-D buffers with no per-step allocation (about 9 numpy calls per time step), so
    one instance must not be called from several threads at once.
    """

    def __init__(self, arrays: Mapping[str, np.ndarray]):
        w_ih = _np(arrays, "lstm.weight_ih_l0")  # (4H, C), gates i f g o
        w_hh = _np(arrays, "lstm.weight_hh_l0")  # (4H, H)
        b = _np(arrays, "lstm.bias_ih_l0") + _np(arrays, "lstm.bias_hh_l0")
        mean, std = _np(arrays, "input_mean"), _np(arrays, "input_std")
        H = w_hh.shape[1]
        self.hidden = H
        self.n_channels = mean.shape[0]
        order = np.r_[2 * H:3 * H, H:2 * H, 0:H, 3 * H:4 * H]  # g f i o
        scale = np.r_[np.ones(H), np.full(3 * H, 0.5)]
        w_ih = w_ih[order] * scale[:, None]
        w_hh = w_hh[order] * scale[:, None]
        b = b[order] * scale
        w_ih_s = w_ih / std  # fold the input normalisation
        self.w_ih_t = np.ascontiguousarray(w_ih_s.T)         # (C, 4H)
        self.b = b - w_ih_s @ mean                           # (4H,)
        self.w_hh_t = np.ascontiguousarray(0.5 * w_hh.T)     # (H, 4H), acts on 2h
        self.head = _Head(arrays)
        self.head.w_t = 0.5 * self.head.w_t                  # acts on 2h
        # single-window buffers: U = [c | g f i o], T = [f c | i g], th = tanh(c), h2 = 2 h
        self._U = np.zeros(5 * H)
        self._T = np.zeros(2 * H)
        self._th = np.zeros(H)
        self._h2 = np.zeros(H)
        U = self._U
        self._v = (U[:H], U[H:], U[H:2 * H], U[2 * H:], U[2 * H:4 * H], U[0:2 * H], U[3 * H:4 * H],
                   U[4 * H:], self._T[:H], self._T[H:])

    def _single(self, x: np.ndarray) -> np.ndarray:
        """x (W, C) float64 raw -> (1, D)."""
        c, a, g, sig, fi, cg, i, o, T0, T1 = self._v
        T, th, h2 = self._T, self._th, self._h2
        P = x @ self.w_ih_t
        P += self.b
        # t = 0 (h = c = 0): c = i g, 2h = 2 o tanh(c)
        np.tanh(P[0], out=a)
        sig += 1.0                     # 2 sigmoid(f, i, o)
        np.multiply(i, g, out=c)
        c *= 0.5
        np.tanh(c, out=th)
        np.multiply(o, th, out=h2)
        for t in range(1, P.shape[0]):
            np.dot(h2, self.w_hh_t, out=a)
            a += P[t]
            np.tanh(a, out=a)
            sig += 1.0
            np.multiply(fi, cg, out=T)  # [2 f c, 2 i g]
            np.add(T0, T1, out=c)
            c *= 0.5
            np.tanh(c, out=th)
            np.multiply(o, th, out=h2)  # 2 h
        return self.head(h2[None, :])

    def __call__(self, X: np.ndarray) -> np.ndarray:
        X = _as_batch(X, None, self.n_channels)
        if X.shape[0] == 1:
            return self._single(X[0])
        H = self.hidden
        B, W, _ = X.shape
        P = X @ self.w_ih_t  # (B, W, 4H)
        P += self.b
        c = np.zeros((B, H))
        h2 = np.zeros((B, H))
        for t in range(W):
            a = P[:, t] + h2 @ self.w_hh_t
            np.tanh(a, out=a)
            a[:, H:] += 1.0
            c = 0.5 * (a[:, H:2 * H] * c + a[:, 2 * H:3 * H] * a[:, :H])
            h2 = a[:, 3 * H:] * np.tanh(c)
        return self.head(h2)


class _NpzPredictor:
    """``predict_npz`` bound to its arrays (cast once)."""

    def __init__(self, arrays: Mapping[str, np.ndarray]):
        self.arrays = dict(arrays)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        return predict_npz(self.arrays, X)


def make_predictor(arrays: Mapping[str, np.ndarray], model_type: str):
    """A callable ``(B, W, C) raw counts -> (B, D) float64 SI targets`` for any model type.

    fnn/lstm: :func:`make_numpy_forward`; mvlr/svr/svr-nystroem: :func:`predict_npz`.
    """
    if model_type in ("fnn", "lstm"):
        return make_numpy_forward(arrays, model_type)
    if model_type in ("mvlr", "svr", "svr-nystroem"):
        return _NpzPredictor(arrays)
    raise ValueError(f"unknown model_type {model_type!r}")


def make_numpy_forward(arrays: Mapping[str, np.ndarray], model_type: str):
    """Prepared numpy predictor for a torch model type (``"fnn"`` or ``"lstm"``)."""
    if model_type == "fnn":
        return FNNForward(arrays)
    if model_type == "lstm":
        return LSTMForward(arrays)
    raise ValueError(f"numpy forward passes exist for fnn and lstm, not {model_type!r}")


def numpy_forward(arrays: Mapping[str, np.ndarray], X: np.ndarray, *, model_type: str) -> np.ndarray:
    """One-shot numpy forward pass of an fnn/lstm model from its ``weights.safetensors`` arrays.

    X : (B, W, C) or (W, C) raw counts -> (B, D) float64 SI targets. For repeated calls build the
    predictor once with :func:`make_numpy_forward`.
    """
    return make_numpy_forward(arrays, model_type)(X)
