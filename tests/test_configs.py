"""experiments/configs: every config loads and validates; method configs compose over a base."""

import pytest

from experiments.configs import cpu, leaky_decoder, lstm, methods, neural_ode, no_dyn
from so3jax import train


@pytest.mark.parametrize("name", [n for n in methods.BASE_CONFIGS if n != "cpu"])
def test_every_base_config_validates(name):
    train.validate_config(methods.base_config(name))


@pytest.mark.parametrize("preset", cpu.PRESETS)
def test_the_cpu_recipe_runs_on_each_dataset_and_its_methods_share_data_and_budget(preset):
    config = cpu.get_config(preset)
    train.validate_config(config)
    assert config.dataset.generation.preset == preset
    for method in (lstm, neural_ode, no_dyn):
        other = method.get_config(f"cpu/{preset}")
        train.validate_config(other)
        assert other.dataset.generation == config.dataset.generation
        assert other.training.num_steps == config.training.num_steps
        # The same images a step, whatever the window.
        assert (
            other.training.batch_size * other.training.seq_len == config.training.batch_size * config.training.seq_len
        )
    assert lstm.get_config(f"cpu/{preset}").model.dynamics == "lstm"
    assert leaky_decoder.get_config(f"cpu/{preset}").model.unpool_with_ground_truth_indices


def test_a_bad_base_or_dataset_is_named():
    with pytest.raises(ValueError, match="must be one of"):
        methods.base_config("nope")
    with pytest.raises(ValueError, match="cpu.py: the dataset after ':' must be one of"):
        methods.base_config("cpu/moon")
