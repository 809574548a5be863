"""gatejax.detectors.input_filters against OpenCV on rendered gate images: PencilNet's pencil filter
(against a float reimplementation and PencilNet's own uint8 code), Sobel, the Gaussian blur and Canny."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gatejax.data import synthetic
from gatejax.detectors import input_filters as F
from gatejax.geometry import fisheye

canny_jit = jax.jit(F.canny, static_argnames=("low", "high", "blur_sigma", "hysteresis_steps"))


@pytest.fixture(scope="module")
def images():
    """Four rendered 160x120 scenes (uint8 RGB), one per label."""
    geo = synthetic.Geometry(fisheye.authors_camera((160, 120)), 1)
    return np.stack([synthetic.render_sample(i, 11, label, geo)[0]
                     for i, label in enumerate(("single", "multiple", "close", "far"))])


def cv_grey(images_u8):
    """OpenCV's uint8 grey of each RGB image."""
    return np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images_u8])


def cv_grey_float(images_u8):
    return np.stack([cv2.cvtColor(im.astype(np.float32) / 255, cv2.COLOR_RGB2GRAY) for im in images_u8])


def f1(pred: np.ndarray, ref: np.ndarray) -> float:
    tp = np.sum(pred & ref)
    return 2 * tp / (pred.sum() + ref.sum())


def test_shapes_channels_and_names(images):
    x = images.astype(np.float32) / 255
    for name in F.NAMES:
        out = np.asarray(F.apply(name, x))
        assert out.shape == (4, 120, 160, F.channels(name)) and out.dtype == np.float32, name
        np.testing.assert_allclose(np.asarray(F.apply(name, images)), out, atol=1e-6)  # uint8 in: the same
    np.testing.assert_array_equal(np.asarray(F.apply("none", x)), x)
    with pytest.raises(ValueError, match="unknown input filter 'sepia'"):
        F.channels("sepia")
    with pytest.raises(ValueError, match="choose from none, pencil, sobel, canny"):
        F.apply("sepia", x)


def test_grey_and_dilation_are_opencvs(images):
    np.testing.assert_allclose(np.asarray(F.grey(images)), cv_grey_float(images), atol=2e-6)
    np.testing.assert_array_equal(F.ELLIPSE_5, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    g = cv_grey_float(images)
    want = np.stack([cv2.dilate(im, F.ELLIPSE_5) for im in g])
    np.testing.assert_array_equal(np.asarray(F.dilate(jnp.asarray(g))), want)


def test_pencil_is_grey_over_its_dilation(images):
    g = cv_grey_float(images)
    d = np.stack([cv2.dilate(im, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))) for im in g])
    with np.errstate(invalid="ignore", divide="ignore"):
        want = np.where(d > 0, g / d, 1.0)
    got = np.asarray(F.apply("pencil", images))[..., 0]
    np.testing.assert_allclose(got, want, atol=2e-6)
    assert got.min() >= 0 and got.max() <= 1 and (got == 1).mean() > 0.04  # local maxima are white
    black = np.zeros((1, 12, 12, 3), np.uint8)
    np.testing.assert_array_equal(np.asarray(F.apply("pencil", black)), 1.0)  # PencilNet's 0 / 0 -> 255


def pencilnet_uint8(rgb: np.ndarray) -> np.ndarray:
    """PencilNet's ``PencilFilter.apply`` (training/pencil_filter.py) on one RGB image, its grey
    channel: BGR -> grey, dilate with the 5x5 ellipse, grey * 255 / dilated truncated, 0/0 -> 255."""
    grey = cv2.cvtColor(rgb[..., ::-1].copy(), cv2.COLOR_BGR2GRAY)
    dilated = cv2.dilate(grey, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5), (2, 2)))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = (grey.astype(np.uint32) * 255) / dilated
    return np.where(np.isnan(ratio), 255, ratio).astype(np.uint8)


def test_pencil_agrees_with_pencilnets_uint8_filter(images):
    """PencilNet rounds the grey image to 8 bits before the ratio and truncates the result: the
    float filter is within 3.5 levels of it everywhere (measured: at most 3.1, 98.7 % within 2,
    mean 0.61)."""
    theirs = np.stack([pencilnet_uint8(im) for im in images]).astype(np.float64)
    ours = 255 * np.asarray(F.apply("pencil", images), np.float64)[..., 0]
    diff = np.abs(ours - theirs)
    assert diff.max() < 3.5 and (diff <= 2).mean() > 0.98 and diff.mean() < 0.7


