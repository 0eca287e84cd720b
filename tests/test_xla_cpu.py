"""The XLA CPU flags training starts with (experiments/xla_cpu.py) leave the mathematics alone.

XLA reads its flags once a process, so the flagged side runs in a subprocess: the loss
and gradients of the training layers (custom VJPs, chunking) under the training flags
must equal those of plain XLA layers, unchunked, without the flags (this process).
"""

import os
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
