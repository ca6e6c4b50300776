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

import contextlib
import logging
import os
import sys
import tempfile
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


# ---- the validation view: what an anchor's order is chosen on -------------------------------------------


def _covered(rows: Rows, part: np.ndarray, memory: int) -> list[tuple[int, int, int]]:
    """Per episode, the stretch (episode, lo, hi) the rows of `part` cover, from `memory` frames before the
    first (the frames a free run starts from) to the last."""
    out = []
    for e in np.unique(rows.episode[part]):
        t = rows.t[part][rows.episode[part] == e]
        out.append((int(e), int(t.min()) - memory, int(t.max()) + 1))
    return out


def validation_view(rows: Rows, split: Split, memory: int) -> Split | None:
    """The split with its validation rows in the test role and its training rows' stretches as the
    training series: what an anchor's order is chosen on, so the choice never reads a test row. (In the
    classical estimation/validation protocol the anchors then re-estimate on the whole estimation stretch,
    validation part included, as `splits.estimation_validation` has it.) None without validation rows."""
    train, val = split.parts[0], split.parts[1]
    if len(val) == 0 or len(train) == 0:
        return None
    # the split's own training series where they hold no validation frame (by episode: whole training
    # episodes), so that the model an order is chosen on is the model then reported at that order; else
    # (`series_through_validation`) the stretches the training rows cover. The two differ by the frames
    # before the first row: on the flexarm 20 per episode, which turned the chosen order-2 forward model
    # (spectral radius 0.986) into an unstable reported one (1.007, free run 16 m on test)
    v_episode, v_t = rows.episode[val], rows.t[val]
    reads_validation = any(
        np.any((v_episode == e) & (v_t >= lo) & (v_t < hi)) for e, lo, hi in split.train_segments
    )
    train_series = (
        _covered(rows, train, memory)
        if reads_validation or not split.train_segments
        else list(split.train_segments)
    )
    return Split(
        split.scheme,
        [train, np.zeros(0, dtype=int), val],
        _covered(rows, val, memory),
        split.episodes,
        "validation rows in the test role (an anchor's order is chosen here)",
        train_series,
    )


def _series_of(
    episodes: list[Episode], segments: list[tuple[int, int, int]]
) -> tuple[np.ndarray, np.ndarray]:
    us = [episodes[e].u[lo:hi] for e, lo, hi in segments]
    ys = [episodes[e].y[lo:hi] for e, lo, hi in segments]
    return np.vstack(us), np.vstack(ys)


# ---- SysIdentPy --------------------------------------------------------------------------------------------


def sysidentpy_lags(spec: Spec) -> tuple[list[int], list[int], bool]:
    """SysIdentPy's input and output lags covering the network's memory: the network's own taps. SysIdentPy
    has no lag 0, so where the network reads u(t) the input series is advanced by one frame (lag k + 1 of
    u(t + 1) is u(t − k)); the output lags are the network's output taps (none: an NFIR model)."""
    advance = 0 in spec.input_taps
    xlag = sorted(k + 1 if advance else k for k in spec.input_taps)
    return xlag, sorted(spec.output_taps), advance


def _advanced(u: np.ndarray, advance: bool) -> np.ndarray:
    """u(t + 1) at row t (the last frame held: it only feeds a prediction past the segment's end)."""
    return np.vstack([u[1:], u[-1:]]) if advance and len(u) else u


