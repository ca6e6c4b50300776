"""Real data: a NARX network of the DaISy flexible robot arm (first half estimation, second half
validation) beside linear ARX models of order 4–6, and a forward model of the KUKA KR300 log."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from pipeline.nn import data, fitting, lm, sysid
from tests.ingest_helpers import real

pytestmark = pytest.mark.slow


def daisy():
    table = np.loadtxt(real("daisy_robot_arm", "robot_arm.dat"))
    u, y = table[:, 0], table[:, 1]
    half = len(u) // 2
    return u, y, half


def test_daisy_arx_orders_4_to_6_and_a_narx_network():
    """One step ahead every ARX order fits well; free-run simulation separates them (order 5 even diverges:
    one-step least squares does not promise a stable simulator). A small NARX network on the order-6 lags
    beats ARX(6) on both."""
    import torch

    u, y, half = daisy()
    scores = {}
    for order in (4, 5, 6):
        theta = sysid.arx_fit(u[:half], y[:half], order, order)
        x_val, t_val, first = sysid.lagged(u[half:], y[half:], order, order)
        one_step = np.column_stack([x_val, np.ones(len(x_val))]) @ theta
        with np.errstate(over="ignore", invalid="ignore"):
            sim = sysid.simulate(sysid.arx_step(theta), u[half:], y[half:], order, order)
            scores[order] = (
                sysid.fit_percent(t_val, one_step),
                sysid.fit_percent(y[half + first :], sim[first:]),
            )
    assert all(one_step > 97 for one_step, _ in scores.values()), scores
    assert scores[6][1] > 90 and scores[4][1] < scores[6][1], scores

    order = 6
    x_est, t_est, _ = sysid.lagged(u[:half], y[:half], order, order)
    cut = int(0.85 * len(x_est))  # the estimation half, split in time for validation stopping
    parts = [np.arange(cut), np.arange(cut, len(x_est)), np.zeros(0, dtype=int)]
    fitted = fitting.fit(
        x_est, t_est[:, None], parts, [4], "tansig", lm.LMConfig(epochs=500, max_fail=50), seed=0
    )
    x_val, t_val, first = sysid.lagged(u[half:], y[half:], order, order)
    with torch.no_grad():
        one_step = fitted.net(torch.from_numpy(x_val)).numpy()[:, 0]
    sim = sysid.simulate(sysid.net_step(fitted.net), u[half:], y[half:], order, order)
    narx = (sysid.fit_percent(t_val, one_step), sysid.fit_percent(y[half + first :], sim[first:]))
    assert narx[0] > scores[6][0] and narx[1] > scores[6][1], (narx, scores[6])
    assert sysid.nrmse(t_val, one_step) < 0.005


def test_kuka_kr300_forward_model_reference_to_link_side():
    rec = scipy.io.loadmat(
        str(real("kuka_kr300", "recorded_FF_A_08ms.mat")), squeeze_me=True, struct_as_record=False
    )["rec"]
    reference = np.deg2rad(rec.ref_pos_deg[:3].T)
    link = np.deg2rad(rec.act_pos_se_deg[:3].T)
    episodes = [{"ref": reference, "link": link}]
    x, y, episode = data.rows(episodes, ["ref"], ["link"], [0, 5, 10], None)
    parts = data.split(len(x), (0.7, 0.15, 0.15), "contiguous", episode, 0)
    fitted = fitting.fit(x, y, parts, [10], "logsig", lm.LMConfig(epochs=200), seed=0)
    rmse_mrad = np.sqrt(np.mean(fitted.mse["test"])) * 1e3
    # the reference itself, as a model of the link angle, is the baseline to beat
    baseline_mrad = np.sqrt(np.mean((x[parts[2], :3] - y[parts[2]]) ** 2)) * 1e3
    assert rmse_mrad < baseline_mrad
