"""GateNet in Keras 3 on TensorFlow (the authors' framework) for ``benchmarks.train_speed``.

Same network, loss and optimizer as ``benchmarks._peers_torch`` (and ``gatejax``): Keras
BatchNormalization(momentum=0.997, epsilon=1e-5), ``l2(2e-4)`` kernel and bias regularisers
(coupled L2), Adam(1e-3). The train step is ``model.train_on_batch`` after
``compile(jit_compile=...)``: ``False`` is TensorFlow's graph executor with oneDNN kernels
(the authors' setting), ``True`` is TensorFlow's own XLA. Inference is the model called
inside a ``tf.function``.
"""

from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import tensorflow as tf  # noqa: E402
import keras  # noqa: E402

FILTERS = (16, 32, 16, 16, 16, 16)
LAMBDAS = dict(coord=5.0, obj=5.0, noobj=0.5, dist=5.0, ori=5.0)


def build(grid=(3, 4), image_size=(160, 120)):
    w, h = image_size
    reg = keras.regularizers.l2(2e-4)
    inp = keras.Input((h, w, 3), dtype="uint8")
    x = keras.layers.Rescaling(1.0 / 255.0)(inp)
    for i, f in enumerate(FILTERS):
        x = keras.layers.Conv2D(f, 3, padding="same", kernel_initializer="he_normal",
                                kernel_regularizer=reg, bias_regularizer=reg)(x)
        x = keras.layers.BatchNormalization(momentum=0.997, epsilon=1e-5)(x)
        x = keras.layers.ReLU()(x)
        if i < len(FILTERS) - 1:
            x = keras.layers.MaxPooling2D(2)(x)
    x = keras.layers.Flatten()(x)
    x = keras.layers.Dense(grid[0] * grid[1] * 5, kernel_initializer="he_normal",
                           kernel_regularizer=reg, bias_regularizer=reg)(x)
    x = keras.layers.Reshape((grid[0], grid[1], 5))(x)
    return keras.Model(inp, x)


def loss_fn(target, pred):
    obj = target[..., 0]
    sq = tf.square(pred - target)
    per_cell = (
        LAMBDAS["coord"] * obj * (sq[..., 1] + sq[..., 2])
        + LAMBDAS["dist"] * obj * sq[..., 3]
        + LAMBDAS["ori"] * obj * sq[..., 4]
        + LAMBDAS["obj"] * obj * sq[..., 0]
        + LAMBDAS["noobj"] * (1 - obj) * sq[..., 0]
    )
    # one value per sample (sum over cells); Keras averages it over the batch
    return tf.reduce_sum(per_cell, axis=(1, 2))


class Runner:
    """``train_step(batch, target)`` (uses ``batch['images']``), ``infer(images_u8) -> np.ndarray`` for the benchmark."""

    def __init__(self, grid=(3, 4), image_size=(160, 120), jit_compile=False):
        keras.utils.set_random_seed(0)
        self.name = "keras-xla" if jit_compile else "keras"
        self.model = build(grid, image_size)
        self.model.compile(
            optimizer=keras.optimizers.Adam(1e-3, beta_1=0.9, beta_2=0.999, epsilon=1e-8),
            loss=loss_fn,
            jit_compile=jit_compile,
        )
        self._infer = tf.function(lambda x: self.model(x, training=False), jit_compile=jit_compile)
        self.version = f"tf {tf.__version__} keras {keras.__version__} jit_compile={jit_compile}"

    def train_step(self, batch, target):
        images = batch["images"]
        return float(self.model.train_on_batch(images, target))

    def infer(self, images):
        return self._infer(tf.constant(images)).numpy()
