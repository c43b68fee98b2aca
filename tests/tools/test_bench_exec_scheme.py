import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

from bench_exec_scheme import parse_scheme  # noqa: E402


def test_keypose_schemes_carry_executor_fields():
    assert parse_scheme("kp") == {"action": "keypose", "temporal_ensemble": False, "steps_per_chunk": 1,
                                  "executor": {}}
    scheme = parse_scheme("kp:refine_held=3,refine_pos_tolerance=0.0005")
    assert scheme["executor"] == {"refine_held": 3, "refine_pos_tolerance": 0.0005}
    assert isinstance(scheme["executor"]["refine_held"], int)
    assert parse_scheme("rh:4") == {"temporal_ensemble": False, "steps_per_chunk": 4}


@pytest.mark.parametrize("text, match", [("kp:refine=3", "not an executor field"),
                                         ("kp:refine_held=-1", "must be 0 or more"),
                                         ("kp:refine_held=x", "is not ens")])
def test_bad_keypose_schemes_are_refused_by_name(text, match):
    with pytest.raises(SystemExit, match=match):
        parse_scheme(text)