def test_pencil_ignores_a_gain_that_does_not_clip(images):
    x = images.astype(np.float32) / 255
    for gain in (0.3, 0.7):
        np.testing.assert_allclose(np.asarray(F.apply("pencil", x * gain)), np.asarray(F.apply("pencil", x)),
                                   atol=2e-5)
        assert np.abs(np.asarray(F.apply("sobel", x * gain)) - np.asarray(F.apply("sobel", x)) * gain).max() < 1e-5


def test_sobel_is_cv2_sobel(images):
    g = cv_grey_float(images)
    got = np.asarray(F.apply("sobel", images))
    for k, (dx, dy) in enumerate(((1, 0), (0, 1))):
        want = np.stack([cv2.Sobel(im, cv2.CV_32F, dx, dy, ksize=3) for im in g]) / 4
        np.testing.assert_allclose(got[..., k], want, atol=2e-6)
    assert np.abs(got).max() <= 1.0


def test_gaussian_blur_is_cv2s(images):
    g = cv_grey_float(images)
    for sigma in (0.8, 1.5):
        k = len(F.gaussian_kernel(sigma))
        want = np.stack([cv2.GaussianBlur(im, (k, k), sigma) for im in g])
        np.testing.assert_allclose(np.asarray(F.gaussian_blur(jnp.asarray(g), sigma)), want, atol=2e-6)


def test_canny_on_an_exact_grey_image_is_cv2_canny(images):
    """Where the grey image is exact (R = G = B = OpenCV's uint8 grey) the edge maps are OpenCV's,
    pixel for pixel, once hysteresis has converged (64 steps do on these images)."""
    g = cv_grey(images)
    rgb = np.repeat(g[..., None], 3, -1)
    ref = np.stack([cv2.Canny(im, 100, 200) for im in g]) > 0
    assert ref.mean() > 0.05  # the images have edges
    converged = np.asarray(F.apply("canny", rgb))[..., 0] > 0
    np.testing.assert_array_equal(converged, ref)
    few = np.asarray(canny_jit(rgb, hysteresis_steps=8))[..., 0] > 0
    assert f1(few, ref) < 0.99 and not (few & ~ref).any()  # 8 steps: not converged, a subset


def test_canny_agrees_with_cv2_canny_at_pencilnets_thresholds(images):
    """On colour images (a float grey against OpenCV's rounded one), with and without a blur:
    F1 >= 0.95 on the edge pixels (measured 0.972 and 0.980)."""
    ours = np.asarray(F.apply("canny", images))[..., 0] > 0
    ref = np.stack([cv2.Canny(im, 100, 200) for im in cv_grey(images)]) > 0
    assert f1(ours, ref) >= 0.95
    sigma = 1.0
    k = len(F.gaussian_kernel(sigma))
    blurred = np.asarray(canny_jit(images, blur_sigma=sigma))[..., 0] > 0
    ref_blur = np.stack([cv2.Canny(cv2.GaussianBlur(im, (k, k), sigma), 100, 200) for im in cv_grey(images)]) > 0
    assert f1(blurred, ref_blur) >= 0.95
    assert blurred.sum() < 0.7 * ours.sum()  # the blur removes texture edges


def test_hysteresis_grows_a_chain_one_pixel_per_step():
    """A seed at one end of an 8-connected chain of candidates (a line with a diagonal kink) and a
    separate candidate: each step adds the next pixel; what no chain reaches stays out."""
    cand = np.zeros((1, 8, 30), bool)
    cand[0, 2, :15] = True
    cand[0, 3, 15:25] = True  # diagonal step at column 15
    cand[0, 6, 28] = True  # unconnected
    seeds = np.zeros_like(cand)
    seeds[0, 2, 0] = True
    grown = [int(np.asarray(F.hysteresis(jnp.asarray(seeds), jnp.asarray(cand), s)).sum()) for s in (0, 1, 7, 100)]
    assert grown == [1, 2, 8, 25]


def test_pencil_differentiates_canny_checks_its_thresholds(images):
    """(Sobel is linear: its gradient is its transpose.)"""
    x = jnp.asarray(images[:1, :24, :32], jnp.float32) / 255
    grad = jax.jit(jax.grad(lambda v: jnp.sum(F.pencil(v))))(x)
    assert grad.shape == x.shape and bool(jnp.all(jnp.isfinite(grad))) and float(jnp.abs(grad).sum()) > 0
    with pytest.raises(ValueError, match="low <= high"):
        F.canny(x, low=0.5, high=0.2)
