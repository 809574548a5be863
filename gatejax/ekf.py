"""Gate map: one extended Kalman filter per gate (paper Eq. 8), data association, batching.

State of a gate (``STATE_DIM = 4``): its centre in the world frame and the world yaw of its
normal, ``[x_m, y_m, z_m, yaw_rad]``. Gates do not move, so the process model is Eq. 8's
static one, ``x- = x+``, ``P- = P+ + Q``; ``Q`` lets a moved gate be re-learnt.

Two measurement models, both ``z`` of size 4:

* **world** (linear): the detection back-projected to the world (``fisheye.backproject``
  then ``camera_to_world``) and its world yaw ``drone_yaw + yaw_relative``; ``h(x) = x``.
* **camera** (nonlinear): the raw network output ``[cx_px, cy_px, distance_m, yaw_rad]``;
  ``h`` = world -> optical frame -> pixels (``gatejax.fisheye``), the norm of the optical
  frame point, and ``yaw - drone_yaw``.

In both, ``H = jax.jacfwd(h)`` at the predicted mean (for the world model that is ``I``).

Update (Eq. 8 with Joseph's form, as ``filterpy.kalman.ExtendedKalmanFilter.update``)::

    y  = wrap(z - h(x-))         (only the yaw entry is wrapped)
    S  = H P- H^T + R,   K = P- H^T S^-1
    x+ = x- + K y,       P+ = (I - K H) P- (I - K H)^T + K R K^T

Only the upper triangle of ``P+`` is computed and mirrored, so it is exactly symmetric
(Joseph's form keeps it positive definite for any gain).

Yaw and the symmetry of gates. A gate looks the same from both sides, so the network's
``yaw_relative`` (``gatejax.data.synthetic``: gate normal yaw minus drone yaw, wrapped to
``(-pi/2, pi/2]``) only fixes the world yaw modulo pi. The yaw innovation is therefore
wrapped with a period ``yaw_period_rad``: ``pi`` (the default of :class:`MapConfig`, the
right one for symmetric gates) wraps it to ``(-pi/2, pi/2]``, so a measurement and the
state may differ by any multiple of pi; ``2 pi`` wraps it to ``(-pi, pi]`` for gates whose
two sides are told apart. The state's yaw itself is left unwrapped (it is continuous over
time); wrap it for display with :func:`wrap_angle`.

Measurement noise (the authors' node): detections at 2-5 m are trusted, 2.5-3 m most. The
noise standard deviations are scaled by a piecewise constant of the *measured* distance:
``1`` in ``best_range_m``, ``trusted_scale`` elsewhere in ``trusted_range_m``,
``untrusted_scale`` outside it. These values (:func:`default_noise`) suit the oracle
detector of ``gatejax.track``; a trained network errs 3-10x more, so its noise is fitted
to its own errors (:class:`FittedNoise`, ``gatejax.detector_noise``): per-channel stds of
the raw output against the measured distance, carried into the world frame through the
back-projection's Jacobian (:func:`detection_noise`).

Association (:func:`associate`): each valid detection goes to the gate filter whose
predicted position is nearest in 3-D Euclidean distance to the detection's back-projected
world position, if that distance is below ``gate_threshold_m`` (default 2.25 m: the outer
width of a gate and half the ~4.5 m gate spacing of the track, beyond which a detection is
as close to a neighbour's slot as to its own). A filter takes at most one detection per
frame, the nearest; every other valid detection is counted as unmatched, not fused. The
filters are seeded from the coarse map of gate positions.

Outlier gate (optional, ``MapConfig.innovation_gate_chi2``): a detection is fused into its
nearest filter only when the squared Mahalanobis distance of its innovation,
``d2 = y^T S^-1 y`` with ``S = H P- H^T + R`` of that filter and measurement model, is
below a chi-square quantile (:func:`chi2_quantile`, 4 degrees of freedom: the measurement
size of both models). A rejected detection is fused nowhere (its filter only predicts,
unless another detection claims it and passes) and is counted per gate. Only the nearest
filter is tested; the one-detection-per-filter choice is made among the accepted ones, by
Euclidean distance as before. The gate is data, not a static flag: ``inf`` (the
:func:`default_config`) switches it off and gives exactly the ungated filter.

Crowded detections (optional, ``MapConfig.crowd_radius_px``): a grid network reports one
gate per cell, and where two gates meet in the image (a far gate seen through or beside a
near one) its output blends them: centre and distance are off by a multiple of their usual
error, the same way frame after frame. A detection whose centre has two or more gates of
the *predicted* map within ``crowd_radius_px`` pixels (:func:`crowded_detections`) is
therefore fused nowhere and counted as crowded. ``0`` (the :func:`default_config`)
switches it off; the radius of a trained network is fitted on its validation split
(``gatejax.detector_noise.fit_crowding``).

Everything is pure ``jax.numpy`` with fixed-size padded arrays: ``lax.scan`` over time,
``vmap`` over gates and over independent flights; dtypes follow the inputs.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from gatejax import fisheye

Array = Any

STATE_DIM = 4  # [x_m, y_m, z_m, yaw_rad] in the world frame
MEAS_DIM = 4
YAW = 3  # index of the yaw in the state and in both measurements

WORLD = "world"
CAMERA = "camera"
MODELS = (WORLD, CAMERA)


class GaussState(NamedTuple):
    """Gaussian belief: ``mean (..., 4)``, ``cov (..., 4, 4)``."""

    mean: Array
    cov: Array


def wrap_angle(angle_rad: Array, period_rad: Array = 2 * math.pi) -> Array:
    """Wrap to ``(-period/2, period/2]``: ``(-pi, pi]`` for 2 pi, ``(-pi/2, pi/2]`` for pi."""
    return angle_rad + period_rad * jnp.floor((period_rad / 2 - angle_rad) / period_rad)


# ------------------------------------------------------------------------ Eq. 8


def predict(state: GaussState, Q: Array) -> GaussState:
    """Eq. 8, static gate: ``x- = x+``, ``P- = P+ + Q``. Broadcasts over leading axes."""
    return GaussState(state.mean, state.cov + Q)


def innovation(z: Array, hx: Array, yaw_period_rad: Array) -> Array:
    """``z - h(x)`` (..., 4) with its yaw entry wrapped to ``(-period/2, period/2]``."""
    y = z - hx
    return y.at[..., YAW].set(wrap_angle(y[..., YAW], yaw_period_rad))


# Batched small-matrix algebra. A matrix is held "entries first": (n, m, *batch), so each
# entry A[i, j] is one contiguous array over the batch, and the update below is written
# entry by entry with Python lists. XLA fuses it into a few loops over the batch that
# vectorise well on CPU; batched 4x4 ``dot_general`` / LAPACK calls run one small matrix
# after another and were 5-10x slower for 1000+ filters.


def _rows(A):
    return [[A[i][j] for j in range(len(A[0]))] for i in range(len(A))]


def _mm(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(len(B))) for j in range(len(B[0]))]
            for i in range(len(A))]


def _tr(A):
    return [list(r) for r in zip(*A)]


def _add(A, B):
    return [[a + b for a, b in zip(ra, rb)] for ra, rb in zip(A, B)]


def _spd_solve(S, B):
    """``S^-1 B`` for symmetric positive definite ``S`` (lists of entries), by Cholesky."""
    n, m = len(S), len(B[0])
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(S[j][j] - sum(L[j][k] * L[j][k] for k in range(j)))
        for i in range(j + 1, n):
            L[i][j] = (S[i][j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    Y = []
    for i in range(n):
        Y.append([(B[i][c] - sum(L[i][k] * Y[k][c] for k in range(i))) / L[i][i]
                  for c in range(m)])
    X = [None] * n
    for i in reversed(range(n)):
        X[i] = [(Y[i][c] - sum(L[k][i] * X[k][c] for k in range(i + 1, n))) / L[i][i]
                for c in range(m)]
    return X


def _entries(x):
    """(..., n) -> (n, ...)."""
    return jnp.moveaxis(x, -1, 0)


def _entries2(A):
    """(..., n, m) -> (n, m, ...)."""
    return jnp.moveaxis(A, (-2, -1), (0, 1))


def _joseph_update(m, P, y, H, R, mask):
    """Eq. 8 update, Joseph form, on entries-first arrays.

    ``m (n, *b)``, ``y (n, *b)`` (array or list of entries), ``P, R (n, n, *b)``,
    ``H (n, n, *b)`` or None for ``H = I``,
    ``mask (*b)``. Returns the posterior ``(m, P)`` entries first (the prior where not
    ``mask``). K = P H^T S^-1 is computed as (S^-1 H P)^T (P and S symmetric).
    """
    n = m.shape[0]
    Pl, Rl = _rows(P), _rows(R)
    eye = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    if H is None:
        HP = Pl
        S = _add(Pl, Rl)
        K = _tr(_spd_solve(S, HP))
        I_KH = [[eye[i][j] - K[i][j] for j in range(n)] for i in range(n)]
    else:
        Hl = _rows(H)
        HP = _mm(Hl, Pl)
        S = _add(_mm(HP, _tr(Hl)), Rl)
        K = _tr(_spd_solve(S, HP))
        KH = _mm(K, Hl)
        I_KH = [[eye[i][j] - KH[i][j] for j in range(n)] for i in range(n)]
    # Joseph form; only the upper triangle is computed and mirrored (exactly symmetric)
    A, B = _mm(I_KH, Pl), _mm(K, Rl)
    P_post = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            P_post[i][j] = P_post[j][i] = (sum(A[i][k] * I_KH[j][k] for k in range(n))
                                           + sum(B[i][k] * K[j][k] for k in range(n)))
    m_post = [m[i] + sum(K[i][j] * y[j] for j in range(n)) for i in range(n)]
    m_out = jnp.stack([jnp.where(mask, m_post[i], m[i]) for i in range(n)])
    P_out = jnp.stack([jnp.stack([jnp.where(mask, P_post[i][j], P[i, j]) for j in range(n)])
                       for i in range(n)])
    return m_out, P_out


def jacobian(h: Callable[..., Array], mean: Array, h_args: tuple = ()) -> Array:
    """``H = jax.jacfwd(h)`` at ``mean (..., 4)`` -> ``(..., 4, 4)``.

    For leading batch axes (``h`` maps each row on its own) the same forward-mode columns
    are taken for all rows at once: one ``jvp`` per basis vector, as ``jacfwd`` does.
    """
    if mean.ndim == 1:
        return jax.jacfwd(h)(mean, *h_args)
    n = mean.shape[-1]
    eye = jnp.eye(n, dtype=mean.dtype).reshape((n,) + (1,) * (mean.ndim - 1) + (n,))
    basis = jnp.broadcast_to(eye, (n,) + mean.shape)
    cols = jax.vmap(lambda t: jax.jvp(lambda x: h(x, *h_args), (mean,), (t,))[1])(basis)
    return jnp.moveaxis(cols, 0, -1)


def update(
    state: GaussState,
    z: Array,
    R: Array,
    h: Callable[..., Array],
    h_args: tuple = (),
    mask: Array = True,
    yaw_period_rad: Array = math.pi,
) -> GaussState:
    """Eq. 8 measurement update, Joseph form, ``H = jacfwd(h)``.

    Args:
      state: prior ``mean (..., 4)``, ``cov (..., 4, 4)``: one gate, or any leading batch
        axes (each row is an independent filter; ``vmap`` works too).
      z: measurement ``(..., 4)``.
      R: measurement noise ``(..., 4, 4)``.
      h: measurement function ``h(mean, *h_args) -> (..., 4)``, row by row.
        :func:`world_measurement` is recognised as linear with ``H = I``.
      h_args: extra arguments of ``h`` (e.g. camera, pose, mount).
      mask: bool ``(...)``; where False the prior is returned unchanged (no measurement).
      yaw_period_rad: period of the yaw innovation (pi for symmetric gates).

    Returns:
      The posterior (or the prior where ``mask`` is False).
    """
    H = None if h is world_measurement else jacobian(h, state.mean, h_args)
    return _update_linearised(state, z, R, h(state.mean, *h_args), H, mask, yaw_period_rad)


def _update_linearised(state, z, R, hx, H, mask, yaw_period_rad):
    """:func:`update` given ``hx = h(x-) (..., 4)`` and ``H (..., 4, 4)`` (None: ``I``)."""
    mean, P = state
    batch = mean.shape[:-1]
    y = innovation(z, hx, yaw_period_rad)
    H = None if H is None else _entries2(H)
    R = jnp.broadcast_to(R, P.shape)
    mask = jnp.broadcast_to(jnp.asarray(mask, bool), batch)
    m, P_new = _joseph_update(_entries(mean), _entries2(P), _entries(y), H, _entries2(R), mask)
    return GaussState(jnp.moveaxis(m, 0, -1), jnp.moveaxis(P_new, (0, 1), (-2, -1)))


# ------------------------------------------------------------------- outlier gate


def chi2_quantile(prob: Array, dof: int | Array = MEAS_DIM) -> Array:
    """The ``prob`` quantile of the chi-square distribution with ``dof`` degrees of freedom.

    Pure ``jnp`` (jit/vmap over ``prob`` and ``dof``, which broadcast): the Wilson-Hilferty approximation, then Newton
    steps on the log of the upper tail ``Q(dof/2, x/2)`` (``jax.scipy.special.gammaincc``),
    which is nearly linear in ``x`` there. Agrees with ``scipy.stats.chi2.ppf`` to 3e-6
    relative in float32 for ``prob`` in [0.5, 0.999] (beyond, float32 holds ``1 - prob``
    itself less closely) and to 1e-14 in float64 (tests/test_ekf.py). For 4 degrees of
    freedom: 13.28 at 0.99, 16.01 at 0.997, 18.47 at 0.999.
    """
    prob = jnp.asarray(prob)
    if not jnp.issubdtype(prob.dtype, jnp.floating):
        prob = prob.astype(jnp.result_type(float))
    dof = jnp.asarray(dof, prob.dtype)
    k = dof / 2
    c = 2.0 / (9.0 * dof)
    wh = 1.0 - c + jax.scipy.special.ndtri(prob) * jnp.sqrt(c)
    x = dof * jnp.maximum(wh, 0.1) ** 3
    log_tail = jnp.log1p(-prob)
    for _ in range(6):
        q = jax.scipy.special.gammaincc(k, x / 2)
        log_pdf = (k - 1) * jnp.log(x / 2) - x / 2 - jax.scipy.special.gammaln(k) - math.log(2.0)
        # d log Q / dx = -pdf / Q
        x = x + (jnp.log(q) - log_tail) * q / jnp.exp(log_pdf)
        x = jnp.maximum(x, 1e-3)
    return x


def projected_cov(cov: Array, H: Array | None = None) -> Array:
    """``H P H^T (..., 4, 4)`` for ``P = cov (..., 4, 4)`` (``H = None``: the identity)."""
    if H is None:
        return cov
    Hl, Pl = _rows(_entries2(H)), _rows(_entries2(cov))
    HPHt = _mm(_mm(Hl, Pl), _tr(Hl))
    return jnp.moveaxis(jnp.stack([jnp.stack(r) for r in HPHt]), (0, 1), (-2, -1))


def mahalanobis2(z: Array, R: Array, hx: Array, HPHt: Array,
                 yaw_period_rad: Array = math.pi) -> Array:
    """Squared Mahalanobis distance of the innovation, ``y^T S^-1 y`` with ``S = H P H^T + R``.

    Args:
      z: ``(..., 4)`` measurements; R: ``(..., 4, 4)`` their noise.
      hx: ``(..., 4)`` the predicted measurements ``h(x-)`` of the filters they are tested
        against; HPHt: ``(..., 4, 4)`` (:func:`projected_cov`). Leading axes broadcast.
      yaw_period_rad: period of the yaw innovation.

    Returns:
      ``(...)``, solved by Cholesky entry by entry as the update is.
    """
    y = innovation(z, hx, yaw_period_rad)
    S = HPHt + R
    batch = jnp.broadcast_shapes(y.shape[:-1], S.shape[:-2])
    y, S = jnp.broadcast_to(y, batch + y.shape[-1:]), jnp.broadcast_to(S, batch + S.shape[-2:])
    ye = _entries(y)
    X = _spd_solve(_rows(_entries2(S)), [[ye[i]] for i in range(ye.shape[0])])
    return sum(ye[i] * X[i][0] for i in range(ye.shape[0]))


# ---------------------------------------------------------------- measurement models


def world_measurement(mean: Array) -> Array:
    """Model (a): the back-projected world position and world yaw, ``h(x) = x``."""
    return mean


def camera_measurement(mean: Array, camera: fisheye.Camera, pose: fisheye.Pose,
                       mount: fisheye.Mount | None = None) -> Array:
    """Model (b): gate state ``(..., 4)`` -> network output ``[cx_px, cy_px, distance_m, yaw_rad]``.

    World -> optical frame (Eq. 7 inverted) -> Kannala-Brandt pixels; distance = norm of the
    optical-frame point; yaw = gate yaw minus drone yaw (wrapped by the innovation).
    """
    p_cam = fisheye.world_to_camera(mean[..., :3], pose, _mount(mount))
    px = fisheye.project(camera, p_cam)
    distance_m = jnp.sqrt(jnp.sum(p_cam * p_cam, axis=-1))
    yaw_rel = mean[..., YAW] - jnp.asarray(pose.yaw_rad, mean.dtype)
    return jnp.concatenate([px, distance_m[..., None], yaw_rel[..., None]], axis=-1)


def _mount(mount: fisheye.Mount | None) -> fisheye.Mount:
    # A fresh default per call: a shared module-level Mount() closed over by jit fails to
    # lower when one process traces it both without and with x64 (seen with jax 0.10.2).
    return fisheye.Mount() if mount is None else mount


def _model_fn(model: str):
    if model == WORLD:
        return world_measurement
    if model == CAMERA:
        return camera_measurement
    raise ValueError(f"unknown measurement model {model!r}; known: {MODELS}")


# -------------------------------------------------------------------- noise model


class NoiseModel(NamedTuple):
    """Measurement noise, standard deviations scaled by the trust in the measured distance.

    ``camera_std`` (4,): ``[px, px, m, rad]`` for model (b); ``world_std`` (4,):
    ``[m, m, m, rad]`` for model (a); both at the most trusted distances.
    """

    camera_std: Array
    world_std: Array
    best_range_m: Array  # (2,) most trusted distances (authors: 2.5-3.0 m)
    trusted_range_m: Array  # (2,) trusted distances (authors: 2-5 m)
    trusted_scale: Array  # std multiplier in trusted_range_m outside best_range_m
    untrusted_scale: Array  # std multiplier outside trusted_range_m


def default_noise() -> NoiseModel:
    return NoiseModel(
        camera_std=jnp.array([2.0, 2.0, 0.1, 0.08]),
        world_std=jnp.array([0.1, 0.1, 0.1, 0.08]),
        best_range_m=jnp.array([2.5, 3.0]),
        trusted_range_m=jnp.array([2.0, 5.0]),
        trusted_scale=jnp.asarray(1.5),
        untrusted_scale=jnp.asarray(3.0),
    )


def trust_scale(distance_m: Array, noise: NoiseModel) -> Array:
    """Std multiplier for a measured distance: 1 / trusted_scale / untrusted_scale."""
    in_best = (distance_m >= noise.best_range_m[0]) & (distance_m <= noise.best_range_m[1])
    in_trusted = (distance_m >= noise.trusted_range_m[0]) & (
        distance_m <= noise.trusted_range_m[1])
    return jnp.where(in_best, 1.0, jnp.where(in_trusted, noise.trusted_scale,
                                             noise.untrusted_scale))


def measurement_noise(distance_m: Array, noise: NoiseModel, model: str) -> Array:
    """``R (..., 4, 4)`` diagonal, for the measured ``distance_m (...)``."""
    std = noise.world_std if model == WORLD else noise.camera_std
    std = std * trust_scale(distance_m, noise)[..., None]
    return jnp.eye(MEAS_DIM, dtype=std.dtype) * (std * std)[..., None, :]


class FittedNoise(NamedTuple):
    """Measurement noise fitted to a detector's own errors (``gatejax.detector_noise``).

    ``raw_std (B, 4)``: the standard deviation of each raw output channel ``[cx_px, cy_px,
    distance_m, yaw_rad]`` at the measured distances ``distance_m (B,)`` (increasing);
    between knots it is interpolated linearly, beyond the ends held constant. For the
    camera model ``R = diag(std^2)``; for the world model the same raw noise is carried
    through the back-projection, ``R = J diag(std^2) J^T`` with ``J`` the Jacobian of the
    world measurement with respect to the raw output (``jax.jacfwd``): a distance error
    lies along the line of sight, a pixel error across it, both as far as the gate is.
    """

    distance_m: Array
    raw_std: Array


def fitted_raw_std(distance_m: Array, noise: FittedNoise) -> Array:
    """``(..., 4)`` raw-channel stds of :class:`FittedNoise` at the measured ``distance_m (...)``."""
    d = jnp.asarray(distance_m)
    knots = jnp.asarray(noise.distance_m, d.dtype)
    table = jnp.asarray(noise.raw_std, d.dtype)
    flat = d.reshape(-1)
    cols = [jnp.interp(flat, knots, table[:, j]) for j in range(MEAS_DIM)]
    return jnp.stack(cols, -1).reshape(d.shape + (MEAS_DIM,))


def raw_to_world(raw: Array, camera: fisheye.Camera, pose: fisheye.Pose,
                 mount: fisheye.Mount | None = None) -> Array:
    """One raw detection ``(4,)`` ``[cx_px, cy_px, distance_m, yaw_rel]`` -> the world
    measurement ``[x, y, z, yaw]`` (:func:`detections_to_world` for one detection)."""
    pts_cam, _ = fisheye.backproject(camera, raw[:2], raw[2])
    pts_world = fisheye.camera_to_world(pts_cam, pose, _mount(mount))
    return jnp.concatenate([pts_world, (jnp.asarray(pose.yaw_rad, raw.dtype) + raw[YAW])[None]])


def detection_noise(frame: "FrameDetections", camera: fisheye.Camera, noise: NoiseModel | FittedNoise,
                    model: str, mount: fisheye.Mount | None = None) -> Array:
    """``R (K, 4, 4)`` of a frame's detections under ``noise`` and measurement ``model``.

    :class:`NoiseModel`: :func:`measurement_noise` of the measured distance (the default).
    :class:`FittedNoise`: see its docstring. A non-finite Jacobian (a pixel outside the
    lens's valid range, never fused) gives a huge diagonal ``R`` instead of NaN.
    """
    if isinstance(noise, NoiseModel):
        return measurement_noise(frame.raw[:, 2], noise, model)
    std = fitted_raw_std(frame.raw[:, 2], noise)  # (K, 4)
    R_raw = jnp.eye(MEAS_DIM, dtype=std.dtype) * (std * std)[..., None, :]
    if model == CAMERA:
        return R_raw
    J = jax.vmap(jax.jacfwd(lambda r: raw_to_world(r, camera, frame.pose, mount)))(frame.raw)
    R = J @ R_raw @ jnp.swapaxes(J, -1, -2)
    R = 0.5 * (R + jnp.swapaxes(R, -1, -2))
    ok = jnp.all(jnp.isfinite(R), axis=(-2, -1))
    return jnp.where(ok[:, None, None], R, 1e6 * jnp.eye(MEAS_DIM, dtype=R.dtype))


# --------------------------------------------------------------- single-gate filter


def filter_sequence(
    init: GaussState,
    z: Array,
    R: Array,
    mask: Array,
    Q: Array,
    model: str = WORLD,
    h_args: tuple = (),
    yaw_period_rad: Array = math.pi,
) -> GaussState:
    """Gates over time: predict then (masked) update at every step, ``lax.scan``.

    Args:
      init: ``mean (..., 4)``, ``cov (..., 4, 4)`` before the first step: one gate, or
        any leading batch axes ``...`` (gates, flights), filtered independently.
      z: ``(T, ..., 4)`` measurements; R: ``(T, ..., 4, 4)``; mask: ``(T, ...)`` bool.
      Q: ``(4, 4)`` process noise per step.
      model: ``"world"`` or ``"camera"`` (static).
      h_args: for ``"camera"``, ``(camera, poses, mount)`` with ``poses`` a ``Pose`` whose
        leaves have a leading ``T`` axis (shared by the batch; the mount may be None).

    Returns:
      The posterior after every step, ``mean (T, ..., 4)``, ``cov (T, ..., 4, 4)``.

    The scan carries the batch "entries first" (``(4, ...)``, ``(4, 4, ...)``), so a large
    batch runs as one vectorised loop per step (see ``benchmarks/ekf.py``).
    """
    h = _model_fn(model)
    if model == CAMERA:
        camera, poses, mount = h_args
    else:
        camera = poses = mount = None
    # the batch is flattened to one axis, the last one: long contiguous vector loops
    batch = init.mean.shape[:-1]
    size = math.prod(batch)
    steps = z.shape[0]
    Q_e = _entries2(jnp.asarray(Q, init.cov.dtype))[..., None]
    z_e = jnp.moveaxis(z, -1, 1).reshape(steps, 4, size)
    R_e = jnp.moveaxis(jnp.broadcast_to(R, z.shape + (4,)), (-2, -1), (1, 2)).reshape(
        steps, 4, 4, size)
    mask = jnp.broadcast_to(jnp.asarray(mask, bool), z.shape[:-1]).reshape(steps, size)

    def step(carry, inputs):
        m, P = carry
        z_t, R_t, mask_t, pose_t = inputs
        P = P + Q_e  # Eq. 8 predict
        if model == CAMERA:
            mean = jnp.moveaxis(m, 0, -1)
            args = (camera, pose_t, mount)
            hx = _entries(h(mean, *args))
            H = _entries2(jacobian(h, mean, args))
        else:
            hx, H = m, None
        y = [z_t[i] - hx[i] for i in range(4)]
        y[YAW] = wrap_angle(y[YAW], yaw_period_rad)
        carry = _joseph_update(m, P, y, H, R_t, mask_t)
        return carry, carry

    init_e = (_entries(init.mean).reshape(4, size), _entries2(init.cov).reshape(4, 4, size))
    _, (m, P) = jax.lax.scan(step, init_e, (z_e, R_e, mask, poses))
    m = jnp.moveaxis(m, 1, -1).reshape((steps,) + batch + (4,))
    P = jnp.moveaxis(P, (1, 2), (-2, -1)).reshape((steps,) + batch + (4, 4))
    return GaussState(m, P)


# ---------------------------------------------------------------- detections, map


class FrameDetections(NamedTuple):
    """One frame's detections (K padded slots) and the drone pose.

    ``raw (K, 4)``: ``[cx_px, cy_px, distance_m, yaw_rel_rad]`` as the network outputs;
    ``mask (K,)`` bool; ``pose``: the drone's :class:`fisheye.Pose` (scalars).
    """

    raw: Array
    mask: Array
    pose: fisheye.Pose


def from_decoded(detections, pose: fisheye.Pose) -> FrameDetections:
    """From ``gatejax.encoding.Detections`` (one image) and the drone pose."""
    raw = jnp.concatenate([detections.center_px, detections.distance_m[..., None],
                           detections.yaw_rad[..., None]], axis=-1)
    return FrameDetections(raw, detections.mask, pose)


def detections_to_world(frame: FrameDetections, camera: fisheye.Camera,
                        mount: fisheye.Mount | None = None) -> tuple[Array, Array]:
    """Back-project (Eq. 3-7): world measurements ``(K, 4)`` ``[x, y, z, yaw]`` and valid (K,).

    Valid = detected and its pixel inside the lens's valid range.
    """
    pts_cam, ok = fisheye.backproject(camera, frame.raw[..., :2], frame.raw[..., 2])
    pts_world = fisheye.camera_to_world(pts_cam, frame.pose, _mount(mount))
    yaw = jnp.asarray(frame.pose.yaw_rad, frame.raw.dtype) + frame.raw[..., YAW]
    return jnp.concatenate([pts_world, yaw[..., None]], axis=-1), frame.mask & ok


class Association(NamedTuple):
    """Result of :func:`associate` for G gates and K detections.

    Every valid detection is exactly one of: fused, rejected (by the outlier gate),
    crowded (not considered: :func:`crowded_detections`) or unmatched (no gate within the
    threshold, or its gate took a nearer detection).
    """

    det_of_gate: Array  # (G,) int32: index of the detection fused into each gate
    gate_mask: Array  # (G,) bool: the gate gets a measurement this frame
    gate_of_det: Array  # (K,) int32: gate a detection is fused into, -1 if none
    n_unmatched: Array  # int32: valid detections neither fused nor rejected
    det_mahalanobis2: Array  # (K,) innovation d2 against the nearest gate's filter (inf: untested)
    det_rejected: Array  # (K,) bool: tested and above the outlier gate
    rejected_of_gate: Array  # (G,) int32: detections each gate's filter rejected this frame
    n_rejected: Array  # int32
    det_crowded: Array = None  # (K,) bool: valid, but crowded (:func:`crowded_detections`)
    n_crowded: Array = None  # int32


def nearest_gate(gate_positions_m: Array, det_positions_m: Array) -> tuple[Array, Array]:
    """Each detection's nearest gate ``(K,)`` int and its Euclidean distance ``(K,)`` (m)."""
    diff = det_positions_m[:, None, :] - gate_positions_m[None, :, :]
    dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1))  # (K, G)
    return jnp.argmin(dist, axis=1), jnp.min(dist, axis=1)


