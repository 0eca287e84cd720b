"""The paper's leaky decoder, only to measure how much of the paper's figures it explains.

    python -m experiments.run --config=experiments/configs/leaky_decoder.py:cpu/uniform_prism --workdir=runs/cpu/uniform_prism/leaky_decoder

The model of the base config with the paper's public decoder: every frame, predicted ones
included, is max-unpooled with the encoder's pooling indices of the ground-truth frame
at the same step (BUILD_NOTES.md, "The paper's errata"). A prediction then sees the frame it predicts; its
figures are not predictions, and every table row of this config is marked so.
"""

from experiments.configs import methods


def get_config(base: str = ""):
    """Returns the leaky-decoder config over ``experiments/configs/<base>.py``."""
    config = methods.base_config(base)
    config.model.decoder_kind = "mirror"
    config.model.unpool_with_ground_truth_indices = True
    return config
