"""The XLA CPU flags training starts with (experiments/xla_cpu.py) leave the mathematics alone.

XLA reads its flags once a process, so the flagged side runs in a subprocess: the loss
and gradients of the training layers (custom VJPs, chunking) under the training flags
must equal those of plain XLA layers, unchunked, without the flags (this process).
"""

import os
import platform
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from experiments import xla_cpu
from so3jax import model

_LOSS = """
def loss(params, spec, variables, frames):
    prediction, _ = model.predict_windows(spec, {"params": params, "batch_stats": variables["batch_stats"]}, frames, train=True)
    terms = model.loss_terms(frames, prediction)
    return terms["ae"] + terms["dyn"] + terms["latent_rotation"] + terms["latent_momentum"] + 0.1 * terms["energy"]
"""

_FLAGGED = (
    textwrap.dedent("""
    import sys
    from experiments import xla_cpu
    xla_cpu.add_training_flags()
    import jax, numpy as np
    from so3jax import model
    """)
    + _LOSS
    + textwrap.dedent("""
    frames = jax.random.uniform(jax.random.key(1), (2, 4, 28, 28, 3))
    spec = model.ModelSpec(frame_dt=1.0, conv_impl="matmul_vjp", pool_impl="mask_vjp", conv_chunk_size=3)
    variables = model.init_variables(spec, key=jax.random.key(0))
    value, grads = jax.jit(jax.value_and_grad(loss), static_argnums=1)(variables["params"], spec, variables, frames)
    leaves = {str(i): np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(grads))}
    np.savez(sys.argv[1], value=np.asarray(value), **leaves)
    """)
)


def test_add_training_flags_respects_the_opt_out_and_existing_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    monkeypatch.delenv("SO3JAX_NO_YNN", raising=False)
    assert xla_cpu.add_training_flags() == f"--xla_cpu_enable_fast_math=false {xla_cpu.TRAINING_FLAGS}"
    assert xla_cpu.add_training_flags() == f"--xla_cpu_enable_fast_math=false {xla_cpu.TRAINING_FLAGS}"  # once
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("SO3JAX_NO_YNN", "1")
    assert xla_cpu.add_training_flags() == ""


def test_training_flags_and_layers_give_the_plain_xla_losses_and_gradients(tmp_path):
    # The subprocess adds the training flags to this process's XLA_FLAGS (the suite's
    # backend level, tests/conftest.py), so the two differ by the training flags alone.
    env = {k: v for k, v in os.environ.items() if k != "SO3JAX_NO_YNN"}
    env["XLA_FLAGS"] = " ".join(flag for flag in env.get("XLA_FLAGS", "").split() if "ynn_fusion" not in flag)
    out = tmp_path / "flagged.npz"
    subprocess.run([sys.executable, "-c", _FLAGGED, str(out)], env=env, check=True, cwd=os.getcwd())
    flagged = np.load(out)

    namespace = {"model": model}
    exec(_LOSS, namespace)  # the same loss as the subprocess's
    frames = jax.random.uniform(jax.random.key(1), (2, 4, 28, 28, 3))
    spec = model.ModelSpec(frame_dt=1.0, conv_impl="xla", pool_impl="xla", conv_chunk_size=0)
    variables = model.init_variables(spec, key=jax.random.key(0))
    value, grads = jax.jit(jax.value_and_grad(namespace["loss"]), static_argnums=1)(
        variables["params"], spec, variables, frames
    )
    np.testing.assert_allclose(flagged["value"], value, rtol=1e-5)
    leaves = jax.tree.leaves(grads)
    # As in test_model's chunking test: biases before a batch norm have a zero gradient in
    # exact arithmetic, so each leaf's tolerance has a floor set by the whole gradient.
    # Against a float64 run of the plain layers, the flagged float32 gradients are off by up
    # to 1.5e-4 of a leaf's largest entry (the encoder's, whose gradient comes back through
    # the decoder, the rollout and the latent terms: its first blocks' biases; measured on a
    # CPU with AVX-512, where the YNN kernels sum in another order), the plain float32 ones by
    # up to 3e-5: rounding, not a term left out, which would move a leaf by its own size.
    floor = 1e-6 * max(float(np.abs(leaf).max()) for leaf in leaves)
    for index, whole in enumerate(leaves):
        np.testing.assert_allclose(
            flagged[str(index)], whole, rtol=1e-3, atol=max(floor, 3e-4 * float(np.abs(whole).max()))
        )


def test_huge_page_tunables_add_the_tunable_once_and_keep_the_users():
    assert xla_cpu.huge_page_tunables("") == "glibc.malloc.hugetlb=1"
    assert xla_cpu.huge_page_tunables("glibc.malloc.arena_max=2") == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert xla_cpu.huge_page_tunables("glibc.malloc.hugetlb=0") == "glibc.malloc.hugetlb=0"  # the user's choice


# Prints the environment the running program image started with (/proc/self/environ: a
# change to os.environ without a re-exec does not show there) and the command's argument.
# glibc parses GLIBC_TUNABLES in place, its ':' separators turned into NULs: put back.
_STARTED_TUNABLES = """
started = open("/proc/self/environ", "rb").read().replace(b"\\0glibc.", b":glibc.").split(b"\\0")
tunables = [entry.decode() for entry in started if entry.startswith(b"GLIBC_TUNABLES=")]
"""
_RESTART = (
    """
import sys
from experiments import xla_cpu
xla_cpu.restart_with_huge_pages()
"""
    + _STARTED_TUNABLES
    + """
print(tunables, sys.argv[1:])
"""
)


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc only")
@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        ({}, ["GLIBC_TUNABLES=glibc.malloc.hugetlb=1"]),
        (
            {"GLIBC_TUNABLES": "glibc.malloc.arena_max=4"},
            ["GLIBC_TUNABLES=glibc.malloc.arena_max=4:glibc.malloc.hugetlb=1"],
        ),
        ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, ["GLIBC_TUNABLES=glibc.malloc.hugetlb=1"]),
        ({"SO3JAX_NO_HUGE_PAGES": "1"}, []),
    ],
)
def test_restart_with_huge_pages_re_executes_once_with_the_same_command_line(extra, expected):
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "SO3JAX_NO_HUGE_PAGES")}
    env.update(extra)
    result = subprocess.run(
        [sys.executable, "-c", _RESTART, "--an-argument"], env=env, cwd=os.getcwd(), capture_output=True, text=True,
        check=True,
    )  # fmt: skip
    assert result.stdout.splitlines() == [f"{expected!r} ['--an-argument']"]  # one process printed, argv kept


_PREPARE = (
    """
import os, sys
from experiments import xla_cpu
xla_cpu.prepare_process(sys.argv[1])
"""
    + _STARTED_TUNABLES
    + """
print(tunables, xla_cpu.YNN_FLAG in os.environ["XLA_FLAGS"])
"""
)


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc only")
@pytest.mark.parametrize(
    ("module_name", "expected"), [("__main__", ["GLIBC_TUNABLES=glibc.malloc.hugetlb=1"]), ("experiments.run", [])]
)
def test_prepare_process_restarts_only_as_main_and_adds_the_training_flags_either_way(module_name, expected):
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "SO3JAX_NO_HUGE_PAGES", "SO3JAX_NO_YNN")}
    env["XLA_FLAGS"] = ""
    result = subprocess.run(
        [sys.executable, "-c", _PREPARE, module_name], env=env, cwd=os.getcwd(), capture_output=True, text=True,
        check=True,
    )  # fmt: skip
    assert result.stdout.splitlines() == [f"{expected!r} True"]
