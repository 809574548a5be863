"""PencilNet's input filters as pure, jittable image transforms: ``none``, ``pencil``, ``sobel``, ``canny``.

Source: H. X. Pham, A. Sarabakha, M. Odnoshyvkin, E. Kayacan, "PencilNet: Zero-Shot Sim-to-Real
Transfer Learning for Robust Gate Perception in Autonomous Drone Racing", IEEE RA-L 2022
(arXiv:2207.14131), and its repository github.com/open-airlab/pencilnet: the pencil filter is
``training/pencil_filter.py`` (``PencilFilter``), the Sobel and Canny filters of its
comparison (GateNet + Sobel, GateNet + Canny) ``training/edge_detection_filters.py``.

Every filter maps RGB images ``(B, H, W, 3)`` float in [0, 1] (uint8 is divided by 255) to
``(B, H, W, C)`` float32, ``C = channels(name)``; grey is OpenCV's ``COLOR_RGB2GRAY``,
``0.299 R + 0.587 G + 0.114 B`` (:func:`grey`). Borders follow OpenCV's defaults, so that
each filter equals its OpenCV counterpart (``tests/test_input_filters.py``):

* ``none`` (C = 3): the image.
* ``pencil`` (C = 1, in [0, 1]): ``grey / dilate(grey)``, the grey-level dilation (a local
  maximum) over OpenCV's 5x5 ellipse (``cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))``,
  PencilNet's ``dilatation_size = 2``; pixels outside the image ignored), and 1 where the
  whole neighbourhood is black (PencilNet's ``0 / 0 -> 255``). PencilNet computes it in uint8
  (``grey * 255 / dilated``, truncated) and copies it into three channels; here it is float
  and one channel (three equal channels give the first convolution nothing more). A gain
  ``g`` cancels: ``g grey / dilate(g grey) = grey / dilate(grey)`` wherever ``g x`` does not
  clip, which is why PencilNet holds up under illumination changes.
* ``sobel`` (C = 2, in [-1, 1]): the grey image's x and y derivatives by 3x3 Sobel kernels
  (``cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)`` and ``(0, 1)``, border reflect-101), / 4.
  PencilNet's Sobel filter is ``cv2.Sobel(grey, cv2.CV_64F, 1, 1, ksize=3)``: the mixed
  second derivative d2/dxdy (which answers corners, not edges), cast to uint8 so that
  negative values wrap around; this module takes the two first derivatives, the gradient
  that Sobel edges usually mean.
* ``canny`` (C = 1, 0 or 1): the edges of ``cv2.Canny(grey, 100, 200)`` (PencilNet's
  thresholds; 3x3 Sobel with a replicated border, L1 magnitude ``|gx| + |gy|``): an optional
  Gaussian blur (``blur_sigma``; 0 by default, as PencilNet calls ``cv2.Canny`` on the grey
  image directly), non-maximum suppression along the gradient quantised to four directions
  (OpenCV's tan 22.5 deg test and its tie rules), the double threshold (``low``, ``high``: a
  candidate above ``low``, a seed above ``high``, in grey units of [0, 1]: OpenCV's / 255) and
  hysteresis as :data:`HYSTERESIS_STEPS` 3x3 dilations of the seeds through the candidates
  (OpenCV grows them to convergence; a weak chain longer than the steps is cut). On an exact
  grey image (R = G = B, uint8) it is ``cv2.Canny``'s edge map pixel for pixel.

``pencil`` and ``sobel`` are differentiable (``pencil`` almost everywhere: the maximum's
subgradient); ``canny`` is a step function of its input (zero gradient). Nothing here reads,
writes or prints.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

NAMES = ("none", "pencil", "sobel", "canny")
_CHANNELS = {"none": 3, "pencil": 1, "sobel": 2, "canny": 1}

GREY_WEIGHTS = (0.299, 0.587, 0.114)  # cv2.COLOR_RGB2GRAY (ITU-R BT.601)

# cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)): PencilNet's dilation element
ELLIPSE_5 = np.array([[0, 0, 1, 0, 0],
                      [1, 1, 1, 1, 1],
                      [1, 1, 1, 1, 1],
                      [1, 1, 1, 1, 1],
                      [0, 0, 1, 0, 0]], np.uint8)

SOBEL_X = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], np.float32)  # correlation kernel, as cv2.Sobel
SOBEL_Y = SOBEL_X.T.copy()

CANNY_LOW, CANNY_HIGH = 100 / 255, 200 / 255  # PencilNet's cv2.Canny(grey, 100, 200), in grey units of [0, 1]
HYSTERESIS_STEPS = 64
TIE = 1e-5  # magnitudes closer than this are equal (a 400th of a grey level of 0..255)
# OpenCV's fixed-point tan(22.5 deg): TG22 = round(0.41421356 * 2**15) / 2**15
_TG22 = 13573 / 32768


def check(name: str) -> str:
    """``name`` if it is one of :data:`NAMES`; ValueError naming the choices otherwise."""
    if name not in _CHANNELS:
        raise ValueError(f"unknown input filter {name!r}; choose from {', '.join(NAMES)}")
    return name


def channels(name: str) -> int:
    """The number of channels ``C`` of filter ``name``'s output (module docstring)."""
    return _CHANNELS[check(name)]


