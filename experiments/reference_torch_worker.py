"""The paper's PyTorch train step, timed: the torch side of `experiments.benchmark_reference`.

    TORCH_PYTHON experiments/reference_torch_worker.py --reference=CHECKOUT --threads=N

Runs under the interpreter of a separate environment that has a CPU build of torch (and
numpy, matplotlib, pandas, plotly, tensorboard, which the paper's modules import at the
top); it imports nothing from so3jax. It builds the model, optimiser, scheduler and loss
as the paper's ``scripts/train_devs_v2.py`` does (its ``get_args`` defaults, its
``DEVS_SO3`` with ``EncoderNetSO3(obs_len=1)``, ``DecoderNetSO3(in_channels=6)``,
``init_weights``, Adam with the ``moi`` parameter groups, ``ExponentialLR``,
``devs_loss_plus_energy``) and times ``train_epoch``'s body: forward, loss,
``zero_grad``, ``backward``, ``clip_grad_value_``, ``optimizer.step``, ``lr_scheduler.step``.

The checkout is used as fetched, never edited. Its modules do not import as shipped, so
`install_import_shim` does the smallest thing that lets them:

- ``utils/physics_utils.py`` imports ``integrate_trajectory`` from ``utils.integrator_utils``;
  the file is ``utils/integration_utils.py``, and it imports ``utils.physics_utils`` back
  (a circular import) and defines no ``integrate_trajectory``. A stand-in module
  ``utils.integrator_utils`` is put in ``sys.modules`` whose ``integrate_trajectory``
  raises if called: only ``generate_groundtruth`` (dataset generation) calls it.
- ``torchvision`` is imported by the training script but never used by the step; the
  PyPI torchvision does not load beside a CPU build of torch, so when it is not
  installed an empty stand-in module takes its place.

Protocol: one JSON object a line on stdin, one reply a line on the original stdout
(anything the paper's code prints goes to stderr):
``{"op": "setup", "name", "windows": path.npy (B, tau, H, W, 3) float32, "warmup"}``
builds a fresh model for that batch and runs the warm-up steps;
``{"op": "time", "name", "steps"}`` replies ``{"seconds": [...]}``, one wall time a step;
``{"op": "layer", "name", "repeats"}`` times one convolution alone (`ConvLayerTimer`; the
first request of a name also carries ``transposed, cin, cout, side, images, input_grad,
seed`` and builds it) and replies ``{"forward": [...], "backward": [...]}``;
``{"op": "exit"}``.
"""

import argparse
import json
import os
import sys
import time
import types


def install_import_shim() -> list[str]:
    """Lets the paper's modules import as shipped; returns a line per stand-in used."""
    used = []
    stand_in = types.ModuleType("utils.integrator_utils")

    def integrate_trajectory(*args, **kwargs):
        raise NotImplementedError("the benchmark's stand-in for utils.integrator_utils (datagen only)")

    stand_in.integrate_trajectory = integrate_trajectory
    sys.modules["utils.integrator_utils"] = stand_in
    used.append("utils.integrator_utils: stand-in (the file is integration_utils.py, which imports physics_utils back)")
    try:
        import torchvision  # noqa: F401
    except ImportError:
        empty = types.ModuleType("torchvision")
        empty.datasets, empty.transforms = types.ModuleType("torchvision.datasets"), types.ModuleType("t.transforms")
        sys.modules["torchvision"] = empty
        used.append("torchvision: empty stand-in (not installed; the train step never uses it)")
    return used


class PaperTrainStep:
    """The paper's model, optimiser and one ``train_epoch`` iteration on a fixed batch."""

    def __init__(self, script, windows, seed: int = 0):
        import torch

        batch, seq_len = windows.shape[:2]
        argv, sys.argv = sys.argv, ["train_devs_v2.py", "--batch_size", str(batch), "--seq_len", str(seq_len)]
        try:
            self.args = script.get_args()
        finally:
            sys.argv = argv
        torch.manual_seed(seed)
        self.args.device = torch.device("cpu")
        encoder = script.EncoderNetSO3(obs_len=self.args.obs_len)
        decoder = script.DecoderNetSO3(in_channels=6)
        self.model = script.DEVS_SO3(device=self.args.device, encoder=encoder, decoder=decoder)
        self.model.apply(script.init_weights)
        args, model = self.args, self.model
        self.optimizer = torch.optim.Adam(
            params=[
                {"params": model.parameters()},
                {"params": model.moi_diag, "lr": args.lr_dyn, "weight_decay": args.wd},
                {"params": model.moi_off_diag, "lr": args.lr_dyn, "weight_decay": args.wd},
            ],
            lr=args.lr_ae,
            weight_decay=args.wd,
        )
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer=self.optimizer, gamma=0.01 ** (4e-5))
        self.loss_fn = script.devs_loss_plus_energy
        # The paper's data are (N, T, C, W, H): channels before the image axes.
        self.x = torch.from_numpy(windows).permute(0, 1, 4, 2, 3).contiguous()
        self.model.train()

    def step(self) -> float:
        """One iteration of ``train_epoch``'s loop body; returns the total loss."""
        import torch

        args, model, x = self.args, self.model, self.x
        xhat_recon, xhat_pred, z_enc, z_pred, pi_enc, pi_pred = model(x.float(), seq_len=args.seq_len, dt=args.dt)
        loss, *_ = self.loss_fn(
            x=x.float(), xhat_recon=xhat_recon.float(), xhat_pred=xhat_pred.float(), z_pred=z_pred.float(),
            z_enc=z_enc.float(), pi_enc=pi_enc.float(), pi_pred=pi_pred.float(), model=model, seed=args.seed,
            gamma=args.gamma,
        )  # fmt: skip
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_value_(model.parameters(), clip_value=1.0)
        self.optimizer.step()
        self.scheduler.step()
        return float(loss.detach())


