"""The baselines beside every network, on the same rows of the same split:

- trivial: the last measured output where the model has output taps (one-step; its free-run is the held
  initial output), else the input itself where inputs and outputs match in number and unit ("link =
  reference"), else the training mean;
- linear: least squares on exactly the network's regressors (ARX with output taps, FIR without), with a
  bias, by numpy's lstsq;
- the field's anchors, fitted on the training stretches of the same split: SysIdentPy's polynomial NARX
  chosen by FROLS (one model per output channel: its models are single-output), and the subspace
  state-space model of nfoursid (N4SID, multi-output), one-step through its Kalman filter and free-run.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.evaluation import scoring
from pipeline.evaluation.splits import Split
from pipeline.nn.spec import Episode, Rows, Spec
from pipeline.params import AnchorParams

log = logging.getLogger("flexid.fit")


@dataclass
class Anchor:
    """An anchor's predictions on the split's test segments: per episode (first frame, one-step, free-run
    outputs), scored from `first` frames into each segment."""

    series: dict[int, tuple[int, np.ndarray, np.ndarray]]
    first: int
    method: str
    settings: dict


def trivial(spec: Spec, rows: Rows, split: Split) -> tuple[str, scoring.Predictor]:
    return trivial_rule(spec, rows.y[split.parts[0]].mean(axis=0))


def linear_theta(rows: Rows, split: Split) -> np.ndarray:
    """Least-squares coefficients (n_regressors + 1, n_outputs) on the training rows; the last row: bias."""
    train = split.parts[0]
    design = np.column_stack([rows.x[train], np.ones(len(train))])
    theta, *_ = np.linalg.lstsq(design, rows.y[train], rcond=None)
    return theta


def linear_predictor(theta: np.ndarray) -> scoring.Predictor:
    return lambda x: x @ theta[:-1] + theta[-1]


def linear(rows: Rows, split: Split) -> scoring.Predictor:
    return linear_predictor(linear_theta(rows, split))


def trivial_rule(spec: Spec, mean: np.ndarray) -> tuple[str, scoring.Predictor]:
    """The trivial predictor of `trivial`, with the training mean given (a saved model carries it)."""
    width = len(spec.regressor_columns)  # u's columns: raw inputs, then derived regressors
    n_in = width * len(spec.input_taps)
    if 1 in spec.output_taps:
        offset = n_in + spec.output_taps.index(1) * len(spec.outputs)
        return "last output y(t-1)", lambda x: x[:, offset : offset + len(spec.outputs)]
    identity = spec.identity_columns()
    if identity is not None:
        label, columns = identity
        k = spec.input_taps.index(min(spec.input_taps))
        cols = [k * width + j for j in columns]
        what = "input u" if label == "input" else f"derived {label}"  # derived: e.g. rigid FK(command)
        return f"output = {what}(t-{min(spec.input_taps)})", lambda x: x[:, cols]
    return "training mean", lambda x: np.broadcast_to(mean, (len(x), len(mean))).copy()


def _train_series(episodes: list[Episode], split: Split) -> tuple[np.ndarray, np.ndarray]:
    us, ys = [], []
    for e, lo, hi in split.train_segments:
        us.append(episodes[e].u[lo:hi])
        ys.append(episodes[e].y[lo:hi])
    return np.vstack(us), np.vstack(ys)


def _gather(rows: Rows, split: Split, series: dict[int, tuple[int, np.ndarray, np.ndarray]], first: int):
    """Anchor outputs at the split's test rows (those at least `first` frames into their segment)."""
    test = split.parts[2]
    one, free, keep = [], [], []
    for n, i in enumerate(test):
        e, t = int(rows.episode[i]), int(rows.t[i])
        if e not in series:
            continue
        lo, one_step, free_run = series[e]
        if t - lo < first:
            continue
        keep.append(n)
        one.append(one_step[t - lo])
        free.append(free_run[t - lo])
    return np.asarray(keep, dtype=int), np.asarray(one), np.asarray(free)


def sysidentpy_narx(episodes: list[Episode], split: Split, anchors: AnchorParams) -> Anchor:
    """SysIdentPy's FROLS polynomial NARX, one model per output channel, on the training stretches."""
    from sysidentpy.basis_function import Polynomial
    from sysidentpy.model_structure_selection import FROLS
    from sysidentpy.parameter_estimation import LeastSquares

    u, y = _train_series(episodes, split)
    models = []
    for j in range(y.shape[1]):
        model = FROLS(
            order_selection=False,
            n_terms=anchors.sysidentpy_terms,
            ylag=anchors.sysidentpy_ylag,
            xlag=[list(range(1, anchors.sysidentpy_xlag + 1))] * u.shape[1]
            if u.shape[1] > 1
            else anchors.sysidentpy_xlag,
            estimator=LeastSquares(),
            basis_function=Polynomial(degree=anchors.sysidentpy_degree),
        )
        model.fit(X=u, y=y[:, [j]])
        models.append(model)
    first = max(anchors.sysidentpy_ylag, anchors.sysidentpy_xlag)
    series = {}
    with np.errstate(all="ignore"):
        for e, lo, hi in split.segments:
            uu, yy = episodes[e].u[lo:hi], episodes[e].y[lo:hi]
            one = np.column_stack(
                [m.predict(X=uu, y=yy[:, [j]], steps_ahead=1)[:, 0] for j, m in enumerate(models)]
            )
            free = np.column_stack([m.predict(X=uu, y=yy[:first, [j]])[:, 0] for j, m in enumerate(models)])
            series[e] = (lo, one, free)
    return Anchor(
        series,
        first,
        "SysIdentPy 0.9.0 FROLS polynomial NARX",
        {
            "degree": anchors.sysidentpy_degree,
            "ylag": anchors.sysidentpy_ylag,
            "xlag": anchors.sysidentpy_xlag,
            "terms_per_output": anchors.sysidentpy_terms,
            "note": "one single-output model per channel; lags start at 1 (u(t) is not a regressor)",
        },
    )