def as_float01(images: jax.Array) -> jax.Array:
    """uint8 images -> float32 in [0, 1]; float images as float32."""
    images = jnp.asarray(images)
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def grey(images: jax.Array) -> jax.Array:
    """``(B, H, W, 3)`` RGB -> ``(B, H, W)`` grey, OpenCV's weights (:data:`GREY_WEIGHTS`)."""
    return as_float01(images) @ jnp.asarray(GREY_WEIGHTS, jnp.float32)


def _shifted(padded: jax.Array, dy: int, dx: int, r: int, shape: tuple[int, int]) -> jax.Array:
    """The ``(B, H, W)`` window of ``padded`` (padded by ``r`` on each side) offset by ``(dy, dx)``."""
    h, w = shape
    return padded[:, r + dy: r + dy + h, r + dx: r + dx + w]


def correlate3(x: jax.Array, kernel: np.ndarray, mode: str) -> jax.Array:
    """3x3 correlation of ``(B, H, W)`` maps (as ``cv2.filter2D``), border ``mode`` of ``jnp.pad``
    (``"reflect"``: OpenCV's reflect-101, its default; ``"edge"``: replicate)."""
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1)), mode=mode)
    out = jnp.zeros_like(x)
    for i in range(3):
        for j in range(3):
            if kernel[i, j]:
                out = out + float(kernel[i, j]) * _shifted(padded, i - 1, j - 1, 1, x.shape[1:])
    return out


def gaussian_kernel(sigma: float) -> np.ndarray:
    """The normalised 1-D Gaussian of ``sigma`` px, ``2 ceil(3 sigma) + 1`` taps."""
    r = int(np.ceil(3 * sigma))
    t = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (t / sigma) ** 2)
    return (k / k.sum()).astype(np.float32)


def gaussian_blur(x: jax.Array, sigma: float) -> jax.Array:
    """``(B, H, W)`` maps blurred by a separable Gaussian of ``sigma`` px (:func:`gaussian_kernel`),
    border reflect-101 (as ``cv2.GaussianBlur(x, (k, k), sigma)``)."""
    k = gaussian_kernel(sigma)
    r = len(k) // 2
    h, w = x.shape[1:]
    p = jnp.pad(x, ((0, 0), (0, 0), (r, r)), mode="reflect")
    x = sum(float(k[i]) * p[:, :, i: i + w] for i in range(len(k)))
    p = jnp.pad(x, ((0, 0), (r, r), (0, 0)), mode="reflect")
    return sum(float(k[i]) * p[:, i: i + h, :] for i in range(len(k)))


def dilate(x: jax.Array, element: np.ndarray = ELLIPSE_5) -> jax.Array:
    """Grey-level dilation of ``(B, H, W)`` maps: the maximum over ``element`` (odd square,
    centred), pixels outside the map ignored (as ``cv2.dilate``)."""
    r = element.shape[0] // 2
    padded = jnp.pad(x, ((0, 0), (r, r), (r, r)), constant_values=-jnp.inf)
    out = None
    for i, j in zip(*np.nonzero(element)):
        s = _shifted(padded, int(i) - r, int(j) - r, r, x.shape[1:])
        out = s if out is None else jnp.maximum(out, s)
    return out


def pencil(images: jax.Array) -> jax.Array:
    """PencilNet's pencil filter: ``(B, H, W, 3) -> (B, H, W, 1)`` in [0, 1] (module docstring)."""
    g = grey(images)
    d = dilate(g)
    safe = jnp.where(d > 0, d, 1.0)
    return jnp.where(d > 0, g / safe, 1.0)[..., None]


