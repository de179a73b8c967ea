"""scripts/stress.py's machinery on its cheapest case (one coarse cell compressed to 80 %,
under a second of solving): the case runs in its own process, the JSON has every field,
and the case either converged with finite positions and min J > 0 at the end, or was
refused with a reason."""
import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("case", "scene", "overrides", "description", "ranks", "command", "status", "reason", "step_cuts",
          "step_attempts", "newton_its", "newton_its_rejected", "min_J", "min_J_run", "positions_finite", "cells",
          "time_reached_h", "time_end_h", "wall_s", "process_s")


def test_stress_script_cheapest_case(tmp_path):
    out = tmp_path / "stress.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "stress.py"), "--cases", "compression80",
                        "--timeout", "50", "--json", str(out)], capture_output=True, text=True, timeout=58)
    assert out.exists(), (r.returncode, r.stderr[-2000:])
    data = json.loads(out.read_text())
    assert "commit" in data and data["ranks"] == 1
    (row,) = data["rows"]
    assert row["status"] in ("converged", "refused"), row  # not a crash, a hang or a NaN
    assert r.returncode == 0, r.stderr[-2000:]
    missing = [f for f in FIELDS if f not in row]
    assert not missing, (missing, row)
    assert row["case"] == "compression80" and "loading.max_strain=0.8" in row["overrides"]
    assert "| compression80 |" in r.stdout  # the table
    assert row["step_attempts"] >= 1 and row["newton_its"] > 0
    assert row["cells"] == 1
    if row["status"] == "converged":
        assert row["positions_finite"] is True
        assert math.isfinite(row["min_J"]) and 0.0 < row["min_J"] < 1.0  # compressed, not inverted
        assert 0.0 < row["min_J_run"] <= row["min_J"] + 1e-12
        assert row["time_reached_h"] == row["time_end_h"]
        assert row["reason"] == ""
    else:
        assert row["reason"].strip(), row
        assert row["positions_finite"] is True and row["min_J"] > 0.0
