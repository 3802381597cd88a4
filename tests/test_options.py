"""Options several subcommands share are range-checked in one sentence, exit 2 (model/options.py)."""
import pytest

from bodyformer.model.errors import UserError
from bodyformer.model.options import SEED_MAX, check_positive_seconds, check_seed
from bodyformer.realtime.cli import _add_module_arguments, build_parser, main

# every subcommand with a seed option, with what it needs besides
SEEDED = [
    (["synth", "x.wav", "-o", "x.bvh"], "--seed"),
    (["live", "--input", "x.wav"], "--seed"),
    (["eval", "--data", "nowhere"], "--condition-seed"),
    (["train", "--data", "nowhere", "--out", "nowhere"], "--seed"),
    (["corpus", "build", "--mocap", "nowhere", "--out", "nowhere"], "--seed"),
    (["corpus", "keywords", "--corpus", "nowhere", "--out", "nowhere"], "--seed"),
]


def _parse(argv):
    parser = build_parser()
    _add_module_arguments(parser, argv)
    return parser.parse_args(argv)


@pytest.mark.parametrize("argv, flag", SEEDED)
@pytest.mark.parametrize("seed", [str(2**64), "-1", str(10**30)])
def test_a_seed_no_generator_takes_is_one_sentence_before_anything_starts(argv, flag, seed, capsys):
    assert main([*argv, flag, seed]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"bodyformer: error: {flag} must be a whole number from 0 to {SEED_MAX} (2^64 - 1), got {seed}"


@pytest.mark.parametrize("argv, flag", SEEDED)
def test_every_seed_torch_and_numpy_take_is_accepted(argv, flag):
    import numpy as np
    import torch

    for seed in (0, 1, SEED_MAX):
        args = _parse([*argv, flag, str(seed)])
        assert getattr(args, flag[2:].replace("-", "_")) == seed
        torch.Generator().manual_seed(seed)            # what the subcommands do with it
        np.random.default_rng([seed, 9])


def test_the_checks_themselves():
    assert check_seed(SEED_MAX) == SEED_MAX and check_positive_seconds("2.5", "--duration-s") == 2.5
    for bad in ("nan", "inf", "-inf", "0", "-3"):
        with pytest.raises(UserError, match="--duration-s must be a positive number of seconds"):
            check_positive_seconds(bad, "--duration-s")
    with pytest.raises(UserError, match="--condition-seed must be"):
        check_seed(-5, "--condition-seed")


def test_a_duration_that_is_not_a_number_stays_argparses_error(capsys):
    with pytest.raises(SystemExit) as exc:
        _parse(["live", "--duration-s", "soon"])
    assert exc.value.code == 2 and "argument --duration-s: invalid seconds value: 'soon'" in capsys.readouterr().err
    assert _parse(["live", "--duration-s", "1.5"]).duration_s == 1.5
    assert _parse(["live"]).duration_s is None
