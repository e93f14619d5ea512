"""The model directory: its format (one checked reader and writer) and its inference.

``softsense.learn`` writes and reads model directories through this package and
``softsense.runtime`` loads them through it; it imports only numpy, ``softsense.errors`` and
``softsense._io`` (safetensors, onnx and onnxruntime on use), never training code.

* :mod:`softsense.modelfile.format`: :func:`read_model` (every check), :func:`read_info`,
  :func:`write_model_dir`, :func:`check_compatible` (model vs data/stream layout).
* :mod:`softsense.modelfile.numpy_forward`: numpy inference of all five model types (the module;
  its one-shot function of the same name is ``softsense.modelfile.numpy_forward.numpy_forward``).
* :mod:`softsense.modelfile.onnx_backend`: ONNX graphs of lstm/fnn and the ONNX Runtime predictor.
* :mod:`softsense.modelfile.backends`: :func:`make_backend` ("auto" | "numpy" | "onnx").
* :mod:`softsense.modelfile.calibration`: the optional ``input_calibration`` record (per-channel
  gain/offset in log-resistance units) and its elementwise transform, applied by every path.
"""

from softsense.modelfile.calibration import (
    CalibratedPredictor,
    InputCalibration,
    calibrate_counts,
    calibration_from_record,
    calibration_of,
)
from softsense.modelfile.backends import BACKENDS, Backend, make_backend, probe_windows
from softsense.modelfile.format import (
    MODEL_FORMAT,
    MODEL_FORMAT_VERSION,
    CALIBRATED_FORMAT_VERSION,
    MODEL_TYPES,
    NPZ_FORMAT,
    OWN_FILES,
    SUPPORTED_FORMAT_VERSIONS,
    TARGET_TYPES,
    TORCH_MODEL_TYPES,
    ModelFile,
    check_compatible,
    describe_layout,
    expected_arrays,
    n_outputs,
    read_info,
    read_model,
    read_weights,
    sha256_file,
    validate_info,
    write_model_dir,
)
from softsense.modelfile.numpy_forward import (
    FNNForward,
    LSTMForward,
    make_numpy_forward,
    make_predictor,
    predict_npz,
)

__all__ = [
    "MODEL_FORMAT", "MODEL_FORMAT_VERSION", "CALIBRATED_FORMAT_VERSION", "SUPPORTED_FORMAT_VERSIONS", "MODEL_TYPES", "TORCH_MODEL_TYPES",
    "TARGET_TYPES", "NPZ_FORMAT", "OWN_FILES",
    "ModelFile", "read_model", "read_info", "read_weights", "validate_info", "expected_arrays", "write_model_dir",
    "check_compatible", "describe_layout", "sha256_file", "n_outputs",
    "predict_npz", "FNNForward", "LSTMForward", "make_numpy_forward", "make_predictor",
    "BACKENDS", "Backend", "make_backend", "probe_windows",
    "InputCalibration", "CalibratedPredictor", "calibrate_counts", "calibration_from_record", "calibration_of",
]
