"""Ways to compute each convolution of the paper's networks, timed at the training chunk's shape.

    python -m experiments.benchmark_conv_layouts [--images=80] [--repeats=9]

A benchmark, not a test: it chose `so3jax.layers`' kernel-gradient layouts
(BUILD_NOTES.md, "Train-step speed against the paper's PyTorch code"). For each of the
eight 3x3 convolutions of the encoder and mirror decoder at 28 x 28 (input side, channels,
padding), on a chunk of ``--images`` images, under `experiments.xla_cpu`'s training flags,
it times (median ms, jitted, interleaved by layer):

- forward: ``lax.conv`` (what the layers run), im2col (one product against the
  ``(pixels, 9 C_in)`` patches), and nine per-position products summed;
- kernel gradient: nine products (the ``matmul_vjp`` layout for wide layers), one
  product against the patches of x, one against the patches of dy (the two narrow-side
  layouts), and XLA's own transpose of the convolution;
- input gradient: the flipped-kernel convolution (``matmul_vjp``'s) and XLA's own.

Each alternative's largest difference from the first of its group, relative to the
largest value, is printed beside it (all compute the same sums).
"""

from experiments import xla_cpu

# Before jax is imported: malloc on huge pages and XLA's training flags (experiments/xla_cpu.py).
xla_cpu.prepare_process(__name__)

import os  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402
from jax import lax  # noqa: E402

_IMAGES = flags.DEFINE_integer("images", 80, "images a chunk (the training default on CPU)")
_REPEATS = flags.DEFINE_integer("repeats", 9, "timed calls a variant")

# (input side, C_in, C_out, padding) of the encoder's and the mirror decoder's convolutions.
LAYERS = [(28, 3, 16, 0), (26, 16, 16, 0), (12, 16, 32, 0), (10, 32, 32, 0)]
LAYERS += [(8, 32, 32, 2), (10, 32, 16, 2), (24, 16, 16, 2), (26, 16, 3, 2)]
_DN = ("NHWC", "HWIO", "NHWC")


def _shifts(a, out, pad_before=0):
    # a[:, pad_before - ... ]: the nine 3x3-shifted (out x out) views, row-major (i, j).
    return [[a[:, i : i + out, j : j + out, :] for j in range(3)] for i in range(3)]


def variants(size: int, cin: int, cout: int, pad: int) -> dict[str, dict]:
    """group -> {name: function(x, kernel, dy)} for one layer shape."""
    out = size + 2 * pad - 2
    padded = size + 2 * pad

    def conv(x, k):
        return lax.conv_general_dilated(x, k, (1, 1), ((pad, pad), (pad, pad)), dimension_numbers=_DN)

    def x_pad(x):
        return jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))

    def patches(views):
        return jnp.stack([jnp.stack(row, axis=-2) for row in views], axis=-3)

    def forward_im2col(x, k, dy):
        return (patches(_shifts(x_pad(x), out)).reshape(-1, 9 * cin) @ k.reshape(9 * cin, cout)).reshape(dy.shape)

    def forward_nine(x, k, dy):
        views = _shifts(x_pad(x), out)
        return sum(views[i][j] @ k[i, j] for i in range(3) for j in range(3))

    def kernel_nine(x, k, dy):
        views, rows = _shifts(x_pad(x), out), dy.reshape(-1, cout)
        return jnp.stack([jnp.stack([v.reshape(-1, cin).T @ rows for v in row]) for row in views])

    def kernel_x_patches(x, k, dy):
        p = patches(_shifts(x_pad(x), out)).reshape(-1, 9 * cin)
        return (p.T @ dy.reshape(-1, cout)).reshape(3, 3, cin, cout)

    def kernel_dy_patches(x, k, dy):
        dy_padded = jnp.pad(dy, ((0, 0), (2, 2), (2, 2), (0, 0)))
        views = [[dy_padded[:, 2 - i : 2 - i + padded, 2 - j : 2 - j + padded, :] for j in range(3)] for i in range(3)]
        product = x_pad(x).reshape(-1, cin).T @ patches(views).reshape(-1, 9 * cout)
        return product.reshape(cin, 3, 3, cout).transpose(1, 2, 0, 3)

    def kernel_xla(x, k, dy):
        return jax.vjp(lambda k: conv(x, k), k)[1](dy)[0]

    def input_flipped(x, k, dy):
        flipped = jnp.flip(k, (0, 1)).swapaxes(2, 3)
        return lax.conv_general_dilated(dy, flipped, (1, 1), ((2 - pad, 2 - pad),) * 2, dimension_numbers=_DN)

    def input_xla(x, k, dy):
        return jax.vjp(lambda x: conv(x, k), x)[1](dy)[0]

    return {
        "forward": {"lax.conv": lambda x, k, dy: conv(x, k), "im2col": forward_im2col, "nine": forward_nine},
        "kernel grad": {
            "nine": kernel_nine,
            "x patches": kernel_x_patches,
            "dy patches": kernel_dy_patches,
            "xla": kernel_xla,
        },  # fmt: skip
        "input grad": {"flipped conv": input_flipped, "xla": input_xla},
    }


def main(argv):
    del argv
    rng = np.random.default_rng(0)
    print(
        f"jax {jax.__version__}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, {_IMAGES.value} images, "
        f"median of {_REPEATS.value}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    for size, cin, cout, pad in LAYERS:
        out = size + 2 * pad - 2
        x = jnp.asarray(rng.uniform(size=(_IMAGES.value, size, size, cin)), jnp.float32)
        k = jnp.asarray(rng.standard_normal((3, 3, cin, cout)) / np.sqrt(9 * cin), jnp.float32)
        dy = jnp.asarray(rng.standard_normal((_IMAGES.value, out, out, cout)), jnp.float32)
        groups = variants(size, cin, cout, pad)
        compiled = {(g, n): jax.jit(f) for g, fs in groups.items() for n, f in fs.items()}
        outputs = {key: np.asarray(f(x, k, dy)) for key, f in compiled.items()}
        times = {key: [] for key in compiled}
        for _ in range(_REPEATS.value):
            for key, f in compiled.items():
                start = time.perf_counter()
                jax.block_until_ready(f(x, k, dy))
                times[key].append(time.perf_counter() - start)
        print(f"{size}x{size} {cin}->{cout}, padding {pad}:")
        for group, functions in groups.items():
            first = outputs[(group, next(iter(functions)))]
            cells = []
            for name in functions:
                diff = np.abs(outputs[(group, name)] - first).max() / np.abs(first).max()
                cells.append(f"{name} {statistics.median(times[(group, name)]) * 1e3:7.2f} ({diff:.0e})")
            print(f"  {group:12s} " + "  ".join(cells))


if __name__ == "__main__":
    app.run(main)
