"""The variant syntax of experiments.benchmark_variants: a bad field is named before any child starts."""

import pytest
from absl import app

from experiments import benchmark_variants


def test_parse_variant_reads_fields_and_environment_pairs():
    variant = benchmark_variants.parse_variant("plain; chunk=0; env=GLIBC_TUNABLES= SO3JAX_NO_HUGE_PAGES=1")
    assert variant == {"label": "plain", "chunk": "0", "env": "GLIBC_TUNABLES= SO3JAX_NO_HUGE_PAGES=1"}
    assert benchmark_variants.parse_variant("")["label"] == "unnamed"
    assert benchmark_variants.parse_variant("wide;decoder_hidden=256, 512")["decoder_hidden"] == [256, 512]
    assert benchmark_variants.parse_variant("fine-tune;config=pose:nu_cube")["config"] == "pose:nu_cube"
    assert benchmark_variants.load_config("pose:nu_cube").dataset.generation.preset == "nu_cube"


def test_the_training_spec_takes_the_decoder_widths():
    from experiments.train_step_timing import training_spec
    from so3jax import networks

    assert training_spec().decoder_hidden == networks.PAPER_DECODER_HIDDEN
    assert training_spec(decoder_hidden=(256, 512)).decoder_hidden == (256, 512)


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("a;threads=2", "'threads=2'"),
        ("a;chunk", "'chunk'"),
        ("a;env=NOVALUE", "'NOVALUE'"),
        ("a;decoder_hidden=256", "decoder_hidden='256' is not two positive widths"),
        ("a;decoder_hidden=256,x", "decoder_hidden='256,x'"),
        ("a;decoder_hidden=0,512", "decoder_hidden='0,512'"),
        ("a;config=no_such_config", "config='no_such_config': no experiments/configs/no_such_config.py"),
    ],
)
def test_parse_variant_names_the_bad_field(text, named):
    with pytest.raises(app.UsageError, match=named):
        benchmark_variants.parse_variant(text)


def test_parse_shape_names_the_flag():
    assert benchmark_variants.parse_shape("32x10") == (32, 10)
    with pytest.raises(app.UsageError, match="--shape"):
        benchmark_variants.parse_shape("32x2")


def test_a_child_that_exits_is_named_by_its_variant():
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"], stdout=subprocess.PIPE, text=True)
    with pytest.raises(SystemExit, match=r"--variant 'bad flag': its child process exited \(code 3\)"):
        benchmark_variants._reply(child, {"label": "bad flag"})
    talking = subprocess.Popen(
        [sys.executable, "-c", "print('{\"seconds\": [1.5]}')"], stdout=subprocess.PIPE, text=True
    )
    assert benchmark_variants._reply(talking, {"label": "fine"}) == {"seconds": [1.5]}
    talking.wait()
