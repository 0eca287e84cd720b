"""The XLA CPU flags training starts with (experiments/xla_cpu.py) leave the mathematics alone.

XLA reads its flags once a process, so the flagged side runs in a subprocess: the loss
and gradients of the training layers (custom VJPs, chunking) under the training flags
must equal those of plain XLA layers, unchunked, without the flags (this process).
"""

import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import numpy as np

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
    monkeypatch.setenv("SO3JAX_NO_MALLOPT", "1")  # this process's malloc as it is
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
    floor = 1e-6 * max(float(np.abs(leaf).max()) for leaf in leaves)
    for index, whole in enumerate(leaves):
        np.testing.assert_allclose(
            flagged[str(index)], whole, rtol=1e-3, atol=max(floor, 1e-4 * float(np.abs(whole).max()))
        )


REPOSITORY = pathlib.Path(__file__).resolve().parents[1]

_FAULTS = textwrap.dedent("""
    import ctypes, ctypes.util, resource, sys
    from experiments import xla_cpu
    told = xla_cpu.keep_freed_memory()
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    size, faults = 64 << 20, []
    for _ in range(4):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        block = libc.malloc(size)
        ctypes.memset(block, 1, size)  # touch every page, as a step writes its temporaries
        libc.free(block)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(told, *faults)
""")


def _block_faults(**env) -> tuple[bool, list[int]]:
    """Page faults of a 64 MiB malloc, written and freed four times, in a fresh process."""
    environ = {key: value for key, value in os.environ.items() if key != "SO3JAX_NO_MALLOPT"} | env
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS], capture_output=True, text=True, check=True, env=environ, cwd=REPOSITORY
    ).stdout.split()
    return out[0] == "True", [int(count) for count in out[1:]]


def test_kept_memory_serves_a_freed_block_again_without_page_faults():
    pages = (64 << 20) // os.sysconf("SC_PAGE_SIZE")
    told, faults = _block_faults()
    assert told
    # The first block faults its pages in; the later ones reuse them.
    assert faults[0] >= pages // 2 and max(faults[1:]) < pages // 100
    # glibc's default unmaps a block this large on free: every block faults afresh.
    told, faults = _block_faults(SO3JAX_NO_MALLOPT="1")
    assert not told and min(faults) >= pages // 2
