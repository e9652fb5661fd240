"""The estimator starts in motion through the dynamic initialiser (issue 8) and keeps going."""

import numpy as np
import pytest

from backend.estimator import Estimator, EstimatorConfig
from vio.eval.align import align_posyaw
from vio.motion.interpolation import interpolate_linear
from vio.sim import SimConfig, make_sequence_in_memory


def _run(sim, config):
    est = Estimator(sim.calibration, config)
    j, out = 0, []
    for fr in sim.tracks:
        while j < len(sim.imu) and sim.imu.t_ns[j] <= fr.t_ns:
            est.feed_imu(sim.imu[j])
            j += 1
        e = est.feed_tracks(fr)
        if e is not None:
            out.append(e)
    return est, out


@pytest.mark.parametrize("shape", ["drone", "figure8"])
def test_starts_in_motion(shape):
    sim = make_sequence_in_memory(SimConfig(trajectory=shape, duration_s=6.0, seed=4, features_only=True))
    speed0 = np.linalg.norm(sim.groundtruth.velocities[0])
    assert speed0 > 0.3  # it really starts moving
    est, out = _run(sim, EstimatorConfig())
    first = (out[0].t_ns - sim.tracks[0].t_ns) * 1e-9
    assert first < 2.0  # initialised within 2 s
    t = np.array([e.t_ns for e in out])
    p = np.array([e.p_IinG for e in out])
    gt = interpolate_linear(sim.groundtruth, t)
    Rz, tt, _ = align_posyaw(p, gt.positions_xyz)
    ate = np.sqrt(np.mean(np.sum((p @ Rz.T + tt - gt.positions_xyz) ** 2, axis=1)))
    assert ate < 0.03
    v_err = np.linalg.norm(out[-1].v_IinG @ Rz.T - gt.velocities[-1])
    assert v_err < 0.1
    # with the dynamic initialiser switched off, a moving start never initialises
    _, none = _run(sim, EstimatorConfig().with_changes({"dynamic_init.enabled": False}))
    assert none == []