def sysidentpy_narx(spec: Spec, episodes: list[Episode], split: Split, anchors: AnchorParams) -> Anchor:
    """SysIdentPy's FROLS polynomial NARX (NFIR where the network has no output taps), one model per
    output channel, on the training stretches, with the network's lags (`sysidentpy_lags`) unless the
    params fix them (`sysidentpy_xlag`, `sysidentpy_ylag`: lags 1..n)."""
    from sysidentpy.basis_function import Polynomial
    from sysidentpy.model_structure_selection import FROLS
    from sysidentpy.parameter_estimation import LeastSquares

    xlag, ylag, advance = sysidentpy_lags(spec)
    if anchors.sysidentpy_xlag is not None:
        xlag, advance = list(range(1, anchors.sysidentpy_xlag + 1)), False
    if anchors.sysidentpy_ylag is not None and ylag:
        ylag = list(range(1, anchors.sysidentpy_ylag + 1))
    model_type = "NARMAX" if ylag else "NFIR"
    u, y = _series_of(episodes, split.train_segments)
    u = np.vstack([_advanced(episodes[e].u[lo:hi], advance) for e, lo, hi in split.train_segments])
    models = []
    for j in range(y.shape[1]):
        model = FROLS(
            order_selection=False,
            n_terms=anchors.sysidentpy_terms,
            ylag=ylag if ylag else 1,
            xlag=[xlag] * u.shape[1] if u.shape[1] > 1 else xlag,
            estimator=LeastSquares(),
            basis_function=Polynomial(degree=anchors.sysidentpy_degree),
            model_type=model_type,
        )
        model.fit(X=u, y=y[:, [j]])
        models.append(model)
    first = max(xlag + ylag)  # SysIdentPy's predictions start here (before: its initial conditions)
    series = {}
    with np.errstate(all="ignore"):
        for e, lo, hi in split.segments:
            uu, yy = _advanced(episodes[e].u[lo:hi], advance), episodes[e].y[lo:hi]
            free = np.column_stack([m.predict(X=uu, y=yy[:first, [j]])[:, 0] for j, m in enumerate(models)])
            if ylag:
                one = np.column_stack(
                    [m.predict(X=uu, y=yy[:, [j]], steps_ahead=1)[:, 0] for j, m in enumerate(models)]
                )
            else:
                one = free  # no output lags: one step ahead is the simulation
            series[e] = (lo, one, free)
    return Anchor(
        series,
        first,
        f"SysIdentPy 0.9.0 FROLS polynomial {'NARX' if ylag else 'NFIR'}",
        {
            "degree": anchors.sysidentpy_degree,
            "input_lags": xlag,
            "output_lags": ylag,
            "input_advanced_one_frame": advance,
            "terms_per_output": anchors.sysidentpy_terms,
            "note": "one single-output model per channel, its own output's lags only; lags cover the "
            "network's memory (its taps; with u(t) tapped the input is advanced one frame, as SysIdentPy has "
            "no lag 0); scored from the first frame SysIdentPy predicts",
        },
    )


# ---- N4SID with a steady-state Kalman predictor ------------------------------------------------------------


class AnchorRefusedError(ValueError):
    """An anchor that cannot run on these data, with the reason (reported, never hidden)."""


@contextlib.contextmanager
def _lapack_messages(out: list[str]):
    """LAPACK's Fortran routines print to file descriptor 2 ("** On entry to DLASCL parameter number 4 had
    an illegal value"), past Python's sys.stderr: the lines are caught here and travel in the refusal."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            out.extend(line for line in sink.read().decode(errors="replace").splitlines() if line.strip())


@dataclass
class StateSpace:
    """x(t+1) = A x(t) + B u(t) (+ K e(t) in the predictor), y(t) = C x(t) + D u(t), on centred signals."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    gain: np.ndarray  # steady-state Kalman predictor gain K (x_dim, y_dim)
    u_mean: np.ndarray
    y_mean: np.ndarray

    @property
    def order(self) -> int:
        return len(self.a)


def steady_state_gain(
    a: np.ndarray, c: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray
) -> np.ndarray:
    """The steady-state Kalman predictor gain K = (A P Cᵀ + S)(C P Cᵀ + R)⁻¹, P the stabilising solution of
    the filter Riccati equation P = A P Aᵀ + Q − (A P Cᵀ + S)(C P Cᵀ + R)⁻¹(A P Cᵀ + S)ᵀ (scipy's
    solve_discrete_are on the dual pair (Aᵀ, Cᵀ); Van Overschee and De Moor, *Subspace Identification for
    Linear Systems*, 1996, §4.3.2). nfoursid's time-varying recursion (`time_varying_one_step`) integrates the
    same equation step by step and, in floating point, loses positive definiteness on near-deterministic data
    (on the flexarm its covariance's smallest eigenvalue reached −1.9e266 and the prediction 6.6e11 mm); the
    algebraic solution has no such drift, and its predictor A − K C is stable by construction."""
    from scipy.linalg import solve_discrete_are

    q, r = (q + q.T) / 2, (r + r.T) / 2
    try:
        p = solve_discrete_are(a.T, c.T, q, r, s=s)
    except (np.linalg.LinAlgError, ValueError) as error:
        raise AnchorRefusedError(f"no stabilising Riccati solution ({error})") from error
    gain = (a @ p @ c.T + s) @ np.linalg.inv(c @ p @ c.T + r)
    if not np.all(np.isfinite(gain)):
        raise AnchorRefusedError("the Riccati solution gives a non-finite Kalman gain")
    # near-singular noise covariances (an order above the data's) can return a solution that does not
    # stabilise the predictor: that order is refused rather than run into a blow-up
    radius = float(np.max(np.abs(np.linalg.eigvals(a - gain @ c))))
    if not radius < 1.0:
        raise AnchorRefusedError(
            f"the Riccati solution does not stabilise the predictor (spectral radius of A − K C {radius:.4g})"
        )
    return gain