def associate(gate_positions_m: Array, det_positions_m: Array, det_valid: Array,
              threshold_m: Array, innovation_d2: Array | None = None,
              chi2_threshold: Array = math.inf, crowded: Array | None = None) -> Association:
    """Nearest-gate association (paper: coarse map, nearest by Euclidean distance), with an
    optional outlier gate on the innovation.

    Args:
      gate_positions_m: ``(G, 3)`` predicted gate centres.
      det_positions_m: ``(K, 3)`` back-projected detections; det_valid ``(K,)`` bool.
      threshold_m: a detection farther than this from every gate is not fused.
      innovation_d2: ``(K,)`` innovation ``y^T S^-1 y`` of every detection for the filter
        of its :func:`nearest_gate` (:func:`mahalanobis2`); None: no outlier gate.
      chi2_threshold: a detection whose ``innovation_d2`` is at or above this is rejected;
        ``inf`` (the default) rejects none, whatever the distances (nan included).
      crowded: ``(K,)`` bool, detections left out (counted as crowded); None: none.
    """
    nearest, d_near = nearest_gate(gate_positions_m, det_positions_m)
    crowded = jnp.zeros(d_near.shape, bool) if crowded is None else det_valid & crowded
    in_reach = det_valid & ~crowded & (d_near < threshold_m)
    num_gates = gate_positions_m.shape[0]
    if innovation_d2 is None:
        d2 = jnp.full(d_near.shape, jnp.inf, d_near.dtype)
        rejected = jnp.zeros(d_near.shape, bool)
    else:
        d2 = innovation_d2
        chi2_threshold = jnp.asarray(chi2_threshold, d2.dtype)
        rejected = in_reach & ~jnp.isinf(chi2_threshold) & ~(d2 < chi2_threshold)
        d2 = jnp.where(in_reach, d2, jnp.inf)
    candidate = in_reach & ~rejected
    gate_ids = jnp.arange(num_gates)[None, :]
    claims = candidate[:, None] & (nearest[:, None] == gate_ids)
    cost = jnp.where(claims, d_near[:, None], jnp.inf)  # (K, G)
    det_of_gate = jnp.argmin(cost, axis=0).astype(jnp.int32)
    gate_mask = jnp.any(claims, axis=0)
    k = jnp.arange(det_positions_m.shape[0])
    fused = candidate & (det_of_gate[nearest] == k)
    return Association(
        det_of_gate=det_of_gate,
        gate_mask=gate_mask,
        gate_of_det=jnp.where(fused, nearest, -1).astype(jnp.int32),
        n_unmatched=jnp.sum(det_valid & ~fused & ~rejected & ~crowded).astype(jnp.int32),
        det_mahalanobis2=d2,
        det_rejected=rejected,
        rejected_of_gate=jnp.sum(rejected[:, None] & (nearest[:, None] == gate_ids),
                                 axis=0).astype(jnp.int32),
        n_rejected=jnp.sum(rejected).astype(jnp.int32),
        det_crowded=crowded,
        n_crowded=jnp.sum(crowded).astype(jnp.int32),
    )


