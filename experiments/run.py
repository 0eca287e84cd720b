"""Trains a model: ``python -m experiments.run --config=CONFIG --workdir=DIR``.

    python -m experiments.run --config=experiments/configs/nu_cube.py --workdir=runs/nu_cube \
        --config.training.num_steps=2000

Generates the config's dataset when it is not on disk, writes the resolved config to
``DIR/config.json``, and trains (resuming from ``DIR/checkpoints`` when present). Any
config field can be overridden with ``--config.a.b=value``; an unknown field is an
error before anything runs.

Multi-host: run the same command on every host with ``--config.distributed.enabled=True``
and either the cluster's environment (SLURM, Cloud TPU, ...) or
``--config.distributed.coordinator_address=HOST:PORT --config.distributed.num_processes=N
--config.distributed.process_id=I``; `jax.distributed.initialize` joins them and the
batch is split over every device of every host.
"""

import contextlib
import json
import pathlib

from experiments import xla_cpu

# Before jax is imported: malloc on huge pages and XLA's training flags (experiments/xla_cpu.py).
xla_cpu.prepare_process(__name__)

import jax  # noqa: E402
from absl import app, flags, logging  # noqa: E402
from ml_collections import config_flags  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from experiments.datasets import ensure_dataset  # noqa: E402
from so3jax import command_line, train  # noqa: E402
from so3jax.workdir_lock import hold_workdir  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", None, "Training config file.", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints and metrics.", required=True)


def _say(message: str) -> None:
    tqdm.write(message)  # above the progress bar, not through it


def main(argv):
    del argv
    # Orbax narrates every save at INFO; keep the terminal for the progress bar.
    logging.set_verbosity(logging.WARNING)
    command_line.quiet_orbax()
    config = _CONFIG.value
    if config is None:
        raise app.UsageError("--config is required")
    try:
        train.validate_config(config)
    except ValueError as error:  # bad input: the message is the whole story
        command_line.exit_with(error)
    if config.distributed.enabled:
        kwargs = {}
        if config.distributed.coordinator_address:
            kwargs = dict(
                coordinator_address=config.distributed.coordinator_address,
                num_processes=config.distributed.num_processes,
                process_id=config.distributed.process_id,
            )
        jax.distributed.initialize(**kwargs)
    print(f"process {jax.process_index()} of {jax.process_count()}; devices: {jax.devices()}")
    workdir = pathlib.Path(_WORKDIR.value)
    stored_config = workdir / "config.json"
    if stored_config.is_file():  # resuming: a run trained with a removed option cannot go on
        from so3jax.report import drop_removed_options

        try:
            drop_removed_options(json.loads(stored_config.read_text()), stored_config)
        except ValueError as error:
            raise app.UsageError(str(error)) from None
    is_chief = jax.process_index() == 0
    try:
        # Held before anything is written: a second run on this workdir stops here.
        with hold_workdir(workdir, notify=_say) if is_chief else contextlib.nullcontext():
            dataset_dir = ensure_dataset(config, show_progress=is_chief)
            with config.unlocked():
                config.dataset.path = str(dataset_dir)
            if is_chief:
                (workdir / "config.json").write_text(config.to_json_best_effort(indent=2) + "\n")
            train.train_and_evaluate(config, workdir, notify=_say)
    except command_line.USER_ERRORS as error:
        command_line.exit_with(error)
    report_path = workdir / "autoencoder_report.json"
    if is_chief and report_path.exists():
        for split, figures in json.loads(report_path.read_text()).items():
            print(
                f"{split}: reconstruction MSE {figures['reconstruction_mse']:.5f} +- {figures['reconstruction_mse_std']:.5f} "
                f"(mean training image: {figures['mean_image_mse']:.5f}) over {figures['num_frames']} frames"
            )
    print(
        f"checkpoints: {workdir / 'checkpoints'}\nmetrics: {workdir / 'metrics.jsonl'} (TensorBoard: {workdir / 'tensorboard'})"
    )


if __name__ == "__main__":
    app.run(main, flags_parser=command_line.parse_flags)