@dataclass
class _Identified:
    """nfoursid's subspace step on centred training series, and the SVD of its observability estimate
    (computed once: every order is a truncation of it)."""

    identifier: object
    u_mean: np.ndarray
    y_mean: np.ndarray
    svd: tuple[np.ndarray, np.ndarray, np.ndarray]


def _identify(u: np.ndarray, y: np.ndarray, block_rows: int) -> _Identified:
    """nfoursid's subspace step (PO-MOESP's QR) and the observability matrix's SVD, LAPACK's messages caught.

    nfoursid's own `system_identification` recomputes that SVD for every order with full matrices (an
    N × N factor for N training frames: 25 s for 7,000 frames); the thin SVD here is the same truncation
    (Verhaegen and Verdult 2007, §9.6) at a fraction of the cost, and one serves every order."""
    import pandas as pd
    from nfoursid.nfoursid import NFourSID
    from nfoursid.utils import Utils

    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise AnchorRefusedError("N4SID cannot run: the training series hold non-finite values")
    u_mean, y_mean = u.mean(axis=0), y.mean(axis=0)
    u_names = [f"u{k}" for k in range(u.shape[1])]
    y_names = [f"y{k}" for k in range(y.shape[1])]
    frame = pd.DataFrame(np.column_stack([u - u_mean, y - y_mean]), columns=u_names + y_names)
    messages: list[str] = []
    try:
        with _lapack_messages(messages), np.errstate(all="ignore"):
            identifier = NFourSID(
                frame, output_columns=y_names, input_columns=u_names, num_block_rows=block_rows
            )
            identifier.subspace_identification()
            hankel = np.concatenate(
                [
                    Utils.block_hankel_matrix(identifier.u_array, block_rows),
                    Utils.block_hankel_matrix(identifier.y_array, block_rows),
                ]
            )
            observability = identifier.R32 @ np.linalg.pinv(identifier.R22) @ hankel
            svd = np.linalg.svd(observability, full_matrices=False)
    except (np.linalg.LinAlgError, ValueError) as error:
        said = f"; LAPACK said: {' | '.join(messages[:3])}" if messages else ""
        raise AnchorRefusedError(f"N4SID cannot run on these training stretches ({error}){said}") from error
    return _Identified(identifier, u_mean, y_mean, svd)


def _state_space(identified: _Identified, order: int) -> StateSpace:
    """The order-`order` model: nfoursid's least squares for (A, B, C, D) and the noise covariances on the
    truncated SVD, and the steady-state Kalman gain."""
    from nfoursid.utils import Decomposition

    identifier = identified.identifier
    left, values, right = identified.svd
    y_dim = len(identified.y_mean)
    if order > min(identifier.num_block_rows * y_dim, len(values)):
        raise AnchorRefusedError(
            f"order {order} exceeds block rows × outputs ({identifier.num_block_rows} × {y_dim})"
        )
    messages: list[str] = []
    try:
        with _lapack_messages(messages), np.errstate(all="ignore"):
            identifier.x_dim = order
            decomposition = Decomposition(left[:, :order], np.diag(values[:order]), right[:order])
            ss, covariance = identifier._identify_state_space(decomposition)
            # nfoursid's covariance is [[R, Sᵀ], [S, Q]] (its Kalman filter's layout)
            r, s, q = covariance[:y_dim, :y_dim], covariance[y_dim:, :y_dim], covariance[y_dim:, y_dim:]
            gain = steady_state_gain(ss.a, ss.c, q, r, s)
    except (np.linalg.LinAlgError, ValueError) as error:
        said = f"; LAPACK said: {' | '.join(messages[:3])}" if messages else ""
        raise AnchorRefusedError(f"N4SID order {order}: {error}{said}") from error
    return StateSpace(ss.a, ss.b, ss.c, ss.d, gain, identified.u_mean, identified.y_mean)