# a gate nearer than this is being flown through: its projection sweeps the whole image
CROWD_MIN_DISTANCE_M = 0.3


def crowded_detections(frame: FrameDetections, gates_mean: Array, camera: fisheye.Camera,
                       radius_px: Array, mount: fisheye.Mount | None = None) -> Array:
    """``(K,)`` bool: the detection's centre has two or more of the gates ``gates_mean (G, 4)``
    (the predicted map) within ``radius_px`` pixels, counting the gates that project inside
    the image from in front of the lens and farther than :data:`CROWD_MIN_DISTANCE_M`.
    ``radius_px`` 0: none is crowded."""
    p_cam = fisheye.world_to_camera(gates_mean[:, :3], frame.pose, _mount(mount))
    px = fisheye.project(camera, p_cam)
    width, height = camera.size
    seen = (fisheye.project_valid(camera, p_cam)
            & (jnp.linalg.norm(p_cam, axis=-1) > CROWD_MIN_DISTANCE_M)
            & (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < height))
    d_px = jnp.linalg.norm(frame.raw[:, None, :2] - px[None, :, :], axis=-1)  # (K, G)
    near = seen[None, :] & (d_px < jnp.asarray(radius_px, d_px.dtype))
    return jnp.sum(near, axis=1) >= 2