class ConvLayerTimer:
    """One of the paper's convolutions alone (``Conv2d``, or a stride-1 ``ConvTranspose2d``) on random tensors.

    The forward is ``torch.nn.functional.conv2d`` / ``conv_transpose2d`` under ``no_grad``;
    the backward is ``torch.ops.aten.convolution_backward``, the op autograd calls for
    these layers, asked for the kernel and bias gradients and, with ``input_grad``, the
    input's.
    """

    def __init__(self, request: dict):
        import torch

        generator = torch.Generator().manual_seed(request["seed"])
        cin, cout, side, images = request["cin"], request["cout"], request["side"], request["images"]
        self.transposed, self.cout = request["transposed"], cout
        self.mask = [request["input_grad"], True, True]
        self.x = torch.randn(images, cin, side, side, generator=generator)
        weight_shape = (cin, cout, 3, 3) if self.transposed else (cout, cin, 3, 3)
        self.weight = torch.randn(*weight_shape, generator=generator)
        self.bias = torch.randn(cout, generator=generator)
        out_side = side + 2 if self.transposed else side - 2
        self.dy = torch.randn(images, cout, out_side, out_side, generator=generator)

    def forward(self):
        import torch

        with torch.no_grad():
            op = torch.nn.functional.conv_transpose2d if self.transposed else torch.nn.functional.conv2d
            return op(self.x, self.weight, self.bias)

    def backward(self):
        import torch

        return torch.ops.aten.convolution_backward(
            self.dy, self.x, self.weight, [self.cout], [1, 1], [0, 0], [1, 1], self.transposed, [0, 0], 1, self.mask
        )

    def time(self, repeats: int) -> dict:
        """``{"forward": [...], "backward": [...]}``: wall seconds, ``repeats`` calls each."""
        seconds = {"forward": [], "backward": []}
        for part, call in (("forward", self.forward), ("backward", self.backward)):
            for _ in range(repeats):
                start = time.perf_counter()
                call()
                seconds[part].append(time.perf_counter() - start)
        return seconds


def main():
    """Serves the JSON-lines protocol of the module docstring."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--reference", required=True, help="checkout of the paper's public code")
    parser.add_argument("--threads", type=int, required=True, help="torch intra-op threads")
    flags = parser.parse_args()
    replies = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # the paper's prints go to stderr, the protocol keeps stdout

    import numpy as np
    import torch

    torch.set_num_threads(flags.threads)
    sys.path.insert(0, os.path.abspath(flags.reference))
    shims = install_import_shim()
    sys.path.insert(0, os.path.join(os.path.abspath(flags.reference), "scripts"))
    import train_devs_v2 as script

    replies.write(json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads(), "shims": shims}) + "\n")
    steps, layers = {}, {}
    for line in sys.stdin:
        request = json.loads(line)
        if request["op"] == "exit":
            break
        if request["op"] == "setup":
            windows = np.load(request["windows"])
            steps[request["name"]] = step = PaperTrainStep(script, windows)
            losses = [step.step() for _ in range(request.get("warmup", 2))]
            replies.write(json.dumps({"losses": losses}) + "\n")
        elif request["op"] == "time":
            step, seconds = steps[request["name"]], []
            for _ in range(request["steps"]):
                start = time.perf_counter()
                step.step()
                seconds.append(time.perf_counter() - start)
            replies.write(json.dumps({"seconds": seconds}) + "\n")
        elif request["op"] == "layer":
            if request["name"] not in layers:
                layers[request["name"]] = ConvLayerTimer(request)
                layers[request["name"]].time(1)
            replies.write(json.dumps(layers[request["name"]].time(request["repeats"])) + "\n")


if __name__ == "__main__":
    main()