def sobel(images: jax.Array) -> jax.Array:
    """Sobel derivatives of grey: ``(B, H, W, 3) -> (B, H, W, 2)`` (d/dx, d/dy) / 4, in [-1, 1]."""
    g = grey(images)
    return jnp.stack([correlate3(g, SOBEL_X, "reflect"), correlate3(g, SOBEL_Y, "reflect")], -1) / 4.0


def _local_maximum(gx: jax.Array, gy: jax.Array, mag: jax.Array) -> jax.Array:
    """OpenCV Canny's non-maximum suppression: whether ``mag`` beats its two neighbours along the
    gradient direction (horizontal, vertical or one of the diagonals; zero outside the image),
    strictly against the left / upper one and ``>=`` against the right / lower one. Values
    within :data:`TIE` count as equal: OpenCV compares integers, and the float sums of equal
    integer magnitudes / 255 differ in their last bits."""
    padded = jnp.pad(mag, ((0, 0), (1, 1), (1, 1)))
    shape = mag.shape[1:]

    def nb(dy, dx):
        return _shifted(padded, dy, dx, 1, shape)

    ax, ay = jnp.abs(gx), jnp.abs(gy)
    horizontal = ay < ax * _TG22
    vertical = ay > ax * (_TG22 + 2.0)
    opposite = (gx < 0) != (gy < 0)  # the gradient points up-right / down-left

    def above(dy, dx):
        return mag > nb(dy, dx) + TIE

    def not_below(dy, dx):
        return mag >= nb(dy, dx) - TIE

    along_x = above(0, -1) & not_below(0, 1)
    along_y = above(-1, 0) & not_below(1, 0)
    anti = above(-1, 1) & above(1, -1)
    main = above(-1, -1) & above(1, 1)
    return jnp.where(horizontal, along_x, jnp.where(vertical, along_y, jnp.where(opposite, anti, main)))


def hysteresis(seeds: jax.Array, candidates: jax.Array, steps: int) -> jax.Array:
    """Hysteresis: ``steps`` 8-connected dilations of ``seeds`` within ``candidates`` (bool
    ``(B, H, W)`` maps): a candidate ``k`` pixels along a chain from a seed joins at step ``k``.

    ``candidates`` rides in the loop's carry, unchanged, rather than being closed over: jax2onnx
    converts a loop body that closes over a traced array into no ONNX graph, and this way the
    ONNX export (``gatejax.detectors.gatenet.onnx_export``) puts Canny into the graph."""
    shape = seeds.shape[1:]

    def step(_, carry):
        edges, within = carry
        padded = jnp.pad(edges, ((0, 0), (1, 1), (1, 1)))
        near = edges
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy or dx:
                    near = near | _shifted(padded, dy, dx, 1, shape)
        return near & within, within

    return jax.lax.fori_loop(0, steps, step, (seeds, candidates))[0]


def canny(images: jax.Array, low: float = CANNY_LOW, high: float = CANNY_HIGH, blur_sigma: float = 0.0,
          hysteresis_steps: int = HYSTERESIS_STEPS) -> jax.Array:
    """Canny edges: ``(B, H, W, 3) -> (B, H, W, 1)``, 1.0 on an edge, else 0 (module docstring).

    Args:
      images: RGB, float in [0, 1] or uint8.
      low, high: the hysteresis thresholds on ``|gx| + |gy|`` of grey in [0, 1] (OpenCV's / 255).
      blur_sigma: a Gaussian blur of the grey image first (px; 0: none).
      hysteresis_steps: dilations of the strong edges through the weak ones.
    """
    if not 0 <= low <= high:
        raise ValueError(f"canny thresholds must satisfy 0 <= low <= high, got {low}, {high}")
    g = grey(images)
    if blur_sigma > 0:
        g = gaussian_blur(g, blur_sigma)
    gx, gy = correlate3(g, SOBEL_X, "edge"), correlate3(g, SOBEL_Y, "edge")
    mag = jnp.abs(gx) + jnp.abs(gy)
    candidates = _local_maximum(gx, gy, mag) & (mag > low + TIE)
    edges = hysteresis(candidates & (mag > high + TIE), candidates, int(hysteresis_steps))
    return edges.astype(jnp.float32)[..., None]


@functools.partial(jax.jit, static_argnums=(0,))
def apply(name: str, images: jax.Array) -> jax.Array:
    """Filter ``name`` (:data:`NAMES`, static) with its defaults: ``(B, H, W, 3) -> (B, H, W, channels(name))``."""
    check(name)
    if name == "none":
        return as_float01(images)
    return {"pencil": pencil, "sobel": sobel, "canny": canny}[name](images)