class MapConfig(NamedTuple):
    """Filter parameters shared by all gates (array leaves: vmappable for sweeps)."""

    Q: Array  # (4, 4) process noise per frame
    noise: NoiseModel | FittedNoise  # measurement noise (detection_noise)
    gate_threshold_m: Array  # association threshold (see module docstring)
    yaw_period_rad: Array  # pi: gates are symmetric
    innovation_gate_chi2: Array  # outlier gate on y^T S^-1 y (inf: off; see module docstring)
    crowd_radius_px: Array = 0.0  # crowded detections are not fused (0: off; module docstring)


def default_config(frame_rate_hz: float = 50.0,
                   innovation_gate_prob: float | None = None,
                   noise: NoiseModel | FittedNoise | None = None,
                   crowd_radius_px: float = 0.0) -> MapConfig:
    """Q: random walk of 0.05 m/sqrt(s) in position and 0.02 rad/sqrt(s) in yaw.

    ``innovation_gate_prob``: the outlier gate keeps a detection whose innovation is below
    the chi-square quantile at this probability (4 dof; 0.997 -> 16.01); None: no gate.
    ``noise``: the measurement noise; None: :func:`default_noise` (set for the oracle
    detector); a trained network's is fitted to its errors (:class:`FittedNoise`).
    ``crowd_radius_px``: :func:`crowded_detections` are not fused (0: off, the oracle's).
    """
    if innovation_gate_prob is None:
        chi2 = jnp.asarray(math.inf)
    elif not 0 < innovation_gate_prob < 1:
        raise ValueError(f"innovation gate probability must be in (0, 1), got {innovation_gate_prob}")
    else:
        chi2 = chi2_quantile(jnp.asarray(innovation_gate_prob), MEAS_DIM)
    per_s = jnp.array([0.05, 0.05, 0.05, 0.02]) ** 2
    return MapConfig(Q=jnp.diag(per_s / frame_rate_hz),
                     noise=default_noise() if noise is None else noise,
                     gate_threshold_m=jnp.asarray(2.25),
                     yaw_period_rad=jnp.asarray(math.pi),
                     innovation_gate_chi2=chi2,
                     crowd_radius_px=jnp.asarray(float(crowd_radius_px)))


