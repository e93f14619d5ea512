"""Simulated rest recordings of a build and the rest levels a randomised episode records.

A rest recording is the robot at zero pressure with no payload, its LDR counts sampled at the
sensor rate with ADC noise (:func:`softsense.optics.ldr.simulate_sensors`). Its per-channel
median is the *rest level* the input calibration (:mod:`softsense.learn.calibration`) maps
between builds: ``u = ln(N / c - 1)`` is shifted per channel so that one build's rest level lands
on the other's.

``softsense simulate --randomize`` records in each episode's metadata (``rest_levels``,
:func:`rest_record`) the rest level of that episode's own drawn build and of the nominal build
(the run's config before the draw), so ``softsense dataset`` can rest-calibrate every
randomised episode onto the nominal level as the sim-to-real study does
(``softsense.learn.studies.randomized_transfer_data``), without simulating anything again.

Seeds. The episode's rest recording uses :func:`episode_rest_seed` (from the run seed, the
episode and the sequence, independent of the worker layout). The nominal build's recording
uses the fixed :data:`NOMINAL_REST_SEED`, whatever the run seed: a train run and a test run
(or two runs with different seeds) of the same config then record the *same* nominal levels,
the one reference a dataset built from them (and a model trained on it) is calibrated to.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["REST_DURATION_S", "NOMINAL_REST_SEED", "REST_RECORD_VERSION", "rest_recording", "rest_levels_of",
           "episode_rest_seed", "rest_record"]

#: seconds of a simulated rest recording (the 3 s the user records on the real robot:
#: ``softsense calibrate-input --rest``, docs/transfer.md)
REST_DURATION_S = 3.0
#: seed of the nominal build's rest recording (fixed: every run of one config records one reference)
NOMINAL_REST_SEED = 7
#: version of the ``rest_levels`` metadata record
REST_RECORD_VERSION = 1
_REST_TAG = 0x2E57  # separates the rest recording's seed from the episode's own streams


def rest_recording(config: Mapping[str, Any], *, duration_s: float = REST_DURATION_S,
                   seed: int | None = 0) -> np.ndarray:
    """(T, C) float64 counts of a rest recording (zero pressure, no payload) of the build
    ``config`` (a merged robot config: ``robot``, ``sensors``, ``episode``) at the sensor rate,
    T = max(2, round(duration_s * rate)), channels in the robot's order, with ADC noise and the
    per-recording nuisance draws of ``seed`` (None = noiseless)."""
    from softsense.optics.layout import ldr_model_from_layout
    from softsense.optics.ldr import simulate_sensors
    from softsense.robots import robot_from_config
    from softsense.synth.episode import static_response

    rb = robot_from_config(config)
    st = static_response(rb, np.zeros((1, rb.n_chambers)))
    rate = float(rb.episode["sensor_rate_hz"])
    n = max(2, int(round(float(duration_s) * rate)))
    tr = simulate_sensors(ldr_model_from_layout(rb.sensors), np.repeat(st.lux, n, axis=0), rate, rate, seed=seed)
    return np.asarray(tr.counts[:n], dtype=np.float64)


def rest_levels_of(config: Mapping[str, Any], *, duration_s: float = REST_DURATION_S,
                   seed: int | None = 0) -> np.ndarray:
    """(C,) float64 counts: the per-channel median of :func:`rest_recording`."""
    return np.median(rest_recording(config, duration_s=duration_s, seed=seed), axis=0)


def episode_rest_seed(seed: int, episode: int, sequence: str) -> int:
    """The (63-bit, non-negative) seed of an episode's rest recording, from the run seed, the
    episode number and the sequence ("train" | "test")."""
    from softsense.synth.episode import SEQUENCES

    ss = np.random.SeedSequence([int(seed), int(episode), SEQUENCES.index(sequence), _REST_TAG])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def rest_record(config: Mapping[str, Any], nominal_levels: Sequence[float], channels: Sequence[str], *,
                seed: int, duration_s: float = REST_DURATION_S,
                nominal_seed: int = NOMINAL_REST_SEED) -> dict[str, Any]:
    """The ``rest_levels`` metadata record of one episode (JSON-ready).

    config : the episode's (drawn) build; nominal_levels : (C,) counts, the nominal build's
    rest levels (:func:`rest_levels_of` with ``nominal_seed``); channels : the C names;
    seed : the episode's rest recording seed (:func:`episode_rest_seed`).
    Fields: ``version``, ``channels``, ``episode`` and ``nominal`` ((C,) median counts),
    ``duration_s``, ``seed``, ``nominal_seed``, ``statistic`` ("median"), ``what``.
    """
    lv = rest_levels_of(config, duration_s=duration_s, seed=seed)
    nom = np.asarray(nominal_levels, dtype=np.float64)
    if lv.shape != nom.shape or lv.shape != (len(channels),):
        raise ValueError(f"rest levels of {lv.shape} and {nom.shape} channels for {len(channels)} names")
    return {"version": REST_RECORD_VERSION, "channels": [str(c) for c in channels],
            "episode": [float(v) for v in lv], "nominal": [float(v) for v in nom],
            "duration_s": float(duration_s), "seed": int(seed), "nominal_seed": int(nominal_seed),
            "statistic": "median",
            "what": "counts of a simulated rest recording (zero pressure, no payload) of the episode's own build "
                    "and of the nominal build"}