def n4sid(episodes: list[Episode], split: Split, anchors: AnchorParams, memory: int) -> Anchor:
    """nfoursid's N4SID state-space model on the training stretches (centred), scored from `memory`
    frames into each test segment (the network's first scored row)."""
    import pandas as pd
    from nfoursid.kalman import Kalman
    from nfoursid.nfoursid import NFourSID

    u, y = _train_series(episodes, split)
    u_mean, y_mean = u.mean(axis=0), y.mean(axis=0)
    u_names = [f"u{k}" for k in range(u.shape[1])]
    y_names = [f"y{k}" for k in range(y.shape[1])]
    frame = pd.DataFrame(np.column_stack([u - u_mean, y - y_mean]), columns=u_names + y_names)
    identifier = NFourSID(
        frame, output_columns=y_names, input_columns=u_names, num_block_rows=anchors.n4sid_block_rows
    )
    identifier.subspace_identification()
    ss, covariance = identifier.system_identification(rank=anchors.n4sid_order)
    series = {}
    with np.errstate(all="ignore"):
        for e, lo, hi in split.segments:
            uu, yy = episodes[e].u[lo:hi] - u_mean, episodes[e].y[lo:hi] - y_mean
            kalman = Kalman(ss, covariance)
            one = np.zeros_like(yy)
            for t in range(len(yy)):
                # prediction of y(t) from y(..t-1): C x(t|t-1) + D u(t)
                x_pred = kalman.x_predicteds[-1] if kalman.x_predicteds else np.zeros((ss.x_dim, 1))
                one[t] = (ss.c @ x_pred + ss.d @ uu[t][:, None])[:, 0]
                kalman.step(yy[t][:, None], uu[t][:, None])
            x = np.zeros((ss.x_dim, 1))
            free = np.zeros_like(yy)
            for t in range(len(yy)):
                free[t] = (ss.c @ x + ss.d @ uu[t][:, None])[:, 0]
                x = ss.a @ x + ss.b @ uu[t][:, None]
            series[e] = (lo, one + y_mean, free + y_mean)
    return Anchor(
        series,
        memory,
        "nfoursid 1.0.2 N4SID state space",
        {
            "order": anchors.n4sid_order,
            "block_rows": anchors.n4sid_block_rows,
            "note": "signals centred by the training means; one-step through nfoursid's Kalman filter, free-run "
            "from a zero state",
        },
    )


def _anchor_scores(
    spec: Spec, rows: Rows, split: Split, anchor: Anchor, divergence_multiple: float | None
) -> dict:
    keep, one, free = _gather(rows, split, anchor.series, anchor.first)
    y = rows.y[split.parts[2]][keep]
    return {
        "method": anchor.method,
        "settings": anchor.settings,
        "one_step": scoring.scores(spec, y, one, divergence_multiple) if len(keep) else {"rows": 0},
        "free_run": scoring.scores(spec, y, free, divergence_multiple) if len(keep) else {"rows": 0},
    }


def anchors_for(
    spec: Spec,
    episodes: list[Episode],
    rows: Rows,
    split: Split,
    anchors: AnchorParams,
    divergence_multiple: float | None = None,
) -> dict:
    """The enabled anchors on the split's test rows; one that cannot fit is reported as failed, and (with
    `divergence_multiple`) one whose predictions leave the output's range by that multiple as diverged."""
    out = {}
    for key, enabled, fit_anchor in (
        ("sysidentpy", anchors.sysidentpy, lambda: sysidentpy_narx(episodes, split, anchors)),
        ("n4sid", anchors.n4sid, lambda: n4sid(episodes, split, anchors, spec.memory)),
    ):
        if not enabled:
            continue
        try:
            out[key] = _anchor_scores(spec, rows, split, fit_anchor(), divergence_multiple)
        except (
            ValueError,
            np.linalg.LinAlgError,
        ) as error:  # an anchor that cannot fit is reported, not hidden
            log.warning("%s: anchor %s failed: %s", spec.name, key, error)
            out[key] = {"failed": f"{type(error).__name__}: {error}"}
    return out
