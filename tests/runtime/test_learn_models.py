"""Model directories written by softsense.learn load in the runtime and predict identically.

(Tests may import softsense.learn; the runtime library never does.) Skips if softsense.learn
or its save_model is not available.
"""

from __future__ import annotations

import numpy as np
import pytest

from softsense.runtime.model import load_model

learn = pytest.importorskip("softsense.learn")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("model_type,params", [("mvlr", {}), ("fnn", {"max_epochs": 2, "seed": 0}),
                                               ("lstm", {"max_epochs": 1, "seed": 0})])
def test_learn_model_dir_predicts_like_learn(tmp_path, model_type, params):
    if not all(hasattr(learn, n) for n in ("make_model", "save_model", "synthetic_problem")):
        pytest.skip("softsense.learn has no make_model/save_model/synthetic_problem")
    prob = learn.synthetic_problem(300, target_type="rigid", seed=1)
    est = learn.make_model(model_type, **params)
    est.fit(prob.X, prob.Y, spec=prob.spec)
    info = {"robot": "joint", "channels": [f"LDR{i + 1:02d}" for i in range(12)], "sensor_rate": 1000.0,
            "marker_rate": 100.0}
    d = learn.save_model(est, tmp_path / model_type, info=info)
    m = load_model(d)
    x = prob.X[:16]
    np.testing.assert_allclose(m.predict(x), est.predict(x), rtol=1e-4, atol=1e-5)
