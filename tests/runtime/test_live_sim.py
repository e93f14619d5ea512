"""The whole live path on simulated data: simulator capture -> virtual device (real pty) ->
`live` -> UDP predictions, compared with the simulator's truth (the markers' R, T).

A model is trained on a simulated training episode; its offline error on a simulated test
episode (the other actuation family) is the reference the live predictions must meet.
"""

from __future__ import annotations

import numpy as np
import pytest

from softsense.capture import write_capture, write_dataset
from softsense.runtime.device import ReplaySource, VirtualDevice
from softsense.runtime.publish import PredictionReceiver
from softsense.shape import rotation_errors_deg, translation_error_mm
from softsense.synth import simulate_episode
from softsense.targets import joint_targets


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from softsense.learn.data import build_dataset
    from softsense.learn.evaluate import evaluate_model
    from softsense.learn.modeldir import save_model
    from softsense.learn.studies import fit_on_dataset

    root = tmp_path_factory.mktemp("live_sim")
    train = [simulate_episode("joint", duration_s=20.0, seed=s).capture for s in (11, 12)]
    test = simulate_episode("joint", duration_s=6.0, seed=13, sequence="test").capture
    info, episodes, _ = build_dataset(train + [test], robot="joint", window=10, seed=0)
    data = write_dataset(root / "joint.h5", info, episodes)
    fitted = fit_on_dataset(data, "fnn", epochs=80, seed=0, num_threads=1)
    save_model(fitted.estimator, root / "fnn", info=fitted.info)
    offline = evaluate_model(root / "fnn", data, "test")
    cap_path = write_capture(test, root / "test.csv")[0]
    return root / "fnn", test, cap_path, offline


def test_live_predictions_meet_the_offline_test_error(trained, tmp_path, live_procs):
    mdir, test, cap_path, offline = trained
    truth = joint_targets(test, "joint")
    n_samples = test.sensors.n_samples
    link = tmp_path / "ttySIM"
    with VirtualDevice(ReplaySource(test), link=link), PredictionReceiver() as rx:
        live = live_procs("--port", str(link), "--model", str(mdir), "--rate", "every",
                          "--publish", f"127.0.0.1:{rx.addr[1]}")
        live.wait_for("live: predicting")
        preds = rx.recv(3000, timeout=60)
        assert live.interrupt() == 0
    assert len(preds) == 3000
    # the replay loops over the capture: sample index = seq mod length; marker frame i is sample 10 i
    seq = np.array([p.seq for p in preds])
    sample = seq % n_samples
    on_frame = (sample % 10 == 0) & (sample >= 10)
    frame = sample[on_frame] // 10
    ok = truth.ok[frame]
    assert ok.sum() > 100
    R = np.stack([p.R for p in preds])[on_frame][ok]
    T = np.stack([p.T for p in preds])[on_frame][ok]
    t_err = translation_error_mm(T, truth.T[frame[ok]])
    g_err = rotation_errors_deg(R, truth.R[frame[ok]]).geodesic
    off_t = offline.summary["translation_mm"].mean
    off_g = offline.summary["geodesic_deg"].mean
    # the live path computes what the model computes: its error on these frames is the model's
    # test error (a subset of the same frames, so allow sampling spread), and far below the
    # spread of the targets themselves
    assert np.mean(t_err) <= 1.5 * off_t + 0.05, (np.mean(t_err), off_t)
    assert np.mean(g_err) <= 1.5 * off_g + 0.05, (np.mean(g_err), off_g)
    spread = np.linalg.norm(truth.T[frame[ok]] - truth.T[frame[ok]].mean(0), axis=1).mean() * 1e3
    assert np.mean(t_err) < 0.5 * spread
