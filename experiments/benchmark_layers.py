"""Times forward+backward of the model's conv stacks for each `so3jax.layers` implementation.

    python -m experiments.benchmark_layers [--batch=256] [--repeats=10] [--alternations=2] [--xla_flag_variants=both]

Stacks (the conv part of the networks; dense and batch-norm layers cost the same for every
implementation and are left out):
- encoder: 28x28x3 -> conv 16 -> conv 16 -> pool -> conv 32 -> conv 32 -> pool -> 4x4x32;
- decoder "full" (the paper's mirror): 4x4x32 -> up -> 8 -> convT 32 -> convT 16 -> 12 -> up
  -> 24 -> convT 16 -> convT 3 -> 28x28x3, each stride-1 transposed conv written either as
  `lax.conv_transpose` (what `nn.ConvTranspose` runs) or as conv2d(padding="FULL");
- decoder "same": 7x7x32 -> up -> 14 -> conv 32 -> conv 16 -> up -> 28 -> conv 16 -> conv 3,
  SAME 3x3 convs, the upsample + SAME alternative.
ELU between layers, sigmoid at the decoder's end. Each variant is the jitted gradient of
`sum(output * cotangent)` w.r.t. the kernels and biases, warmed up, then timed in rounds
that visit every variant once (so load on a shared machine hits them all alike); images/s
is batch / median time. The figure `GFLOP/s` counts the convolutions' multiply-adds x 2 x 3
(forward, input gradient, kernel gradient), next to the machine's float32 matmul rate.

XLA reads XLA_FLAGS once, when the backend starts, so the parent process runs one child per
flag setting (`--xla_flag_variants=both`: none and `--xla_cpu_experimental_ynn_fusion_type=dot`)
and prints their tables side by side. The children alternate (none, ynn, none, ynn, ...,
`--alternations` times each) and their rounds are pooled, so a change of machine load hits
both settings. The ratios within one setting compare variants timed in the same rounds and
are the most reliable figures on a shared machine. Not a test: figures go to BUILD_NOTES.md.
"""

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from jax import lax

from so3jax import layers

_BATCH = flags.DEFINE_integer("batch", 256, "images per forward+backward pass")
_REPEATS = flags.DEFINE_integer("repeats", 10, "timed rounds per child process; the median is reported")
_ALTERNATIONS = flags.DEFINE_integer("alternations", 2, "child processes per XLA_FLAGS setting, run alternately")
_VARIANTS = flags.DEFINE_enum("xla_flag_variants", "both", ["both", "none", "ynn"], "XLA_FLAGS settings to run")
_WORKER = flags.DEFINE_bool("worker", False, "internal: time in this process and print JSON")

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type=dot"
ENCODER = [(3, 16), (16, 16), "pool", (16, 32), (32, 32), "pool"]
# Both decoders: the "full" one from 4x4 (convs grow 8->10->12, 24->26->28), the "same" one from 7x7.
DECODER = ["up", (32, 32), (32, 16), "up", (16, 16), (16, 3)]


