"""The triple-system benchmark's resume: which finished conditions a run keeps."""

import importlib.util
import json
from pathlib import Path

import pytest

_path = Path(__file__).resolve().parents[1] / "benchmarks" / "triple_system.py"
_spec = importlib.util.spec_from_file_location("triple_system", _path)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

ARGS = {"section": "stalls", "episodes": "100", "vla": "checkpoints/psi0-vla", "seed": "20000"}


def _finished(tmp_path: Path, args: dict) -> Path:
    path = tmp_path / "stalls.json"
    row = {"success_rate": 0.9, "label": "no fault", "delay_vs_no_fault_s": 0.0}
    path.write_text(json.dumps({"args": args, "date": "then", "none": row}))
    return path


def test_only_missing_keeps_a_finished_result_made_with_the_same_settings(tmp_path):
    # (numbers as numbers, as the results files record them)
    finished = _finished(tmp_path, {**ARGS, "episodes": 100, "seed": 20000})
    bench._resume(tmp_path / "stalls.partial.json", ARGS, finished)
    assert bench.PARTIAL["rows"] == {"no fault": {"success_rate": 0.9, "label": "no fault"}}
    assert bench.PARTIAL["source"] == "stalls.json"
    assert bench.PARTIAL["kept_date"] == "then"  # recorded beside the new run's date
    older = {k: v for k, v in ARGS.items() if k != "seed"}  # made before --seed existed
    bench._resume(tmp_path / "stalls.partial.json", ARGS, _finished(tmp_path, older))
    assert list(bench.PARTIAL["rows"]) == ["no fault"]


@pytest.mark.parametrize("change", [{"episodes": "50"}, {"seed": "30000"}])
def test_a_finished_result_with_other_settings_or_without_the_flag_is_not_kept(tmp_path, change):
    finished = _finished(tmp_path, ARGS)
    bench._resume(tmp_path / "stalls.partial.json", {**ARGS, **change}, finished)
    assert bench.PARTIAL["rows"] == {}
    bench._resume(tmp_path / "stalls.partial.json", ARGS, None)  # no --only-missing
    assert bench.PARTIAL["rows"] == {} and bench.PARTIAL["kept_date"] is None