class StepOutput(NamedTuple):
    """Per-frame output of :func:`map_step` (besides the new map)."""

    posterior: GaussState  # (G, 4), (G, 4, 4)
    det_world: Array  # (K, 4) back-projected detections
    det_valid: Array  # (K,)
    association: Association


def map_step(gates: GaussState, frame: FrameDetections, camera: fisheye.Camera,
             config: MapConfig, model: str = WORLD,
             mount: fisheye.Mount | None = None) -> tuple[GaussState, StepOutput]:
    """One frame for a map of G gates: predict all, associate, update the matched ones.

    ``gates``: ``mean (G, 4)``, ``cov (G, 4, 4)``. The association uses the back-projected
    positions in both models, after leaving out the detections crowded among the predicted
    gates (``config.crowd_radius_px``); the outlier gate and the update use the world measurement
    (model ``"world"``) or the raw network output (model ``"camera"``) of a detection.
    """
    prior = predict(gates, config.Q)
    det_world, det_valid = detections_to_world(frame, camera, mount)
    R_all = detection_noise(frame, camera, config.noise, model, mount)  # (K, 4, 4)
    z_all = det_world if model == WORLD else frame.raw
    h = _model_fn(model)
    h_args = (camera, frame.pose, mount) if model == CAMERA else ()
    hx = h(prior.mean, *h_args)  # (G, 4)
    H = None if model == WORLD else jacobian(h, prior.mean, h_args)
    # the outlier gate's statistic, each detection against its nearest gate's filter
    nearest, _ = nearest_gate(prior.mean[:, :3], det_world[:, :3])
    d2 = mahalanobis2(z_all, R_all, hx[nearest], projected_cov(prior.cov, H)[nearest],
                      config.yaw_period_rad)
    crowded = crowded_detections(frame, prior.mean, camera, config.crowd_radius_px, mount)
    assoc = associate(prior.mean[:, :3], det_world[:, :3], det_valid,
                      config.gate_threshold_m, d2, config.innovation_gate_chi2, crowded)
    z = z_all[assoc.det_of_gate]
    R = R_all[assoc.det_of_gate]
    post = _update_linearised(prior, z, R, hx, H, assoc.gate_mask, config.yaw_period_rad)
    return post, StepOutput(post, det_world, det_valid, assoc)


def run_map(init: GaussState, frames: FrameDetections, camera: fisheye.Camera,
            config: MapConfig, model: str = WORLD,
            mount: fisheye.Mount | None = None) -> StepOutput:
    """:func:`map_step` over T frames (``lax.scan``); ``frames`` leaves have a leading T.

    Returns the :class:`StepOutput` of every frame (leading T axis). ``vmap`` it over
    independent flights (``init`` and ``frames`` with a leading flight axis).
    """

    def step(gates, frame):
        return map_step(gates, frame, camera, config, model, mount)

    _, out = jax.lax.scan(step, init, frames)
    return out


def initial_map(coarse_map: Array, position_std_m: Array, yaw_std_rad: Array) -> GaussState:
    """Filters seeded from the coarse map ``(G, 4)`` with diagonal prior covariance."""
    coarse_map = jnp.asarray(coarse_map)
    std = jnp.concatenate([jnp.broadcast_to(jnp.asarray(position_std_m, coarse_map.dtype), (3,)),
                           jnp.asarray(yaw_std_rad, coarse_map.dtype)[None]])
    cov = jnp.broadcast_to(jnp.diag(std * std), coarse_map.shape[:-1] + (4, 4))
    return GaussState(coarse_map, cov)