def _conv_transpose(x, kernel, bias):
    # nn.ConvTranspose(padding="VALID")'s lowering, the reference the FULL convs replace.
    return lax.conv_transpose(x, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")) + bias


def make_stack(layout: list, conv: Callable, pool_impl: str, final: Callable) -> Callable:
    """The function `(params, x) -> y` of a conv stack, `params` a list of (kernel, bias)."""

    def stack(params, x):
        convs = iter(params)
        for i, layer in enumerate(layout):
            if layer == "pool":
                x = layers.max_pool_2x2(x, impl=pool_impl)
            elif layer == "up":
                x = layers.upsample_nearest_2x(x)
            else:
                x = conv(x, *next(convs))
                x = final(x) if i == len(layout) - 1 else jax.nn.elu(x)
        return x

    return stack


def stack_flops(layout: list, size: int, pad: int) -> float:
    """Forward multiply-adds x 2 of one image through the stack's convolutions."""
    flops = 0.0
    for layer in layout:
        if layer == "pool":
            size //= 2
        elif layer == "up":
            size *= 2
        else:
            size += 2 * pad - 2
            flops += 2.0 * size * size * 9 * layer[0] * layer[1]
    return flops


def variants() -> dict[str, tuple[list, Callable, str, Callable, int, int]]:
    """name -> (layout, conv, pool impl, final activation, input size, conv padding)."""
    result = {}
    for conv_impl in ["xla", "matmul_vjp"]:
        for pool_impl in ["xla", "mask_vjp"]:
            conv = lambda x, k, b, impl=conv_impl: layers.conv2d(x, k, b, padding="VALID", impl=impl)  # noqa: E731
            result[f"encoder conv={conv_impl} pool={pool_impl}"] = (ENCODER, conv, pool_impl, jax.nn.elu, 28, 0)
    result["decoder full conv_transpose"] = (DECODER, _conv_transpose, "xla", jax.nn.sigmoid, 4, 2)
    for conv_impl in ["xla", "matmul_vjp"]:
        for padding, size, pad in [("FULL", 4, 2), ("SAME", 7, 1)]:
            conv = lambda x, k, b, p=padding, impl=conv_impl: layers.conv2d(x, k, b, padding=p, impl=impl)  # noqa: E731
            result[f"decoder {padding.lower()} conv={conv_impl}"] = (DECODER, conv, "xla", jax.nn.sigmoid, size, pad)
    return result


MATMUL = "float32 1024^3 matmul"


def time_variants(batch: int, repeats: int) -> dict:
    """Times every variant and a 1024^3 matmul in interleaved rounds; returns the raw seconds."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((1024, 1024)), jnp.float32)
    steps, inputs, flops = {MATMUL: jax.jit(lambda a: a @ a)}, {MATMUL: (a,)}, {MATMUL: 2 * 1024.0**3}
    for name, (layout, conv, pool_impl, final, size, pad) in variants().items():
        shapes = [layer for layer in layout if isinstance(layer, tuple)]
        params = [
            (jnp.asarray(rng.standard_normal((3, 3, cin, cout)) / np.sqrt(9 * cin), jnp.float32), jnp.zeros(cout))
            for cin, cout in shapes
        ]
        x = jnp.asarray(rng.uniform(size=(batch, size, size, shapes[0][0])), jnp.float32)
        stack = make_stack(layout, conv, pool_impl, final)
        cotangent = jnp.asarray(rng.standard_normal(jax.eval_shape(stack, params, x).shape), jnp.float32)
        steps[name] = jax.jit(jax.grad(lambda p, x, stack=stack, c=cotangent: jnp.sum(stack(p, x) * c)))
        inputs[name] = (params, x)
        flops[name] = 3 * stack_flops(layout, size, pad) * batch
    for name, step in steps.items():
        for _ in range(2):
            jax.block_until_ready(step(*inputs[name]))
    times = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            start = time.perf_counter()
            jax.block_until_ready(step(*inputs[name]))
            times[name].append(time.perf_counter() - start)
    return {"jax": jax.__version__, "seconds": times, "flops": flops}


def run_worker(xla_flags: str) -> dict:
    """Runs this module as a child process with XLA_FLAGS set, returns its JSON."""
    env = {**os.environ, "XLA_FLAGS": xla_flags}
    argv = [sys.executable, "-m", "experiments.benchmark_layers", "--worker"]
    argv += [f"--batch={_BATCH.value}", f"--repeats={_REPEATS.value}"]
    out = subprocess.run(argv, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def report(results: dict[str, list[dict]]) -> None:
    """Prints images/s per variant and setting, with ratios against the plain XLA stack."""
    settings = list(results)
    seconds = {
        s: {n: sum((r["seconds"][n] for r in runs), []) for n in runs[0]["seconds"]} for s, runs in results.items()
    }
    median = {s: {n: float(np.median(t)) for n, t in by_name.items()} for s, by_name in seconds.items()}
    flops = results[settings[0]][0]["flops"]
    rounds = len(seconds[settings[0]][MATMUL])
    print(
        f"jax {results[settings[0]][0]['jax']}, batch {_BATCH.value}, median of {rounds} rounds, {os.cpu_count()} CPUs"
    )
    for s in settings:
        print(f"{MATMUL} [{s}]: {flops[MATMUL] / median[s][MATMUL] / 1e9:.1f} GFLOP/s")
    head = "".join(f"{'img/s [' + s + ']':>16s}{'x plain':>8s}{'GFLOP/s':>9s}" for s in settings)
    print(f"{'variant':36s}{head}" + ("" if len(settings) == 1 else f"{settings[1] + '/' + settings[0]:>10s}"))
    for name in median[settings[0]]:
        if name == MATMUL:
            continue
        base = "encoder conv=xla pool=xla" if name.startswith("encoder") else "decoder full conv_transpose"
        row = f"{name:36s}"
        for s in settings:
            t = median[s][name]
            row += f"{_BATCH.value / t:16.0f}{median[s][base] / t:8.2f}{flops[name] / t / 1e9:9.1f}"
        if len(settings) > 1:
            row += f"{median[settings[0]][name] / median[settings[1]][name]:10.2f}"
        print(row)
    print("'x plain': speed over the plain XLA stack of the same setting, timed in the same rounds: the encoder")
    print("with conv=xla pool=xla; every decoder against 'decoder full conv_transpose' (nn.ConvTranspose).")


def main(argv):
    del argv
    if _WORKER.value:
        print(json.dumps(time_variants(_BATCH.value, _REPEATS.value)))
        return
    inherited = os.environ.get("XLA_FLAGS", "")
    settings = {"none": inherited, "ynn": f"{inherited} {YNN_FLAG}".strip()}
    chosen = settings if _VARIANTS.value == "both" else {_VARIANTS.value: settings[_VARIANTS.value]}
    results = {name: [] for name in chosen}
    for _ in range(_ALTERNATIONS.value):
        for name, xla_flags in chosen.items():
            results[name].append(run_worker(xla_flags))
    report(results)


if __name__ == "__main__":
    app.run(main)