def simulate(model: StateSpace, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Free-run outputs from state x0 (centred units in and out)."""
    x = x0.copy()
    out = np.zeros((len(u), len(model.c)))
    for t in range(len(u)):
        out[t] = model.c @ x + model.d @ u[t]
        x = model.a @ x + model.b @ u[t]
    return out


def initial_state(model: StateSpace, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The state at the first frame that best explains the measured outputs of the given frames (least
    squares on the observability matrix [C; CA; CA²; ...] after the inputs' forced response; Ljung 1999,
    §10.3, 'estimating the initial state'); minimum norm where the frames are too few to determine it."""
    forced = simulate(model, np.zeros(model.order), u)
    rows, power = [], np.eye(model.order)
    for _ in range(len(u)):
        rows.append(model.c @ power)
        power = model.a @ power
    observability = np.vstack(rows)
    x0, *_ = np.linalg.lstsq(observability, (y - forced).reshape(-1), rcond=None)
    return x0


def one_step(model: StateSpace, x0: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """ŷ(t|t−1) = C x̂(t|t−1) + D u(t), x̂(t+1|t) = A x̂ + B u(t) + K (y(t) − ŷ(t|t−1))."""
    x = x0.copy()
    out = np.zeros_like(y)
    for t in range(len(u)):
        out[t] = model.c @ x + model.d @ u[t]
        x = model.a @ x + model.b @ u[t] + model.gain @ (y[t] - out[t])
    return out


def time_varying_one_step(ss, covariance: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """nfoursid's own time-varying Kalman recursion from a zero state (the anchor before issue 22), kept to
    show what the steady-state gain replaces: its covariance update drifts out of positive definiteness."""
    from nfoursid.kalman import Kalman

    kalman = Kalman(ss, covariance)
    out = np.full_like(y, np.nan)
    with np.errstate(all="ignore"):
        for t in range(len(y)):
            x_pred = kalman.x_predicteds[-1] if kalman.x_predicteds else np.zeros((ss.x_dim, 1))
            out[t] = (ss.c @ x_pred + ss.d @ u[t][:, None])[:, 0]
            try:
                kalman.step(y[t][:, None], u[t][:, None])
            except np.linalg.LinAlgError:  # the covariance overflowed: the rest is not a prediction
                break
    return out


def _n4sid_series(
    model: StateSpace, episodes: list[Episode], segments: list[tuple[int, int, int]], memory: int
) -> dict[int, tuple[int, np.ndarray, np.ndarray]]:
    """One-step and free-run outputs per segment, from the initial state the first `memory` frames (the
    frames the network's free run is also given) estimate."""
    series = {}
    with np.errstate(all="ignore"):
        for e, lo, hi in segments:
            uu = episodes[e].u[lo:hi] - model.u_mean
            yy = episodes[e].y[lo:hi] - model.y_mean
            x0 = initial_state(model, uu[:memory], yy[:memory])
            series[e] = (
                lo,
                one_step(model, x0, uu, yy) + model.y_mean,
                simulate(model, x0, uu) + model.y_mean,
            )
    return series


def _rank_key(scores: dict, mode: str = "free_run") -> tuple[float, float]:
    """Validation order for the predictions of `mode`: that mode's error first, the other to break a tie of
    two diverged runs; a diverged score (None) ranks last."""
    other = "one_step" if mode == "free_run" else "free_run"
    return tuple(np.inf if scores.get(m) is None else scores[m] for m in (mode, other))


def n4sid(spec: Spec, episodes: list[Episode], rows: Rows, split: Split, anchors: AnchorParams) -> Anchor:
    """N4SID (nfoursid's subspace step) with a steady-state Kalman predictor from scipy's DARE, its order
    chosen among `n4sid_orders` on the split's validation rows per mode (one-step and free run, each on its
    own validation error; models estimated on the training rows' stretches), then re-estimated at that order on the split's training series and scored from the
    network's first row (`memory` frames into each test segment), its state initialised from those frames."""
    memory = spec.memory
    view = validation_view(rows, split, memory)
    orders = list(anchors.n4sid_orders)
    table: dict[str, dict] = {}
    identified = None  # the subspace step on the selection's training stretches, reused where they agree
    if view is None or len(orders) == 1:
        chosen = chosen_one_step = orders[0]
        criterion = (
            "the only order listed" if len(orders) == 1 else "no validation rows: the first order listed"
        )
    else:
        identified = _identify(*_series_of(episodes, view.train_segments), anchors.n4sid_block_rows)
        y_val = rows.y[view.parts[2]]
        for n in orders:
            try:
                model = _state_space(identified, n)
            except AnchorRefusedError as error:
                table[str(n)] = {"refused": str(error)}
                continue
            keep, one, free = _gather(
                rows, view, _n4sid_series(model, episodes, view.segments, memory), memory
            )
            table[str(n)] = {
                mode: scoring.headline(scoring.scores(spec, y_val[keep], pred))
                for mode, pred in (("one_step", one), ("free_run", free))
            }
        fitted = {k: v for k, v in table.items() if "refused" not in v}
        if not fitted:
            raise AnchorRefusedError(f"N4SID: no order of {orders} could be estimated ({table})")
        chosen = int(min(fitted, key=lambda k: _rank_key(fitted[k], "free_run")))
        chosen_one_step = int(min(fitted, key=lambda k: _rank_key(fitted[k], "one_step")))
        criterion = (
            "per mode: the free-run predictions from the order with the lowest validation free-run error, "
            "the one-step predictions from the order with the lowest validation one-step error (the other "
            "mode breaks a tie of diverged runs)"
        )
    if identified is None or view.train_segments != split.train_segments:
        identified = _identify(*_series_of(episodes, split.train_segments), anchors.n4sid_block_rows)
    # one order per mode, as the network's own search scores each mode: a Kalman predictor's one-step
    # error keeps falling with the order where a simulation's free run does not (the flexarm's forward
    # model: order 2 free-runs best, 39 mm against order 10's 41 mm, but predicts one step at 10 mm against
    # 0.25 mm), so one order for both would report a one-step baseline far below its strength
    model = _state_space(identified, chosen)
    one_step_model = model if chosen_one_step == chosen else _state_space(identified, chosen_one_step)
    free = _n4sid_series(model, episodes, split.segments, memory)
    one = free if one_step_model is model else _n4sid_series(one_step_model, episodes, split.segments, memory)
    series = {e: (lo, one[e][1], free_run) for e, (lo, _, free_run) in free.items()}
    return Anchor(
        series,
        memory,
        "nfoursid 1.0.2 N4SID, steady-state Kalman predictor (scipy DARE)",
        {
            "order": chosen,
            "one_step_order": chosen_one_step,
            "orders": orders,
            "order_criterion": criterion,
            "validation": table,
            "validation_metric": "headline error on the validation rows (Euclidean RMS mm, else mean RMSE)",
            "block_rows": anchors.n4sid_block_rows,
            # the one-step model's predictor, the free-run model's system
            "predictor_spectral_radius": float(
                np.max(np.abs(np.linalg.eigvals(one_step_model.a - one_step_model.gain @ one_step_model.c)))
            ),
            "system_spectral_radius": float(np.max(np.abs(np.linalg.eigvals(model.a)))),
            "note": "signals centred by the training means; one-step through the steady-state Kalman "
            "predictor, free-run by simulation; both from the initial state the first `memory` frames of "
            "each segment estimate (least squares on the observability matrix)",
        },
    )


def _anchor_scores(spec: Spec, rows: Rows, split: Split, anchor: Anchor) -> dict:
    keep, one, free = _gather(rows, split, anchor.series, anchor.first)
    y = rows.y[split.parts[2]][keep]
    return {
        "method": anchor.method,
        "settings": anchor.settings,
        "one_step": scoring.scores(spec, y, one) if len(keep) else {"rows": 0},
        "free_run": scoring.scores(spec, y, free) if len(keep) else {"rows": 0},
    }


def anchors_for(spec: Spec, episodes: list[Episode], rows: Rows, split: Split, anchors: AnchorParams) -> dict:
    """The enabled anchors on the split's test rows; one that cannot run is reported as refused with its
    reason, and one whose predictions leave the output's range by `scoring.DIVERGENCE_MULTIPLE` as
    diverged (`scoring.scores`)."""
    out = {}
    for key, enabled, fit_anchor in (
        ("sysidentpy", anchors.sysidentpy, lambda: sysidentpy_narx(spec, episodes, split, anchors)),
        ("n4sid", anchors.n4sid, lambda: n4sid(spec, episodes, rows, split, anchors)),
    ):
        if not enabled:
            continue
        try:
            out[key] = _anchor_scores(spec, rows, split, fit_anchor())
        except (
            ValueError,
            np.linalg.LinAlgError,
        ) as error:  # an anchor that cannot run is reported, not hidden
            log.warning("%s: anchor %s refused: %s", spec.name, key, error)
            out[key] = {"failed": f"refused: {error}"}
    return out
