"""Training loop: checkpoints, resume after an interrupt, early stopping, progress."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from softsense.errors import ConfigError
from softsense.learn.models import FitProgress, make_model, synthetic_problem

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from softsense.learn.training import CHECKPOINT_FILE, CHECKPOINT_JSON, read_checkpoint_state  # noqa: E402

TR = synthetic_problem(400, seed=21)
VA = synthetic_problem(100, seed=22)
KW = dict(max_epochs=6, patience=10, batch_size=32, lr=3e-3, num_threads=1, seed=3)


class Interrupt(Exception):
    pass


def _interrupt_after(k: int):
    def cb(p: FitProgress):
        if p.step == k:
            raise Interrupt(f"simulated interrupt after epoch {k}")
    return cb


def _equal_states(a, b) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("model_type", ["lstm", "fnn"])
def test_resume_after_interrupt_gives_the_same_weights(tmp_path, model_type):
    ref = make_model(model_type, **KW).fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y)
    ck = tmp_path / "ck"
    with pytest.raises(Interrupt):
        make_model(model_type, **KW).fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y,
                                         progress=_interrupt_after(3), checkpoint_dir=ck)
    state = read_checkpoint_state(ck)
    assert state["epoch"] == 3 and not state["finished"]
    assert json.loads((ck / CHECKPOINT_JSON).read_text())["epoch"] == 3
    seen = []
    torch.manual_seed(5)
    before = torch.rand(3)
    torch.manual_seed(5)
    res = make_model(model_type, **KW).fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y,
                                           progress=seen.append, checkpoint_dir=ck, resume=True)
    assert torch.equal(torch.rand(3), before)  # resuming restores a training-local RNG only
    assert [p.step for p in seen] == [4, 5, 6]  # continued with the next epoch
    assert res.training_info_["resumed_from_epoch"] == 3
    assert _equal_states(res.state_arrays(), ref.state_arrays())
    assert res.history_ == ref.history_ and res.best_epoch_ == ref.best_epoch_
    np.testing.assert_array_equal(res.predict(VA.X), ref.predict(VA.X))
    # a finished checkpoint resumes to the same model without training
    seen.clear()
    again = make_model(model_type, **KW).fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y,
                                             progress=seen.append, checkpoint_dir=ck, resume=True)
    assert seen == [] and _equal_states(again.state_arrays(), ref.state_arrays())


def test_interrupt_without_resume_differs_from_resume(tmp_path):
    """Guard for the test above: a restart that ignores the checkpoint's optimizer/RNG state does
    not reproduce the reference (so equality there is evidence, not a tautology)."""
    ref = make_model("fnn", **KW).fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y)
    part = make_model("fnn", **{**KW, "max_epochs": 3}).fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y)
    # continue from the epoch-3 weights with a fresh optimizer and shuffling: not the same run
    import copy

    from softsense.learn.training import train_net

    net = copy.deepcopy(part.net_)
    Xn = torch.from_numpy(part._normalise_x(TR.X))
    Yn = torch.from_numpy(part._normalise_y(TR.Y).astype(np.float32))
    w = torch.tensor(part.training_info_["loss_weights"], dtype=torch.float32)
    train_net(net, Xn, Yn, w, None, lr=3e-3, batch_size=32, max_epochs=3, patience=10, min_delta=0.0,
              weight_decay=0.0, seed=3)
    assert not np.array_equal(net.state_dict()["head.weight"].numpy(), ref.net_.state_dict()["head.weight"].numpy())


def test_checkpoint_contents_are_not_pickles(tmp_path):
    from safetensors.torch import load_file

    make_model("lstm", **{**KW, "max_epochs": 2}).fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y,
                                                     checkpoint_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_JSON, CHECKPOINT_FILE]
    t = load_file(str(tmp_path / CHECKPOINT_FILE))
    assert any(k.startswith("model/lstm.") for k in t) and any(k.startswith("best/") for k in t)
    assert any(k.startswith("optim/") and k.endswith("/exp_avg") for k in t) and "torch_rng" in t
    st = read_checkpoint_state(tmp_path)
    assert st["finished"] and st["epoch"] == 2 and len(st["history"]) == 2
    assert st["numpy_rng"]["bit_generator"] == "PCG64"


def test_resume_refuses_other_data_or_parameters(tmp_path):
    make_model("fnn", **{**KW, "max_epochs": 2}).fit(TR.X, TR.Y, spec=TR.spec, checkpoint_dir=tmp_path)
    with pytest.raises(ConfigError, match="other training data or hyper-parameters"):
        make_model("fnn", **{**KW, "max_epochs": 2}).fit(TR.X[:-1], TR.Y[:-1], spec=TR.spec,
                                                         checkpoint_dir=tmp_path, resume=True)
    with pytest.raises(ConfigError, match="other training data or hyper-parameters"):
        make_model("fnn", **{**KW, "max_epochs": 2, "lr": 1e-2}).fit(TR.X, TR.Y, spec=TR.spec,
                                                                      checkpoint_dir=tmp_path, resume=True)
    with pytest.raises(ConfigError):
        make_model("fnn").fit(TR.X, TR.Y, spec=TR.spec, resume=True)  # resume needs a folder


def test_resume_without_checkpoint_starts_fresh(tmp_path):
    a = make_model("fnn", **KW).fit(TR.X, TR.Y, spec=TR.spec, checkpoint_dir=tmp_path / "none", resume=True)
    b = make_model("fnn", **KW).fit(TR.X, TR.Y, spec=TR.spec)
    assert _equal_states(a.state_arrays(), b.state_arrays())


def test_early_stopping_keeps_the_best_epoch():
    # a learning rate far too high makes validation loss stop improving quickly
    seen: list[FitProgress] = []
    est = make_model("fnn", max_epochs=60, patience=3, batch_size=16, lr=0.3, num_threads=1).fit(
        TR.X, TR.Y, spec=TR.spec, X_val=VA.X, Y_val=VA.Y, progress=seen.append)
    assert est.training_info_["stopped_early"] and est.n_epochs_ < 60
    assert est.n_epochs_ == est.best_epoch_ + 3
    vals = [h["val_loss"] for h in est.history_]
    assert min(vals) == vals[est.best_epoch_ - 1] == est.training_info_["best_val_loss"]
    # the kept weights are the best epoch's: recomputing the validation loss gives it back
    yn = (VA.Y - est.output_mean_) / est.output_std_
    w = np.asarray(est.training_info_["loss_weights"])
    with torch.no_grad():
        out = est.net_.forward_normalised(torch.from_numpy(est._normalise_x(VA.X))).numpy()
    assert float(((out - yn) ** 2 * w).mean()) == pytest.approx(vals[est.best_epoch_ - 1], rel=1e-4)
    assert [p.step for p in seen] == list(range(1, est.n_epochs_ + 1))
    assert all(p.phase == "epoch" and p.total == 60 for p in seen)
    assert seen[-1].best_step == est.best_epoch_


def test_without_validation_all_epochs_run():
    seen: list[FitProgress] = []
    est = make_model("fnn", **{**KW, "max_epochs": 4}).fit(TR.X, TR.Y, spec=TR.spec, progress=seen.append)
    assert est.n_epochs_ == 4 and est.best_epoch_ == 4
    assert all(math.isnan(p.val_loss) for p in seen)
    losses = [h["train_loss"] for h in est.history_]
    assert losses[-1] < losses[0]


def test_bad_training_parameters():
    with pytest.raises(ConfigError):
        make_model("fnn", batch_size=0).fit(TR.X, TR.Y, spec=TR.spec)
    with pytest.raises(ConfigError):
        make_model("fnn").fit(TR.X, TR.Y, spec=TR.spec, X_val=VA.X)
