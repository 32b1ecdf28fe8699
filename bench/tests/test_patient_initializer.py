"""bench.patient_initializer's --inits: the named starts or one checkpoint file to train on from."""

import pytest

from bench.patient_initializer import parse_args


def test_inits_take_named_starts_or_one_existing_checkpoint_file(tmp_path, capsys):
    first, second = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    first.write_bytes(b"x")
    second.write_bytes(b"x")
    base = ["--ct", "ct.nii.gz", "--checkpoint-dir", str(tmp_path / "out")]
    assert parse_args(base).inits == ["cohort", "scratch"]
    assert parse_args([*base, "--inits", "cohort", str(first)]).inits == ["cohort", str(first)]
    for inits, needle in [([str(tmp_path / "missing.safetensors")], "neither cohort, scratch nor an existing"),
                          (["cohort", str(first), str(second)], "at most one checkpoint file")]:
        with pytest.raises(SystemExit) as exit_info:
            parse_args([*base, "--inits", *inits])
        assert exit_info.value.code == 2
        assert needle in capsys.readouterr().err
